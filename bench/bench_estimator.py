"""Cost of the navigation filter per loop tick and per update kind (issue 5).

A short open-loop dive (nominal model, RK4) provides sensor records at realistic rates: IMU every
tick at 250 Hz, heading and depth at 50 Hz, DVL at 5 Hz, USBL at 1 Hz arriving 0.5 s late. The
records are made before timing; each tick then times predict, each feed and estimate with the
thread's CPU clock (a second pass: the wall clock). The tick figure is everything the loop calls
on the estimator in that tick; per-kind figures include ~0.7 µs of clock reading.
"""

from __future__ import annotations

import gc
import math
import time
from collections.abc import Callable

import numpy as np

from autopilot.estimation import (
    DepthSample,
    DvlSample,
    EstimatorParams,
    HeadingSample,
    ImuSample,
    NavFilter,
    UsblFix,
    wrap_angle,
)
from autopilot.vehicle.model import VehicleModel, rotation
from autopilot.vehicle.params import DEFAULT_VEHICLE, GRAVITY_M_S2
from bench.harness import Figure

TITLE = "Navigation filter tick cost (issue 5)"

RATE_HZ = 250.0
DURATION_S = 24.0
WARMUP_S = 4.0
TICK_TARGET_US = 150.0


def _tau(t: float) -> np.ndarray:
    """Open-loop body force for a spiral-like dive: surge, heave and yaw with slow variations."""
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


def _records(params: EstimatorParams, seed: int = 7) -> tuple[list[list], list[np.ndarray], np.ndarray]:
    """Per tick: the sensor records that arrive in it, the τ commanded over it, the initial η."""
    rng = np.random.default_rng(seed)
    model = VehicleModel(DEFAULT_VEHICLE)
    dt = 1.0 / RATE_HZ
    n = int(DURATION_S * RATE_HZ)
    x = np.zeros(12)
    x[1], x[2] = 4.0, 0.5
    eta0 = x[:6].copy()
    gravity = np.array([0.0, 0.0, GRAVITY_M_S2])
    per_tick: list[list] = [[] for _ in range(n)]
    taus: list[np.ndarray] = []
    step_imu, step_slow, step_dvl, step_usbl = 1, int(RATE_HZ / 50), int(RATE_HZ / 5), int(RATE_HZ)
    delay_ticks = round(params.usbl_latency_s * RATE_HZ)
    tau = np.zeros(6)
    for k in range(n):
        t = k * dt
        xd = model.state_derivative(x, tau)
        f = xd[6:9] + np.cross(x[9:12], x[6:9]) - rotation(*x[3:6]).T @ gravity
        if k % step_imu == 0:
            per_tick[k].append(ImuSample(t, x[9:12] + rng.normal(0, 0.01, 3), f + rng.normal(0, 0.02, 3)))
        if k % step_slow == 0:
            per_tick[k].append(HeadingSample(t, wrap_angle(x[5] + rng.normal(0, math.radians(1)))))
            per_tick[k].append(DepthSample(t, x[2] + rng.normal(0, 0.01)))
        if k % step_dvl == 0:
            per_tick[k].append(DvlSample(t, x[6:9] + rng.normal(0, 0.01, 3)))
        if k % step_usbl == 0 and k + delay_ticks < n:
            s = params.usbl_sigma_m(float(np.linalg.norm(x[:3])))
            fix = UsblFix(t, t + delay_ticks * dt, x[:3] + rng.normal(0, s, 3), s)
            per_tick[k + delay_ticks].append(fix)
        tau = _tau(t)
        taus.append(tau)
        k1 = model.state_derivative(x, tau)
        k2 = model.state_derivative(x + 0.5 * dt * k1, tau)
        k3 = model.state_derivative(x + 0.5 * dt * k2, tau)
        k4 = model.state_derivative(x + dt * k3, tau)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return per_tick, taus, eta0


