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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot.control.actuator import ControlLoop, LoopSpec
from autopilot.control.types import (
    ControlOutput,
    Reference,
    VehicleState,
    check_step,
    inputs_finite,
    per_dof,
    tracking_error,
)
from autopilot.vehicle.model import VehicleModel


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


class PID:
    """The cascade of the module docstring; output via the nominal M_η of eq. (14)."""

    def __init__(self, model: VehicleModel, gains: PIDGains | None = None, loop: LoopSpec | None = None) -> None:
        self.model = model
        self.loop = ControlLoop(loop if loop is not None else LoopSpec(), model.params.thruster.time_constant_s)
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

    def actuated(self, achieved: np.ndarray) -> None:
        """The body force the allocator achieved for the last command (the lag model's input)."""
        self.loop.actuated(achieved)

    def update(self, state: VehicleState, ref: Reference, dt: float) -> ControlOutput:
        if not self.engaged:
            raise RuntimeError("PID.update before reset: engage the controller first")
        e = tracking_error(state.eta, ref.eta_d)
        x = self._x
        x[:6] = e
        e_dot = np.subtract(state.eta_dot, ref.eta_d_dot, out=x[6:])
        if not inputs_finite(x, ref, state.t, dt):
            check_step(state, ref, dt)  # raises ValueError naming the bad input
        self.loop.predict_error(e, state.eta_dot, dt)  # the state's age (actuator.LoopSpec)
        x[:6] = e
        vel_err = -(self._kp_pos * e) - e_dot  # v_t − η̇ = K_p,pos(η_d − η) + η̇_d − η̇
        integ = np.clip(self.integrator + self._ki_vel * vel_err * dt, -self._i_max, self._i_max)
        a = self._ff * ref.eta_d_ddot + self._kp_vel * vel_err + integ
        _, M_eta = self.model.earth_frame_terms(state.eta, state.eta_dot)
        tau = self.loop.demand(M_eta @ a, dt)  # the thrusters' lag inverted (actuator.py)
        if not math.isfinite(float(tau.sum())):
            raise ValueError("PID produced a non-finite force from finite input (error beyond float range?)")
        self.integrator = integ
        return ControlOutput(tau=tau, e=e)
