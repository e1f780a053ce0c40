"""`obfn-sil demo`: the paper's abrupt case over the full SIL, PPATC against ATC.

Plant and autopilot as two processes in lockstep (as fast as they go); this process is the ground
station, over MAVLink with `ground_tools`: it uploads the paper's spiral, arms, starts the mission,
injects the abrupt 50 % loss of thruster T-1 (eq. 32, MAV_CMD_INJECT_FAILURE) 30 s in, and flies
to the spiral's end, recording the tlog, the whole thruster bus (candump) and the autopilot's log.
Then the same with ATC (eqs. 35-37) on the same seed: the autopilot boots with CTL_TYPE = ATC.
Faults are left to the controller (`FaultAllocation.PAPER`), as in the paper's simulation and the
in-process campaign (`obfn-sil paper`); `--fault-allocation reallocate` hands the allocator the ESC
health's view instead: T-1's 50 % loss is flagged UNDERPERFORMING and its weight becomes the
estimated effectiveness (the delivered share, in steps of 0.1, never below 0.2: thruster_bus/health.py),
so the allocator shortens T-1's column of B = B0 diag(health), still commands it (it can be judged
again, and cleared) and the other seven make up what it no longer gives (autopilot/allocation.py);
only a thruster flagged OFFLINE or without telemetry is dropped (weight 0, command exactly 0).

The loop is the realistic one: the plant's T200 thrusters with their 50 ms spin-up lag (the world
file sets no lag), the CAN bus and the ESCs; the paper's instantaneous thrust is only the in-process
campaign's idealisation.

Each run is judged as a scenario on one yardstick (`ground_tools.yardstick`): the true error (the
plant's record of every frame against the reference the autopilot flew, its log) against the funnel
the paper's targets declare before the run (FunnelSpec's defaults: ρ0 = ρ0_min 0.05, k 0.15,
ρ∞ 3.5 mm, δ 0.1, engaged at the mission start), never moved, every re-arm of the vehicle's own
funnel after engagement counted as a violation. PPATC and ATC are judged on the same declared
funnel; PPATC must hold it (true_funnel_violations = 0, rearms = 0) and fly the exact state it is
sent (perfect sensors); ATC's verdict is reported. A failed expectation is printed with the table
and makes the exit code 1. OUT/results.json has, per controller, the interface fields of issue 16
(declared_funnel, violations, rearms, max_true_error_after_convergence) with the table's other
figures; each run's own OUT/<controller>/results.json has its checks.

The table's other columns are `ground_tools.metrics.tracking_metrics` of the same truth drawn in
the declared funnel, on mission time (t = 0 at MISSION_START); the PPATC run's tlog report (the
error the vehicle estimated, against the same declared funnel) is printed too. The world is
scenarios/paper_abrupt.toml without its scheduled fault, starting at rest (the vehicle waits for
the ground station to arm it).

example:
  obfn-sil demo --out out/demo                    # a 60 s spiral, both controllers
  obfn-sil demo --spiral 200 --out out/demo200    # the paper's full 200 s
"""

from __future__ import annotations

import argparse
import json
import math
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from autopilot.app import FaultAllocation
from autopilot.control import ControllerKind
from ground_tools.connection import json_safe
from ground_tools.faults import FaultType
from ground_tools.metrics import TrackingMetrics, tracking_metrics
from ground_tools.plots import plot_commands, plot_errors, plot_trajectory
from ground_tools.report import format_report, plot_run, report
from ground_tools.run_record import RunRecord
from ground_tools.tlog import read_tlog
from ground_tools.yardstick import DeclaredFunnel, Verdict
from obfn_protocol.modes import FlightMode
from obfn_protocol.params import CONTROLLER_KINDS, CTL_TYPE
from obfn_protocol.progress import progress_bar
from obfn_protocol.record_log import read_record_log
from sil_plant.scenarios.scenario import scenario_from_dict
from sil_plant.scenarios.scenario_file import (
    DEFAULT_FUNNEL,
    Action,
    ActionKind,
    Expectation,
    Metric,
    MissionKind,
    MissionSpec,
    RunSettings,
    SuiteScenario,
)
from sil_plant.scenarios.scenario_runner import (
    Check,
    RunFailed,
    ScenarioResult,
    frame_keys,
    run_scenario,
)
from sil_plant.sil_launch import SensorChoice, TimingMode

