"""The navigation filter against a truth simulation built here (no plant import).

Truth: the OBFN equations of motion (`VehicleModel`) with parameters 5 % off the nominal set,
integrated by RK4 at 250 Hz, driven by an open-loop body force that makes a descending spiral,
through a 50 ms first-order thruster lag, in a constant current, plus random body forces with the
spectral density the filter's process noise assumes (turbulence; without it no filter with
non-zero process noise can be consistent: its errors would be about half its variances).
Sensors: the EstimatorParams classes with fixed seeds, all noise drawn before the run so outages
and injected outliers do not shift the random streams. USBL transceiver at the NED origin.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import pytest
from scipy.stats import chi2

from autopilot.estimation import (
    DepthSample,
    DvlSample,
    EstimatorParams,
    HeadingSample,
    ImuSample,
    NavFilter,
    Outcome,
    PerfectState,
    PerfectStateEstimator,
    SensorKind,
    UsblFix,
    coarse_alignment,
    wrap_angle,
)
from autopilot.vehicle.model import VehicleModel, kinematics, rotation
from autopilot.vehicle.params import DEFAULT_VEHICLE, GRAVITY_M_S2, SCALE_LAYOUT

RATE_HZ = 250.0
DT = 1.0 / RATE_HZ
PARAMS = EstimatorParams()
CURRENT_NED = np.array([0.15, -0.05, 0.0])
GYRO_BIAS = np.array([0.003, -0.002, 0.004])
THRUSTER_LAG_S = 0.05
SETTLE_S = 10.0  # convergence from the coarse alignment, excluded from statistics
SAMPLE_EVERY = int(RATE_HZ)  # NEES samples at 1 Hz
MC_SEEDS = (1, 2, 3, 4)
MC_DURATION_S = 60.0


def _tau_command(t: float) -> np.ndarray:
    """Surge, heave and yaw make a descending spiral (≈0.3 m/s, 0.5 m/s down, ≈0.1 rad/s);
    the slow sinusoids excite every degree of freedom."""
    return np.array(
        [
            6 + 2 * math.sin(0.3 * t),
            1.5 * math.sin(0.2 * t),
            42 + 3 * math.sin(0.25 * t),
            math.sin(0.5 * t),
            math.cos(0.4 * t),
            9 + 2 * math.sin(0.15 * t),
        ]
    )


@dataclass
class Run:
    t: np.ndarray
    truth: np.ndarray  # (n, 12) [η; ν]
    eta_err: np.ndarray  # (n, 6), angles wrapped
    eta_dot_err: np.ndarray  # (n, 6)
    cov_diag: np.ndarray  # (n, 12) diagonal of Cov[η; η̇]
    nees_pos: np.ndarray  # (n,) 3-dof NEES of the NED position
    nees_vel: np.ndarray  # (n,) 3-dof NEES of the NED velocity (η̇ linear part)
    usbl_raw_err: np.ndarray  # (fixes, 3) the raw USBL fixes' error
    outcomes: dict[tuple[SensorKind, Outcome], int]
    extra: dict[int, list[tuple[Outcome, np.ndarray, np.ndarray]]]  # tick -> (outcome, x before, x after)
    healthy: np.ndarray  # (n,) bool
    nav: NavFilter

    def after(self, t0: float) -> np.ndarray:
        return self.t >= t0


_KIND = {
    ImuSample: SensorKind.IMU,
    HeadingSample: SensorKind.HEADING,
    DepthSample: SensorKind.DEPTH,
    DvlSample: SensorKind.DVL,
    UsblFix: SensorKind.USBL,
}


def simulate(
    seed: int,
    duration_s: float,
    *,
    params: EstimatorParams = PARAMS,
    usbl_outage: tuple[float, float] | None = None,
    stamp_usbl_at_receipt: bool = False,
    inject: Callable[[int, np.ndarray, NavFilter], list] | None = None,
) -> Run:
    """One run. `inject(k, truth, nav)` (truth rows 0..k filled) returns extra records fed at tick k
    after the normal ones; their outcomes and the state before and after go to Run.extra."""
    rng = np.random.default_rng(seed)
    truth_model = VehicleModel(DEFAULT_VEHICLE.scaled(rng.uniform(0.95, 1.05, len(SCALE_LAYOUT))))
    n = round(duration_s * RATE_HZ)
    noise = {
        "gyro": rng.normal(0.0, 0.01, (n, 3)),
        "accel": rng.normal(0.0, 0.02, (n, 3)),
        "heading": rng.normal(0.0, math.radians(1.0), n),
        "depth": rng.normal(0.0, 0.01, n),
        "dvl": rng.normal(0.0, 0.01, (n, 3)),
        "usbl": rng.normal(0.0, 1.0, (n, 3)),  # scaled by each fix's sigma
        "turbulence": rng.normal(0.0, 1.0, (n, 6))
        * np.r_[[params.linear_accel_noise] * 2, params.heave_accel_noise, [params.angular_accel_noise] * 3]
        / math.sqrt(DT),
        "align": rng.normal(0.0, 1.0, 6),
    }
    gravity = np.array([0.0, 0.0, GRAVITY_M_S2])
    x = np.zeros(12)
    x[1], x[2] = 4.0, 0.5  # the paper's spiral starts at (0, 4); half a metre down

    def specific_force(k: int, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        a = truth_model.state_derivative(x, tau, CURRENT_NED)[6:9]
        u, v, w, p, q, r = x[6:12]
        omega_x_v = np.array([q * w - r * v, r * u - p * w, p * v - q * u])
        return a + omega_x_v - rotation(*x[3:6]).T @ gravity + noise["accel"][k]

    # coarse alignment at rest (t = 0)
    sigma0 = params.usbl_sigma_m(float(np.linalg.norm(x[:3])))
    a0 = noise["align"]
    eta0 = coarse_alignment(
        ImuSample(0.0, GYRO_BIAS + noise["gyro"][0], specific_force(0, x, np.zeros(6))),
        HeadingSample(0.0, x[5] + math.radians(1.0) * a0[0]),
        DepthSample(0.0, x[2] + 0.01 * a0[1]),
        UsblFix(0.0, 0.0, x[:3] + sigma0 * a0[2:5], sigma0),
    )
    nav = NavFilter(params)
    nav.initialize(0.0, eta0)

    out_t = np.arange(n) * DT
    truth = np.zeros((n, 12))
    eta_err, eta_dot_err, cov_diag = np.zeros((n, 6)), np.zeros((n, 6)), np.zeros((n, 12))
    nees_pos, nees_vel = np.zeros(n), np.zeros(n)
    healthy = np.zeros(n, dtype=bool)
    raw: list[np.ndarray] = []
    outcomes: dict[tuple[SensorKind, Outcome], int] = {}
    extra_out: dict[int, list] = {}
    pending: list[UsblFix] = []
    latency_ticks = round(params.usbl_latency_s * RATE_HZ)
    tau_applied = np.zeros(6)
    tau_prev = np.zeros(6)
    lag = 1.0 - math.exp(-DT / THRUSTER_LAG_S)
    mass = truth_model.M

    for k in range(n):
        t = k * DT
        tau_true = tau_applied + mass @ noise["turbulence"][k]  # held over [t, t + DT)
        records: list = [ImuSample(t, x[9:12] + GYRO_BIAS + noise["gyro"][k], specific_force(k, x, tau_true))]
        if k % 5 == 0:  # 50 Hz
            records.append(HeadingSample(t, wrap_angle(x[5] + noise["heading"][k])))
            records.append(DepthSample(t, x[2] + noise["depth"][k]))
        if k % 50 == 0:  # 5 Hz
            records.append(DvlSample(t, x[6:9] + noise["dvl"][k]))
        if k % 250 == 0 and k > 0 and not (usbl_outage and usbl_outage[0] <= t < usbl_outage[1]):  # 1 Hz
            s = params.usbl_sigma_m(float(np.linalg.norm(x[:3])))
            fix = UsblFix(t, (k + latency_ticks) * DT, x[:3] + s * noise["usbl"][k], s)
            raw.append(fix.position - x[:3])
            pending.append(fix)
        while pending and pending[0].t_received <= t + 1e-9:
            fix = pending.pop(0)
            if stamp_usbl_at_receipt:
                fix = replace(fix, t_measured=fix.t_received)
            records.append(fix)

        if k > 0:
            nav.predict(t, tau_prev)
        for record in records:
            key = (_KIND[type(record)], nav.feed(record))
            outcomes[key] = outcomes.get(key, 0) + 1
        truth[k] = x
        for record in inject(k, truth, nav) if inject is not None else ():
            before = nav.state
            outcome = nav.feed(record)
            extra_out.setdefault(k, []).append((outcome, before, nav.state))
        est = nav.estimate()

        e = est.eta - x[:6]
        e[3:] = [wrap_angle(a) for a in e[3:]]
        eta_err[k] = e
        eta_dot_err[k] = est.eta_dot - kinematics(x[:6]) @ x[6:12]
        cov_diag[k] = np.diag(est.covariance)
        healthy[k] = est.healthy
        if k % SAMPLE_EVERY == 0:
            nees_pos[k] = e[:3] @ np.linalg.solve(est.covariance[:3, :3], e[:3])
            ev = eta_dot_err[k, :3]
            nees_vel[k] = ev @ np.linalg.solve(est.covariance[6:9, 6:9], ev)

        tau_prev = _tau_command(t)
        k1 = truth_model.state_derivative(x, tau_true, CURRENT_NED)
        k2 = truth_model.state_derivative(x + 0.5 * DT * k1, tau_true, CURRENT_NED)
        k3 = truth_model.state_derivative(x + 0.5 * DT * k2, tau_true, CURRENT_NED)
        k4 = truth_model.state_derivative(x + DT * k3, tau_true, CURRENT_NED)
        x = x + DT / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        tau_applied = tau_applied + lag * (tau_prev - tau_applied)

    return Run(
        out_t,
        truth,
        eta_err,
        eta_dot_err,
        cov_diag,
        nees_pos,
        nees_vel,
        np.array(raw),
        outcomes,
        extra_out,
        healthy,
        nav,
    )


# Outliers injected into the first Monte Carlo run, on top of the normal records:
OUTLIER_USBL_TICK = int(40.7 * RATE_HZ)  # a fix 5 m off in x (acoustic multipath), measured at 40.2 s
OUTLIER_DVL_TICK = int(45.0 * RATE_HZ) + 1  # a DVL spike of 0.5 m/s in surge (50 sigma)


def _inject_outliers(k: int, truth: np.ndarray, _nav: NavFilter) -> list:
    if k == OUTLIER_USBL_TICK:
        m = k - round(PARAMS.usbl_latency_s * RATE_HZ)
        s = PARAMS.usbl_sigma_m(float(np.linalg.norm(truth[m, :3])))
        return [UsblFix(m * DT, k * DT, truth[m, :3] + np.array([5.0, 0.0, 0.0]), s)]
    if k == OUTLIER_DVL_TICK:
        return [DvlSample(k * DT, truth[k, 6:9] + np.array([0.5, 0.0, 0.0]))]
    return []


@pytest.fixture(scope="module")
def monte_carlo() -> list[Run]:
    return [
        simulate(seed, MC_DURATION_S, inject=_inject_outliers if seed == MC_SEEDS[0] else None)
        for seed in MC_SEEDS
    ]


def _sample_ticks(run: Run) -> np.ndarray:
    return np.nonzero(run.after(SETTLE_S) & (np.arange(run.t.size) % SAMPLE_EVERY == 0))[0]


def _correlation_time_s(series: np.ndarray) -> float:
    """1/e time of a series' autocorrelation [s] (an error that is exponentially correlated)."""
    e = series - series.mean()
    n = e.size  # the linear autocorrelation at lags 0..n-1 (np.correlate's), through a zero-padded FFT
    spectrum = np.fft.rfft(e, 1 << (2 * n - 1).bit_length())
    c = np.fft.irfft(spectrum * np.conj(spectrum))[:n]
    below = np.nonzero(c < c[0] / math.e)[0]
    return (below[0] if below.size else e.size) * DT


