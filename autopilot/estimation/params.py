"""Navigation filter parameters: sensor noise, process noise, gates and timing, with units.

Sensor defaults are realistic classes, not a particular unit's datasheet:
* IMU: tactical-grade MEMS, gyro white noise 0.01 rad/s and accelerometer 0.02 m/s² per sample.
* Heading: a tilt-compensated compass, 1° (1 sigma).
* Depth: a pressure sensor, 0.01 m.
* DVL: Nortek DVL1000 class in bottom lock, 0.01 m/s per axis at 5 Hz.
* USBL: 1 Hz fixes arriving 0.5 s after the ping, 1 sigma = 0.05 m + 0.5 % of slant range.

Process noise is continuous white noise, given as the standard deviation of its spectral density
(unit per √s): the filter adds Q = diag(q²)·dt each step. Slow model error (the plant's parameters
are 20 % off, a thruster fault; the thrusters' lag is modelled in the drive) is not process noise
here but the filter's acceleration-bias state d;
`linear_accel_noise` (surge, sway), `heave_accel_noise` and `angular_accel_noise` are the fast,
unpredictable part (turbulence, the unsteady current). The defaults (0.02 (m/s²)/√Hz, 0.01
(rad/s²)/√Hz) suit a steady current; the Gauss–Markov current of eq. (31) (μ = 3, unit white noise)
is much rougher: its fluctuation, through the surge drag slope (X_u + 2 X_u|u| |u_r|)/(m + X_u̇)
≈ 0.26 s⁻¹, acts as about 0.09 (m/s²)/√Hz, so use linear_accel_noise ≈ 0.1 with it; being
horizontal, it leaves heave_accel_noise at 0.02.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from autopilot.estimation.measurements import SensorKind

# Fields that may be zero (every other field must be strictly positive).
_MAY_BE_ZERO = frozenset(
    {
        "accel_model_error_m_s2",
        "usbl_sigma_range_fraction",
        "usbl_latency_s",
        "position_noise_m",
        "attitude_noise_rad",
        "linear_accel_noise",
        "heave_accel_noise",
        "angular_accel_noise",
        "gyro_bias_walk",
        "current_walk",
        "accel_bias_walk",
        "future_tolerance_s",
        "heading_bias_rad",
    }
)


@dataclass(frozen=True)
class EstimatorParams:
    # --- sensor noise (1 sigma) -----------------------------------------------------------
    gyro_noise_rad_s: float = 0.01
    accel_noise_m_s2: float = 0.02
    # error of the model acceleration subtracted from the specific force to read roll and pitch
    # from gravity (model error, thruster lag, IMU lever arm) [m/s²], and its correlation time [s]:
    # it is slow, so per sample it counts as white noise of variance 2σ²τ·f_imu (equal power at
    # low frequency), not σ², or 250 samples a second would average it away (see accel_variance)
    accel_model_error_m_s2: float = 0.01
    accel_model_error_time_s: float = 1.0
    heading_noise_rad: float = math.radians(1.0)
    # the compass's calibration residual, a per-run constant (hard/soft iron; the plant's
    # HeadingConfig.bias_sigma_rad, 0.5°): no sensor here observes it, so the filter cannot
    # estimate it; its variance is added to the reported yaw variance (a consider term, P itself is
    # untouched) so that the yaw σ says what the heading can be trusted to (issue 16: without it the
    # yaw error was 2.7x the reported σ RMS, 6.9x at its largest)
    heading_bias_rad: float = math.radians(0.5)
    depth_noise_m: float = 0.01
    dvl_noise_m_s: float = 0.01
    usbl_sigma_base_m: float = 0.05
    usbl_sigma_range_fraction: float = 0.005  # of slant range
    usbl_latency_s: float = 0.5  # nominal; the filter uses each fix's own time stamps

    # --- nominal sensor rates [Hz]: staleness limits and the benchmark's schedule -----------
    imu_rate_hz: float = 250.0
    heading_rate_hz: float = 50.0
    depth_rate_hz: float = 50.0
    dvl_rate_hz: float = 5.0
    usbl_rate_hz: float = 1.0
    stale_periods: float = 5.0  # a sensor is stale after this many nominal periods without data

    # --- process noise (spectral density, 1 sigma per √s) ---------------------------------
    position_noise_m: float = 1e-3  # m/√s, unmodelled kinematics
    attitude_noise_rad: float = 1e-4  # rad/√s
    linear_accel_noise: float = 0.02  # (m/s²)/√Hz on u̇, v̇
    heave_accel_noise: float = 0.02  # (m/s²)/√Hz on ẇ (the paper's current is horizontal)
    angular_accel_noise: float = 0.01  # (rad/s²)/√Hz on ṗ, q̇, ṙ
    gyro_bias_walk: float = 1e-4  # (rad/s)/√s
    current_walk: float = 0.01  # (m/s)/√s, horizontal NED current
    accel_bias_walk: float = 0.005  # (m/s²)/√s, the body-frame acceleration the model misses

    # --- initial 1 sigma after initialize() ---------------------------------------------
    init_position_m: float = 1.0
    init_roll_pitch_rad: float = 0.05
    init_yaw_rad: float = 0.1
    init_linear_velocity_m_s: float = 0.1
    init_angular_velocity_rad_s: float = 0.05
    init_gyro_bias_rad_s: float = 0.005
    init_current_m_s: float = 0.2
    init_accel_bias_m_s2: float = 0.05

    # --- plausibility: a reading outside its sensor's range is invalid, never fused -------------
    accel_range_m_s2: float = 160.0  # ±16 g, a MEMS IMU's widest full scale
    gyro_range_rad_s: float = math.radians(2000.0)  # ±2000 °/s full scale
    dvl_range_m_s: float = 10.0  # bottom-track velocity limit of a DVL1000-class unit
    depth_range_m: float = 11_000.0  # full ocean depth (readings above −depth_range_m/1000 too)
    usbl_range_m: float = 10_000.0  # a fix farther than this from the origin is not a fix
    # a USBL fix that claims to be better than usbl_sigma_base_m is fused at usbl_sigma_base_m

    # --- gating ----------------------------------------------------------------------------
    gate_probability: float = 0.9999  # chi-square gate: P(reject a good measurement) = 1e-4
    max_consecutive_gated: int = 5  # then the gate is bypassed once (recovery; counted)

    # --- timing ----------------------------------------------------------------------------
    direct_max_lag_s: float = 0.03  # up to this age: fused now, aligned to first order
    future_tolerance_s: float = 0.01  # a stamp this far after the filter time is still taken
    history_s: float = 1.5  # delayed fusion window (USBL latency plus margin)
    max_tick_rate_hz: float = 500.0  # sizes the history buffer (history_s at this rate)
    max_step_s: float = 0.01  # propagation sub-step for long ticks

    # --- linearisation -----------------------------------------------------------------
    jacobian_columns_per_tick: int = 1  # finite-difference columns refreshed per predict (11 in all)
    jacobian_step: float = 1e-6  # finite-difference step (m/s, rad, rad/s)

    # --- health -----------------------------------------------------------------------------
    nis_window_s: float = 4.0  # NIS average over this many seconds of a sensor's nominal rate...
    nis_min_samples: int = 10  # ...but at least this many accepted innovations
    # windowed NIS above its chi-square quantile = unhealthy; small, because the sliding window is
    # tested at every sample (hundreds of correlated chances a minute)
    nis_alarm_probability: float = 1e-5
    max_position_sigma_m: float = 2.0  # healthy only while the largest position sigma is below
    converged_position_sigma_m: float = 0.5
    converged_yaw_sigma_rad: float = math.radians(5.0)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"EstimatorParams.{f.name} must be a finite number, got {value!r}")
            if value < 0 or (value == 0 and f.name not in _MAY_BE_ZERO):
                raise ValueError(f"EstimatorParams.{f.name} must be positive, got {value!r}")
        if not 0.0 < self.gate_probability < 1.0 or not 0.0 < self.nis_alarm_probability < 1.0:
            raise ValueError("gate_probability and nis_alarm_probability must lie in (0, 1)")
        if self.history_s <= self.direct_max_lag_s:
            raise ValueError("history_s must exceed direct_max_lag_s")
        for name in ("max_consecutive_gated", "jacobian_columns_per_tick", "nis_min_samples"):
            if not isinstance(getattr(self, name), int):
                raise TypeError(f"EstimatorParams.{name} must be an integer")

    def accel_variance(self) -> float:
        """Per-sample variance [(m/s²)²] of the accelerometer-as-gravity channel: sensor noise, the
        slow model-acceleration error as white noise of the same low-frequency power, and the
        process noise on u̇, v̇, ẇ itself, which the accelerometer feels (q² per unit bandwidth)."""
        slow = 2.0 * self.accel_model_error_m_s2**2 * self.accel_model_error_time_s * self.imu_rate_hz
        return self.accel_noise_m_s2**2 + slow + self.linear_accel_noise**2 * self.imu_rate_hz

    def usbl_sigma_m(self, slant_range_m: float) -> float:
        """1-sigma USBL position error per axis at a slant range [m]: base + fraction · range."""
        if not math.isfinite(slant_range_m) or slant_range_m < 0:
            raise ValueError(f"slant range must be a finite non-negative distance, got {slant_range_m!r}")
        return self.usbl_sigma_base_m + self.usbl_sigma_range_fraction * slant_range_m

    def nominal_rate_hz(self, kind: SensorKind) -> float:
        return {
            SensorKind.IMU: self.imu_rate_hz,
            SensorKind.HEADING: self.heading_rate_hz,
            SensorKind.DEPTH: self.depth_rate_hz,
            SensorKind.DVL: self.dvl_rate_hz,
            SensorKind.USBL: self.usbl_rate_hz,
        }[kind]

    def nis_window(self, kind: SensorKind) -> int:
        """Accepted innovations in a sensor's NIS average."""
        return max(self.nis_min_samples, round(self.nis_window_s * self.nominal_rate_hz(kind)))

    def stale_after_s(self, kind: SensorKind) -> float:
        """Age beyond which a sensor counts as stale (pre-arm checks, health)."""
        return self.stale_periods / self.nominal_rate_hz(kind)


