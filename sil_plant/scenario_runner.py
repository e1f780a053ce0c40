"""`obfn-sil run SCENARIO.toml [--realtime]`: one scenario over the full SIL, judged like ArduPilot's
autotest: pass or fail per expectation, with the value measured.

The plant and the autopilot run as two processes (`sil_plant.sil_launch`); this process is the
ground station (`ground_tools.GroundStation`, MAVLink only, recording the tlog): it boots the
autopilot with the scenario's parameters, uploads the mission, arms (retrying while the pre-arm
checks refuse), starts the mission, plays the timeline on the vehicle's clock, sends its
heartbeats every 0.5 s of vehicle time unless the timeline silences it, and stops both processes
when the run's duration has passed.

In lockstep all of that happens with the run held (`sil_plant.sim_gate`): the plant stops at
frame 0 for the set-up (the mission starts on frame 0), at each action's frame until the action
is answered, between arming tries (ARM_RETRY_S of simulated time apart) and at the end. So every
action lands on its frame and a run is the same, bit for bit, for a seed, whatever the host's
speed (tests/test_sim_gate.py). In real time the timeline follows the vehicle time heard.

Where each expectation is measured (`sil_plant.scenario_metrics.METRICS`, its source):
- tlog: the FUNNEL stream (the error the vehicle reported, 10 Hz) through `ground_tools.tlog`;
  its bounds are the vehicle's own, moved at every re-arm, and judge nothing;
- truth: the plant's ground-truth record of every frame (`obfn-plant --record`), never seen by
  the autopilot; the reference η_d for TRUE_ERROR and TRUE_FUNNEL_VIOLATIONS (and the estimate
  for ESTIMATE_ERROR) is the one the autopilot flew, from its own log file after the run (as
  ArduPilot's autotest reads a DataFlash log), frame by frame. TRUE_FUNNEL_VIOLATIONS is the
  yardstick (`ground_tools.yardstick.judge`): that true error against the scenario's declared
  funnel ([funnel], engaged at t0 + engaged_at_s, never moved), every re-arm after the
  engagement counted as a violation;
- log: the autopilot's log alone (the health weights its allocator was given; the funnel's
  re-arms, `rearm_times`);
- link: HEARTBEAT modes and STATUSTEXTs as the ground station received them, stamped with the
  latest vehicle time it had heard;
- each timeline action: its answer (accepted, or refused with the MAV_RESULT/MAV_MISSION_RESULT).
  An `esc_offline` action is no MAVLink command: the runner joins the SIL's CAN bus for a moment
  as a DroneCAN tool (node TOOL_NODE_ID) and writes FAULT_OFFLINE = 1 to that thruster's ESC node
  with param.GetSet; the node answers, then dies (`thruster_bus.esc_node`). Its answer is the
  action's.

Every run writes OUT/results.json: the scenario's name, its checks (label, measured, bound, passed)
and the yardstick's verdict of the whole flight (t0 + engaged_at_s to the end, all six DOFs), on
mission time (s after t0): declared_funnel, violations, rearms, max_true_error_after_convergence
(`Verdict.as_json`), whether or not an expectation asks for it.

Exit codes: 0 every expectation passed, 1 one failed (or the run broke), 2 a bad scenario file.

example:
  obfn-sil run scenarios/suite/paper_abrupt.toml
  obfn-sil run scenarios/suite/hold_current.toml --realtime --out out/hold --can-log
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ground_tools.connection import Connection, FileFormatError, GcsError, Msg, Refused, json_safe
from ground_tools.missions import paper_spiral, spiral_items
from ground_tools.params_client import to_text
from ground_tools.station import GroundStation
from ground_tools.tlog import TlogRun, read_tlog
from ground_tools.yardstick import DeclaredFunnel, Verdict
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import MissionItem
from obfn_protocol.record_log import read_record_log
from sil_plant.scenario_file import (
    Action,
    ActionKind,
    Expectation,
    Metric,
    MissionKind,
    MissionSpec,
    Outcome,
    ScenarioFileError,
    SuiteScenario,
    load_suite_scenario,
)
from sil_plant.scenario_metrics import (  # noqa: F401 (rearm_times, true_error_series, frame_keys: re-exported)
    Flight,
    describe_verdict,
    frame_keys,
    judge_flight,
    measure_flight,
    rearm_times,
    true_error_series,
)
from sil_plant.sil_launch import LaunchSpec, SilPaths, SilProcesses, TimingMode
from sil_plant.sim_gate import RunnerGate
from thruster_bus.bus import open_bus
from thruster_bus.commander import FaultInjection, ThrusterCommander
from thruster_bus.nodes import TOOL_NODE_ID

HEARTBEAT_PERIOD_S = 0.5  # vehicle time between the ground station's heartbeats
START_TIMEOUT_S = 60.0  # wall: the autopilot's first heartbeat
ARM_TIMEOUT_S = 120.0  # wall (lockstep: vehicle) time for the pre-arm checks to pass
ARM_RETRY_S = 0.3  # wall (lockstep: vehicle) time between tries
GATE_TIMEOUT_S = 60.0  # wall: lockstep, the plant reaching the frame it was told to hold at, plus
GATE_WALL_PER_S = 20.0  # wall seconds per simulated second to get there (20x slower than real time)
POLL_S = 0.05
BAD_SPEED_TYPE = 7.0  # DO_CHANGE_SPEED param1 is 0..3: refused with MAV_MISSION_INVALID_PARAM1
ESC_TOOL_TIMEOUT_S = 2.0  # wall: the ESC node's answer to the tool's GetSet (retried every 0.1 s)
OFFLINE_PARAM = "FAULT_OFFLINE"
BARRIER_PARAM = "PPA_RHO_INF"  # a read of it answered: what was sent before it has been handled

Progress = Callable[[float, float], None]  # (simulated s since t0, duration)


class RunFailed(RuntimeError):
    """The SIL could not be brought up or broke during the run; the message says what happened."""


@dataclass(frozen=True)
class Check:
    label: str
    source: str  # tlog, truth, link, or gcs (a timeline action's answer)
    measured: float
    shown: str  # the measured value as printed
    bound: str
    passed: bool


@dataclass(frozen=True)
class ScenarioResult:
    name: str
    checks: tuple[Check, ...]
    t0: float  # vehicle time of the mission start (or arming)
    t_end: float  # vehicle time when the run was stopped
    wall_s: float  # from launch to stop
    tlog: Path
    paths: SilPaths
    verdict: Verdict | None = None  # the whole flight on the yardstick, mission time (None: nothing flown)

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def speedup(self) -> float:
        """Simulated seconds per wall second, set-up included."""
        return self.t_end / self.wall_s if self.wall_s > 0 else math.nan


def mission_items(spec: MissionSpec) -> tuple[MissionItem, ...]:
    items = spiral_items(paper_spiral(spec.duration_s))
    if spec.kind is MissionKind.BAD_ITEM:
        i = next(k for k, it in enumerate(items) if it.command == mavlink.MAV_CMD_DO_CHANGE_SPEED)
        items = (*items[:i], replace(items[i], param1=BAD_SPEED_TYPE), *items[i + 1 :])
    return items


class LinkWatch:
    """A Connection hook: the vehicle's clock, its modes and texts; the GCS heartbeats on that clock."""

    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self.t = 0.0
        self.modes: list[tuple[float, bool, int]] = []  # (vehicle t, armed, custom mode), on change
        self.texts: list[tuple[float, str]] = []
        self.silent = False
        self._next_heartbeat = 0.0

    def __call__(self, m: Msg) -> None:
        v = self.conn.vehicle
        if v is not None and m.get_srcSystem() != v.system:
            return
        kind = m.get_type()
        if kind in ("LOCAL_POSITION_NED", "ATTITUDE"):
            self.t = max(self.t, m.time_boot_ms * 1e-3)
        elif kind == "FUNNEL":
            self.t = max(self.t, m.time_usec * 1e-6)
        elif kind == "HEARTBEAT" and m.type != mavlink.MAV_TYPE_GCS:
            state = (bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED), int(m.custom_mode))
            if not self.modes or self.modes[-1][1:] != state:
                self.modes.append((self.t, *state))
        elif kind == "STATUSTEXT":
            self.texts.append((self.t, m.text.rstrip("\x00") if isinstance(m.text, str) else str(m.text)))
        if not self.silent and v is not None and self.t >= self._next_heartbeat:
            self._next_heartbeat = self.t + HEARTBEAT_PERIOD_S
            self.conn.send_heartbeat()

    def mode_at(self, t: float) -> tuple[bool, int] | None:
        state = None
        for tm, armed, mode in self.modes:
            if tm <= t:
                state = (armed, mode)
        return state