@pytest.mark.parametrize("quantity", ["position", "velocity"])
def test_nees_is_within_its_chi_square_bounds(monte_carlo, quantity):
    """Monte Carlo NEES (Bar-Shalom, Li & Kirubarajan 2001, §5.4.2) of NED position and velocity.

    Over M runs and the 1 Hz samples after convergence, the mean NEES ε̄ of a consistent filter is
    χ²(3·M·n)/(M·n) with n the effectively independent samples per run. Samples closer than about
    two correlation times are not independent, so n = run length / (2 τ), τ the longest 1/e
    correlation time of the error measured in these runs (position ~10 s: it rides on the slow
    USBL averaging; velocity ~0.2 s: every 1 Hz sample counts). Two checks: ε̄ inside the
    two-sided 95 % interval, and the single samples inside theirs in at least 90 % of cases
    (95 % expected)."""
    nees = np.array(
        [(r.nees_pos if quantity == "position" else r.nees_vel)[_sample_ticks(r)] for r in monte_carlo]
    )
    err = [r.eta_err[:, :3] if quantity == "position" else r.eta_dot_err[:, :3] for r in monte_carlo]
    tau = max(
        _correlation_time_s(e[r.after(SETTLE_S), i]) for e, r in zip(err, monte_carlo) for i in range(3)
    )
    m, samples = nees.shape
    n_eff = min(samples, max(1, int((MC_DURATION_S - SETTLE_S) / (2.0 * tau))))
    dof = 3 * m * n_eff
    lo, hi = chi2.ppf(0.025, dof) / (m * n_eff), chi2.ppf(0.975, dof) / (m * n_eff)
    inside = np.mean((nees >= chi2.ppf(0.025, 3)) & (nees <= chi2.ppf(0.975, 3)))
    print(
        f"\n{quantity} NEES: mean {nees.mean():.2f} (95 % bounds {lo:.2f}..{hi:.2f}, tau {tau:.2f} s, "
        f"{m} runs x {n_eff} independent samples); single samples inside their bounds: {inside:.1%}"
    )
    assert lo <= nees.mean() <= hi
    assert inside >= 0.90


