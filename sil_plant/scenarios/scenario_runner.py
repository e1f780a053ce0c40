"""`obfn-sil run SCENARIO.toml [--realtime]`: one scenario over the full SIL, judged like ArduPilot's
autotest: pass or fail per expectation, with the value measured.

The plant and the autopilot run as two processes (`sil_plant.sil_launch`); this process is the
ground station (`ground_tools.GroundStation`, MAVLink only, recording the tlog): it boots the
autopilot with the scenario's parameters, uploads the mission, arms (retrying while the pre-arm
checks refuse), starts the mission, plays the timeline on the vehicle's clock, sends its
heartbeats every 0.5 s of vehicle time unless the timeline silences it, and stops both processes
when the run's duration has passed.

In lockstep all of that happens with the run held (`sil_plant.io.sim_gate`): the plant stops at
frame 0 for the set-up (the mission starts on frame 0), at each action's frame until the action
is answered, between arming tries (ARM_RETRY_S of simulated time apart) and at the end. So every
action lands on its frame and a run is the same, bit for bit, for a seed, whatever the host's
speed (tests/test_sim_gate.py). In real time the timeline follows the vehicle time heard.

A scenario with several [[vehicle]] runs a SilProcesses pair per vehicle (MAV_SYSID from its boot
parameters, its own CAN bus, sensor link and ground-station link, OUT/vehicleN/), lockstep only:
every gate is asked for the same frame and the run waits for all of them, so an action for one
vehicle holds the others at that frame too, which changes nothing in their runs (a hold is a slow
host). With [isolation] the run is repeated without the faulted vehicle's faults (OUT/reference)
and the other vehicles' truth records compared bit for bit (`truth_difference`).

Where each expectation is measured (`sil_plant.scenarios.scenario_metrics.METRICS`, its source):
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
from contextlib import ExitStack
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ground_tools.connection import Connection, FileFormatError, GcsError, Msg, Refused, json_safe
from ground_tools.fleet import Target, spiral_to
from ground_tools.missions import paper_spiral, spiral_items
from ground_tools.params_client import to_text
from ground_tools.station import GroundStation
from ground_tools.tlog import TlogRun, read_tlog
from ground_tools.yardstick import DeclaredFunnel, Verdict
from obfn_protocol.dataflash import SCHEMAS, read_messages
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import MissionItem
from obfn_protocol.modes import FlightMode
from obfn_protocol.record_log import read_record_log
from sil_plant.io.sim_gate import RunnerGate
from sil_plant.scenarios.scenario_file import (
    Action,
    ActionKind,
    Expectation,
    Metric,
    MissionKind,
    MissionSpec,
    Outcome,
    ScenarioFileError,
    SuiteScenario,
    VehicleSpec,
    load_suite_scenario,
    to_toml,
    without_faults,
)
from sil_plant.scenarios.scenario_metrics import (  # noqa: F401 (rearm_times, true_error_series, frame_keys: re-exported)
    Flight,
    describe_verdict,
    frame_keys,
    judge_flight,
    measure_flight,
    rearm_times,
    true_error_series,
)
from sil_plant.sil_launch import LaunchSpec, SilPaths, SilProcesses, TimingMode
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
class VehicleResult:
    sysid: int | None
    tlog: Path
    paths: SilPaths
    verdict: Verdict | None = None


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
    vehicles: tuple[VehicleResult, ...] = ()  # a multi-vehicle scenario: each vehicle's (the first's above)

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def speedup(self) -> float:
        """Simulated seconds per wall second, set-up included."""
        return self.t_end / self.wall_s if self.wall_s > 0 else math.nan


def mission_items(spec: MissionSpec) -> tuple[MissionItem, ...]:
    spiral = paper_spiral(spec.duration_s)
    if spec.target is not None:
        spiral = spiral_to(Target(*spec.target), spiral)
    items = spiral_items(spiral)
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
        if isinstance(m, (mavlink.MAVLink_local_position_ned_message, mavlink.MAVLink_attitude_message)):
            self.t = max(self.t, m.time_boot_ms * 1e-3)
        elif isinstance(m, mavlink.MAVLink_funnel_message):
            self.t = max(self.t, m.time_usec * 1e-6)
        elif isinstance(m, mavlink.MAVLink_heartbeat_message) and m.type != mavlink.MAV_TYPE_GCS:
            state = (bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED), int(m.custom_mode))
            if not self.modes or self.modes[-1][1:] != state:
                self.modes.append((self.t, *state))
        elif isinstance(m, mavlink.MAVLink_statustext_message):
            text = m.text  # pymavlink decodes it to str; typed as the wire's bytes
            self.texts.append((self.t, text.rstrip("\x00") if isinstance(text, str) else str(text)))
        if not self.silent and v is not None and self.t >= self._next_heartbeat:
            self._next_heartbeat = self.t + HEARTBEAT_PERIOD_S
            self.conn.send_heartbeat()

    def mode_at(self, t: float) -> tuple[bool, int] | None:
        state = None
        for tm, armed, mode in self.modes:
            if tm <= t:
                state = (armed, mode)
        return state


@dataclass
class _Craft:
    """One vehicle of the run: its processes, its own ground-station link and records."""

    spec: VehicleSpec
    out: Path
    conn: Connection
    watch: LinkWatch
    sil: SilProcesses | None = None
    gs: GroundStation | None = None

    @property
    def label(self) -> str:
        return "" if self.spec.sysid is None else f"vehicle {self.spec.sysid}: "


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
        self._crafts: list[_Craft] = []
        if len(sc.fleet()) > 1 and timing is not TimingMode.LOCKSTEP:
            raise ScenarioFileError(f"{sc.source}: several [[vehicle]] fly in lockstep only (not --realtime)")

    @property
    def _gates(self) -> list[RunnerGate]:
        return [c.sil.gate for c in self._crafts if c.sil is not None and c.sil.gate is not None]

    def run(self) -> ScenarioResult:
        sc, out = self.sc, self.out
        out.mkdir(parents=True, exist_ok=True)
        fleet = sc.fleet()
        wall0 = time.monotonic()
        with ExitStack() as stack:
            for v in fleet:
                d = out if v.sysid is None else out / f"vehicle{v.sysid}"
                d.mkdir(parents=True, exist_ok=True)
                conn = Connection.open("udpin:127.0.0.1:0", tlog=d / "gcs.tlog")
                stack.callback(conn.close)
                watch = LinkWatch(conn)
                conn.hooks.append(watch)
                self._crafts.append(_Craft(v, d, conn, watch))
            for c in self._crafts:
                c.sil = stack.enter_context(SilProcesses(self._launch_spec(c)))
            try:
                t0 = self._fly()
            except GcsError as exc:  # a timeout or refusal outside the timeline: the run is broken
                raise RunFailed(
                    f"ground station at vehicle t = {self._now():.2f} s: {exc}\n{self._console()}"
                ) from None
            t_end = self._now()
            codes = [code for c in self._crafts for code in c.sil.stop()]  # type: ignore[union-attr]
            if any(code not in (0, None) for code in codes):
                raise RunFailed(f"a process failed (exit codes {codes}):\n{self._console()}")
        wall = time.monotonic() - wall0
        vehicles = []
        for c in self._crafts:
            assert c.sil is not None
            log = read_record_log(c.sil.paths.autopilot_log)[0]
            truth = on_vehicle_clock(read_record_log(c.sil.paths.truth)[0], log)
            t0_c = vehicle_mission_start(log, t0) if self.timing is TimingMode.REALTIME else t0
            expectations = (*sc.expectations, *c.spec.expectations)
            if expectations:
                tlog = _read_tlog(c.out / "gcs.tlog", sc.name)
                self._evaluate(expectations, Flight(tlog, truth, log, c.watch, t0_c, sc.funnel), c.label)
            verdict = judge_flight(truth, log, t0_c, sc.funnel, t_end - t0_c)
            vehicles.append(
                VehicleResult(
                    c.spec.sysid, c.out / "gcs.tlog", c.sil.paths, verdict if verdict.samples else None
                )
            )
        first = vehicles[0]
        result = ScenarioResult(
            sc.name,
            tuple(self.checks),
            t0,
            t_end,
            wall,
            first.tlog,
            first.paths,
            first.verdict,
            tuple(vehicles) if sc.vehicles else (),
        )
        write_results(result, out / "results.json")
        return result

    def _launch_spec(self, c: _Craft) -> LaunchSpec:
        sc = self.sc
        world = c.out / "world.toml"
        world.write_text(to_toml(c.spec.world_doc) + "\n", encoding="utf-8")
        params = None
        if c.spec.params:
            params = c.out / "boot.parm"
            params.write_text(to_text(c.spec.params), encoding="ascii")
        return LaunchSpec(
            world,
            c.out,
            c.conn.local_port,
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

    def _console(self) -> str:
        return "\n".join(c.label + c.sil.console() for c in self._crafts if c.sil is not None)

    def _fly(self) -> float:
        """Set-up, then the timeline; the mission's start time (vehicle clock). In lockstep every
        step happens with the run held at its frame (`sil_plant.io.sim_gate`), every vehicle held at
        the same frame: the same frames for a seed on any host, and an action for one vehicle is no
        event for another. In real time the timeline follows the vehicle time heard on the link."""
        sc = self.sc
        for c in self._crafts:  # every vehicle's two interpreters start at once: N times the wait
            c.conn.wait_heartbeat(START_TIMEOUT_S * len(self._crafts))
        self._run_to(0.0)
        for c in self._crafts:
            c.gs = GroundStation(c.conn)
            c.gs.params.get("PPA_RHO_INF")  # in the tlog: the report reads ρ∞ from it
            if c.spec.mission is not None:
                c.gs.missions.upload(mission_items(c.spec.mission))
        self._arm()
        for c in self._crafts:
            if c.spec.mission is not None:
                c.gs.commands.start_mission()  # type: ignore[union-attr]
        t0 = self._now()
        end = t0 + sc.run.duration_s
        timeline = sorted(
            ((a, c) for c in self._crafts for a in (*sc.actions, *c.spec.actions)), key=lambda ac: ac[0].at_s
        )
        try:
            for a, c in timeline:
                if a.at_s >= sc.run.duration_s:  # due at or after the end: never sent
                    self.checks.append(
                        Check(
                            f"{c.label}gcs: {a.describe()}",
                            "gcs",
                            math.nan,
                            "not reached",
                            a.expect.value,
                            False,
                        )
                    )
                    continue
                self._run_to(t0 + a.at_s, t0)
                if a.kind is ActionKind.ESC_OFFLINE:
                    self._esc_offline(c, a, self._now() - t0)
                    if self._gates:  # held until the ESC answered (the tool then leaves)
                        self._serve(lambda: self._tool is None, t0)
                else:
                    self._act(c, a, t0)
            self._run_to(end, t0)
        finally:
            self._close_tool()
        return t0

    def _now(self) -> float:
        """The vehicle's time: the frame the run holds at, or (real time) the latest heard."""
        gates = self._gates
        if gates:
            return min(g.t for g in gates)
        return min(c.watch.t for c in self._crafts)

    def _run_to(self, t: float, t0: float = 0.0) -> None:
        """Let the run reach vehicle time t (every vehicle held there in lockstep), serving the
        links meanwhile; a RunFailed if a process ends or a plant stops short. Held, the vehicle's
        clock is known exactly: what it says now (a STATUSTEXT) is stamped with the held frame's time."""
        gates = self._gates
        if not gates:
            watch = self._crafts[0].watch
            self._serve(lambda: watch.t >= t, t0)
            return
        for gate in gates:
            k = gate.frame_at(t)
            if k != gate.requested:
                gate.request(k)
        held = min(g.t for g in gates)
        deadline = time.monotonic() + GATE_TIMEOUT_S + GATE_WALL_PER_S * len(gates) * max(t - held, 0.0)

        def stuck() -> str | None:
            if any(g.closed for g in gates) or time.monotonic() > deadline:
                at = ", ".join(f"{g.t:.3f}" for g in gates)
                return f"the plant did not reach t = {t:.3f} s (held at {at} s)"
            return None

        def reached() -> bool:
            return all([g.poll() for g in gates])  # every gate read, each poll

        self._serve(reached, t0, stuck)
        for c in self._crafts:
            assert c.sil is not None and c.sil.gate is not None
            c.watch.t = max(c.watch.t, c.sil.gate.t)

    def _serve(
        self,
        done: Callable[[], bool],
        t0: float = 0.0,
        stuck: Callable[[], str | None] = lambda: None,
    ) -> None:
        """Serve the links (and the CAN tool) until done(); a RunFailed if a process ends or stuck()
        says why the wait is over."""
        poll_s = POLL_S / len(self._crafts)
        while not done():
            if not all(c.sil.alive() for c in self._crafts):  # type: ignore[union-attr]
                raise RunFailed(f"a process ended at vehicle t = {self._now():.2f} s:\n{self._console()}")
            why = stuck()
            if why is not None:
                raise RunFailed(f"{why}:\n{self._console()}")
            if self._tool is not None:
                self._poll_tool()
            for c in self._crafts:
                c.conn.poll(poll_s)
            if self.progress is not None:
                watch = self._crafts[0].watch
                self.progress(min(max(watch.t - t0, 0.0), self.sc.run.duration_s), self.sc.run.duration_s)

    # -- the test tool on the CAN bus ---------------------------------------------------------------
    def _esc_offline(self, c: _Craft, a: Action, at: float) -> None:
        """GetSet FAULT_OFFLINE = 1 to the ESC node of thruster a.thruster, from the tool's node."""
        assert c.sil is not None
        if self._tool is None:  # lockstep: the previous write was answered (and the tool left) first
            self._tool = ThrusterCommander(open_bus(c.sil.bus), node_id=TOOL_NODE_ID)
        job = self._tool.start_param_writes(a.thruster - 1, [(OFFLINE_PARAM, 1)], ESC_TOOL_TIMEOUT_S)
        self._esc_jobs.append((f"{c.label}gcs: {a.describe()} (sent at {at:.2f} s)", a, job))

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

    def _arm(self) -> None:
        """Arm every vehicle, retrying while the pre-arm checks refuse: every ARM_RETRY_S of wall
        time, or in lockstep of vehicle time (the run moves on by that much between tries, and only
        then; every vehicle not yet armed is tried at each held frame)."""
        gates = self._gates
        first = min(g.t for g in gates) if gates else time.monotonic()

        def waited() -> float:
            return min(g.t for g in gates) - first if gates else time.monotonic() - first

        pending = list(self._crafts)
        last = ""
        while waited() < ARM_TIMEOUT_S:
            if not all(c.sil.alive() for c in self._crafts):  # type: ignore[union-attr]
                raise RunFailed(f"a process ended before arming:\n{self._console()}")
            for c in list(pending):
                try:
                    c.gs.commands.arm()  # type: ignore[union-attr]
                    pending.remove(c)
                except Refused as exc:
                    last = f"{c.label}{exc}"
            if not pending:
                return
            if gates:
                self._run_to(min(g.t for g in gates) + ARM_RETRY_S)
                continue
            conn = self._crafts[0].conn
            retry = time.monotonic() + ARM_RETRY_S
            while time.monotonic() < retry:
                conn.poll(retry - time.monotonic())
        raise RunFailed(f"the vehicle did not arm within {ARM_TIMEOUT_S:g} s: {last}")

    def _act(self, c: _Craft, a: Action, t0: float) -> None:
        gs, watch = c.gs, c.watch
        assert gs is not None
        at = self._now() - t0
        result: Outcome | None = Outcome.ACCEPTED  # None: the GCS failed to send or hear
        shown = "accepted"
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
                if self._gates:  # the last heartbeat before the silence (or the first after
                    gs.conn.send_heartbeat()  # it) lands on the held frame: the failsafe's timer starts
                    gs.params.get(BARRIER_PARAM)  # there; the answer says it was read (MAVLink in order)
                watch.silent = a.kind is ActionKind.GCS_SILENT
        except Refused as exc:
            result, shown = Outcome.REFUSED, f"refused {exc.result_name}"
        except GcsError as exc:
            result, shown = None, f"failed: {exc}"
        self.checks.append(
            Check(
                f"{c.label}gcs: {a.describe()} (sent at {at:.2f} s)",
                "gcs",
                float(result is a.expect),
                shown,
                a.expect.value,
                result is a.expect,
            )
        )

    # -- expectations ---------------------------------------------------------------------------------
    def _evaluate(self, expectations: tuple[Expectation, ...], f: Flight, label: str = "") -> None:
        for x in expectations:
            lo, hi = f.t0 + x.from_s, f.t0 + min(x.to_s, self.sc.run.duration_s)
            if x.metric.spec.funnel:  # from the declared engagement
                lo = f.t0 + self.sc.funnel.engaged_at_s
            value, shown = measure_flight(x, f, lo, hi)
            ok = bool(np.isfinite(value) and x.minimum <= value <= x.maximum)
            self.checks.append(
                Check(
                    f"{label}{x.label} [{lo - f.t0:g} s, {min(x.to_s, self.sc.run.duration_s):g} s]",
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


def vehicle_mission_start(log: np.ndarray, t0: float) -> float:
    """Real time: when the vehicle itself began the mission, its first armed AUTO row at or after
    the ground station's t0 (the latest vehicle time it had heard once MISSION_START was accepted,
    which can precede the vehicle's switch by the telemetry's delay: judged from there, the first
    sample's reference was still the one held before, metres off, and the declared funnel's branch
    came from that). t0 when the log has no such row (no mission flown). In lockstep the two are one
    frame: the runner keeps t0."""
    if not log.size:
        return t0
    rows = log[(log["armed"] == 1) & (log["mode"] == int(FlightMode.AUTO)) & (log["t"] >= t0)]
    return float(rows["t"][0]) if rows.size else t0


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
    by its metric in `sil_plant.scenarios.scenario_metrics.METRICS`. TRUE_FUNNEL_VIOLATIONS and REARMS are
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
    if r.vehicles:
        doc["vehicles"] = [
            {
                "sysid": v.sysid,
                "tlog": str(v.tlog),
                "truth": str(v.paths.truth),
                "autopilot_log": str(v.paths.autopilot_log),
                **(v.verdict.as_json() if v.verdict is not None else {}),
            }
            for v in r.vehicles
        ]
    safe = json_safe(doc)
    assert isinstance(safe, dict)  # json_safe keeps a dict a dict
    return safe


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
    MAVLink links the autopilot opens besides the runner's (other ground stations, a load).
    With [isolation] the scenario is flown a second time without the faulted vehicle's faults
    (`without_faults`, in OUT/reference) and each other vehicle's truth record compared with its
    first flight's, bit for bit (`isolation_checks`)."""
    result = _Runner(sc, Path(out), timing, record_can, progress, extra_links).run()
    if sc.isolation is None:
        return result
    reference = _Runner(
        without_faults(sc, sc.isolation.faulted), Path(out) / "reference", timing, False, None
    ).run()
    result = replace(
        result, checks=(*result.checks, *isolation_checks(result, reference, sc.isolation.faulted))
    )
    write_results(result, Path(out) / "results.json")
    return result


@dataclass(frozen=True)
class TruthDifference:
    frames: int  # truth frames in the longer record
    differing: int  # frames whose truth messages are not the same bytes (or present in one only)
    first_s: float  # the plant's time of the first of them (NaN: none)


def truth_difference(a: Path, b: Path) -> TruthDifference:
    """Two plant truth records (DataFlash truth.bin, read with pymavlink's DFReader) compared frame
    by frame, bit for bit: every per-frame message (SIM, SIM2, STAU, STHR, SEFF, SCMD) as stored."""
    ma, mb = read_messages(a), read_messages(b)
    names = [m.name for m in SCHEMAS["truth"] if m.per_tick]
    n = max(max(len(ma.get(k, ())), len(mb.get(k, ()))) for k in names)
    bad = np.zeros(n, bool)
    for k in names:
        x, y = ma.get(k, np.zeros(0)), mb.get(k, np.zeros(0))
        m = min(len(x), len(y))
        if m:
            rx = np.ascontiguousarray(x[:m]).view(np.uint8).reshape(m, -1)
            ry = np.ascontiguousarray(y[:m]).view(np.uint8).reshape(m, -1)
            bad[:m] |= (rx != ry).any(axis=1) if rx.shape == ry.shape else True
        bad[m:] = True
    first = int(np.argmax(bad)) if bad.any() else -1
    sim = ma.get("SIM", np.zeros(0))
    first_s = float(sim["TimeUS"][first]) * 1e-6 if 0 <= first < len(sim) else math.nan
    return TruthDifference(n, int(bad.sum()), first_s)


def isolation_checks(flown: ScenarioResult, reference: ScenarioResult, faulted: int) -> list[Check]:
    """Each other vehicle's truth the same bit for bit with and without the fault; the faulted
    vehicle's own truth changed by it (else the comparison proves nothing)."""
    ref = {v.sysid: v for v in reference.vehicles}
    checks = []
    for v in flown.vehicles:
        d = truth_difference(v.paths.truth, ref[v.sysid].paths.truth)
        differ = f"{d.differing} of {d.frames} frames differ, first at {d.first_s:.4f} s"
        if v.sysid == faulted:
            checks.append(
                Check(
                    f"isolation: vehicle {v.sysid}'s truth changed by its fault",
                    "truth",
                    float(d.differing),
                    differ if d.differing else f"identical ({d.frames} frames)",
                    ">= 1 frame",
                    d.differing > 0,
                )
            )
        else:
            checks.append(
                Check(
                    f"isolation: vehicle {v.sysid}'s truth bit for bit without vehicle {faulted}'s fault",
                    "truth",
                    float(d.differing),
                    differ if d.differing else f"identical ({d.frames} frames)",
                    "= 0 frames",
                    d.differing == 0 and d.frames > 0,
                )
            )
    return checks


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
    for v in r.vehicles[1:]:
        if v.verdict is not None:
            lines.append(f"vehicle {v.sysid}: yardstick violations {describe_verdict(v.verdict)}")
    lines.append(
        f"tlog: {r.tlog}; truth: {r.paths.truth}; autopilot log: {r.paths.autopilot_log}"
        + (f"; CAN log: {r.paths.can_log}" if r.paths.can_log else "")
        + f"; results: {(r.tlog.parent.parent if r.vehicles else r.tlog.parent) / 'results.json'}"
    )
    return "\n".join(lines)


# -- obfn-sil run ---------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "scenario",
        type=Path,
        help="scenario TOML (see sil_plant/scenarios/scenario_file.py; scenarios/suite/)",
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
    except ScenarioFileError as exc:
        print(f"obfn-sil run: {exc}")
        return 2
    except RunFailed as exc:
        print(f"obfn-sil run: FAIL: {exc}")
        return 1
    print(format_result(result))
    return 0 if result.passed else 1
