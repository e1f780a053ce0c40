"""The loop around the controller, taken into the design (issue 16): the thrusters' first-order lag,
the loop's delay, and saturation. Shared by PPATC, ATC and PID.

Thruster lag. Each thruster's thrust follows Ṫ = (T* − T)/T_a towards the static map of its command
(`sil_plant/thrusters.py`; T_a = `ThrusterSpec.time_constant_s`, the T200's spin-up). The map and B0
are linear, so the body force τ_a = B0 T follows the force the allocator achieved, τ_c, through the
same lag; over a sample T held by the zero-order hold, exactly

    τ_a[k+1] = α τ_a[k] + (1 − α) τ_c[k],        α = e^(−T/T_a)                          (L1)

`LagCompensator` runs (L1) on the force the allocator actually achieved (saturation included, so the
model never believes in thrust that was not asked for) and inverts it: the demand

    τ_c[k] = (τ*[k] − α τ̂_a[k]) / (1 − α)                                               (L2)

gives τ_a[k+1] = τ*[k] wherever the thrusters are not saturated. The 50 ms lag, whose pole sits at
20 rad/s below the funnel's ε-loop (r K2 ≈ 300 s⁻¹), becomes one sample of pure delay, which the
gain rule below accounts for. Where (L2) asks more than the thrusters give, the allocator saturates
and (L1) carries on from what was achieved: the inversion catches up over the next samples, and the
adaptive laws are told (`saturated`) so that they do not integrate an error the thrusters could not
have removed.

Loop delay and the gain rule. Per DOF the sampled ε-loop near a sample is s[k+1] = s[k] − κ s[k−d]
(κ = T r_i times the loop's gain, d samples between a state and the force it asks for taking
effect: the command delay, the state's age, and the one sample (L2) leaves of the lag). Its
characteristic polynomial z^(d+1) − z^d + κ has all roots inside the unit circle iff

    0 < κ < κ_max(d) = 2 sin(π / (2 (2d + 1)))                                           (L3)

(d = 0: 2, the zero-order-hold bound; d = 1: 1; d = 2: 0.618; d = 4: 0.347; tests check it against
the roots). `loop_gain_limit(d, fraction)` returns fraction · κ_max(d); PPATC's discrete-time-safe
rule keeps its per-sample gain at or below it, with fraction ½ (a gain margin of 2, 6 dB) by
default — which for d = 0 is the κ = 1 the rule had before the lag and the delay were in it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MAX_DELAY_TICKS = 50  # a loop delayed by more has other problems than its gain
SATURATION_TOLERANCE = 1e-6  # relative shortfall of the achieved force that counts as saturated


def loop_gain_limit(delay_ticks: int, fraction: float = 0.5) -> float:
    """fraction · κ_max(d) of (L3): the largest per-sample loop gain allowed with d samples of delay."""
    if isinstance(delay_ticks, bool) or not isinstance(delay_ticks, int) or delay_ticks < 0:
        raise ValueError(f"delay_ticks must be a non-negative integer, got {delay_ticks!r}")
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction of the stability bound must lie in (0, 1), got {fraction!r}")
    return fraction * 2.0 * math.sin(math.pi / (2.0 * (2 * delay_ticks + 1)))


class LagCompensator:
    """(L1) and (L2) for six DOFs of body force; T_a = 0 passes the demand through (the paper's τ = B0u)."""

    def __init__(self, time_constant_s: float) -> None:
        if not (math.isfinite(time_constant_s) and time_constant_s >= 0.0):
            raise ValueError(f"thruster time constant must be non-negative and finite, got {time_constant_s!r}")
        self.time_constant_s = float(time_constant_s)
        self.tau_delivered = np.zeros(6)  # τ̂_a, the model's delivered body force [N, N·m]
        self.saturated = np.zeros(6, dtype=bool)  # DOFs whose last demand was not achieved
        self._demand = np.zeros(6)  # the last τ_c handed to the allocator
        self._dt = math.nan
        self._alpha = 0.0

    @property
    def active(self) -> bool:
        return self.time_constant_s > 0.0

    @property
    def delay_ticks(self) -> int:
        """Samples of delay (L2) leaves of the lag: 1 when it inverts a lag, else 0."""
        return 1 if self.active else 0

    def reset(self, tau_delivered: np.ndarray | None = None) -> None:
        """Start from a delivered force (default 0: the thrusters at rest) with nothing saturated."""
        self.tau_delivered[:] = 0.0 if tau_delivered is None else tau_delivered
        self._demand[:] = self.tau_delivered
        self.saturated[:] = False

    def demand(self, tau_wanted: np.ndarray, dt: float) -> np.ndarray:
        """τ_c of (L2) for the force τ* wanted one sample from now (a new array)."""
        if not self.active:
            tau = np.array(tau_wanted, dtype=float)
        else:
            if dt != self._dt:
                self._alpha = math.exp(-dt / self.time_constant_s)
                self._dt = dt
            a = self._alpha
            tau = (tau_wanted - a * self.tau_delivered) / (1.0 - a)
        self._demand[:] = tau
        return tau

    def actuated(self, achieved: np.ndarray) -> None:
        """The force the allocator achieved for the last demand: (L1) steps on it; a DOF whose
        demand it fell short of is marked saturated until the next call."""
        np.greater(np.abs(self._demand - achieved), SATURATION_TOLERANCE * (1.0 + np.abs(self._demand)),
                   out=self.saturated)  # fmt: skip
        if self.active:
            a = self._alpha
            self.tau_delivered *= a
            self.tau_delivered += (1.0 - a) * achieved
        else:
            self.tau_delivered[:] = achieved


@dataclass(frozen=True)
class LoopSpec:
    """What a controller is told of the loop around it.

    actuator_lag_s: the thrusters' first-order time constant T_a (s); None takes the vehicle's
    (`ThrusterSpec.time_constant_s`, 50 ms for the T200); 0 is the paper's instantaneous τ = B0 u.
    state_delay_ticks: samples by which the state handed to the controller is older than its
    reference (the pose is then predicted forward, η + θ η̇, θ = ticks · T).
    command_delay_ticks: samples from a command's computation to its arrival at the thrusters
    (counted in (L3) only: with the state fresh and the reference at the same instant, the error's
    own change over a few samples is negligible).
    """

    actuator_lag_s: float | None = None
    state_delay_ticks: int = 0
    command_delay_ticks: int = 0

    def __post_init__(self) -> None:
        lag = self.actuator_lag_s
        if lag is not None and not (math.isfinite(lag) and lag >= 0.0):
            raise ValueError(f"actuator_lag_s must be None or non-negative, got {lag!r}")
        for name in ("state_delay_ticks", "command_delay_ticks"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= MAX_DELAY_TICKS:
                raise ValueError(f"{name} must be an integer in 0..{MAX_DELAY_TICKS}, got {v!r}")


PAPER_LOOP = LoopSpec(actuator_lag_s=0.0)  # the paper's idealisation: instant thrust, no delay


class ControlLoop:
    """The loop as one controller sees it: (L1)-(L2), the state's age, and d of (L3)."""

    def __init__(self, spec: LoopSpec, vehicle_lag_s: float) -> None:
        self.spec = spec
        self.compensator = LagCompensator(vehicle_lag_s if spec.actuator_lag_s is None else spec.actuator_lag_s)
        self.state_delay_ticks = spec.state_delay_ticks
        self.delay_ticks = spec.state_delay_ticks + spec.command_delay_ticks + self.compensator.delay_ticks

    def predict_error(self, e: np.ndarray, eta_dot: np.ndarray, dt: float) -> None:
        """e ← e + θ η̇ in place: the error of the pose θ = state_delay_ticks · T later."""
        if self.state_delay_ticks:
            e += (self.state_delay_ticks * dt) * eta_dot

    def reset(self) -> None:
        self.compensator.reset()

    def demand(self, tau_wanted: np.ndarray, dt: float) -> np.ndarray:
        return self.compensator.demand(tau_wanted, dt)

    def actuated(self, achieved: np.ndarray) -> None:
        self.compensator.actuated(achieved)

    @property
    def saturated(self) -> np.ndarray:
        return self.compensator.saturated