def test_position_accuracy_meets_the_sensor_physics_bound(monte_carlo):
    """RMS position error against the steady state of an ideal DVL + USBL complementary filter:
    integrating DVL noise makes position a random walk of density q = σ_dvl² T_dvl, the fixes
    measure it with density r = σ² T; the steady-state error is (q r)^¼ (scalar Kalman–Bucy).
    Vertical likewise with the depth sensor. The filter must be within a factor 2 of it (the
    bound ignores turbulence and heading error) and at least 3x better than the raw USBL fixes."""
    p = PARAMS
    q = p.dvl_noise_m_s**2 / p.dvl_rate_hz
    usbl_sigma = np.sqrt(
        np.mean(
            [
                p.usbl_sigma_m(float(np.linalg.norm(r.truth[k, :3]))) ** 2
                for r in monte_carlo
                for k in _sample_ticks(r)
            ]
        )
    )
    bound_h = (q * usbl_sigma**2 / p.usbl_rate_hz) ** 0.25
    bound_z = (q * p.depth_noise_m**2 / p.depth_rate_hz) ** 0.25
    err = np.concatenate([r.eta_err[r.after(SETTLE_S), :3] for r in monte_carlo])
    rms = np.sqrt(np.mean(err**2, axis=0))
    raw = np.sqrt(np.mean(np.concatenate([r.usbl_raw_err for r in monte_carlo])[:, :2] ** 2))
    print(
        f"\nposition RMS x {100 * rms[0]:.2f} cm, y {100 * rms[1]:.2f} cm, z {100 * rms[2]:.2f} cm; "
        f"bound (q r)^1/4: horizontal {100 * bound_h:.2f} cm, vertical {100 * bound_z:.2f} cm; "
        f"raw USBL RMS {100 * raw:.1f} cm"
    )
    assert rms[0] <= 2.0 * bound_h and rms[1] <= 2.0 * bound_h
    assert rms[2] <= 2.0 * bound_z
    assert max(rms[:2]) <= raw / 3.0