def measure(clock: Callable[[], int]) -> dict[str, np.ndarray]:
    """Per-tick and per-kind costs in µs over the timed part of the run, read with `clock`."""
    params = EstimatorParams(imu_rate_hz=RATE_HZ)
    per_tick, taus, eta0 = _records(params)
    nav = NavFilter(params)
    nav.initialize(0.0, eta0)
    dt = 1.0 / RATE_HZ
    warm = int(WARMUP_S * RATE_HZ)
    n = len(per_tick)
    tick = np.zeros(n - warm)
    predict = np.zeros(n - warm)
    estimate = np.zeros(n - warm)
    has_usbl = np.array([any(isinstance(r, UsblFix) for r in per_tick[k]) for k in range(warm, n)])
    kinds: dict[str, list[float]] = {}
    gc.collect()
    gc.disable()  # the loop runs with the collector tuned off its hot path; measure the filter
    try:
        for k in range(n):
            t0 = clock()
            if k > 0:
                nav.predict(k * dt, taus[k - 1])
            t1 = clock()
            costs = []
            for record in per_tick[k]:
                a = clock()
                nav.feed(record)
                costs.append((type(record).__name__, clock() - a))
            t2 = clock()
            nav.estimate()
            t3 = clock()
            if k >= warm:
                i = k - warm
                tick[i], predict[i], estimate[i] = (t3 - t0) / 1e3, (t1 - t0) / 1e3, (t3 - t2) / 1e3
                for name, c in costs:
                    kinds.setdefault(name, []).append(c / 1e3)
    finally:
        gc.enable()
    out = {"tick": tick, "predict": predict, "estimate": estimate, "usbl_tick": tick[has_usbl]}
    out.update({name: np.array(v) for name, v in kinds.items()})
    return out


def run() -> list[Figure]:
    # CPU time of this thread: what the filter costs, without the time other processes on the
    # shared cores take from it; the wall-clock pass shows what the loop sees on this machine.
    m = measure(time.thread_time_ns)
    wall = measure(time.perf_counter_ns)["tick"]
    med, p99 = float(np.median(m["tick"])), float(np.percentile(m["tick"], 99))
    figures = [
        Figure(
            "tick median",
            med,
            "µs",
            f"<= {TICK_TARGET_US:.0f} µs",
            med <= TICK_TARGET_US,
            "CPU time of predict + the updates that fall on the tick + estimate(), 250 Hz, realistic sensor rates",
        ),
        Figure("tick p99", p99, "µs", "", None, "99th percentile of the same"),
        Figure(
            "tick with a USBL fix, median",
            float(np.median(m["usbl_tick"])),
            "µs",
            "",
            None,
            "the heaviest regular tick (1 Hz): a fix 0.5 s late fused through the 125-tick history",
        ),
        Figure(
            "tick max",
            float(m["tick"].max()),
            "µs",
            "",
            None,
            "worst tick; on this shared VM set by the host descheduling the vCPU, not by the filter",
        ),
        Figure(
            "tick median (wall)",
            float(np.median(wall)),
            "µs",
            "",
            None,
            "the same by the wall clock, on a machine shared with other jobs",
        ),
        Figure(
            "tick p99 (wall)",
            float(np.percentile(wall, 99)),
            "µs",
            "",
            None,
            "includes preemption by other processes",
        ),
    ]
    meaning = {
        "predict": "Euler step of eq. (1), 1 Jacobian column by differences, F P Fᵀ + Q (20 states)",
        "estimate": "η̇ = J(η)ν and Cov[η; η̇] for the controller",
        "ImuSample": "gyro + accelerometer, 6-dim gated update (every tick)",
        "HeadingSample": "heading, 1-dim (50 Hz)",
        "DepthSample": "pressure depth, 1-dim (50 Hz)",
        "DvlSample": "DVL velocity, 3-dim (5 Hz)",
        "UsblFix": "USBL fix 0.5 s late: innovation at the stored state, 125-tick cross-covariance chain (1 Hz)",
    }
    for name, text in meaning.items():
        v = m[name]
        figures.append(Figure(f"{name} median", float(np.median(v)), "µs", "", None, text))
        if name in ("predict", "ImuSample", "UsblFix"):
            figures.append(Figure(f"{name} p99", float(np.percentile(v, 99)), "µs", "", None, text))
    return figures


if __name__ == "__main__":
    for f in run():
        print(f"{f.name}: {f.value:.1f} {f.unit} {f.target}")
