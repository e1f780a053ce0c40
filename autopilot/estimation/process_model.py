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
filterpy's ExtendedKalmanFilter holds x, P, F, Q and runs the prediction (predict_x replaced by
the compiled step, `kernels`);
the update is written here: filterpy's neither gates nor fuses late measurements, and with
scipy 1.17 its scipy.linalg.inv alone costs ~40 µs a call, a third of the tick budget.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from autopilot.estimation.params import EstimatorParams
from autopilot.estimation.state_layout import DACC, LIN, N_STATE
from autopilot.vehicle.model import VehicleModel


class ModelAidedEKF(ExtendedKalmanFilter):
    """filterpy's EKF with predict_x replaced by the nominal model of eq. (1) driven by τ
    (compiled, `kernels.predict_x`); filterpy's predict() then forms F P Fᵀ + Q and the priors."""

    def __init__(self, model: VehicleModel, params: EstimatorParams) -> None:
        from autopilot.estimation import kernels  # numba: loaded by a process that runs this filter

        kernels.load()
        super().__init__(dim_x=N_STATE, dim_z=1)
        self._kernels = kernels
        self.model = model
        self._model_params = model._kernel_params  # what the compiled eq. (1) reads
        self.x = np.zeros(N_STATE)
        self.dt = 0.0
        self.xdot = np.zeros(N_STATE)  # f(x, τ) at the last prior state (used to align late samples)
        self.Fc = np.zeros((N_STATE, N_STATE))  # ∂f/∂x, finite differences
        self._work = np.zeros((3, N_STATE))  # the kernels' scratch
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

    def derivative(self, x: np.ndarray, tau: np.ndarray, out: np.ndarray) -> None:
        """out[:12] = [J(η)ν; ν̇] (eq. 2.40, eq. 1) with the estimated horizontal current x[CUR]."""
        self._kernels.derivative(x, tau, self._work[2, :3], self._model_params, out)

    def full_jacobian(self, tau: np.ndarray) -> None:
        """ẋ and every column of ∂f/∂x at the present state."""
        k = self._kernels
        tau = np.ascontiguousarray(tau, dtype=float)
        self.derivative(self.x, tau, self.xdot)
        ncols = len(k.FD_COLUMNS)
        self._col = k.refresh_jacobian(
            self.x, self.xdot, self.Fc, tau, self._model_params, self._col, ncols, self._h, self._work
        )

    def predict_x(self, u: np.ndarray = 0) -> None:  # type: ignore[assignment]  # filterpy's signature
        """x_k+1 = x_k + dt f(x_k, τ) (Euler), and F = I + dt ∂f/∂x, Q = diag(q²) dt for predict()."""
        self._col = self._kernels.predict_x(
            self.x,
            self.xdot,
            self.Fc,
            self.F,
            self.Q,
            self._qc2,
            u,
            self.dt,
            self._model_params,
            self._col,
            self._ncols,
            self._h,
            self._work,
        )