def test_outliers_are_gated_counted_and_leave_the_estimate_untouched(monte_carlo):
    run = monte_carlo[0]
    for tick in (OUTLIER_USBL_TICK, OUTLIER_DVL_TICK):
        ((outcome, before, after),) = run.extra[tick]
        assert outcome is Outcome.GATED
        assert np.array_equal(before, after)
    health = run.nav.health()
    # exactly the injected ones: none of the run's good fixes or DVL samples was rejected
    assert health.sensor(SensorKind.USBL).gated == 1
    assert health.sensor(SensorKind.DVL).gated == 1
    assert run.outcomes.get((SensorKind.USBL, Outcome.GATED), 0) == 0
    # and the error right after each outlier is the filter's normal error (within 3 sigma)
    for tick in (OUTLIER_USBL_TICK, OUTLIER_DVL_TICK):
        assert np.all(np.abs(run.eta_err[tick + 1, :3]) <= 3.0 * np.sqrt(run.cov_diag[tick + 1, :3]))


def test_usbl_outage_of_30_s_degrades_gracefully():
    """No fix from 30 s to 60 s. Physics: dead reckoning on the DVL makes position a random walk
    of density q = σ_dvl² T_dvl, plus the heading error times the distance run. So the
    covariance must grow by at least q·30 s, the error's drift stay within 3 sigma of that walk,
    the filter stay healthy while reporting the USBL stale, and after the fixes return the sigma
    settle back to the complementary-filter steady state (q r)^¼ at the new, longer range."""
    health_at: dict[float, object] = {}

    def watch(k: int, _truth: np.ndarray, nav: NavFilter) -> list:
        if k in (int(29.9 * RATE_HZ), int(59.9 * RATE_HZ)):
            health_at[round(k * DT, 1)] = nav.health()
        return []

    run = simulate(11, 90.0, usbl_outage=(30.0, 60.0), inject=watch)
    p = PARAMS
    q = p.dvl_noise_m_s**2 / p.dvl_rate_hz
    var_h = np.max(run.cov_diag[:, :2], axis=1)
    err = run.eta_err[:, :2]
    at = lambda s: round(s * RATE_HZ)
    start, end = at(30.0), at(59.9)
    print(
        f"\nhorizontal sigma: {100 * math.sqrt(var_h[start]):.1f} cm when the fixes stop, "
        f"{100 * math.sqrt(var_h[end]):.1f} cm 30 s later, {100 * math.sqrt(var_h[at(80.0)]):.1f} cm 20 s after "
        f"they return; error drift over the outage {100 * np.abs(err[end] - err[start]).max():.1f} cm"
    )
    every_second = var_h[start : end + 1 : SAMPLE_EVERY]
    assert np.all(np.diff(every_second) > 0.0)
    assert var_h[end] - var_h[start] >= 0.8 * q * 30.0
    travelled = np.sum(np.linalg.norm(np.diff(run.truth[start : end + 1, :2], axis=0), axis=1))
    drift_sigma = math.sqrt(q * 30.0 + (math.sqrt(run.cov_diag[start, 5]) * travelled) ** 2)
    assert np.all(np.abs(err[start : end + 1] - err[start]) <= 3.0 * drift_sigma)
    assert np.all(np.abs(err[start : end + 1]) <= 4.0 * np.sqrt(run.cov_diag[start : end + 1, :2]))
    assert run.healthy[start : end + 1].all()
    assert not health_at[29.9].sensor(SensorKind.USBL).stale
    assert health_at[59.9].sensor(SensorKind.USBL).stale and health_at[59.9].healthy
    # reconverged 20 s after the first fix returns
    back = slice(at(80.0), at(90.0))
    ranges = np.linalg.norm(run.truth[back, :3], axis=1)
    steady = np.array([(q * p.usbl_sigma_m(float(d)) ** 2 / p.usbl_rate_hz) ** 0.25 for d in ranges])
    assert np.all(np.sqrt(var_h[back]) <= 1.2 * steady)
    assert np.all(np.abs(err[back]) <= 4.0 * np.sqrt(run.cov_diag[back, :2]))
    assert run.outcomes.get((SensorKind.USBL, Outcome.GATED), 0) == 0


