"""An analytic helix reference with exact first and second derivatives (Assumption 2 of the paper).

NED earth frame (x north, y east, z down; m, rad). With τ = t − t_start and the bearing angle
ϑ(τ) = phase + ω τ measured from north towards east:

    x = x_c + R cos ϑ,   ẋ = −R ω sin ϑ,   ẍ = −R ω² cos ϑ
    y = y_c + R sin ϑ,   ẏ =  R ω cos ϑ,   ÿ = −R ω² sin ϑ
    z = z_0 + w τ,       ż = w,            z̈ = 0            (w > 0 dives: depth grows)

ω > 0 turns clockwise seen from above (as a positive yaw rate does). Roll and pitch are 0; yaw
follows `HeadingPolicy` and is left unwrapped (continuous), the controllers wrap angle errors.
Before t_start the reference holds the start pose; after t_start + duration (if set) it holds the
end pose, both with zero derivatives.

The paper's spiral x_d = 2 sin 0.1t, y_d = 2 cos 0.1t + 2, z_d = 0.5144 t (NED: the paper's
z_d = −0.5144 t, z up, is a dive) is centre (0, 2), R = 2, phase π/2, ω = −0.1 rad/s:
2 cos(π/2 − 0.1t) = 2 sin 0.1t and 2 sin(π/2 − 0.1t) = 2 cos 0.1t (`paper_spiral`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from autopilot.control.types import Reference

PAPER_DESCENT_RATE_M_S = 0.5144  # the paper's z_d = −0.5144 t, i.e. 1 knot down


class HeadingPolicy(Enum):
    FIXED = "fixed"  # ψ = heading_rad throughout (the paper: ψ_d = 0)
    TANGENT = "tangent"  # nose along the horizontal path: ψ = ϑ + sign(ω) π/2, ψ̇ = ω
    CENTRE = "centre"  # nose towards the helix axis: ψ = ϑ + π, ψ̇ = ω


@dataclass(frozen=True)
class Helix:
    """A helix about a vertical axis; see the module docstring for the equations."""

    centre_north_m: float
    centre_east_m: float
    radius_m: float
    rate_rad_s: float  # ω, signed
    phase_rad: float = 0.0  # ϑ at t_start
    start_depth_m: float = 0.0  # z_0
    descent_rate_m_s: float = 0.0  # w, positive = deeper
    start_time_s: float = 0.0
    duration_s: float | None = None  # None: no end
    heading: HeadingPolicy = HeadingPolicy.FIXED
    heading_rad: float = 0.0  # ψ for HeadingPolicy.FIXED

    def __post_init__(self) -> None:
        if not isinstance(self.heading, HeadingPolicy):
            raise ValueError(f"heading must be a HeadingPolicy, got {self.heading!r}")
        numbers = (
            self.centre_north_m,
            self.centre_east_m,
            self.radius_m,
            self.rate_rad_s,
            self.phase_rad,
            self.start_depth_m,
            self.descent_rate_m_s,
            self.start_time_s,
            self.heading_rad,
        )
        if not all(math.isfinite(v) for v in numbers):
            raise ValueError(f"helix parameters must be finite, got {numbers}")
        if self.radius_m < 0:
            raise ValueError(f"radius must be non-negative, got {self.radius_m}")
        if self.duration_s is not None and not (self.duration_s >= 0 and math.isfinite(self.duration_s)):
            raise ValueError(f"duration must be non-negative and finite, got {self.duration_s}")
        if self.heading is HeadingPolicy.TANGENT and (self.rate_rad_s == 0 or self.radius_m == 0):
            raise ValueError("a tangent heading needs a turning helix (rate and radius non-zero)")

    def reference(self, t: float) -> Reference:
        """η_d(t), η̇_d(t), η̈_d(t)."""
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        tau = t - self.start_time_s
        moving = True
        if tau < 0.0:
            tau, moving = 0.0, False
        elif self.duration_s is not None and tau > self.duration_s:
            tau, moving = self.duration_s, False
        w = self.rate_rad_s
        bearing = self.phase_rad + w * tau
        c, s = math.cos(bearing), math.sin(bearing)
        R = self.radius_m
        if self.heading is HeadingPolicy.FIXED:
            psi = self.heading_rad
        elif self.heading is HeadingPolicy.TANGENT:
            psi = bearing + math.copysign(0.5 * math.pi, w)
        else:
            psi = bearing + math.pi
        eta_d = np.array(
            [
                self.centre_north_m + R * c,
                self.centre_east_m + R * s,
                self.start_depth_m + self.descent_rate_m_s * tau,
                0.0,
                0.0,
                psi,
            ]
        )
        if not moving:
            return Reference(eta_d, np.zeros(6), np.zeros(6))
        psi_dot = 0.0 if self.heading is HeadingPolicy.FIXED else w
        eta_d_dot = np.array([-R * w * s, R * w * c, self.descent_rate_m_s, 0.0, 0.0, psi_dot])
        eta_d_ddot = np.array([-R * w * w * c, -R * w * w * s, 0.0, 0.0, 0.0, 0.0])
        return Reference(eta_d, eta_d_dot, eta_d_ddot)


def paper_spiral(start_time_s: float = 0.0) -> Helix:
    """The paper's desired trajectory: x = 2 sin 0.1t, y = 2 cos 0.1t + 2, z = 0.5144 t (NED), φ = θ = ψ = 0."""
    return Helix(
        centre_north_m=0.0,
        centre_east_m=2.0,
        radius_m=2.0,
        rate_rad_s=-0.1,
        phase_rad=0.5 * math.pi,
        start_depth_m=0.0,
        descent_rate_m_s=PAPER_DESCENT_RATE_M_S,
        start_time_s=start_time_s,
    )