class _Runner:
    def __init__(
        self,
        sc: SuiteScenario,
        out: Path,
        timing: TimingMode,
        record_can: bool,
        progress: Progress | None,
        extra_links: tuple[str, ...] = (),
    ) -> None:
        self.sc, self.out, self.timing, self.record_can, self.progress = sc, out, timing, record_can, progress
        self.extra_links = extra_links
        self.checks: list[Check] = []
        self._tool: ThrusterCommander | None = None  # on the CAN bus while an esc_offline write is pending
        self._esc_jobs: list[tuple[str, Action, FaultInjection]] = []  # (label, action, GetSet job)
        self._gate: RunnerGate | None = None  # lockstep: the plant's clock gate
        self._watch: LinkWatch | None = None

    def run(self) -> ScenarioResult:
        sc, out = self.sc, self.out
        out.mkdir(parents=True, exist_ok=True)
        world = out / "world.toml"
        world.write_text(sc.world_toml() + "\n", encoding="utf-8")
        params = None
        if sc.params:
            params = out / "boot.parm"
            params.write_text(to_text(sc.params), encoding="ascii")
        tlog = out / "gcs.tlog"
        wall0 = time.monotonic()
        conn = Connection.open("udpin:127.0.0.1:0", tlog=tlog)
        watch = LinkWatch(conn)
        conn.hooks.append(watch)
        spec = LaunchSpec(
            world,
            out,
            conn.conn.port.getsockname()[1],
            sc.run.rate_hz,
            sc.run.sensors,
            self.timing,
            sc.run.speedup,
            params,
            None,
            sc.run.fault_allocation,
            self.record_can,
            self.extra_links,
        )
        try:
            with SilProcesses(spec) as sil:
                try:
                    t0 = self._fly(conn, watch, sil)
                except GcsError as exc:  # a timeout or refusal outside the timeline: the run is broken
                    raise RunFailed(
                        f"ground station at vehicle t = {watch.t:.2f} s: {exc}\n{sil.console()}"
                    ) from None
                t_end = self._now(watch)
                codes = sil.stop()
                if any(c not in (0, None) for c in codes):
                    raise RunFailed(f"a process failed (exit codes {codes}):\n{sil.console()}")
        finally:
            conn.close()
        wall = time.monotonic() - wall0
        log = read_record_log(sil.paths.autopilot_log)[0]
        truth = on_vehicle_clock(read_record_log(sil.paths.truth)[0], log)
        if sc.expectations:
            self._evaluate(_read_tlog(tlog, sc.name), truth, log, watch, t0)
        verdict = judge_flight(truth, log, t0, sc.funnel, t_end - t0)
        result = ScenarioResult(
            sc.name,
            tuple(self.checks),
            t0,
            t_end,
            wall,
            tlog,
            sil.paths,
            verdict if verdict.samples else None,
        )
        write_results(result, out / "results.json")
        return result

    def _fly(self, conn: Connection, watch: LinkWatch, sil: SilProcesses) -> float:
        """Set-up, then the timeline; the mission's start time (vehicle clock). In lockstep every
        step happens with the run held at its frame (`sil_plant.sim_gate`): the same frames for a
        seed on any host. In real time the timeline follows the vehicle time heard on the link."""
        sc = self.sc
        self._gate, self._watch = sil.gate, watch
        conn.wait_heartbeat(START_TIMEOUT_S)
        self._run_to(conn, sil, 0.0)
        gs = GroundStation(conn)
        gs.params.get("PPA_RHO_INF")  # in the tlog: the report reads ρ∞ from it
        if sc.mission is not None:
            gs.missions.upload(mission_items(sc.mission))
        self._arm(gs, sil)
        if sc.mission is not None:
            gs.commands.start_mission()
        t0 = self._now(watch)
        end = t0 + sc.run.duration_s
        try:
            for a in sc.actions:
                if a.at_s >= sc.run.duration_s:  # due at or after the end: never sent
                    self.checks.append(
                        Check(f"gcs: {a.describe()}", "gcs", math.nan, "not reached", a.expect.value, False)
                    )
                    continue
                self._run_to(conn, sil, t0 + a.at_s, t0)
                if a.kind is ActionKind.ESC_OFFLINE:
                    self._esc_offline(sil, a, self._now(watch) - t0)
                    if self._gate is not None:  # held until the ESC answered (the tool then leaves)
                        self._serve(conn, sil, lambda: self._tool is None, t0)
                else:
                    self._act(gs, watch, a, t0)
            self._run_to(conn, sil, end, t0)
        finally:
            self._close_tool()
        return t0

    def _now(self, watch: LinkWatch) -> float:
        """The vehicle's time: the frame the run holds at, or (real time) the latest heard."""
        return self._gate.t if self._gate is not None else watch.t

    def _run_to(self, conn: Connection, sil: SilProcesses, t: float, t0: float = 0.0) -> None:
        """Let the run reach vehicle time t (held there in lockstep), serving the link meanwhile;
        a RunFailed if a process ends or the plant stops short. Held, the vehicle's clock is known
        exactly: what it says now (a STATUSTEXT) is stamped with the held frame's time."""
        gate, watch = self._gate, self._watch
        assert watch is not None
        if gate is None:
            self._serve(conn, sil, lambda: watch.t >= t, t0)
            return
        k = gate.frame_at(t)
        if k != gate.requested:
            gate.request(k)
        deadline = time.monotonic() + GATE_TIMEOUT_S + GATE_WALL_PER_S * max(t - gate.t, 0.0)

        def stuck() -> str | None:
            if gate.closed or time.monotonic() > deadline:
                return f"the plant did not reach t = {t:.3f} s (held at {gate.t:.3f} s)"
            return None

        self._serve(conn, sil, gate.poll, t0, stuck)
        watch.t = max(watch.t, gate.t)

    def _serve(
        self,
        conn: Connection,
        sil: SilProcesses,
        done: Callable[[], bool],
        t0: float = 0.0,
        stuck: Callable[[], str | None] = lambda: None,
    ) -> None:
        """Serve the link (and the CAN tool) until done(); a RunFailed if a process ends or stuck()
        says why the wait is over."""
        watch = self._watch
        assert watch is not None
        while not done():
            if not sil.alive():
                raise RunFailed(f"a process ended at vehicle t = {watch.t:.2f} s:\n{sil.console()}")
            why = stuck()
            if why is not None:
                raise RunFailed(f"{why}:\n{sil.console()}")
            if self._tool is not None:
                self._poll_tool()
            conn.poll(POLL_S)
            if self.progress is not None:
                self.progress(min(max(watch.t - t0, 0.0), self.sc.run.duration_s), self.sc.run.duration_s)

    # -- the test tool on the CAN bus ---------------------------------------------------------------
    def _esc_offline(self, sil: SilProcesses, a: Action, at: float) -> None:
        """GetSet FAULT_OFFLINE = 1 to the ESC node of thruster a.thruster, from the tool's node."""
        if self._tool is None:
            self._tool = ThrusterCommander(open_bus(sil.bus), node_id=TOOL_NODE_ID)
        job = self._tool.start_param_writes(a.thruster - 1, [(OFFLINE_PARAM, 1)], ESC_TOOL_TIMEOUT_S)
        self._esc_jobs.append((f"gcs: {a.describe()} (sent at {at:.2f} s)", a, job))

    def _poll_tool(self) -> None:
        assert self._tool is not None
        self._tool.poll()
        for label, a, job in [j for j in self._esc_jobs if j[2].done]:
            self._esc_jobs.remove((label, a, job))
            result = Outcome.ACCEPTED if job.confirmed else Outcome.REFUSED
            shown = "accepted" if job.confirmed else f"ESC {job.state.value}"
            self.checks.append(
                Check(label, "gcs", float(result is a.expect), shown, a.expect.value, result is a.expect)
            )
        if not self._esc_jobs:
            self._close_tool()  # off the bus again: its traffic costs this process's CPU

    def _close_tool(self) -> None:
        for label, a, _ in self._esc_jobs:  # the run ended first
            self.checks.append(Check(label, "gcs", math.nan, "no answer by the end", a.expect.value, False))
        self._esc_jobs = []
        if self._tool is not None:
            self._tool.close()
            self._tool = None

    def _arm(self, gs: GroundStation, sil: SilProcesses) -> None:
        """Arm, retrying while the pre-arm checks refuse: every ARM_RETRY_S of wall time, or in
        lockstep of vehicle time (the run moves on by that much between tries, and only then)."""
        gate = self._gate
        first = gate.t if gate is not None else time.monotonic()

        def waited() -> float:
            return gate.t - first if gate is not None else time.monotonic() - first

        last = ""
        while waited() < ARM_TIMEOUT_S:
            if not sil.alive():
                raise RunFailed(f"a process ended before arming:\n{sil.console()}")
            try:
                gs.commands.arm()
                return
            except Refused as exc:
                last = str(exc)
            if gate is not None:
                self._run_to(gs.conn, sil, gate.t + ARM_RETRY_S)
                continue
            retry = time.monotonic() + ARM_RETRY_S
            while time.monotonic() < retry:
                gs.conn.poll(retry - time.monotonic())
        raise RunFailed(f"the vehicle did not arm within {ARM_TIMEOUT_S:g} s: {last}")

    def _act(self, gs: GroundStation, watch: LinkWatch, a: Action, t0: float) -> None:
        at = self._now(watch) - t0
        result, shown = Outcome.ACCEPTED, "accepted"
        try:
            if a.kind is ActionKind.INJECT:
                assert a.fault is not None
                gs.faults.inject(a.thruster, a.fault, a.loss, a.tau_s)
            elif a.kind is ActionKind.CLEAR:
                gs.faults.clear(a.thruster)
            elif a.kind is ActionKind.PARAM:
                gs.params.set(a.param, a.value)
            elif a.kind is ActionKind.UPLOAD:
                assert a.mission is not None
                gs.missions.upload(mission_items(a.mission))
            elif a.kind is ActionKind.START:
                gs.commands.start_mission()
            elif a.kind is ActionKind.MODE:
                assert a.mode is not None
                gs.commands.set_mode(a.mode)
            else:
                if self._gate is not None:  # the last heartbeat before the silence (or the first after
                    gs.conn.send_heartbeat()  # it) lands on the held frame: the failsafe's timer starts
                    gs.params.get(BARRIER_PARAM)  # there; the answer says it was read (MAVLink in order)
                watch.silent = a.kind is ActionKind.GCS_SILENT
        except Refused as exc:
            result, shown = Outcome.REFUSED, f"refused {exc.result_name}"
        except GcsError as exc:
            result, shown = None, f"failed: {exc}"
        self.checks.append(
            Check(
                f"gcs: {a.describe()} (sent at {at:.2f} s)",
                "gcs",
                float(result is a.expect),
                shown,
                a.expect.value,
                result is a.expect,
            )
        )

    # -- expectations ---------------------------------------------------------------------------------
    def _evaluate(
        self, tlog: TlogRun | str, truth: np.ndarray, log: np.ndarray, watch: LinkWatch, t0: float
    ) -> None:
        for x in self.sc.expectations:
            lo, hi = t0 + x.from_s, t0 + min(x.to_s, self.sc.run.duration_s)
            if x.metric.spec.funnel:  # from the declared engagement
                lo = t0 + self.sc.funnel.engaged_at_s
            value, shown = measure(x, tlog, truth, log, watch, lo, hi, t0, self.sc.funnel)
            ok = bool(np.isfinite(value) and x.minimum <= value <= x.maximum)
            self.checks.append(
                Check(
                    f"{x.label} [{lo - t0:g} s, {min(x.to_s, self.sc.run.duration_s):g} s]",
                    x.metric.source,
                    value,
                    shown,
                    bound_text(x),
                    ok,
                )
            )