def _along_track_errors(run: Run) -> np.ndarray:
    """Horizontal position error along the true direction of travel [m], after convergence."""
    s = run.after(SETTLE_S)
    velocity = np.array([kinematics(x[:6]) @ x[6:12] for x in run.truth[s]])[:, :2]
    return np.sum(run.eta_err[s, :2] * velocity / np.linalg.norm(velocity, axis=1)[:, None], axis=1)


def test_fusing_the_late_usbl_fix_at_its_measurement_time_beats_ignoring_the_delay(monte_carlo):
    """The same runs with each fix stamped at its arrival (what a link that drops t_measured
    would do). The vehicle runs at ~0.25 m/s, so a fix 0.5 s old taken as current lies ~12 cm
    behind it: the estimate is dragged back along the track. Fused at its measurement time, the
    along-track error has no such bias."""
    sq_handled, sq_ignored = [], []
    for seed, handled in zip(MC_SEEDS[:2], monte_carlo[:2]):
        ignored = simulate(seed, MC_DURATION_S, stamp_usbl_at_receipt=True)
        bias_handled = _along_track_errors(handled).mean()
        bias_ignored = _along_track_errors(ignored).mean()
        s = handled.after(SETTLE_S)
        sq_handled.append(np.sum(handled.eta_err[s, :2] ** 2, axis=1))
        sq_ignored.append(np.sum(ignored.eta_err[s, :2] ** 2, axis=1))
        print(
            f"\nseed {seed}: mean along-track error {100 * bias_handled:+.1f} cm with the delay handled, "
            f"{100 * bias_ignored:+.1f} cm ignoring it"
        )
        assert abs(bias_handled) <= 0.015
        assert bias_ignored <= -0.03  # behind the vehicle
    rms_handled = math.sqrt(np.mean(np.concatenate(sq_handled)))
    rms_ignored = math.sqrt(np.mean(np.concatenate(sq_ignored)))
    print(f"horizontal RMS {100 * rms_handled:.1f} cm handled, {100 * rms_ignored:.1f} cm ignored")
    assert rms_handled <= 0.75 * rms_ignored


CRUISE_NU = np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])  # steady surge, level, heading 0.3 rad
CRUISE_ETA0 = np.array([1.0, 2.0, 3.0, 0.0, 0.0, 0.3])
CRUISE_MODEL = VehicleModel(DEFAULT_VEHICLE)
# the body force that holds the cruise: M ν̇ = 0 in eq. (1) (drag in surge, buoyancy in heave)
CRUISE_TAU = -CRUISE_MODEL.M @ CRUISE_MODEL.body_acceleration(CRUISE_ETA0, CRUISE_NU, np.zeros(6))


def _cruise_position(t: float) -> np.ndarray:
    return CRUISE_ETA0[:3] + rotation(*CRUISE_ETA0[3:]) @ CRUISE_NU[:3] * t


def _cruise_records(t: float, rng: np.random.Generator) -> list:
    """Noisy IMU (250 Hz), heading and depth (50 Hz) and DVL (5 Hz) records of the cruise."""
    f = np.array([0.0, 0.0, -GRAVITY_M_S2])
    out = [ImuSample(t, rng.normal(0, 0.01, 3), f + rng.normal(0, 0.02, 3))]
    k = round(t * RATE_HZ)
    if k % 5 == 0:
        out += [HeadingSample(t, 0.3 + rng.normal(0, 0.017)), DepthSample(t, 3.0 + rng.normal(0, 0.01))]
    if k % 50 == 0:
        out.append(DvlSample(t, CRUISE_NU[:3] + rng.normal(0, 0.01, 3)))
    return out


def _cruise_filter(params: EstimatorParams = PARAMS, eta0: np.ndarray = CRUISE_ETA0) -> NavFilter:
    nav = NavFilter(params)
    nav.initialize(0.0, eta0, CRUISE_NU)
    return nav


