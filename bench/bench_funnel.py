"""Prescribed performance in the realistic loop (issue 16): the true error against a funnel declared
before each run (ground_tools/yardstick.py), re-arms counted as violations.

* Lockstep SIL, perfect sensors, the plant's 50 ms T200 lag, 400 Hz, the paper's 60 s spiral:
  abrupt (eq. 32 at 30 s), incipient (eq. 33 from 15 s) and half gains, each judged on the paper's
  funnel (ρ0 0.05, k 0.15 s⁻¹, ρ∞ 3.5 mm/mrad, δ 0.1, engaged at the mission start). Target 0.
* The same abrupt flight with emulated real-time timing in the lockstep: each command heard 0-2
  frames late, 1 % of them lost (scenarios/suite/paper_abrupt_timing.toml). Target 0.
* Default sensors (IMU, compass, depth, DVL, USBL through the navigation filter), the whole spiral
  with the abrupt fault, judged on a funnel declared from the filter's own steady σ
  (`NAV_SIGMA`, measured once on this spiral): ρ∞ = 3σ per DOF, engaged when the navigation has
  settled, 15 s after the start (bench/default_sensors_abrupt.toml declares it), for the world's
  seed and two more (DEFAULT_SEEDS). Target 0.
* In process, the realistic loop (lag + one sample of state delay): PPATC against the
  bandwidth-matched PID and ATC on the same declared funnel, abrupt and incipient.
* Real time (two processes, each on its own clock): the whole abrupt spiral (the fault at 30 s)
  flown REALTIME_FLIGHTS times (`OBFN_BENCH_RT_FLIGHTS`, default 3): violations and re-arms per
  minute of flight over all of them, with each flight's count and, for a count of 0, the rate's 95 %
  upper bound (3/T, Poisson), beside the lockstep's and this host's floor (an empty 400 Hz loop's
  overruns just before).
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench.harness import Figure
from sil_plant.experiments.campaign import NAV_SIGMA

TITLE = "Prescribed performance in the realistic loop (issue 16)"
ROOT = Path(__file__).resolve().parents[1]
SUITE = ROOT / "scenarios" / "suite"
FLIGHT_S = 60.0  # the paper's spiral flown to 60 s (the campaign's duration)
REALTIME_FLIGHTS = int(
    os.environ.get("OBFN_BENCH_RT_FLIGHTS", "3")
)  # whole spirals in real time, one after another
# NAV_SIGMA, the navigation filter's own steady σ on the spiral, m and rad: its largest σ per DOF over the
# spiral's second half (30-60 s: roll and pitch have stopped falling; x and y keep growing with the
# USBL's slant range, 31 mm at 15 s to 50 mm at 60 s, so a constant funnel takes their largest),
# measured on the world's seed 3 (`obfn-sil run bench/default_sensors_abrupt.toml`, autopilot log
# column `sigma`; seeds 7 and 11 give the same to 0.3 mm). It was the median from 15 s (x 39.8 mm):
# 3σ of that left seed 7's true x error, 135 mm at 49 s where σ was 43 mm, outside for 365 samples.
DEFAULT_SENSORS = Path(__file__).resolve().parent / "default_sensors_abrupt.toml"  # declares ρ∞ = 3 NAV_SIGMA
DEFAULT_SEEDS = (3, 7, 11)  # the world's own seed (3) and two more draws of noise, current and model error
FLOOR_S = 10.0


def _flight(path: Path, out: Path, *, duration: float = FLIGHT_S, realtime: bool = False):
    """One scenario file flown to `duration` with its declared funnel and no expectations."""
    from sil_plant.scenarios.scenario_file import load_suite_scenario
    from sil_plant.scenarios.scenario_runner import run_scenario
    from sil_plant.sil_launch import TimingMode

    sc = load_suite_scenario(path)
    sc = replace(sc, run=replace(sc.run, duration_s=duration), expectations=())
    r = run_scenario(sc, out / sc.name, TimingMode.REALTIME if realtime else TimingMode.LOCKSTEP)
    if r.verdict is None:
        raise RuntimeError(f"{path.name}: nothing flown to judge")
    return r


def _default_sensor_flight(seed: int, out: Path):
    """bench/default_sensors_abrupt.toml flown with the world's seed set to `seed` (a [world_merge]
    table appended: the same declared funnel, another draw), from a file beside it (its world path
    is relative)."""
    text = DEFAULT_SENSORS.read_text(encoding="utf-8") + f"\n[world_merge]\nseed = {seed}\n"
    with tempfile.NamedTemporaryFile(
        "w", suffix=".toml", prefix=f"seed{seed}_", dir=DEFAULT_SENSORS.parent, encoding="utf-8"
    ) as f:
        f.write(text)
        f.flush()
        return _flight(Path(f.name), out / f"seed{seed}")


def _verdict_figures(label: str, r, target: str = "= 0") -> list[Figure]:
    v = r.verdict
    f = v.declared
    peak = max(v.max_true_error_after_convergence[:3]) * 1e3
    return [
        Figure(
            f"{label}: violations",
            float(v.violations),
            "samples×DOF",
            target,
            v.violations == 0,
            f"true error outside the declared funnel (ρ∞ {'/'.join(f'{x * 1e3:g}' for x in f.rho_inf)} mm|mrad, "
            f"δ {f.delta[0]:g}) plus re-arms, over {v.samples} samples of {r.t_end - r.t0:.0f} s; "
            f"{v.rearms} re-arms; first at {v.first_violation_s}; max position error after convergence "
            f"{peak:.2f} mm; {r.wall_s:.0f} s wall",
        ),
    ]


def _campaign_figures() -> list[Figure]:
    from sil_plant.experiments.campaign import LOOPS, PaperCase, RunSpec, fly_many

    real = LOOPS["realistic"]
    labels = ("PPATC", "PID-matched", "ATC")
    cases = (PaperCase.ABRUPT, PaperCase.INCIPIENT)
    specs = [
        RunSpec.for_label(k, c, duration_s=FLIGHT_S, lag_s=real.lag_s, delay_ticks=real.delay_ticks)
        for c in cases
        for k in labels
    ]
    flights = fly_many(specs, workers=2)
    figures = []
    for i, case in enumerate(cases):
        v = {k: flights[i * len(labels) + j].verdict.violations for j, k in enumerate(labels)}
        figures.append(
            Figure(
                f"in process, realistic loop, {case.value}: PPATC violations",
                float(v["PPATC"]),
                "samples×DOF",
                "< PID-matched and ATC",
                v["PPATC"] < min(v["PID-matched"], v["ATC"]),
                f"the same declared funnel for all three: PID-matched {v['PID-matched']}, ATC {v['ATC']} "
                f"(lag {real.lag_s * 1e3:g} ms, {real.delay_ticks} tick of state delay, {FLIGHT_S:g} s)",
            )
        )
    return figures


def _realtime_figure(out: Path, lockstep, floor) -> Figure:
    """REALTIME_FLIGHTS whole abrupt spirals in real time: violations per minute over all of them."""
    from autopilot.process import PLANT_REALTIME_PRIORITY, REALTIME_PRIORITY
    from obfn_protocol.record_log import read_record_log

    outside = rearms = violations = 0
    seconds = 0.0
    each = []
    for k in range(REALTIME_FLIGHTS):
        rt = _flight(SUITE / "paper_abrupt.toml", out / f"rt{k}", realtime=True)
        v = rt.verdict
        seconds += rt.t_end - rt.t0
        outside, rearms, violations = outside + v.outside, rearms + v.rearms, violations + v.violations
        log = read_record_log(rt.paths.autopilot_log)[0]
        work = log["stage_s"].sum(axis=1)  # the tick's own timer, every tick of the flight
        late = float(np.mean(work > np.median(np.diff(log["t"])))) * 100.0  # ticks longer than the period
        each.append(f"{v.violations} (tick p50 {np.median(work) * 1e6:.0f} µs, {late:.1f} % over the period)")
    minutes = seconds / 60.0
    rate = violations / minutes if minutes > 0 else math.nan
    bound = f", below {3.0 / minutes:.2f}/min at 95 %" if violations == 0 and minutes > 0 else ""
    return Figure(
        "real time, abrupt: violations per minute",
        rate,
        "/min",
        "",
        None,
        f"two processes on their own clocks, each loop under SCHED_FIFO (--realtime's default: the autopilot "
        f"{REALTIME_PRIORITY}, the plant {PLANT_REALTIME_PRIORITY}), perfect sensors, 50 ms lag, "
        f"{REALTIME_FLIGHTS} whole spirals "
        f"({seconds:.0f} s, the fault at 30 s in each): violations per flight {'; '.join(each)}; "
        f"{outside} samples×DOF outside the declared funnel and {rearms} re-arms in all{bound}; "
        f"lockstep's, same flight: {lockstep.violations / (FLIGHT_S / 60.0):.1f}/min; this host's floor just "
        f"before, an empty 400 Hz loop: {floor.overruns} overruns in {FLOOR_S:g} s, jitter p99 "
        f"{floor.jitter_p99_us:.0f} µs",
    )


def run() -> list[Figure]:
    from bench.bench_robustness import _empty_loop

    figures: list[Figure] = []
    with tempfile.TemporaryDirectory(prefix="bench_funnel_") as tmp:
        out = Path(tmp)
        lock = {}
        for name, label in (
            ("paper_abrupt", "lockstep, 50 ms lag, abrupt"),
            ("paper_incipient", "lockstep, 50 ms lag, incipient"),
            ("half_gains", "lockstep, 50 ms lag, half gains"),
            ("paper_abrupt_timing", "lockstep, emulated timing (0-2 ticks, 1 % lost), abrupt"),
        ):
            lock[name] = _flight(SUITE / f"{name}.toml", out)
            figures += _verdict_figures(label, lock[name])
        for seed in DEFAULT_SEEDS:
            nav = _default_sensor_flight(seed, out)
            declared = nav.verdict.declared.rho_inf
            wide = all(r <= 3.0 * s + 1e-12 for r, s in zip(declared, NAV_SIGMA))
            figures += _verdict_figures(
                f"lockstep, default sensors, abrupt, seed {seed}, ρ∞ = 3σ of the filter"
                + ("" if wide else " (WIDER)"),
                nav,
            )
        figures += _campaign_figures()
        floor = _empty_loop(FLOOR_S)  # as bench_load measures it
        figures.append(_realtime_figure(out, lock["paper_abrupt"].verdict, floor))
    return figures
