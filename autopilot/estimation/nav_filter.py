"""Model-aided navigation filter for the OBFN: an extended Kalman filter (filterpy) whose process
model is the nominal equations of motion driven by the commanded body force τ.

State, process model and propagation: `process_model`.

Measurements (each at its own rate, time-stamped):
    IMU      z = [ω + b_g;  ν̇₁ + ω×v − Rᵀ g e₃]: gyro, and the accelerometer read as gravity in
             the body frame (roll, pitch) after removing the model's acceleration ν̇₁ = eq. (1) + d
             (the eq. (1) part taken as known, its remaining error in R). IMU at the body origin.
The model is driven by the commanded τ through the thrusters' first-order lag (`_lagged`, the
vehicle's ThrusterSpec.time_constant_s), as the plant delivers it.
    heading  z = ψ (residual wrapped to ±π);  depth z = z;  DVL z = [u, v, w];  USBL z = [x, y, z].
A measurement up to `direct_max_lag_s` old is fused now with its prediction aligned to first
order (h(x) − H ẋ·lag) and its noise raised by the process noise of the lag (R + diag(q²)·lag,
`_direct`); older ones (the USBL) are fused exactly against the stored state at their
measurement time (`delay_line`). Every innovation passes a chi-square gate first.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from autopilot.estimation.delay_line import DelayLine
from autopilot.estimation.estimate import NavEstimate, Outcome
from autopilot.estimation.front_end import SensorFrontEnd
from autopilot.estimation.health import NavHealth, SensorStats
from autopilot.estimation.measurements import (
    DepthSample,
    DvlSample,
    HeadingSample,
    ImuSample,
    Measurement,
    PerfectState,
    SensorKind,
    UsblFix,
)
from autopilot.estimation.params import EstimatorParams
from autopilot.estimation.process_model import ModelAidedEKF
from autopilot.estimation.state_layout import (
    ANG,
    BIAS,
    CUR,
    DACC,
    LIN,
    N_STATE,
    POS,
    YAW,
    wrap_angle,
    wrap_state,
)
from autopilot.vehicle.kernels import as_kernel_array
from autopilot.vehicle.model import VehicleModel
from autopilot.vehicle.params import DEFAULT_VEHICLE, GRAVITY_M_S2, VehicleParams


class _Channel:
    """One measurement channel: its Jacobian, noise, gate and counters (preallocated).

    `block` is the contiguous state slice a selection measurement reads (h(x) = x[block]); the
    update then reads P's columns instead of forming products with H (b0: its first state, or −1
    for the IMU's dense H). The rest is the compiled update's scratch (`kernels.innovation`)."""

    __slots__ = (
        "H",
        "HA",
        "K",
        "PHt",
        "R",
        "S",
        "Sinv",
        "Sinv_y",
        "b0",
        "block",
        "dim",
        "gate",
        "hx",
        "kind",
        "stats",
        "wrap",
        "y",
        "z",
    )

    def __init__(
        self,
        kind: SensorKind,
        H: np.ndarray,
        R: np.ndarray,
        params: EstimatorParams,
        block: slice | None = None,
        wrap: bool = False,
    ) -> None:
        self.kind = kind
        self.dim = H.shape[0]
        self.block = block
        self.b0 = -1 if block is None else block.start
        self.H = H
        self.R = R
        m = self.dim
        self.z, self.hx, self.y, self.Sinv_y = np.zeros(m), np.zeros(m), np.zeros(m), np.zeros(m)
        self.PHt, self.K, self.HA = np.zeros((N_STATE, m)), np.zeros((N_STATE, m)), np.zeros((m, N_STATE))
        self.S, self.Sinv = np.zeros((m, m)), np.zeros((m, m))
        from scipy.stats import chi2  # as in health.SensorStats: loaded by a process that builds a filter

        self.gate = float(chi2.ppf(params.gate_probability, self.dim))
        self.wrap = wrap
        self.stats = SensorStats(
            kind,
            self.dim,
            params.nis_window(kind),
            params.nis_alarm_probability,
            params.max_consecutive_gated,
        )


def _selection(block: slice) -> np.ndarray:
    H = np.zeros((block.stop - block.start, N_STATE))
    H[:, block] = np.eye(block.stop - block.start)
    return H


def _inverse(S: np.ndarray) -> np.ndarray:
    """S⁻¹ of a small innovation covariance (1x1 without LAPACK's call overhead)."""
    return 1.0 / S if S.shape[0] == 1 else np.linalg.inv(S)


class NavFilter:
    """The navigation filter. Per loop tick k at time t_k:
        predict(t_k, τ_{k−1})   τ commanded at the previous tick, held over [t_{k−1}, t_k]
        feed(record)            for each record the sensor link produced since (any order)
        estimate()              η, η̇ and their covariance for guidance and control
    Start it with initialize() (see coarse_alignment). Not thread-safe; one loop owns it."""

    aligns = True  # started by coarse alignment from the first samples (`initialize`)

    def __init__(
        self,
        params: EstimatorParams | None = None,
        vehicle: VehicleParams = DEFAULT_VEHICLE,
        front_end: SensorFrontEnd | None = None,
    ) -> None:
        self.params = p = params if params is not None else EstimatorParams()
        self.front_end = front_end if front_end is not None else SensorFrontEnd()
        self._heading_bias_var = p.heading_bias_rad**2
        self.model = VehicleModel(vehicle)
        self._ekf = ModelAidedEKF(self.model, p)
        self._k = self._ekf._kernels  # the compiled arithmetic (kernels.py)
        self._eta, self._eta_dot = np.zeros(6), np.zeros(6)  # estimate()'s outputs, before copying
        self._cov = np.zeros((12, 12))
        # the thrusters' first-order spin-up lag T (ThrusterSpec.time_constant_s): the body force
        # the model is driven by is the commanded τ through that lag, as the plant delivers it
        self._thrust_lag_s = float(vehicle.thruster.time_constant_s)
        self._tau_lagged = np.zeros(6)
        self._tau_step = np.zeros(6)
        self._t = math.nan
        self._initialized = False
        self._A_open = np.eye(N_STATE)
        self._history = DelayLine(N_STATE, math.ceil(p.history_s * p.max_tick_rate_hz) + 2)
        self._G = np.eye(12)

        imu_H = np.zeros((6, N_STATE))
        imu_H[:3, ANG] = np.eye(3)
        imu_H[:3, BIAS] = np.eye(3)
        imu_H[3:, DACC] = np.eye(3)  # ν̇₁ = nominal + d
        imu_R = np.diag([p.gyro_noise_rad_s**2] * 3 + [p.accel_variance()] * 3)
        self._imu = _Channel(SensorKind.IMU, imu_H, imu_R, p)
        yaw, depth = slice(YAW, YAW + 1), slice(2, 3)
        heading_R = np.array([[p.heading_noise_rad**2]])
        self._heading = _Channel(SensorKind.HEADING, _selection(yaw), heading_R, p, block=yaw, wrap=True)
        self._depth = _Channel(
            SensorKind.DEPTH, _selection(depth), np.array([[p.depth_noise_m**2]]), p, block=depth
        )
        self._dvl = _Channel(SensorKind.DVL, _selection(LIN), np.eye(3) * p.dvl_noise_m_s**2, p, block=LIN)
        self._usbl = _Channel(SensorKind.USBL, _selection(POS), np.eye(3), p, block=POS)
        self._channels = (self._imu, self._heading, self._depth, self._dvl, self._usbl)
        self._handlers: dict[type, Callable[[Any], Outcome]] = {  # keyed by the record's own type
            ImuSample: self.update_imu,
            HeadingSample: self.update_heading,
            DepthSample: self.update_depth,
            DvlSample: self.update_dvl,
            UsblFix: self.update_usbl,
        }

    # ------------------------------------------------------------------ set-up and propagation
    def initialize(
        self, t: float, eta: np.ndarray, nu: np.ndarray | None = None, current_ned: np.ndarray | None = None
    ) -> None:
        """Start (or restart) the filter at time t [s] with pose η, body velocity ν and horizontal
        current (defaults zero), with the initial covariance of EstimatorParams."""
        p = self.params
        eta = np.asarray(eta, dtype=float)
        nu = np.zeros(6) if nu is None else np.asarray(nu, dtype=float)
        cur = np.zeros(2) if current_ned is None else np.asarray(current_ned, dtype=float)[:2]
        if eta.shape != (6,) or nu.shape != (6,) or cur.shape != (2,):
            raise ValueError("initialize needs eta (6,), nu (6,) and current_ned with 2 or 3 entries")
        if not (
            math.isfinite(t) and np.isfinite(eta).all() and np.isfinite(nu).all() and np.isfinite(cur).all()
        ):
            raise ValueError("initialize needs a finite time and state")
        ekf = self._ekf
        x = np.concatenate([eta, nu, np.zeros(3), cur, np.zeros(3)])
        wrap_state(x)
        ekf.x = x
        sig = [p.init_position_m] * 3 + [p.init_roll_pitch_rad] * 2 + [p.init_yaw_rad]
        sig += [p.init_linear_velocity_m_s] * 3 + [p.init_angular_velocity_rad_s] * 3
        sig += [p.init_gyro_bias_rad_s] * 3 + [p.init_current_m_s] * 2 + [p.init_accel_bias_m_s2] * 3
        ekf.P = np.diag(np.square(sig))
        ekf.full_jacobian(np.zeros(6))
        self._tau_lagged[:] = 0.0  # started at rest, thrusters idle
        self._A_open[:] = np.eye(N_STATE)
        self._history.clear()
        for ch in self._channels:
            ch.stats.reset()
        self._t = float(t)
        self._initialized = True

    @property
    def initialized(self) -> bool:
        return self._initialized

    def preprocess(self, records: Sequence[Measurement]) -> Sequence[Measurement]:
        """The raw compass and pressure readings made heading and depth (`front_end`)."""
        return self.front_end.process(records)

    def set_attitude(self, phi: float, theta: float) -> None:
        """Roll and pitch of the estimate the loop accepted, to level the compass with."""
        self.front_end.set_attitude(phi, theta)

    @property
    def t(self) -> float:
        return self._t

    def _require_initialized(self) -> None:
        if not self._initialized:
            raise RuntimeError("NavFilter.initialize() must be called first (see coarse_alignment)")

    def predict(self, t: float, tau: np.ndarray) -> None:
        """Propagate to time t [s] under the body force τ (6, N and N·m) commanded over the interval."""
        self._require_initialized()
        dt = t - self._t
        if not math.isfinite(dt) or dt < 0.0:
            raise ValueError(f"predict time must be finite and not before {self._t}, got {t!r}")
        tau = as_kernel_array(tau)
        if tau.shape != (6,) or not np.isfinite(tau).all():
            raise ValueError(f"tau must be 6 finite numbers, got {tau!r}")
        if dt == 0.0:
            return
        ekf = self._ekf
        self._history.push(self._t, ekf.x, ekf.P, self._A_open)
        n = max(1, math.ceil(dt / self.params.max_step_s - 1e-9))
        ekf.dt = h = dt / n
        ekf.predict(u=self._lagged(tau, h))
        self._A_open[:] = ekf.F
        for _ in range(n - 1):
            ekf.predict(u=self._lagged(tau, h))
            self._A_open = ekf.F @ self._A_open
        self._k.symmetrize(ekf.P)  # the updates' P − K S Kᵀ drifts from symmetry by rounding
        self._t = float(t)

    def _lagged(self, tau: np.ndarray, h: float) -> np.ndarray:
        """The body force over the next h seconds with τ commanded and held: the mean of the
        first-order lag's response over the step, τ + (τ_f − τ)(T/h)(1 − e^(−h/T)), τ_f then moved
        on exactly. Without it the model's acceleration led the plant's by T: every change of
        command (the controller answers the estimate's own noise at 400 Hz) became a velocity
        error the filter's noise model did not hold (issue 16)."""
        T = self._thrust_lag_s
        if T <= 0.0:
            return tau
        a = math.exp(-h / T)
        f = self._tau_lagged
        np.subtract(f, tau, out=self._tau_step)
        self._tau_step *= (T / h) * (1.0 - a)
        self._tau_step += tau
        f -= tau
        f *= a
        f += tau
        return self._tau_step

    # ------------------------------------------------------------------------ measurements
    def feed(self, measurement: Measurement) -> Outcome:
        """Fuse any sensor record; a PerfectState is ground truth, which this filter never reads."""
        if isinstance(measurement, PerfectState):
            return Outcome.IGNORED
        handler = self._handlers.get(type(measurement))
        if handler is None:
            raise TypeError(f"NavFilter cannot fuse a {type(measurement).__name__}")
        return handler(measurement)

    def update_imu(self, s: ImuSample) -> Outcome:
        """Gyro and accelerometer, one 6-dimensional update (see the module docstring)."""
        self._require_initialized()
        ch = self._imu
        p = self.params
        if not (
            math.isfinite(s.t)
            and self._k.within(as_kernel_array(s.gyro), p.gyro_range_rad_s)
            and self._k.within(as_kernel_array(s.accel), p.accel_range_m_s2)
        ):
            ch.stats.invalid += 1
            return Outcome.INVALID
        lag = self._t - s.t
        if not -p.future_tolerance_s <= lag <= p.direct_max_lag_s:
            ch.stats.out_of_window += 1
            return Outcome.OUT_OF_WINDOW
        ch.z[:3] = s.gyro
        ch.z[3:] = s.accel
        self._k.imu_model(self._ekf.x, self._ekf.xdot, ch.hx, ch.H, GRAVITY_M_S2)
        if lag != 0.0:
            ch.hx -= (ch.H @ self._ekf.xdot) * lag
        return self._direct(ch, ch.hx, s.t)

    def update_heading(self, s: HeadingSample) -> Outcome:
        self._require_initialized()
        if not (math.isfinite(s.t) and math.isfinite(s.yaw)):
            self._heading.stats.invalid += 1
            return Outcome.INVALID
        self._heading.z[0] = wrap_angle(s.yaw)
        return self._fuse_linear(self._heading, s.t)

    def update_depth(self, s: DepthSample) -> Outcome:
        self._require_initialized()
        if not (math.isfinite(s.t) and -1e-3 * self.params.depth_range_m <= s.z <= self.params.depth_range_m):
            self._depth.stats.invalid += 1
            return Outcome.INVALID
        self._depth.z[0] = s.z
        return self._fuse_linear(self._depth, s.t)

    def update_dvl(self, s: DvlSample) -> Outcome:
        self._require_initialized()
        if not (
            s.valid
            and math.isfinite(s.t)
            and self._k.within(as_kernel_array(s.velocity), self.params.dvl_range_m_s)
        ):
            self._dvl.stats.invalid += 1
            return Outcome.INVALID
        self._dvl.z[:] = s.velocity
        return self._fuse_linear(self._dvl, s.t)

    def update_usbl(self, s: UsblFix) -> Outcome:
        """A USBL fix, fused at its measurement time t_measured (it arrives at t_received)."""
        self._require_initialized()
        ch = self._usbl
        ok = (
            math.isfinite(s.t_measured)
            and math.isfinite(s.t_received)
            and s.t_received >= s.t_measured
            and self._k.within(as_kernel_array(s.position), self.params.usbl_range_m)
            and math.isfinite(s.sigma)
            and s.sigma > 0.0
        )
        if not ok:
            ch.stats.invalid += 1
            return Outcome.INVALID
        ch.z[:] = s.position
        sigma = max(s.sigma, self.params.usbl_sigma_base_m)  # no fix is better than the floor
        ch.R.flat[::4] = sigma * sigma
        return self._fuse_linear(ch, s.t_measured)

    def _fuse_linear(self, ch: _Channel, t_meas: float) -> Outcome:
        """Fuse ch.z (measured at t_meas, h(x) = H x) now or, if late, against the stored state."""
        p = self.params
        lag = self._t - t_meas
        if lag < -p.future_tolerance_s or lag > p.history_s:
            ch.stats.out_of_window += 1
            return Outcome.OUT_OF_WINDOW
        ekf = self._ekf
        if lag <= p.direct_max_lag_s:
            ch.hx[:] = ekf.x[ch.block]
            if lag > 0.0:
                ch.hx -= ekf.xdot[ch.block] * lag
            return self._direct(ch, ch.hx, t_meas, max(lag, 0.0))
        slot = self._history.find(t_meas, p.max_step_s)
        if slot < 0:
            ch.stats.out_of_window += 1
            return Outcome.OUT_OF_WINDOW
        return self._delayed(ch, slot, t_meas)

    def _gate(self, ch: _Channel, nis: float) -> Outcome:
        """Chi-square innovation gate. After max_consecutive_gated rejections in a row the next
        measurement is taken anyway (a diverged filter must be able to come back; counted)."""
        if nis <= ch.gate:
            return Outcome.ACCEPTED
        if ch.stats.consecutive_gated >= self.params.max_consecutive_gated:
            return Outcome.BYPASSED
        ch.stats.record_gated()
        return Outcome.GATED

    def _reset(self, ch: _Channel, hx: np.ndarray, t_meas: float) -> None:
        """Recovery from a run of gated measurements of a selection channel: its states jump to the
        measurement (moved on by what the filter propagated since t_meas) with the measurement's
        covariance and no correlations; a gain-weighted update would barely move an overconfident
        filter. PX4's EKF2 resets position and heading the same way."""
        ekf, b = self._ekf, ch.block
        ekf.x[b] = ch.z + (ekf.x[b] - hx)
        wrap_state(ekf.x)
        ekf.P[b, :] = 0.0
        ekf.P[:, b] = 0.0
        ekf.P[b, b] = ch.R
        self._A_open[b, :] = 0.0  # the new error is the measurement noise, independent of the past
        ch.stats.record_reset(t_meas)

    def _direct(self, ch: _Channel, hx: np.ndarray, t_meas: float, lag: float = 0.0) -> Outcome:
        """Gated EKF update at the present state (K = P Hᵀ S⁻¹, P ← P − K S Kᵀ), with (I − KH)
        folded into the tick's error transition for later delayed fusion.

        A selection sample `lag` seconds old is compared with the state moved back by the model,
        x − ẋ·lag, which cannot move back the process noise that entered the state since the sample
        was taken: by the filter's own model it is white with covariance diag(q²)·lag on the
        channel's states, so that is added to the measurement's noise (R + diag(q²)_block · lag).
        For the DVL's 0.1 s on surge and sway (q = linear_accel_noise 0.1 (m/s²)/√Hz) that is
        (32 mm/s)² against the unit's (5 mm/s)²: fused as if 5 mm/s accurate about the present, the
        velocity was 6x overconfident, its error (the current's gusts over the last 0.1 s) went into
        the position unseen, and x/y read 1.3-1.7x their σ (issue 16). The inflation leaves out the
        noise's correlation with the present error and the −lag·∂ẋ/∂x term of the alignment (both
        second order in the lag against a 0.1 s gust correlation time); the IMU (no latency) and the
        heading and depth (q·√lag ≪ their noise) are unaffected in effect."""
        ekf = self._ekf
        y = ch.y
        np.subtract(ch.z, hx, out=y)
        if ch.wrap:
            y[0] = wrap_angle(y[0])
        P, k = ekf.P, self._k
        nis = k.innovation(P, ch.H, ch.R, y, ch.b0, lag, ekf.qc2, ch.PHt, ch.S, ch.Sinv, ch.Sinv_y)
        outcome = self._gate(ch, nis)
        if outcome is Outcome.GATED:
            return outcome
        if outcome is Outcome.BYPASSED and ch.block is not None:
            self._reset(ch, hx, t_meas)
            return outcome
        k.correct(ekf.x, P, self._A_open, ch.H, ch.b0, ch.PHt, ch.Sinv, ch.Sinv_y, ch.K, ch.HA)
        if outcome is Outcome.BYPASSED:  # the IMU: fused normally, not a NIS sample
            ch.stats.record_reset(t_meas)
        else:
            ch.stats.record_accepted(nis, t_meas)
        return outcome

    def _delayed(self, ch: _Channel, slot: int, t_meas: float) -> Outcome:
        """Exact late fusion for the linearised filter (see delay_line): innovation against x̂_m,
        gain from the cross-covariance of the present error with the error at time m."""
        hist, ekf, block = self._history, self._ekf, ch.block
        P_m = hist.P[slot]
        hx = hist.x[slot, block]
        y = ch.z - hx
        if ch.wrap:
            y[0] = wrap_angle(y[0])
        PHt = P_m[:, block]
        Sinv = _inverse(P_m[block, block] + ch.R)
        Sinv_y = Sinv @ y
        nis = float(y @ Sinv_y)
        outcome = self._gate(ch, nis)
        if outcome is Outcome.GATED:
            return outcome
        if outcome is Outcome.BYPASSED:
            self._reset(ch, hx, t_meas)
            return outcome
        C = hist.cross_covariance(slot, PHt, self._A_open)
        ekf.x += C @ Sinv_y
        wrap_state(ekf.x)
        ekf.P -= C @ Sinv @ C.T
        ch.stats.record_accepted(nis, t_meas)
        return outcome

    # ----------------------------------------------------------------------------- outputs
    def estimate(self) -> NavEstimate:
        """η, η̇ = J(η)ν and Cov[η; η̇] = G P Gᵀ with G = [[I, 0], [∂(Jν)/∂η, J]]."""
        self._require_initialized()
        ekf = self._ekf
        # the compass residual it cannot observe (params.heading_bias_rad) is added to yaw's variance
        self._k.outputs(
            ekf.x, ekf.P, ekf.Fc, self._heading_bias_var, self._eta, self._eta_dot, self._cov, self._G
        )
        eta, eta_dot, cov = self._eta.copy(), self._eta_dot.copy(), self._cov.copy()
        for a in (eta, eta_dot, cov):
            a.setflags(write=False)
        return NavEstimate(t=self._t, eta=eta, eta_dot=eta_dot, covariance=cov, healthy=self._healthy())

    def _healthy(self) -> bool:
        """Finite, position sigma below the limit, every channel's NIS and gate record fine."""
        x, P = self._ekf.x, self._ekf.P
        # NaN/inf anywhere in P reaches its diagonal through the next F P Fᵀ, so the trace will do
        if not math.isfinite(float(x @ x) + float(P.trace())):
            return False
        if max(P[0, 0], P[1, 1], P[2, 2]) > self.params.max_position_sigma_m**2:
            return False
        if min(P[0, 0], P[1, 1], P[2, 2], P[YAW, YAW]) < 0.0:
            return False  # a negative variance is a broken filter, not a confident one
        for ch in self._channels:  # noqa: SIM110 (a loop: no generator object on the tick's path)
            if not ch.stats.ok:
                return False
        return True

    def health(self) -> NavHealth:
        """A snapshot for telemetry and pre-arm checks (allocates; not for every tick)."""
        p = self.params
        if not self._initialized:
            return NavHealth(
                math.nan, False, False, False, math.inf, math.inf, math.inf, (), ("not initialized",)
            )
        P = self._ekf.P
        variances = (P[0, 0], P[1, 1], P[2, 2], P[YAW, YAW])
        pos_sigma = float(math.sqrt(max(max(variances[:3]), 0.0)))
        yaw_sigma = float(math.sqrt(max(variances[3], 0.0)))
        sensors = tuple(ch.stats.snapshot(self._t, p.stale_after_s(ch.kind)) for ch in self._channels)
        problems: list[str] = []
        if not (np.isfinite(self._ekf.x).all() and np.isfinite(P).all()):
            problems.append("state or covariance is not finite")
        elif min(variances) < 0.0:
            problems.append("covariance has a negative position or yaw variance")
        if pos_sigma > p.max_position_sigma_m:
            problems.append(f"position sigma {pos_sigma:.2f} m above {p.max_position_sigma_m} m")
        for ch, s in zip(self._channels, sensors):
            if not ch.stats.nis_consistent:
                problems.append(
                    f"{s.kind.value}: mean NIS {s.mean_nis_per_dof:.2f} per dof above {s.nis_bound_per_dof:.2f}"
                )
            if ch.stats.consecutive_gated >= p.max_consecutive_gated:
                problems.append(f"{s.kind.value}: {ch.stats.consecutive_gated} measurements in a row gated")
        healthy = not problems
        if pos_sigma > p.converged_position_sigma_m:
            problems.append(
                f"position sigma {pos_sigma:.2f} m above convergence limit {p.converged_position_sigma_m} m"
            )
        if yaw_sigma > p.converged_yaw_sigma_rad:
            problems.append(f"yaw sigma {math.degrees(yaw_sigma):.1f}° above convergence limit")
        return NavHealth(
            t=self._t,
            initialized=True,
            healthy=healthy,
            converged=not problems,
            position_sigma_m=pos_sigma,
            yaw_sigma_rad=yaw_sigma,
            covariance_trace=float(np.trace(P)),
            sensors=sensors,
            problems=tuple(problems),
        )

    @property
    def state(self) -> np.ndarray:
        """A copy of the full state [η; ν; b_g; v_N, v_E; d]."""
        return self._ekf.x.copy()

    @property
    def covariance(self) -> np.ndarray:
        """A copy of the full state covariance (N_STATE x N_STATE)."""
        return self._ekf.P.copy()

    @property
    def gyro_bias(self) -> np.ndarray:
        return self._ekf.x[BIAS].copy()

    @property
    def accel_bias(self) -> np.ndarray:
        """Estimated body-frame acceleration the nominal model misses [m/s²]."""
        return self._ekf.x[DACC].copy()

    @property
    def current_ned(self) -> np.ndarray:
        """Estimated current [m/s] in NED (the vertical component is not estimated: 0)."""
        north, east = self._ekf.x[CUR].tolist()
        return np.array([north, east, 0.0])