def test_a_late_fix_gives_the_state_of_fusing_it_on_time():
    """Filter A gets a fix at its measurement time; B gets it 0.5 s later (125 ticks of IMU,
    heading, depth and DVL updates), stamped with its measurement time; C gets it then too but
    takes it as current, as a naive filter would. The vehicle cruises at 0.5 m/s, so the fix is
    25 cm behind by then. For the linearised filter the delayed fusion is exact: B matches A to a
    small fraction of a sigma, while C is dragged back along the track (here by 25 cm)."""
    t_m, t_r = 0.2, 0.7
    fix = UsblFix(t_m, t_r, _cruise_position(t_m) + np.array([0.05, -0.04, 0.02]), 0.08)
    a, b, c = _cruise_filter(), _cruise_filter(), _cruise_filter()
    rngs = [np.random.default_rng(3) for _ in range(3)]
    for k in range(1, round(t_r * RATE_HZ) + 1):
        t = k * DT
        for nav, rng in zip((a, b, c), rngs):
            nav.predict(t, CRUISE_TAU)
            for record in _cruise_records(t, rng):
                nav.feed(record)
        if k == round(t_m * RATE_HZ):
            assert a.feed(replace(fix, t_received=t)) is Outcome.ACCEPTED
    assert b.feed(fix) is Outcome.ACCEPTED
    assert c.feed(replace(fix, t_measured=t_r)) is Outcome.ACCEPTED
    sigma = np.sqrt(np.diag(a.covariance))
    assert np.all(np.abs(a.state - b.state) <= 0.02 * sigma)  # 0.5 % here: relinearisation only
    scale = np.sqrt(np.outer(np.diag(a.covariance), np.diag(a.covariance)))  # |P_ij| <= this
    assert np.all(np.abs(b.covariance - a.covariance) <= 0.01 * scale)
    heading = rotation(*CRUISE_ETA0[3:])[:2, 0]

    def along(nav: NavFilter) -> float:
        return float((nav.state[:2] - _cruise_position(t_r)[:2]) @ heading)

    assert along(c) < along(a) - 0.05  # C is more than 5 cm further behind


def test_perfect_mode_passes_the_exact_state_through():
    est = PerfectStateEstimator()
    with pytest.raises(RuntimeError):
        est.estimate()
    eta = np.array([1.0, 2.0, 3.0, 0.1, -0.2, 3.0])
    eta_dot = np.array([0.2, -0.1, 0.5, 0.01, 0.02, 0.1])
    est.predict(0.004, np.zeros(6))
    assert est.feed(PerfectState(0.004, eta, eta_dot)) is Outcome.ACCEPTED
    assert est.feed(ImuSample(0.004, np.zeros(3), np.zeros(3))) is Outcome.IGNORED
    assert est.feed(PerfectState(0.008, np.full(6, np.nan), eta_dot)) is Outcome.INVALID
    out = est.estimate()
    assert out.t == 0.004 and np.array_equal(out.eta, eta) and np.array_equal(out.eta_dot, eta_dot)
    assert np.array_equal(out.covariance, np.zeros((12, 12))) and out.healthy
    assert est.invalid == 1 and est.health().converged


def test_nan_and_invalid_measurements_are_rejected_counted_and_never_propagated():
    nav = _cruise_filter()
    nav.predict(DT, CRUISE_TAU)
    x0, P0 = nav.state, nav.covariance
    nan3 = np.array([np.nan, 0.0, 0.0])
    bad = [
        (SensorKind.IMU, ImuSample(DT, nan3, np.zeros(3))),
        (SensorKind.IMU, ImuSample(DT, np.zeros(3), np.array([0.0, np.inf, 0.0]))),
        (SensorKind.HEADING, HeadingSample(DT, math.nan)),
        (SensorKind.DEPTH, DepthSample(math.nan, 3.0)),
        (SensorKind.DVL, DvlSample(DT, nan3)),
        (SensorKind.DVL, DvlSample(DT, np.zeros(3), valid=False)),
        (SensorKind.USBL, UsblFix(0.0, DT, nan3, 0.1)),
        (SensorKind.USBL, UsblFix(0.0, DT, np.ones(3), math.nan)),
        (SensorKind.USBL, UsblFix(0.0, DT, np.ones(3), -0.1)),
        (SensorKind.USBL, UsblFix(DT, 0.0, np.ones(3), 0.1)),  # received before it was measured
    ]
    for _, record in bad:
        assert nav.feed(record) is Outcome.INVALID
    assert np.array_equal(nav.state, x0) and np.array_equal(nav.covariance, P0)
    health = nav.health()
    for kind in SensorKind:
        assert health.sensor(kind).invalid == sum(k is kind for k, _ in bad)
        assert health.sensor(kind).accepted == 0
    est = nav.estimate()
    assert np.isfinite(est.eta).all() and np.isfinite(est.covariance).all() and est.healthy
    # too old or from the future: counted apart
    assert nav.feed(DepthSample(DT + 0.5, 3.0)) is Outcome.OUT_OF_WINDOW
    assert nav.feed(UsblFix(DT - 5.0, DT, np.ones(3), 0.1)) is Outcome.OUT_OF_WINDOW
    assert nav.health().sensor(SensorKind.USBL).out_of_window == 1


def test_bad_calls_raise_clear_errors():
    nav = NavFilter(PARAMS)
    with pytest.raises(RuntimeError, match="initialize"):
        nav.predict(0.1, np.zeros(6))
    nav = _cruise_filter()
    with pytest.raises(ValueError, match="tau"):
        nav.predict(0.1, np.array([0.0, np.nan, 0, 0, 0, 0]))
    nav.predict(0.1, np.zeros(6))
    with pytest.raises(ValueError, match="not before"):
        nav.predict(0.05, np.zeros(6))
    with pytest.raises(ValueError, match="shape"):
        ImuSample(0.0, np.zeros(2), np.zeros(3))
    with pytest.raises(TypeError):
        nav.feed("a depth of 3 m")
    with pytest.raises(ValueError, match="dvl_noise_m_s"):
        EstimatorParams(dvl_noise_m_s=0.0)
    with pytest.raises(ValueError, match="gate_probability"):
        EstimatorParams(gate_probability=1.0)
    with pytest.raises(ValueError, match="finite"):
        nav.initialize(0.0, np.full(6, np.nan))