def _read_tlog(path: Path, label: str) -> TlogRun | str:
    """The tlog's run, or why it has none (e.g. a controller without a funnel streams no bounds)."""
    try:
        return read_tlog(path, label)
    except FileFormatError as exc:
        return str(exc)


def bound_text(x: Expectation) -> str:
    if x.metric is Metric.MODE:
        return f"= {x.mode.name}" if x.mode else "?"
    parts = ([f">= {x.minimum:g}"] if math.isfinite(x.minimum) else []) + (
        [f"<= {x.maximum:g}"] if math.isfinite(x.maximum) else []
    )
    return ", ".join(parts)


def on_vehicle_clock(truth: np.ndarray, log: np.ndarray) -> np.ndarray:
    """The plant's truth with its times moved onto the autopilot's clock, as every window and the
    reference are: in real time by the sensor link's measured offset (local − plant, its lower
    envelope: the last tick's is the best), in lockstep by 0 (the clocks are one)."""
    offsets = log["clock_offset"][np.isfinite(log["clock_offset"])] if log.size else log["clock_offset"]
    if not offsets.size or offsets[-1] == 0.0:
        return truth
    out = truth.copy()
    out["t"] += offsets[-1]
    return out


def measure(
    x: Expectation,
    tlog: TlogRun | str,
    truth: np.ndarray,
    log: np.ndarray,
    watch: LinkWatch,
    lo: float,
    hi: float,
    t0: float = 0.0,
    funnel: DeclaredFunnel | None = None,
) -> tuple[float, str]:
    """The expectation's value over vehicle times [lo, hi] (NaN with the reason when it has none),
    by its metric in `sil_plant.scenario_metrics.METRICS`. TRUE_FUNNEL_VIOLATIONS and REARMS are
    judged from the declared funnel's engagement (`funnel`, engaged_at_s after the mission start
    t0; default: the paper's, at t0) to hi."""
    return measure_flight(x, Flight(tlog, truth, log, watch, t0, funnel), lo, hi)


