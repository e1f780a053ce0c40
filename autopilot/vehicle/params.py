"""The OBFN's physical parameters: one typed place, with units and sources.

Sources
-------
* Table 1 of the paper (Qin et al., "Prescribed performance adaptive fault-tolerant trajectory
  tracking control for an ocean bottom flying node"): added masses, linear and quadratic damping.
  The table prints magnitudes; Fossen's hydrodynamic derivatives are their negatives
  (X_u̇ = -40.6 kg, ...). We store the positive magnitudes and build M_A = diag(added),
  D = diag(linear) + diag(quadratic)|ν_r|.
* The paper's Tables 2-3 (inertia coefficients, initial state) are missing from the text. The
  rigid-body values below are chosen, not measured; README "Where every parameter comes from"
  gives the reasoning:
  - mass 100 kg. Table 1's translational added masses (40.6, 82.3, 114.6 kg) are 0.4-1.15 of the
    body mass for a flattened body of about 1.2 m x 1.0 m x 0.5 m: added mass in heave of a flat
    disc-like body exceeds its mass, in surge it is a fraction of it. A 100 kg body of that size
    displaces 0.0975 m³ of sea water (ρ = 1025 kg/m³), a plausible hull volume.
  - inertia of a uniform 1.2 x 1.0 x 0.5 m box of 100 kg: Ixx = m(B²+H²)/12 = 10.4,
    Iyy = m(L²+H²)/12 = 14.1, Izz = m(L²+B²)/12 = 20.3 kg·m².
  - centre of buoyancy at the body origin, centre of gravity 5 cm below it (z down), so BG·W
    = 49 N·m/rad of roll and pitch stiffness.
  - buoyancy 0.5 % above weight (about 4.9 N net up): near-neutral, and a dead vehicle surfaces.
* Thrusters: Blue Robotics T200 class at 20 V (its rated maximum supply), the thruster of ArduSub's
  BlueROV2 Heavy whose vectored 6-DOF frame this layout scales up: 6.7 kgf forward (65.7 N) and
  5.05 kgf reverse (49.5 N) from the T200's published performance table. At 16 V (5.25 / 4.1 kgf)
  the pitch axis saturates on the paper's spiral: the current's Munk moment (Z_ẇ − X_u̇)·u_r·w_r
  reaches ~40 N·m in gusts, and the campaign's saturation sweep (README) shows where it breaks.
  The 50 ms first-order spin-up constant is an assumption (a propeller of that size reaches speed
  in tens of milliseconds); the paper's own
  campaign treats thrust as instantaneous (time constant 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import cast

import numpy as np

from autopilot.vehicle.frame import VECTORED_6DOF_HEAVY, ThrusterMount
from obfn_protocol.dof import DOF_NAMES as DOF_NAMES
from obfn_protocol.dof import DOF_UNITS as DOF_UNITS

GRAVITY_M_S2 = 9.81
SEA_WATER_DENSITY_KG_M3 = 1025.0
KGF_N = 9.80665


def _vec(values, n: int) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    if array.shape != (n,) or not np.all(np.isfinite(array)):
        raise ValueError(f"expected {n} finite numbers, got {values!r}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class RigidBody:
    """Mass properties about the body origin (the centre of buoyancy), body frame x fwd, z down."""

    mass_kg: float = 100.0
    inertia_kg_m2: tuple[float, float, float] = (10.4, 14.1, 20.3)  # Ixx, Iyy, Izz (box 1.2x1.0x0.5 m)
    r_g_m: tuple[float, float, float] = (0.0, 0.0, 0.05)  # CG 5 cm below CB
    r_b_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    buoyancy_ratio: float = 1.005  # B / W: near-neutral, slightly positive

    def __post_init__(self) -> None:
        if not self.mass_kg > 0 or min(self.inertia_kg_m2) <= 0 or not self.buoyancy_ratio > 0:
            raise ValueError("mass, inertia and buoyancy ratio must be positive")

    @property
    def weight_N(self) -> float:
        return self.mass_kg * GRAVITY_M_S2

    @property
    def buoyancy_N(self) -> float:
        return self.weight_N * self.buoyancy_ratio


@dataclass(frozen=True)
class Hydrodynamics:
    """Table 1 of the paper, as positive magnitudes, ordered surge, sway, heave, roll, pitch, yaw."""

    # X_u̇, Y_v̇, Z_ẇ [kg]; K_ṗ, M_q̇, N_ṙ [kg·m²]
    added_mass: tuple[float, ...] = (40.6, 82.3, 114.6, 55.7, 76.5, 59.1)
    # X_u, Y_v, Z_w [kg/s]; K_p, M_q, N_r [kg·m²/s]
    linear_damping: tuple[float, ...] = (21.9, 47.4, 53.5, 71.9, 97.3, 86.9)
    # X_u|u|, Y_v|v|, Z_w|w| [kg/m]; K_p|p|, M_q|q|, N_r|r| [kg·m²]
    quadratic_damping: tuple[float, ...] = (24.5, 34.7, 40.2, 42.1, 48.3, 39.3)

    def __post_init__(self) -> None:
        for name in ("added_mass", "linear_damping", "quadratic_damping"):
            if np.any(_vec(getattr(self, name), 6) < 0):
                raise ValueError(f"{name} must be non-negative magnitudes")


@dataclass(frozen=True)
class ThrusterSpec:
    """One thruster class: static thrust limits and first-order response."""

    name: str = "Blue Robotics T200 @ 20 V"
    max_forward_N: float = 6.7 * KGF_N  # 65.7 N
    max_reverse_N: float = 5.05 * KGF_N  # 49.5 N
    supply_voltage_V: float = 20.0
    # ESC telemetry at full thrust either way (T200 published performance data, at 16 V: the
    # figures a health detector compares against; rpm ∝ √thrust, current ∝ thrust^1.5)
    max_rpm: float = 3500.0
    max_current_A: float = 24.0
    idle_current_A: float = 0.1  # ESC electronics with the motor stopped (assumed)
    time_constant_s: float = 0.05  # assumed spin-up lag; 0 = instantaneous (the paper)

    def __post_init__(self) -> None:
        if not (
            self.max_forward_N > 0
            and self.max_reverse_N > 0
            and self.time_constant_s >= 0
            and self.supply_voltage_V > 0
            and self.max_rpm > 0
            and self.max_current_A > 0
            and self.idle_current_A >= 0
        ):
            raise ValueError(
                "thrust limits, voltage, rpm and current must be positive; time constant and idle current non-negative"
            )

    def thrust_N(self, command: np.ndarray) -> np.ndarray:
        """Static map from command in [-1, 1] to thrust, asymmetric saturation."""
        c = np.clip(command, -1.0, 1.0)
        return np.where(c >= 0.0, c * self.max_forward_N, c * self.max_reverse_N)


@dataclass(frozen=True)
class VehicleParams:
    rigid_body: RigidBody = field(default_factory=RigidBody)
    hydrodynamics: Hydrodynamics = field(default_factory=Hydrodynamics)
    thruster: ThrusterSpec = field(default_factory=ThrusterSpec)
    frame: tuple[ThrusterMount, ...] = VECTORED_6DOF_HEAVY

    @property
    def n_thrusters(self) -> int:
        return len(self.frame)

    def scaled(self, factors: np.ndarray) -> VehicleParams:
        """A copy with each uncertain scalar multiplied by its factor, in `SCALE_LAYOUT` order:
        mass, 3 inertias, 6 added masses, 6 linear and 6 quadratic damping terms (22 in all).

        Buoyancy follows the mass through `buoyancy_ratio`: a real vehicle is ballasted to
        near-neutral whatever its true mass, so the weight error does not become a 200 N heave load.
        """
        f = np.asarray(factors, dtype=float)
        if f.shape != (len(SCALE_LAYOUT),) or not np.all(np.isfinite(f)) or np.any(f <= 0):
            raise ValueError(f"need {len(SCALE_LAYOUT)} positive finite scale factors")
        rb, hd = self.rigid_body, self.hydrodynamics
        return replace(
            self,
            rigid_body=replace(
                rb,
                mass_kg=float(rb.mass_kg * f[0]),
                inertia_kg_m2=cast(
                    tuple[float, float, float], tuple(float(v) for v in np.multiply(rb.inertia_kg_m2, f[1:4]))
                ),
            ),
            hydrodynamics=Hydrodynamics(
                added_mass=tuple(float(v) for v in np.multiply(hd.added_mass, f[4:10])),
                linear_damping=tuple(float(v) for v in np.multiply(hd.linear_damping, f[10:16])),
                quadratic_damping=tuple(float(v) for v in np.multiply(hd.quadratic_damping, f[16:22])),
            ),
        )


SCALE_LAYOUT = (
    ("mass",)
    + tuple(f"inertia_{a}" for a in "xyz")
    + tuple(f"added_mass_{d}" for d in DOF_NAMES)
    + tuple(f"linear_damping_{d}" for d in DOF_NAMES)
    + tuple(f"quadratic_damping_{d}" for d in DOF_NAMES)
)


DEFAULT_VEHICLE = VehicleParams()
