"""Records and the interface every controller keeps (issue 3).

Frames and units: η = [x, y, z, φ, θ, ψ] in the earth frame (NED, z down; m and rad), η̇ its time
derivative (m/s, rad/s). A controller returns the BODY force and moment τ (N, N·m); the allocator
turns τ into the eight thruster commands. The tracking error is e = η − η_d (the sign the paper's
eq. 12 uses), with the three angle errors wrapped to [−π, π).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Protocol

import numpy as np

from obfn_protocol.dof import N_DOF
from obfn_protocol.funnel import per_dof as per_dof  # one validator, shared with the protocol

_TWO_PI = 2.0 * math.pi


def _vec6(name: str, value: np.ndarray) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != (N_DOF,):
        raise ValueError(f"{name} must have shape (6,), got {array.shape}")
    if not math.isfinite(float(array.sum())):
        raise ValueError(f"{name} must be finite, got {array!r}")
    return array


@dataclass(frozen=True, slots=True)
class Reference:
    """Desired pose η_d and its exact first and second time derivatives (earth frame)."""

    eta_d: np.ndarray
    eta_d_dot: np.ndarray
    eta_d_ddot: np.ndarray

    def __post_init__(self) -> None:
        for name in ("eta_d", "eta_d_dot", "eta_d_ddot"):
            object.__setattr__(self, name, _vec6(name, getattr(self, name)))


@dataclass(frozen=True, slots=True)
class VehicleState:
    """Time (s, on the loop's clock) and the measured η, η̇ (Assumption 1 of the paper)."""

    t: float
    eta: np.ndarray
    eta_dot: np.ndarray

    def __post_init__(self) -> None:
        if not math.isfinite(self.t):
            raise ValueError(f"t must be finite, got {self.t!r}")
        object.__setattr__(self, "t", float(self.t))
        object.__setattr__(self, "eta", _vec6("eta", self.eta))
        object.__setattr__(self, "eta_dot", _vec6("eta_dot", self.eta_dot))


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """One controller step: the body force τ and what the campaign needs to judge it.

    tau: (6,) N, N·m. e: (6,) tracking error (m, rad). rho: (6,) funnel half-width ρ(t) of eq. (5)
    or None for a controller without a funnel; lower/upper: the bounds eq. (6) puts on e
    (−δρ and ρ, or −ρ and δρ) or None. s: (6,) the controller's sliding variable (eq. 13, s_e of
    eq. 35) or None. mu_hat: the adaptive robust bound of eq. (22)/(37). w_norm: ‖Ŵ‖_F.
    funnel_events: samples found outside the funnel since engagement (each re-armed the funnel).
    """

    tau: np.ndarray
    e: np.ndarray
    rho: np.ndarray | None = None
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    s: np.ndarray | None = None
    mu_hat: float = 0.0
    w_norm: float = 0.0
    funnel_events: int = 0


class Controller(Protocol):
    """The interface of PPATC, PPATC-paper, ATC and PID."""

    def reset(self, state: VehicleState, ref: Reference) -> None:
        """Engage at state.t: clear adaptive states, set up the funnel from the current error."""
        ...

    def update(self, state: VehicleState, ref: Reference, dt: float) -> ControlOutput:
        """One step; dt (s) is the sample period the output will be held for."""
        ...

    def actuated(self, achieved: np.ndarray) -> None:
        """The body force the allocator achieved for the last output (saturation included): the
        thruster-lag model and the anti-windup of `actuator.py` run on it. Call it after each
        allocation; a caller that never does leaves the model on the unsaturated demand."""
        ...


class ControllerKind(Enum):
    """The controllers the campaign compares; the value is the name results.json uses."""

    PPATC = "PPATC"  # eqs. (5)-(22) with the discrete-time-safe robust term (default)
    PPATC_PAPER = "PPATC-paper"  # eqs. (5)-(22) literally
    ATC = "ATC"  # eqs. (35)-(37), the paper's baseline
    PID = "PID"  # ArduSub-style cascaded position/attitude PID


def tracking_error(eta: np.ndarray, eta_d: np.ndarray) -> np.ndarray:
    """e = η − η_d with the angle errors wrapped to [−π, π) (a new array)."""
    e = eta - eta_d
    for i in (3, 4, 5):  # three scalars: cheaper than a numpy remainder on a slice
        v = float(e[i])
        if not -math.pi <= v < math.pi:
            e[i] = (v + math.pi) % _TWO_PI - math.pi
    return e


def inputs_finite(x: np.ndarray, ref: Reference, t: float, dt: float) -> bool:
    """True if the stacked errors x = [e; ė], η̈_d, t and dt are finite and dt > 0.

    x covers η, η_d, η̇ and η̇_d (a NaN or infinity in any of them makes the sum non-finite). The
    records validate at construction, but their arrays are mutable, so the hot path re-checks here
    at the cost of two reductions.
    """
    return dt > 0.0 and math.isfinite(float(x.sum()) + float(ref.eta_d_ddot.sum()) + t + dt)


def check_step(state: VehicleState, ref: Reference, dt: float | None = None) -> None:
    """ValueError naming the first non-finite input (or a bad dt); nothing if all is well."""
    for name, value in (
        ("state.eta", state.eta),
        ("state.eta_dot", state.eta_dot),
        ("ref.eta_d", ref.eta_d),
        ("ref.eta_d_dot", ref.eta_d_dot),
        ("ref.eta_d_ddot", ref.eta_d_ddot),
    ):
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{name} contains NaN or infinity ({value!r}); refusing to compute a command")
    if not math.isfinite(state.t):
        raise ValueError(f"state.t is not finite ({state.t!r})")
    if dt is not None and not (dt > 0.0 and math.isfinite(dt)):
        raise ValueError(f"dt must be a positive finite sample period, got {dt!r}")