def results_json(r: ScenarioResult) -> dict:
    """OUT/results.json: the checks and the yardstick's verdict of the flight (issue 16's fields)."""
    doc = {
        "scenario": r.name,
        "passed": r.passed,
        "t0_s": r.t0,
        "t_end_s": r.t_end,
        "wall_s": r.wall_s,
        "checks": [
            {
                "label": c.label,
                "source": c.source,
                "measured": c.measured,
                "shown": c.shown,
                "bound": c.bound,
                "passed": c.passed,
            }
            for c in r.checks
        ],
        "tlog": str(r.tlog),
        "truth": str(r.paths.truth),
        "autopilot_log": str(r.paths.autopilot_log),
    }
    if r.verdict is not None:
        doc.update(r.verdict.as_json())
    return json_safe(doc)


def write_results(r: ScenarioResult, path: Path) -> None:
    Path(path).write_text(json.dumps(results_json(r), indent=2) + "\n", encoding="utf-8")


def run_scenario(
    sc: SuiteScenario,
    out: Path,
    timing: TimingMode = TimingMode.LOCKSTEP,
    record_can: bool = False,
    progress: Progress | None = None,
    extra_links: tuple[str, ...] = (),
) -> ScenarioResult:
    """Run one scenario; RunFailed if the SIL could not be run to its end. `extra_links`: more
    MAVLink links the autopilot opens besides the runner's (other ground stations, a load)."""
    return _Runner(sc, Path(out), timing, record_can, progress, extra_links).run()


