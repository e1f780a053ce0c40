"""A position/attitude PID of the kind ArduSub flies (AC_PosControl / AC_AttitudeControl cascade).

Per DOF, in the earth frame (η, η̇; angles as Euler angles, errors wrapped):

    v_t = η̇_d + K_p,pos (η_d − η)                    P on position → velocity target + feed-forward
    I  ← clamp(I + K_i,vel (v_t − η̇) T, ±I_max)       integrator with ArduPilot's imax clamp
    a  = η̈_d + K_p,vel (v_t − η̇) + I                 PI on velocity + acceleration feed-forward
    τ  = M_η a                                        nominal inertia only: no model of A

Gains (chosen, not ArduSub's stock numbers, which are for thrust-normalised outputs): without the
integrator the loop is ë + K_p,vel ė + K_p,vel K_p,pos e = 0, translation s² + 4s + 4 (a double
pole at 2 rad/s, critically damped), rotation s² + 8s + 24 (ω_n = 4.9 rad/s, ζ = 0.82). The PI
zero K_i/K_p,vel = 0.5 rad/s sits well below those poles, so the integrator removes steady drag
and buoyancy (heave at the paper's 0.51 m/s dive needs ~38 N, 0.18 m/s² on 215 kg of heave mass)
without ringing. I_max = 0.5 m/s² and 1 rad/s² cover those loads with margin. Per sample
K_p,vel T ≤ 0.04 at 200 Hz: rate-insensitive, as a baseline should be.

`PIDGains.bandwidth_matched(funnel, adaptive)` is the fair baseline of issue 16: the same cascade
with PPATC's closed-loop poles (its docstring derives it). The stock gains stay the default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from autopilot.control.actuator import ControlLoop, LoopController, LoopSpec
from autopilot.control.types import (
    ControlOutput,
    Reference,
    VehicleState,
    check_step,
    per_dof,
)
from autopilot.vehicle.model import VehicleModel

if TYPE_CHECKING:
    from autopilot.control.funnel import FunnelSpec
    from autopilot.control.rbf import AdaptiveGains

MATCHED_I_MAX = 5.0  # m/s², rad/s²: wide enough never to bind (PPATC's RBF bias has no clamp)


@dataclass(frozen=True)
class PIDGains:
    """Per DOF (surge, sway, heave, roll, pitch, yaw); one value or six."""

    kp_pos: float | tuple[float, ...] = (1.0, 1.0, 1.0, 3.0, 3.0, 3.0)  # 1/s
    kp_vel: float | tuple[float, ...] = (4.0, 4.0, 4.0, 8.0, 8.0, 8.0)  # 1/s
    ki_vel: float | tuple[float, ...] = (2.0, 2.0, 2.0, 4.0, 4.0, 4.0)  # 1/s²
    i_max: float | tuple[float, ...] = (0.5, 0.5, 0.5, 1.0, 1.0, 1.0)  # m/s², rad/s²
    accel_feedforward: bool = True

    def __post_init__(self) -> None:
        for name in ("kp_pos", "kp_vel", "i_max"):
            object.__setattr__(self, name, per_dof(name, getattr(self, name)))
        ki = per_dof("ki_vel", self.ki_vel, positive=False)
        if min(ki) < 0:
            raise ValueError(f"ki_vel must be non-negative, got {ki}")
        object.__setattr__(self, "ki_vel", ki)

    @classmethod
    def bandwidth_matched(
        cls,
        funnel: FunnelSpec,
        adaptive: AdaptiveGains,
        loop_rate_hz: float | None = None,
        zoh_gain_limit: float = 1.0,
        i_max: float = MATCHED_I_MAX,
    ) -> PIDGains:
        """The PID with PPATC's closed-loop poles near its settling point (issue 16, item 6).

        PPATC linearised where it settles. Converged (ρ = ρ∞, ρ̇ = ρ̈ = 0) near ε = 0, i.e.
        z* = (a + b)/2 = ±(1 − δ)/2 (0.45 for δ = 0.1), ε ≈ r (e − e*) with
            r = (∂S⁻¹/∂z)(z*)/ρ∞ = 2/((1 + δ) ρ∞)          (519.5 /m at ρ∞ = 3.5 mm, δ = 0.1),
        ṙ ≈ 0 there (p = q), so R⁻¹L ≈ λ ė − η̈_d and law (20), read as η̈, gives with ẽ = e − e*
            ë = −λ ė − K2 r (λ ẽ + ė) − D̂ + D,
        and the RBF network's middle node (h ≈ 1 for |x| ≪ b, the others h_j(0) = e^(−‖c_j‖²/2b²))
        makes D̂ an integrator: D̂̇ ≈ τ_w H r (λ ẽ + ė), H = Σ_j h_j(0)² (law 21, leak β neglected).
        Its characteristic polynomial is
            s³ + (λ + K2 r) s² + (K2 r λ + τ_w H r) s + τ_w H r λ.
        The PID (module docstring) has s³ + K_p,vel s² + (K_p,vel K_p,pos + K_i) s + K_i K_p,pos.
        Equal coefficients, per DOF:
            K_p,vel = λ + K2 r
            K_p,vel K_p,pos² − (K2 r λ + τ_w H r) K_p,pos + τ_w H r λ = 0   (root nearest λ)
            K_i = τ_w H r λ / K_p,pos
        (the root nearest λ keeps PPATC's structure: the integrator is driven by ≈ λ e + ė). If the
        quadratic has no real root the approximation K_p,pos = K2 r λ/(λ + K2 r), K_i = τ_w H r is
        used. With the paper's gains (λ 0.125, K2 0.6, τ_w 0.5) at ρ∞ = 3.5 mm: K_p,vel = 311.8 s⁻¹,
        K_p,pos = 0.125 s⁻¹, K_i = 272.5 s⁻² (H = 1.049); the closed loop's poles are PPATC's:
        −310.8, −0.877 and −0.125 rad/s. "Same bandwidth" therefore means the same three poles, not a
        crossover read off a plot. What is not matched: the funnel itself (the PID settles at e = 0,
        PPATC at e* = 0.45 ρ∞ inside the asymmetric funnel), the model feed-forward A of eq. (14),
        the robust term, and the nonlinear gain growth of r towards the funnel's edge.

        loop_rate_hz: if given, PPATC's rule (i) is applied as it is in flight, K2 r T ≤ κ
        (K_p,vel = λ + min(K2 r, κ f)). I_max (default 5 m/s², rad/s²) is wide enough not to bind.
        """
        delta = np.asarray(funnel.delta, dtype=float)
        rho_inf = np.asarray(funnel.rho_inf, dtype=float)
        lam = np.asarray(adaptive.lam, dtype=float)
        k2 = np.asarray(adaptive.k2, dtype=float)
        tau_w = np.asarray(adaptive.tau_w, dtype=float)
        r = 2.0 / ((1.0 + delta) * rho_inf)
        k2r = k2 * r
        if loop_rate_hz is not None:
            k2r = np.minimum(k2r, zoh_gain_limit * loop_rate_hz)
        c = adaptive.rbf.centres()
        h0 = np.exp(-np.einsum("ij,ij->i", c, c) / (2.0 * adaptive.rbf.width**2))
        big_h = float(h0 @ h0)
        kp_vel = lam + k2r
        b_coef = k2r * lam + tau_w * big_h * r
        c_coef = tau_w * big_h * r * lam
        disc = b_coef * b_coef - 4.0 * kp_vel * c_coef
        kp_pos = np.empty(6)
        ki = np.empty(6)
        for i in range(6):
            if disc[i] >= 0.0:
                roots = (b_coef[i] + np.array([-1.0, 1.0]) * math.sqrt(disc[i])) / (2.0 * kp_vel[i])
                kp_pos[i] = roots[np.argmin(np.abs(roots - lam[i]))]
                ki[i] = c_coef[i] / kp_pos[i]
            else:
                kp_pos[i] = k2r[i] * lam[i] / kp_vel[i]
                ki[i] = tau_w[i] * big_h * r[i]
        return cls(
            kp_pos=tuple(float(v) for v in kp_pos),
            kp_vel=tuple(float(v) for v in kp_vel),
            ki_vel=tuple(float(v) for v in ki),
            i_max=float(i_max),
        )


class PID(LoopController):
    """The cascade of the module docstring; output via the nominal M_η of eq. (14)."""

    def __init__(
        self, model: VehicleModel, gains: PIDGains | None = None, loop: LoopSpec | None = None
    ) -> None:
        self.model = model
        self.loop = ControlLoop(loop, model.params.thruster.time_constant_s)
        self.gains = gains if gains is not None else PIDGains()
        self._kp_pos = np.array(self.gains.kp_pos)
        self._kp_vel = np.array(self.gains.kp_vel)
        self._ki_vel = np.array(self.gains.ki_vel)
        self._i_max = np.array(self.gains.i_max)
        self._ff = 1.0 if self.gains.accel_feedforward else 0.0
        self.integrator = np.zeros(6)  # m/s², rad/s²
        self.engaged = False
        self._x = np.empty(12)

    def reset(self, state: VehicleState, ref: Reference) -> None:
        """Engage with the integrator at zero."""
        check_step(state, ref)
        self.integrator[:] = 0.0
        self.loop.reset()
        self.engaged = True

    def update(self, state: VehicleState, ref: Reference, dt: float) -> ControlOutput:
        if not self.engaged:
            raise RuntimeError("PID.update before reset: engage the controller first")
        e, e_dot = self.loop.errors(state, ref, dt, self._x)  # e over the state's age (actuator.py)
        vel_err = -(self._kp_pos * e) - e_dot  # v_t − η̇ = K_p,pos(η_d − η) + η̇_d − η̇
        integ = np.clip(self.integrator + self._ki_vel * vel_err * dt, -self._i_max, self._i_max)
        a = self._ff * ref.eta_d_ddot + self._kp_vel * vel_err + integ
        tau_d = self.model.earth_frame_force(state.eta, state.eta_dot, a, with_A=False)  # M_η a
        tau = self.loop.command(tau_d, dt, "PID")  # the thrusters' lag inverted (actuator.py)
        self.integrator = integ
        return ControlOutput(tau=tau, e=e)