def test_heading_across_plus_minus_pi_is_a_small_innovation():
    """ψ̂ = π − 0.01 and a compass reading of −π + 0.01 (the same direction, 0.02 rad on): the
    update moves ψ̂ a little across π, not by 2π the other way."""
    nav = NavFilter(PARAMS)
    nav.initialize(0.0, np.array([0.0, 0.0, 3.0, 0.0, 0.0, math.pi - 0.01]))
    nav.predict(DT, np.zeros(6))
    assert nav.feed(HeadingSample(DT, -math.pi + 0.01)) is Outcome.ACCEPTED
    yaw = nav.estimate().eta[5]
    step = wrap_angle(yaw - (math.pi - 0.01))
    assert 0.0 < step < 0.02  # towards the reading, across the branch cut
    assert -math.pi <= yaw < math.pi


def test_a_run_of_gated_fixes_ends_in_a_reset_that_recovers_a_diverged_filter():
    """An overconfident filter 3 m off (initial sigma 1 cm): the true fixes fail the gate. After
    max_consecutive_gated rejections it is unhealthy; the next fix resets the position to it
    (carried forward over its 0.5 s latency), and the fixes after pass the gate again."""
    params = replace(PARAMS, init_position_m=0.01)
    nav = _cruise_filter(params, CRUISE_ETA0 + np.array([3.0, 0, 0, 0, 0, 0]))
    rng = np.random.default_rng(5)
    outcomes, healthy_before_reset = [], None
    n = params.max_consecutive_gated
    for k in range(1, round(10.0 * RATE_HZ) + 1):
        t = k * DT
        nav.predict(t, CRUISE_TAU)
        for record in _cruise_records(t, rng):
            nav.feed(record)
        if k % round(RATE_HZ) == 0:
            if len(outcomes) == n:
                healthy_before_reset = nav.estimate().healthy
            position = _cruise_position(t - 0.5) + rng.normal(0, 0.08, 3)
            outcomes.append(nav.feed(UsblFix(t - 0.5, t, position, 0.08)))
    assert outcomes[:n] == [Outcome.GATED] * n and outcomes[n] is Outcome.BYPASSED
    assert all(o is Outcome.ACCEPTED for o in outcomes[n + 1 :])
    assert healthy_before_reset is False
    assert np.all(np.abs(nav.state[:3] - _cruise_position(10.0)) < 3 * 0.08)
    health = nav.health()
    assert health.sensor(SensorKind.USBL).bypassed == 1 and health.healthy


def test_a_negative_variance_reads_unhealthy_and_never_raises():
    """A covariance driven negative (numerical breakdown) is reported as a problem by health() and
    makes the estimate unhealthy, so the autopilot's estimator failsafe acts; sqrt never sees it."""
    nav = _cruise_filter()
    assert nav.estimate().healthy
    nav._ekf.P[2, 2] = -1e-6  # what a broken delayed update can leave
    assert not nav.estimate().healthy
    h = nav.health()
    assert not h.healthy and "covariance has a negative position or yaw variance" in h.problems
    assert math.isfinite(h.position_sigma_m)


def test_the_reported_yaw_variance_carries_the_compass_residual_the_filter_cannot_see():
    """A consider term: the filter's own P is untouched; the yaw variance it reports adds
    heading_bias_rad² (the compass calibration residual, a per-run constant no sensor observes)."""
    for bias in (0.0, math.radians(0.5)):
        nav = NavFilter(replace(EstimatorParams(), heading_bias_rad=bias))
        nav.initialize(0.0, np.zeros(6))
        P = nav._ekf.P
        assert nav.estimate().covariance[5, 5] == pytest.approx(P[5, 5] + bias**2, rel=1e-12)


DESCENT_W = 0.5144  # m/s: the paper spiral's descent rate
DESCENT_ETA0 = np.array([0.0, 3.0, 2.0, 0.0, 0.0, 0.0])
DESCENT_NU = np.array([0.0, 0.0, DESCENT_W, 0.0, 0.0, 0.0])
DESCENT_TAU = -CRUISE_MODEL.M @ CRUISE_MODEL.body_acceleration(DESCENT_ETA0, DESCENT_NU, np.zeros(6))
DEPTH_LATENCY_S = 0.05  # the plant's pressure sensor (sil_plant DepthConfig): sampled at 20 Hz, 50 ms late