def format_result(r: ScenarioResult) -> str:
    lines = [
        (
            f"scenario {r.name!r}: t0 = {r.t0:.2f} s, stopped at {r.t_end:.2f} s (vehicle time); "
            f"{r.wall_s:.1f} s wall, {r.speedup:.1f}x real time"
        )
    ]
    width = max((len(c.label) for c in r.checks), default=0)
    for c in r.checks:
        lines.append(
            f"  {'PASS' if c.passed else 'FAIL'}  {c.label:<{width}}  {c.shown:>22}  {c.bound:<18} [{c.source}]"
        )
    n = sum(c.passed for c in r.checks)
    lines.append(f"{n}/{len(r.checks)} passed: {'PASS' if r.passed else 'FAIL'}")
    if r.verdict is not None:
        f = r.verdict.declared
        lines.append(
            f"yardstick, the whole flight from {f.engaged_at_s:g} s (declared ρ∞ "
            f"{'/'.join(f'{v:g}' for v in f.rho_inf)}): violations {describe_verdict(r.verdict)}"
        )
    lines.append(
        f"tlog: {r.tlog}; truth: {r.paths.truth}; autopilot log: {r.paths.autopilot_log}"
        + (f"; CAN log: {r.paths.can_log}" if r.paths.can_log else "")
        + f"; results: {r.tlog.parent / 'results.json'}"
    )
    return "\n".join(lines)


