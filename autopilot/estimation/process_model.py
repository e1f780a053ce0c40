"""The navigation filter's state and process model: filterpy's EKF propagated by the nominal
equations of motion driven by the commanded body force τ (model-aided navigation).

State (20):  x = [η (6); ν (6); b_g (3); v_c (2); d (3)]
    η = [x, y, z, φ, θ, ψ]  NED position [m], ZYX Euler angles [rad]
    ν = [u, v, w, p, q, r]  body velocity over ground [m/s, rad/s]
    b_g                     gyro bias [rad/s], a random walk
    v_c = [v_N, v_E]        horizontal current in NED [m/s], a random walk (estimated, not
                            process noise: it biases the model's drag, and the DVL's
                            ground velocity against the model's water velocity makes it observable)
    d                       body-frame linear acceleration the nominal model misses [m/s²], a
                            random walk: model error (the plant's parameters are 20 % off),
                            a thruster fault (the thrusters' lag is in the drive,
                            NavFilter._lagged). It is slow, so white process noise alone would be too
                            loose at DVL rate and too tight over seconds; as a state the DVL sees it.
Process model (model-aided navigation, Hegrenæs & Hallingstad 2011):
    η̇ = J(η)ν (Fossen 2011, eq. 2.40),  ν̇ = eq. (1) with ν_r = ν − [Rᵀ(v_N, v_E, 0); 0], + [d; 0],
    ḃ_g = 0,  v̇_c = 0,  ḋ = 0,  plus white process noise (EstimatorParams).
Propagation is one Euler step per tick (dt ≤ max_step_s; the vehicle's fastest pole is ~1 s⁻¹);
F = I + dt·∂f/∂x with the Jacobian by forward differences of the model, one of its 11 non-trivial
columns refreshed per tick in turn (all within 44 ms at 250 Hz), so the tick cost stays flat.
filterpy's ExtendedKalmanFilter holds x, P, F, Q and runs the prediction (predict_x replaced);
the update is written here: filterpy's neither gates nor fuses late measurements, and with
scipy 1.17 its scipy.linalg.inv alone costs ~40 µs a call, a third of the tick budget.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from autopilot.estimation.params import EstimatorParams
from autopilot.vehicle.model import VehicleModel

N_STATE = 20
POS, ATT, LIN, ANG, BIAS, CUR, DACC = (
    slice(0, 3),
    slice(3, 6),
    slice(6, 9),
    slice(9, 12),
    slice(12, 15),
    slice(15, 17),
    slice(17, 20),
)
ROLL, PITCH, YAW = 3, 4, 5
# States that eq. (1) depends on nonlinearly: attitude, velocity, current (position and gyro bias do not
# enter it; d enters linearly, ∂ν̇₁/∂d = I, set once).
_FD_COLUMNS = (3, 4, 5, 6, 7, 8, 9, 10, 11, 15, 16)


def wrap_angle(a: float) -> float:
    """a wrapped to [−π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def wrap_state(x: np.ndarray) -> None:
    x[ROLL] = wrap_angle(x[ROLL])
    x[YAW] = wrap_angle(x[YAW])


class ModelAidedEKF(ExtendedKalmanFilter):
    """filterpy's EKF with predict_x replaced by the nominal model of eq. (1) driven by τ."""

    def __init__(self, model: VehicleModel, params: EstimatorParams) -> None:
        super().__init__(dim_x=N_STATE, dim_z=1)
        self.model = model
        self.x = np.zeros(N_STATE)
        self.dt = 0.0
        self.xdot = np.zeros(N_STATE)  # f(x, τ) at the last prior state (used to align late samples)
        self.Fc = np.zeros((N_STATE, N_STATE))  # ∂f/∂x, finite differences
        self._fp = np.zeros(N_STATE)
        self._xp = np.zeros(N_STATE)
        self._current = np.zeros(3)
        self._col = 0
        self._ncols = params.jacobian_columns_per_tick
        self._h = params.jacobian_step
        p = params
        qc = np.concatenate(
            [
                np.full(3, p.position_noise_m),
                np.full(3, p.attitude_noise_rad),
                [p.linear_accel_noise, p.linear_accel_noise, p.heave_accel_noise],
                np.full(3, p.angular_accel_noise),
                np.full(3, p.gyro_bias_walk),
                np.full(2, p.current_walk),
                np.full(3, p.accel_bias_walk),
            ]
        )
        self._qc2 = qc**2
        self.qc2 = self._qc2  # the process noise's spectral density per state (read-only use)
        self.Fc[LIN, DACC] = np.eye(3)
        self.F = np.eye(N_STATE)
        self.Q = np.zeros((N_STATE, N_STATE))
        self._eye = np.eye(N_STATE)

    def derivative(self, x: np.ndarray, tau: np.ndarray, out: np.ndarray) -> None:
        """out[:12] = [J(η)ν; ν̇] (eq. 2.40, eq. 1) with the estimated horizontal current."""
        self._current[:2] = x[CUR]
        out[:12] = self.model.state_derivative(x[:12], tau, self._current)
        out[LIN] += x[DACC]

    def refresh_jacobian(self, tau: np.ndarray, ncols: int) -> None:
        """Forward differences of f for `ncols` of the dependent columns, in turn."""
        x, f0, xp, fp, h = self.x, self.xdot, self._xp, self._fp, self._h
        for _ in range(ncols):
            c = _FD_COLUMNS[self._col]
            self._col = (self._col + 1) % len(_FD_COLUMNS)
            xp[:] = x
            xp[c] += h
            self.derivative(xp, tau, fp)
            self.Fc[:12, c] = (fp[:12] - f0[:12]) / h

    def full_jacobian(self, tau: np.ndarray) -> None:
        self.derivative(self.x, tau, self.xdot)
        self.refresh_jacobian(tau, len(_FD_COLUMNS))

    def predict_x(self, u: np.ndarray = 0) -> None:  # type: ignore[assignment]  # filterpy's signature
        """x_k+1 = x_k + dt f(x_k, τ) (Euler), and F = I + dt ∂f/∂x, Q = diag(q²) dt for predict()."""
        self.derivative(self.x, u, self.xdot)
        self.refresh_jacobian(u, self._ncols)
        np.multiply(self.Fc, self.dt, out=self.F)
        self.F += self._eye
        self.Q.flat[:: N_STATE + 1] = self._qc2 * self.dt
        x = self.x + self.xdot * self.dt
        wrap_state(x)
        self.x = x