def _descent_depth_error(stamp_at_arrival: bool) -> tuple[float, float]:
    """Mean and σ of the filter's z error over 10-40 s of a level constant-rate descent, its depth
    sample (6 mm noise, the plant's) stamped with its sample time and delivered 50 ms late, as the
    sensor link does; or, `stamp_at_arrival`, stamped when it arrives (a link that lost the stamp)."""
    from autopilot.estimation.params import DEFAULT_SUITE_ESTIMATOR

    rng = np.random.default_rng(16)
    nav = NavFilter(DEFAULT_SUITE_ESTIMATOR)
    nav.initialize(0.0, DESCENT_ETA0, DESCENT_NU)
    f = np.array([0.0, 0.0, -GRAVITY_M_S2])
    late = round(DEPTH_LATENCY_S * RATE_HZ)
    errors = []
    for k in range(1, round(40.0 * RATE_HZ) + 1):
        t = k * DT
        nav.predict(t, DESCENT_TAU)
        records = [ImuSample(t, rng.normal(0, 0.01, 3), f + rng.normal(0, 0.02, 3))]
        if k % 5 == 0:
            records.append(HeadingSample(t, rng.normal(0, 0.005)))
        if k % 50 == 0:
            records.append(DvlSample(t, DESCENT_NU[:3] + rng.normal(0, 0.005, 3)))
        m = k - late  # the depth sample that arrives now was taken at tick m
        if m > 0 and m % 12 == 0:  # 20.8 Hz, off the other sensors' grid
            z = DESCENT_ETA0[2] + DESCENT_W * m * DT + rng.normal(0, 0.006)
            records.append(DepthSample(t if stamp_at_arrival else m * DT, z))
        for r in records:
            nav.feed(r)
        if t >= 10.0:
            errors.append(nav.estimate().eta[2] - (DESCENT_ETA0[2] + DESCENT_W * t))
    e = np.array(errors)
    return float(e.mean()), float(math.sqrt(nav.estimate().covariance[2, 2]))


def test_depth_measured_50_ms_before_it_arrives_gives_no_heave_bias_on_a_constant_descent():
    """The filter fuses the late depth sample at its own time (first-order aligned): on a 0.51 m/s
    descent its mean z error stays below 0.5 mm and a quarter of its σ (−0.44 mm, σ 2.4 mm; −0.24
    mm of it with a noiseless depth sensor), where the same samples stamped at arrival (a 50 ms
    lag) put it 25 mm behind."""
    mean, sigma = _descent_depth_error(stamp_at_arrival=False)
    assert abs(mean) < min(5e-4, sigma / 4)
    lagged, _ = _descent_depth_error(stamp_at_arrival=True)
    assert lagged < -0.5 * DESCENT_W * DEPTH_LATENCY_S


def test_a_dvl_sample_fused_late_carries_the_process_noise_of_its_lag() -> None:
    """A DVL sample 0.1 s old is fused now against the model's motion over the lag, with the noise
    the filter's own process model puts into the velocity since it was taken: R + diag(q²)·lag (the
    suite's surge and sway q = 0.1 (m/s²)/√Hz: (32 mm/s)² against the ping's (5 mm/s)²)."""
    from autopilot.estimation.params import DEFAULT_SUITE_ESTIMATOR as p
    from autopilot.estimation.state_layout import LIN

    lag = 0.1
    nav = NavFilter(p)
    nav.initialize(0.0, np.zeros(6))
    for k in range(1, 101):
        nav.predict(k * 0.01, np.zeros(6))
    P = nav.covariance[LIN, LIN]
    assert nav.feed(DvlSample(1.0 - lag, np.zeros(3))) is Outcome.ACCEPTED
    q2 = np.array([p.linear_accel_noise, p.linear_accel_noise, p.heave_accel_noise]) ** 2
    R = np.diag(p.dvl_noise_m_s**2 + q2 * lag)
    expected = P - P @ np.linalg.solve(P + R, P)
    assert np.allclose(nav.covariance[LIN, LIN], expected, rtol=1e-9, atol=1e-15)
    fresh = NavFilter(p)
    fresh.initialize(0.0, np.zeros(6))
    for k in range(1, 101):
        fresh.predict(k * 0.01, np.zeros(6))
    fresh.feed(DvlSample(1.0, np.zeros(3)))  # on time: the ping's noise alone
    assert nav.covariance[6, 6] > 10.0 * fresh.covariance[6, 6]


def test_the_model_is_driven_by_the_command_through_the_thrusters_lag() -> None:
    """From rest, a surge force held for one time constant T: the filter's predicted surge speed
    is the lagged force's, ∫(1 − e^(−s/T)) ds = T/e, i.e. 1/e of an instantaneous thrust's (the
    drag at a few mm/s is negligible)."""
    speeds = []
    for lag in (DEFAULT_VEHICLE.thruster.time_constant_s, 0.0):
        vehicle = replace(DEFAULT_VEHICLE, thruster=replace(DEFAULT_VEHICLE.thruster, time_constant_s=lag))
        nav = NavFilter(PARAMS, vehicle)
        nav.initialize(0.0, np.zeros(6))
        for k in range(1, 21):
            nav.predict(k * 0.0025, np.array([100.0, 0, 0, 0, 0, 0]))
        speeds.append(nav.state[6])
    assert speeds[1] > 0 and speeds[0] / speeds[1] == pytest.approx(math.exp(-1.0), rel=0.01)