# -- obfn-sil run ---------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "scenario", type=Path, help="scenario TOML (see sil_plant/scenario_file.py; scenarios/suite/)"
    )
    p.add_argument(
        "--realtime", action="store_true", help="each process on its own clock (default: lockstep)"
    )
    p.add_argument("--out", type=Path, default=None, help="run directory (default: out/run/NAME)")
    p.add_argument("--can-log", action="store_true", help="record the thruster bus (candump can.log)")


def main(args: argparse.Namespace) -> int:
    try:
        sc = load_suite_scenario(args.scenario)
    except ScenarioFileError as exc:
        print(f"obfn-sil run: {exc}")
        return 2
    out = args.out if args.out is not None else Path("out") / "run" / sc.name
    timing = TimingMode.REALTIME if args.realtime else TimingMode.LOCKSTEP
    print(
        f"obfn-sil run: {sc.name!r} ({timing.value}, {sc.run.rate_hz:g} Hz, {sc.run.sensors.value} sensors, "
        f"{sc.run.duration_s:g} s) in {out}",
        flush=True,
    )
    try:
        result = run_scenario(sc, out, timing, args.can_log)
    except RunFailed as exc:
        print(f"obfn-sil run: FAIL: {exc}")
        return 1
    print(format_result(result))
    return 0 if result.passed else 1