# The navigation filter tuned to the default sensor suite and the paper's environment (it differs
# from EstimatorParams' generic defaults where the suite or the sea does):
# * direct_max_lag_s 0.12: the pressure (50 ms) and DVL (100 ms) samples are fused at once with
#   their prediction aligned to first order; only the USBL (0.5 s) goes through the delay line. Two
#   delayed channels interleaving (a depth sample measured before a DVL sample is fused) broke the
#   delay line's one-fix-at-a-time assumption and drove the z variance negative.
# * linear_accel_noise 0.1, angular_accel_noise 0.05: the Gauss-Markov current of eq. (31) (σ 0.41
#   m/s, 0.33 s correlation) drags about 20 N of fast force onto 140-215 kg: ≈ 0.1 (m/s²)/√Hz.
# * heave_accel_noise 0.02: that current is horizontal (along +x of NED), so ẇ does not take its
#   0.1; with 0.1 on ẇ too the heave velocity σ was 25 mm/s against a true error of 6 mm/s and the
#   z σ 3.1 mm against a 2.2 mm RMS error (issue 16, default_sensors_abrupt); with 0.02, 6.5 mm/s
#   against 4.3 and 2.3 mm against 2.2 (max 3.2σ, 0.06 % of samples outside 3σ).
# * current_walk 0.02 (m/s)/√s; dvl_noise_m_s 0.005 (the DVL1000 class's ping noise).
# * accel_bias_walk 0.02 (m/s²)/√s: d must follow what the model misses as it changes, and the
#   largest change is a thruster fault: the abrupt 50 % loss of T-1 moves the surge and sway force by
#   7.8 N (commanded less delivered, measured on the spiral), 0.05 m/s² on 150 kg; followed within
#   5 s at 1σ, that is 0.05/√5 ≈ 0.02 (m/s²)/√s. With 0.005 (a 100 s walk to that step) d lagged the
#   model's surge error by 0.06-0.09 m/s²; the DVL, fused against the model's motion over its
#   latency and the 125 ms between samples, then left a surge velocity bias of -10 mm/s (a(L + T/2))
#   that went into x unseen (issue 16, seed 2: x 61 mm mean against σ 41); 0.02 halved it.
DEFAULT_SUITE_ESTIMATOR = EstimatorParams(
    direct_max_lag_s=0.12,
    linear_accel_noise=0.1,
    heave_accel_noise=0.02,
    angular_accel_noise=0.05,
    current_walk=0.02,
    dvl_noise_m_s=0.005,
    accel_bias_walk=0.02,
)