PAPER_WORLD = Path(__file__).resolve().parents[2] / "scenarios" / "paper_abrupt.toml"
CONTROLLERS = (ControllerKind.PPATC, ControllerKind.ATC)
FAULT_AT_S = 30.0  # the paper's case 1
FAULT_LOSS = 0.5
ALL_DOFS = tuple(range(6))
EXACT_STATE_M = 1e-5  # perfect sensors: float32 on the sensor link is ~1e-6 m / rad
DECLARED = DEFAULT_FUNNEL  # the paper's targets, engaged at the mission start: both controllers' yardstick


def demo_expectations(kind: ControllerKind) -> tuple[Expectation, ...]:
    """What each demo run must show: the exact state flown; for PPATC the declared funnel held on the
    truth, never re-armed after engagement (ATC's verdict on the same funnel is reported, not expected)."""
    exact = Expectation(
        Metric.ESTIMATE_ERROR,
        "the autopilot flies the exact state of each frame",
        maximum=EXACT_STATE_M,
        dofs=ALL_DOFS,
    )
    if kind is not ControllerKind.PPATC:
        return (exact,)
    return (
        exact,
        Expectation(
            Metric.TRUE_FUNNEL_VIOLATIONS,
            "true error inside the declared funnel, all DOF",
            maximum=0.0,
            dofs=ALL_DOFS,
        ),
        Expectation(Metric.REARMS, "no re-arm after engagement", maximum=0.0, dofs=ALL_DOFS),
    )


def demo_scenario(
    kind: ControllerKind,
    spiral_s: float,
    rate_hz: float = 400.0,
    allocation: FaultAllocation = FaultAllocation.PAPER,
) -> SuiteScenario:
    """The paper's case 1 for one controller (CTL_TYPE), as a scenario the runner flies."""
    if not spiral_s > FAULT_AT_S:
        raise ValueError(f"the spiral must last longer than the fault's {FAULT_AT_S:g} s, got {spiral_s:g} s")
    doc = tomllib.loads(PAPER_WORLD.read_text(encoding="utf-8"))
    doc.pop("faults", None)  # the ground station injects it
    doc["initial"].pop("nu", None)  # at rest until armed
    world = scenario_from_dict(doc, f"{PAPER_WORLD} (no scheduled fault, at rest)")
    inject = Action(FAULT_AT_S, ActionKind.INJECT, thruster=1, fault=FaultType.ABRUPT, loss=FAULT_LOSS)
    return SuiteScenario(
        f"demo-{kind.value.lower()}",
        doc,
        world,
        RunSettings(spiral_s + 1.0, rate_hz, SensorChoice.PERFECT, allocation),
        {CTL_TYPE.name: float(CONTROLLER_KINDS.index(kind.value)), "SYS_FAILURE_EN": 1.0},
        MissionSpec(MissionKind.PAPER_SPIRAL, spiral_s),
        (inject,),
        demo_expectations(kind),
        "<demo>",
        DECLARED,
    )


def truth_record(
    result: ScenarioResult, label: str, declared: DeclaredFunnel, onsets: tuple[tuple[float, int], ...] = ()
) -> RunRecord:
    """A RunRecord on mission time: the plant's true η, τ and thrust against the reference and the
    commands the autopilot logged, on the same frames, drawn in the declared funnel (engaged_at_s
    after the mission start; its branch from the true error there), never the vehicle's own."""
    truth, _ = read_record_log(result.paths.truth)
    log, _ = read_record_log(result.paths.autopilot_log)
    lo, hi = result.t0, result.t0 + (result.t_end - result.t0)
    flying = (log["armed"] == 1) & (log["mode"] == int(FlightMode.AUTO))  # not the HOLD tick of arming
    log = log[(log["t"] >= lo) & (log["t"] <= hi) & flying]
    common, it, il = np.intersect1d(frame_keys(truth["t"]), frame_keys(log["t"]), return_indices=True)
    if common.size == 0:
        raise RunFailed(f"{label}: the plant's and the autopilot's records share no frame")
    tr, lg = truth[it], log[il]
    t = tr["t"] - result.t0
    e = tr["eta"] - lg["eta_d"]
    e[:, 3:] = np.angle(np.exp(1j * e[:, 3:]))
    first = min(int(np.searchsorted(t, declared.engaged_at_s)), t.size - 1)
    lower, upper = declared.bounds(t, e[first])
    return RunRecord(
        label,
        t,
        tr["eta"],
        lg["eta_d"],
        upper,
        lower,
        tr["tau"],
        tr["thrust"],
        lg["commands"],
        np.asarray(declared.rho_inf),
        max(declared.t_converged, float(t[0])),
        onsets,
    )


@dataclass(frozen=True)
class DemoRun:
    kind: ControllerKind
    result: ScenarioResult
    record: RunRecord
    metrics: TrackingMetrics  # of the truth drawn in the declared funnel (its violations without re-arms)
    after_fault_mm: float  # max true position error from the fault to the end
    verdict: Verdict  # the yardstick: true error against the declared funnel, re-arms counted

    @property
    def failed(self) -> tuple[Check, ...]:
        return tuple(c for c in self.result.checks if not c.passed)


def format_table(runs: list[DemoRun]) -> str:
    head = (
        f"{'controller':<10} {'violations':>10} {'re-arms':>7} {'first (s)':>9} {'max|e| after conv. (mm) x/y/z':>31} "
        f"{'after fault (mm)':>16} {'overshoot x/y/z (mm)':>22} {'peak |τ| (N)':>12} {'wall':>7} {'speed':>6}"
    )
    lines = [head, "-" * len(head)]
    for r in runs:
        m, v = r.metrics, r.verdict
        e = "/".join(f"{1e3 * x:.2f}" for x in v.max_true_error_after_convergence[:3])
        o = "/".join(f"{1e3 * x:.2f}" for x in m.overshoot[:3])
        first = "-" if v.first_violation_s is None else f"{v.first_violation_s:.2f}"
        lines.append(
            f"{r.kind.value:<10} {v.violations:>10} {v.rearms:>7} {first:>9} {e:>31} {r.after_fault_mm:>16.2f} "
            f"{o:>22} {max(m.peak_force[:3]):>12.1f} {r.result.wall_s:>6.1f}s {r.result.speedup:>5.1f}x"
        )
    return "\n".join(lines)


def run_demo(
    out: Path,
    spiral_s: float = 60.0,
    rate_hz: float = 400.0,
    can_log: bool = True,
    show_progress: bool = True,
    allocation: FaultAllocation = FaultAllocation.PAPER,
) -> list[DemoRun]:
    """Both runs; RunFailed if one could not be flown (the fault not injected included). Failed
    expectations do not raise: they are in each DemoRun's `failed`."""
    out = Path(out)
    results: list[tuple[ControllerKind, ScenarioResult]] = []
    for kind in CONTROLLERS:
        sc = demo_scenario(kind, spiral_s, rate_hz, allocation)
        with progress_bar(
            total=sc.run.duration_s,
            desc=f"{kind.value:<6}",
            unit="sim s",
            disable=not show_progress,
            bar_format="{desc} {bar} {n:.0f}/{total:.0f} sim s [{elapsed}<{remaining}]",
        ) as bar:

            def progress(t: float, total: float) -> None:
                bar.update(max(t, 0.0) - bar.n)  # redrawn at tqdm's own pace (mininterval), not every message

            result = run_scenario(sc, out / kind.value.lower(), TimingMode.LOCKSTEP, can_log, progress)
        failed = [c for c in result.checks if not c.passed and c.source == "gcs"]
        if failed:
            raise RunFailed(f"{kind.value}: " + "; ".join(f"{c.label}: {c.shown}" for c in failed))
        results.append((kind, result))
    ppatc_tlog = read_tlog(results[0][1].tlog, "PPATC")
    t0 = results[0][1].t0
    onsets = tuple((float(tt - t0), k) for tt, k in ppatc_tlog.record.fault_onsets)
    runs = []
    for kind, result in results:
        if result.verdict is None:
            raise RunFailed(f"{kind.value}: no armed frame to judge")
        rec = truth_record(result, kind.value, DECLARED, onsets)
        after = rec.t >= FAULT_AT_S
        err = np.abs(rec.error[after, :3]).max() if after.any() else math.nan
        runs.append(DemoRun(kind, result, rec, tracking_metrics(rec), 1e3 * float(err), result.verdict))
    return runs


def write_outputs(runs: list[DemoRun], out: Path) -> list[Path]:
    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    recs = [r.record for r in runs]
    paths = [
        plot_errors(recs, figs / "errors.png", "Tracking error, PPATC against ATC (truth, SIL over MAVLink)"),
        plot_errors(recs, figs / "errors_full.png", "Tracking error, full range", zoom=None),
        plot_trajectory(recs, figs / "trajectory.png", "3-D trajectory against the reference"),
    ]
    for r in runs:
        paths.append(
            plot_commands(
                r.record, figs / f"commands_{r.kind.value.lower()}.png", f"Thruster commands, {r.kind.value}"
            )
        )
    paths += plot_run(read_tlog(runs[0].result.tlog, "PPATC (tlog)"), figs / "ppatc_tlog")
    doc = {
        "declared_funnel": DECLARED.as_json(),
        "controllers": {
            r.kind.value: {
                **r.verdict.as_json(),
                "checks_passed": not r.failed,  # its expectations (ATC has no funnel one)
                "checks": [
                    {
                        "label": c.label,
                        "measured": c.measured,
                        "shown": c.shown,
                        "bound": c.bound,
                        "passed": c.passed,
                    }
                    for c in r.result.checks
                ],
                "overshoot": list(r.metrics.overshoot),
                "time_to_band": list(r.metrics.time_to_band),
                "peak_force": list(r.metrics.peak_force),
                "max_true_position_error_after_fault_mm": r.after_fault_mm,
                "wall_s": r.result.wall_s,
                "speedup": r.result.speedup,
                "t0_s": r.result.t0,
                "tlog": str(r.result.tlog),
                "can_log": str(r.result.paths.can_log),
                "autopilot_log": str(r.result.paths.autopilot_log),
                "truth": str(r.result.paths.truth),
            }
            for r in runs
        },
    }
    (out / "results.json").write_text(json.dumps(json_safe(doc), indent=2) + "\n", encoding="utf-8")
    return paths


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out", type=Path, default=Path("out") / "demo", help="where everything goes (default out/demo)"
    )
    p.add_argument("--spiral", type=float, default=60.0, help="the spiral's descent time, s (the paper: 200)")
    p.add_argument("--rate", type=float, default=400.0, help="loop rate, Hz")
    p.add_argument(
        "--fault-allocation",
        choices=[a.value for a in FaultAllocation],
        default=FaultAllocation.PAPER.value,
        help="paper: faults left to the controller, as the paper and `obfn-sil paper` (default); "
        "reallocate: the ESC health drops a flagged thruster",
    )
    p.add_argument("--no-can-log", action="store_true", help="do not record the thruster bus")
    p.add_argument("--no-progress", action="store_true")


def main(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.spiral) and args.spiral > FAULT_AT_S) or not (
        math.isfinite(args.rate) and args.rate > 0
    ):
        print(f"obfn-sil demo: --spiral must exceed the fault time {FAULT_AT_S:g} s and --rate be positive")
        return 2
    wall0 = time.monotonic()
    print(
        f"obfn-sil demo: the paper's spiral ({args.spiral:g} s), abrupt 50 % loss of T-1 at {FAULT_AT_S:g} s, "
        f"PPATC then ATC, lockstep at {args.rate:g} Hz, fault allocation {args.fault_allocation}, over MAVLink; "
        f"output in {args.out}",
        flush=True,
    )
    try:
        runs = run_demo(
            args.out,
            args.spiral,
            args.rate,
            not args.no_can_log,
            not args.no_progress,
            FaultAllocation(args.fault_allocation),
        )
    except RunFailed as exc:
        print(f"obfn-sil demo: FAIL: {exc}")
        return 1
    paths = write_outputs(runs, args.out)
    print()
    print(
        "Ground truth against the flown reference, mission time, both judged on the funnel declared before "
        f"the run (ρ0 {DECLARED.rho0[0]:g}, k {DECLARED.k[0]:g}, ρ∞ {1e3 * DECLARED.rho_inf[0]:.2f} mm, "
        f"δ {DECLARED.delta[0]:g}, engaged at the mission start; violations = samples x DOF outside + re-arms):"
    )
    print(format_table(runs))
    print()
    print("PPATC as the ground station saw it (tlog: the error the vehicle estimated):")
    print(format_report(report(read_tlog(runs[0].result.tlog, "PPATC"))))
    print()
    for r in runs:
        p = r.result.paths
        print(
            f"{r.kind.value}: tlog {r.result.tlog}; CAN log {p.can_log}; autopilot log {p.autopilot_log}; "
            f"truth {p.truth}"
        )
    print(f"figures: {', '.join(str(p) for p in paths)}")
    print(f"results: {args.out / 'results.json'}; total {time.monotonic() - wall0:.0f} s wall")
    print()
    for r in runs:
        for c in r.result.checks:
            print(
                f"{r.kind.value:<6} {'PASS' if c.passed else 'FAIL'}  {c.label}: {c.shown} ({c.bound}) [{c.source}]"
            )
    failed = [c for r in runs for c in r.failed]
    print(f"obfn-sil demo: {'FAIL' if failed else 'PASS'} ({len(failed)} expectation(s) failed)")
    return 1 if failed else 0
