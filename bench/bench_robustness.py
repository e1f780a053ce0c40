"""Robustness and security (issue 9): inputs fuzzed (and how fast), crashes, faults survived,
records lost, and the MAVLink loop's jitter and cost under load against a quiet run.

The fuzz inputs and invariants are testkit.robustness's (`inputs`, `targets`): the CI tests draw a
few thousand through hypothesis, this draws as many as asked from seeded RNGs. Every input is
checked against every invariant; a broken invariant or an exception is counted, its first
examples kept, and the target rebuilt. Counts come from the environment:

    OBFN_FUZZ_MAVLINK (1000000) MAVLink datagrams, half of them with a signing key set
    OBFN_FUZZ_CAN     (100000)  CAN inputs (a frame, or a transfer's frames)
    OBFN_FUZZ_SENSOR  (20000)   sensor-link datagrams (and 2000 on into the navigation filter)
    OBFN_FUZZ_FILES   (5000)    parameter files and as many mission files
    OBFN_LOAD_S       (10)      seconds of each of the quiet and loaded loop runs

The defaults are the long run of the issue's targets (≥ 10⁶ MAVLink and ≥ 10⁵ CAN inputs,
about 4 min here); a quicker look: OBFN_FUZZ_MAVLINK=100000 OBFN_FUZZ_CAN=20000.

Load is measured here on a `MavlinkServer` over the stand-in vehicle in obfn-autopilot's 400 Hz
loop (`autopilot.loop.FixedRateLoop` with `SocketWait`: MAVLink served between ticks); the same
load on the flying SIL, with tracking error, is bench/bench_load.py. Ten ground stations and the
junk flood run in a child process.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import random
import tempfile
import time
import traceback
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench.harness import Figure

TITLE = "Robustness and security: fuzzing, faults, records kept, load (issue 9)"

MAVLINK_TARGET, CAN_TARGET = 1_000_000, 100_000
LOOP_RT_PRIORITY = 20  # the measured loop's SCHED_FIFO priority, where allowed
CHUNK = 50_000  # inputs per target instance (bounds the memory a long run holds)


def _count(name: str, default: int) -> int:
    return int(os.environ.get(name, default))


@dataclass
class Fuzzed:
    inputs: int = 0
    seconds: float = 0.0
    crashes: Counter = field(default_factory=Counter)
    violations: Counter = field(default_factory=Counter)
    examples: list[str] = field(default_factory=list)
    extra: Counter = field(default_factory=Counter)

    @property
    def rate(self) -> float:
        return self.inputs / self.seconds if self.seconds > 0 else 0.0

    def failed(self, kind: str, exc: BaseException) -> None:
        frame = traceback.extract_tb(exc.__traceback__)[-1]
        key = f"{type(exc).__name__} at {Path(frame.filename).name}:{frame.lineno}"
        (self.violations if kind == "violation" else self.crashes)[key] += 1
        if len(self.examples) < 5:
            self.examples.append(f"{key}: {str(exc)[:300]}")


def _fuzz(
    make: Callable[[int], object],
    one: Callable[[object, random.Random, int], None],
    n: int,
    seed: int,
    finish: Callable[[object, Fuzzed], None] = lambda t, r: None,
) -> Fuzzed:
    """`n` inputs from one seeded RNG into targets made by `make` (a fresh one every CHUNK inputs,
    and after every failure); `finish` collects a target's counters before it is closed."""
    from testkit.robustness.targets import Violation

    result, rng = Fuzzed(), random.Random(seed)
    t0 = time.perf_counter()
    done = 0
    while done < n:
        target, end = make(done), min(n, done + CHUNK)
        try:
            while done < end:
                try:
                    one(target, rng, done)
                except Violation as exc:
                    result.failed("violation", exc)
                    finish(target, result)
                    target.close()
                    target = make(done)
                except Exception as exc:
                    result.failed("crash", exc)
                    finish(target, result)
                    target.close()
                    target = make(done)
                done += 1
            finish(target, result)
        finally:
            target.close()
    result.inputs, result.seconds = n, time.perf_counter() - t0
    return result


def _fuzz_mavlink(n: int, signed: bool) -> Fuzzed:
    from testkit.robustness.targets import MavlinkTarget

    def one(t: MavlinkTarget, rng: random.Random, k: int) -> None:
        for data in t.inputs.datagrams(rng):
            t.feed(data, link=k & 1)
        t.step()

    def finish(t: MavlinkTarget, r: Fuzzed) -> None:
        r.extra["dispatched"] += t.dispatched
        r.extra["changes"] += t.changes
        r.extra["heartbeat seconds"] += len(t.heartbeat_windows)
        r.extra["refused"] += int(t.server.stats.refused.sum())

    return _fuzz(lambda k: MavlinkTarget(signed=signed), one, n, 1 + signed, finish)


def _fuzz_can(n: int) -> Fuzzed:
    from testkit.robustness.targets import CanTarget

    def one(t: CanTarget, rng: random.Random, k: int) -> None:
        t.feed(t.inputs.frames(rng))
        t.step()

    def finish(t: CanTarget, r: Fuzzed) -> None:
        r.extra["frames"] += t.frames_fed
        r.extra["wrong commands"] += len(t.wrong_commands)
        r.extra["commands applied"] += t.commands_delivered
        r.extra["errors counted"] += t.escs.transport.errors.total

    return _fuzz(lambda k: CanTarget(f"bench-fuzz-{k}", seed=k), one, n, 3, finish)


def _fuzz_sensor(n: int, estimate: bool) -> Fuzzed:
    from testkit.robustness.inputs import sensor_datagram
    from testkit.robustness.targets import SensorLinkTarget

    def one(t: SensorLinkTarget, rng: random.Random, k: int) -> None:
        t.feed(sensor_datagram(rng, t.inputs))

    def finish(t: SensorLinkTarget, r: Fuzzed) -> None:
        r.extra["records"] += t.records
        r.extra["diverged"] += t.diverged

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return _fuzz(lambda k: SensorLinkTarget(estimate=estimate), one, n, 4 + estimate, finish)


class _NoTarget:
    def close(self) -> None:
        pass


def _fuzz_files(n: int) -> Fuzzed:
    from testkit.robustness.inputs import mission_text, param_text
    from testkit.robustness.targets import check_mission_text, check_param_text

    def one(t: _NoTarget, rng: random.Random, k: int) -> None:
        if k & 1:
            check_mission_text(mission_text(rng))
        else:
            check_param_text(param_text(rng))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # float32 overflow of huge numbers (then refused)
        return _fuzz(lambda k: _NoTarget(), one, 2 * n, 6)


# --- faults ---------------------------------------------------------------------------------------
def _faults() -> tuple[list[Figure], int, int]:
    from testkit.robustness.runs import sender_kill
    from testkit.robustness.targets import LossyRig
    from thruster_bus.health import ThrusterHealth
    from thruster_bus.nodes import ESC_NODE_IDS

    figs: list[Figure] = []
    ok = total = 0
    kills = [sender_kill() for _ in range(7)]
    slowest = np.array([k.zeroed.max() for k in kills]) * 1e3  # per kill, its slowest of 8 ESCs
    median, worst = float(np.median(slowest)), float(slowest.max())
    fifo = (
        "under SCHED_FIFO 10" if all(k.realtime for k in kills) else "normal scheduling (SCHED_FIFO refused)"
    )
    total += 1
    ok += median <= 201.0
    figs += [
        Figure(
            "ESC stop after the commander's SIGKILL (median of 7 kills, slowest of 8 ESCs)",
            median,
            "ms",
            "≤ 201 (200 + poll)",
            median <= 201.0,
            f"two processes on udp_multicast, the ESC process {fifo}; each ESC's output at zero, "
            "from the kill",
        ),
        Figure(
            "ESC stop after the commander's SIGKILL (worst of 7)",
            worst,
            "ms",
            "",
            None,
            "200 ms plus the host's wake-up delay, which on this VM reaches tens of ms even under "
            "SCHED_FIFO (see the empty loop's jitter below)",
        ),
    ]

    rig = LossyRig("bench-lossy", dict(drop=0.1, repeat=0.05, reorder=0.05), {})
    rig.run(30.0)
    total += 1
    ok += not rig.wrong_commands and rig.timeouts_delivered == 0
    figs += [
        Figure(
            "lossy bus (10 % lost, 5 % repeated, 5 % reordered, 30 s): wrong commands",
            len(rig.wrong_commands),
            "",
            "0",
            not rig.wrong_commands,
            "ESC commands applied that were never sent",
        ),
        Figure(
            "lossy bus: commands applied",
            rig.commands_delivered / (30 * 400) * 100,
            "%",
            "",
            None,
            f"of 12000 sent; {rig.escs.transport.errors.total} bad frames/transfers counted",
        ),
    ]
    rig.close()

    rig = LossyRig("bench-burst", {}, {})
    rig.run(1.0)
    rig.down.silent_until = rig.t + 0.3
    rig.run(0.3)
    stopped = rig.timeouts_delivered == 1 and all(n.command == 0.0 for n in rig.escs.nodes)
    rig.run(0.1)
    resumed = all(n.command != 0.0 for n in rig.escs.nodes)
    rig.close()
    total += 1
    ok += stopped and resumed
    figs.append(
        Figure(
            "300 ms of lost commands: ESCs stopped at 200 ms and resumed",
            float(stopped and resumed),
            "",
            "1",
            stopped and resumed,
            "the ESC time-out, then the next command",
        )
    )

    silent = ESC_NODE_IDS[2]
    rig = LossyRig("bench-silent", {}, dict(only=lambda m: (m.arbitration_id & 0x7F) == silent))
    rig.run(1.0)
    rig.up.silent_until = rig.t + 4.0
    start, flagged, offline = rig.t, np.nan, np.nan
    while rig.t - start < 4.0:
        rig.step()
        h = rig.commander.state(2).health
        if np.isnan(flagged) and h & ThrusterHealth.NO_TELEMETRY:
            flagged = rig.t - start
        if np.isnan(offline) and h & ThrusterHealth.OFFLINE:
            offline = rig.t - start
    rig.close()
    total += 1
    ok += 2.9 <= offline <= 3.01
    figs += [
        Figure(
            "silent thruster: weight 0 (no telemetry) after",
            flagged,
            "s",
            "",
            None,
            "ten Status (20 Hz) missed: the allocator drops it",
        ),
        Figure(
            "silent thruster: offline after",
            offline,
            "s",
            "3",
            2.9 <= offline <= 3.01,
            "DroneCAN's node timeout",
        ),
    ]

    fs = _gcs_failsafe()
    total += 4
    ok += fs
    figs.append(
        Figure(
            "GCS heartbeat lost: failsafe acts as configured",
            fs,
            "of 4",
            "4",
            fs == 4,
            "FS_GCS_ENABLE 0 (nothing), 1 warn, 2 hold, 3 surface; cleared on return",
        )
    )

    detect, picked_up = _plant_kill()
    total += 2
    ok += (detect <= 500.0) + picked_up
    figs += [
        Figure(
            "SIL: plant killed, failsafe announced after",
            detect,
            "ms",
            "≤ 500",
            detect <= 500.0,
            "real-time two-process SIL, default sensors at 200 Hz: STATUSTEXT 'Failsafe: ... stale'",
        ),
        Figure(
            "SIL: restarted plant picked up",
            float(picked_up),
            "",
            "1",
            picked_up,
            "finding: the real-time clock offset keeps the old plant's (autopilot/sensor_link.py)",
        ),
    ]
    return figs, ok, total


def _gcs_failsafe() -> int:
    from autopilot.mavlink.vehicle_api import GcsFailsafeAction
    from testkit.mavlink_harness import Bench

    good = 0
    for action in GcsFailsafeAction:
        b = Bench.loopback()
        try:
            g, server, vehicle = b.gcs[0], b.server, b.vehicle
            server.params.set("FS_GCS_ENABLE", int(action))
            server.params.set("FS_GCS_TIMEOUT", 2.0)
            g.heartbeat()
            b.until(lambda s=server: s.failsafe.seen)
            b.collect(g, 2.5, dt=0.05)
            fired = [(e.action, e.active) for e in vehicle.failsafe_events]
            g.heartbeat()
            b.collect(g, 0.2, dt=0.05)
            events = [(e.action, e.active) for e in vehicle.failsafe_events]
            expected = [] if action is GcsFailsafeAction.DISABLED else [(action, True), (action, False)]
            good += len(fired) == len(expected) // 2 and events == expected
        finally:
            b.close()
    return good


def _plant_kill() -> tuple[float, bool]:
    from testkit.robustness.runs import plant_kill

    with tempfile.TemporaryDirectory() as d:
        return plant_kill(Path(d))


# --- records kept ---------------------------------------------------------------------------------
def _records() -> list[Figure]:
    from testkit.robustness.runs import (
        BLOCK_ROWS,
        TLOG_BUFFER,
        can_log_kill,
        record_log_kill,
        rewrite_kill,
        stalled_rename_kill,
        tlog_kill,
    )

    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        dirs = [root / name for name in ("log", "can", "tlog", "rename")] + [
            root / f"w{k}" for k in range(10)
        ]
        for p in dirs:
            p.mkdir()
        log, canlog, tlog = record_log_kill(dirs[0]), can_log_kill(dirs[1]), tlog_kill(dirs[2])
        kill_points = (1, 2, 3, 5, 8, 13, 21, 34, 55, 89)  # writes done before the kill
        torn = sum(not rewrite_kill(p, k) for p, k in zip(dirs[4:], kill_points, strict=True))
        (dirs[3] / "vehicle.parm").write_text("PPA_K2 2.5\n")
        stalled_rename_kill(dirs[3])
        torn += (dirs[3] / "vehicle.parm").read_text() != "PPA_K2 2.5\n"
    return [
        Figure(
            "autopilot tick log: rows lost on kill -9",
            log.lost,
            "rows",
            f"< {BLOCK_ROWS} (one block)",
            0 <= log.lost < BLOCK_ROWS and log.in_order,
            f"of {log.written}; the rest read back whole, in order",
        ),
        Figure(
            "CAN log: frames lost on kill -9",
            max(canlog.lost, 0),
            "frames",
            "0",
            canlog.lost <= 0 and canlog.in_order,
            f"of {canlog.written} the recorder had handled; can.LogReader reads every line",
        ),
        Figure(
            "tlog: bytes lost on kill -9",
            tlog.bytes_written - tlog.bytes_on_disk,
            "B",
            f"≤ {TLOG_BUFFER} (its buffer)",
            tlog.bytes_written - tlog.bytes_on_disk <= TLOG_BUFFER,
            f"{tlog.lost} of {tlog.written} frames; mavlogdump.py reads the rest. ground_tools' writer "
            "never flushes on its own: a quiet link holds frames unwritten indefinitely",
        ),
        Figure(
            "parameter and mission files torn by a kill mid-write",
            torn,
            "of 11 kills",
            "0",
            torn == 0,
            "10 kills at arbitrary points of repeated atomic rewrites, 1 between fsync and rename",
        ),
    ]


# --- load -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LoopRun:
    jitter_p99_us: float
    cost_p50_us: float
    cost_p99_us: float
    cost_max_us: float
    overruns: int
    heartbeats_min_per_s: float  # heartbeats heard by the station that heard fewest, per second
    answered: float  # share of parameter reads answered
    realtime: bool = False  # the loop ran under SCHED_FIFO


def _empty_loop(seconds: float, rt_priority: int = LOOP_RT_PRIORITY) -> LoopRun:
    """The same loop with nothing in its tick: this host's own jitter floor (`rt_priority` 0:
    normal scheduling)."""
    from autopilot.loop import FixedRateLoop, Stage, TickTimer, set_realtime_priority

    timer = TickTimer(400.0, capacity=int(400 * seconds) + 10)
    refused = set_realtime_priority(rt_priority) if rt_priority else "normal scheduling asked"
    try:
        FixedRateLoop(400.0, timer).run(
            lambda now: timer.mark(Stage.TELEMETRY), stop=lambda: False, max_ticks=int(400 * seconds)
        )
    finally:
        if refused is None:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    s = timer.summary()
    return LoopRun(
        s.jitter.p99_s * 1e6,
        s.compute.p50_s * 1e6,
        s.compute.p99_s * 1e6,
        s.compute.max_s * 1e6,
        s.overruns,
        math.nan,
        math.nan,
        refused is None,
    )


def _loop(seconds: float, loaded: bool) -> LoopRun:
    from autopilot.loop import FixedRateLoop, SocketWait, Stage, TickTimer, set_realtime_priority
    from autopilot.mavlink.links import LinkSpec
    from autopilot.mavlink.server import MavlinkConfig, MavlinkServer
    from testkit.mavlink_harness import StandInVehicle
    from testkit.robustness.procs import SPAWN, load_process
    from testkit.robustness.targets import udp_socket

    gcs = udp_socket()  # the quiet run's one ground station (udpout), drained by the kernel's limits
    vehicle = StandInVehicle()
    server = MavlinkServer(
        vehicle,
        MavlinkConfig(
            links=(
                LinkSpec.parse(f"udpout:127.0.0.1:{gcs.getsockname()[1]}"),
                LinkSpec.parse("udpin:127.0.0.1:0"),
            )
        ),
    )
    n = 10
    heard, asked, answered = SPAWN.Array("q", n), SPAWN.Array("q", n), SPAWN.Array("q", n)
    child = None
    if loaded:
        ready = SPAWN.Event()
        child = SPAWN.Process(
            target=load_process,
            args=(server.link_address(1)[1], seconds + 0.5, n, 1000, ready, heard, asked, answered),
            daemon=True,
        )
        child.start()
        ready.wait(60.0)
    timer = TickTimer(400.0, capacity=int(400 * (seconds + 1.0)) + 10)
    loop = FixedRateLoop(
        400.0, timer, between=SocketWait(server)
    )  # obfn-autopilot's: input served between ticks

    def tick(now: float) -> None:
        vehicle.time_s = now
        server.poll(now)
        timer.mark(Stage.TELEMETRY)

    gc.collect()
    gc.freeze()  # what obfn-autopilot does before its loop: start-up objects out of the collector's way
    refused = set_realtime_priority(LOOP_RT_PRIORITY)  # as `obfn-autopilot --rt-priority` runs it
    try:
        loop.run(
            tick, stop=lambda: False, max_ticks=int(400 * (seconds + 1.0))
        )  # the stations stop 0.5 s before
    finally:
        if refused is None:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        gc.unfreeze()
    s = timer.summary()
    server.close()
    gcs.close()
    if child is not None:
        child.join(30.0)
        return LoopRun(
            s.jitter.p99_s * 1e6,
            s.compute.p50_s * 1e6,
            s.compute.p99_s * 1e6,
            s.compute.max_s * 1e6,
            s.overruns,
            min(heard) / math.floor(seconds),
            sum(answered) / max(sum(asked), 1),
            refused is None,
        )
    return LoopRun(
        s.jitter.p99_s * 1e6,
        s.compute.p50_s * 1e6,
        s.compute.p99_s * 1e6,
        s.compute.max_s * 1e6,
        s.overruns,
        math.nan,
        math.nan,
        refused is None,
    )


def _load(seconds: float, rounds: int = 2) -> list[Figure]:
    """Quiet and loaded runs interleaved (`rounds` of each, seconds/rounds long), so that what else
    the host is doing falls on both alike; p50/p99 are the rounds' means, max and overruns their
    worst and sum."""
    quiet_runs: list[LoopRun] = []
    loaded_runs: list[LoopRun] = []
    empty_runs: list[LoopRun] = []
    load_avg = os.getloadavg()[0]
    for _ in range(rounds):
        empty_runs.append(_empty_loop(seconds / rounds))
        quiet_runs.append(_loop(seconds / rounds, False))
        loaded_runs.append(_loop(seconds / rounds, True))
    load_avg = max(load_avg, os.getloadavg()[0])
    quiet, loaded, empty = _combine(quiet_runs), _combine(loaded_runs), _combine(empty_runs)
    ratio = loaded.jitter_p99_us / quiet.jitter_p99_us
    load = "10 ground stations (a heartbeat and 10 parameter reads a second each) and 1000 junk datagrams/s"
    policy = f"SCHED_FIFO {LOOP_RT_PRIORITY}" if quiet.realtime and loaded.realtime else "normal scheduling"
    host = f"loop under {policy}; host load average up to {load_avg:.1f} on {os.cpu_count()} cores"
    return [
        Figure(
            "loop jitter p99, empty tick (this host's floor)",
            empty.jitter_p99_us,
            "µs",
            "",
            None,
            f"the same loop doing nothing: {empty.overruns} overruns of {int(400 * seconds)} ticks; {host}",
        ),
        Figure(
            "loop jitter p99, quiet",
            quiet.jitter_p99_us,
            "µs",
            "",
            None,
            f"400 Hz deadline loop polling a MavlinkServer (stand-in vehicle): tick start minus deadline; {host}",
        ),
        Figure(
            "loop jitter p99, loaded",
            loaded.jitter_p99_us,
            "µs",
            "within 10 % of quiet",
            ratio <= 1.1,
            f"{load}; {ratio:.2f} × quiet",
        ),
        Figure(
            "poll cost p50, quiet",
            quiet.cost_p50_us,
            "µs",
            "",
            None,
            "one MavlinkServer.poll in the tick (input is served between ticks)",
        ),
        Figure(
            "poll cost p50, loaded",
            loaded.cost_p50_us,
            "µs",
            "",
            None,
            "telemetry to 10 stations instead of 1 (requests and junk are read between ticks)",
        ),
        Figure("poll cost p99, quiet", quiet.cost_p99_us, "µs", "", None, f"max {quiet.cost_max_us:.0f} µs"),
        Figure(
            "poll cost p99, loaded", loaded.cost_p99_us, "µs", "", None, f"max {loaded.cost_max_us:.0f} µs"
        ),
        Figure(
            "loop overruns, quiet",
            quiet.overruns,
            "ticks",
            "0",
            quiet.overruns == 0,
            f"of {int(400 * (seconds + rounds))}",
        ),
        Figure(
            "loop overruns, loaded",
            loaded.overruns,
            "ticks",
            "0",
            loaded.overruns == 0,
            f"of {int(400 * (seconds + rounds))}",
        ),
        Figure(
            "loaded: heartbeats heard per ground station",
            loaded.heartbeats_min_per_s,
            "per s (min of 10)",
            "≥ 0.9",
            loaded.heartbeats_min_per_s >= 0.9,
            "every station still hears the 1 Hz heartbeat",
        ),
        Figure(
            "loaded: parameter reads answered",
            loaded.answered * 100,
            "%",
            "≥ 99",
            loaded.answered >= 0.99,
            "PARAM_REQUEST_READ → PARAM_VALUE, all stations",
        ),
    ]


def _combine(runs: list[LoopRun]) -> LoopRun:
    mean = lambda f: float(np.mean([getattr(r, f) for r in runs]))
    return LoopRun(
        mean("jitter_p99_us"),
        mean("cost_p50_us"),
        mean("cost_p99_us"),
        max(r.cost_max_us for r in runs),
        sum(r.overruns for r in runs),
        min(r.heartbeats_min_per_s for r in runs),
        mean("answered"),
        all(r.realtime for r in runs),
    )


# --- the benchmark --------------------------------------------------------------------------------
def _fuzz_figures(
    name: str, r: Fuzzed, target: int | None, unit: str, extra: str = "", env: str = ""
) -> list[Figure]:
    met = None if target is None else r.inputs >= target
    crash_note = "; ".join(r.examples) if r.examples else "none"
    return [
        Figure(
            f"{name}: inputs fuzzed",
            r.inputs,
            unit,
            f"≥ {target:.0e} (long run)" if target else "",
            met,
            f"{env}{r.rate:.0f} {unit}/s, so 10⁶ take {1e6 / max(r.rate, 1e-9) / 60:.1f} min. {extra}".strip(),
        ),
        Figure(f"{name}: crashes", sum(r.crashes.values()), "", "0", not r.crashes, crash_note),
        Figure(
            f"{name}: invariant violations",
            sum(r.violations.values()),
            "",
            "0",
            not r.violations,
            "see testkit/robustness/targets.py for the invariants",
        ),
    ]


def run() -> list[Figure]:
    logging.disable(logging.WARNING)  # the vehicle announces every refusal; millions of them here
    try:
        return _run()
    finally:
        logging.disable(logging.NOTSET)


def _run() -> list[Figure]:
    n_mav, n_can = _count("OBFN_FUZZ_MAVLINK", 1_000_000), _count("OBFN_FUZZ_CAN", 100_000)
    n_sensor, n_files = _count("OBFN_FUZZ_SENSOR", 20_000), _count("OBFN_FUZZ_FILES", 5_000)
    figs: list[Figure] = []
    plain, signed = _fuzz_mavlink(n_mav - n_mav // 2, False), _fuzz_mavlink(n_mav // 2, True)
    mav = Fuzzed(
        plain.inputs + signed.inputs,
        plain.seconds + signed.seconds,
        plain.crashes + signed.crashes,
        plain.violations + signed.violations,
        plain.examples + signed.examples,
        plain.extra + signed.extra,
    )
    figs += _fuzz_figures(
        "MAVLink",
        mav,
        MAVLINK_TARGET,
        "datagrams",
        f"Half with a signing key; {mav.extra['dispatched']} messages reached a handler, "
        f"{mav.extra['changes']} of them valid changes; {mav.extra['refused']} frames refused; "
        f"{mav.extra['heartbeat seconds']} simulated seconds, each with exactly one HEARTBEAT.",
        f"OBFN_FUZZ_MAVLINK={n_mav}: ",
    )
    can = _fuzz_can(n_can)
    figs += _fuzz_figures(
        "CAN",
        can,
        CAN_TARGET,
        "inputs",
        f"{can.extra['frames']} frames; {can.extra['errors counted']} counted as bad input; "
        f"{can.extra['commands applied']} commands applied.",
        f"OBFN_FUZZ_CAN={n_can}: ",
    )
    figs.append(
        Figure(
            "CAN: wrong commands applied",
            can.extra["wrong commands"],
            "",
            "0",
            can.extra["wrong commands"] == 0,
            "a damaged transfer passing the CRC-16 (DroneCAN's only check) would show here",
        )
    )
    sensor = _fuzz_sensor(n_sensor, False)
    figs += _fuzz_figures(
        "sensor link", sensor, None, "datagrams", f"{sensor.extra['records']} records decoded."
    )
    est = _fuzz_sensor(min(n_sensor, 2000), True)
    figs.append(
        Figure(
            "navigation filter fed the decoded fuzz: exceptions",
            sum(est.crashes.values()),
            "",
            "0",
            not est.crashes,
            f"of {est.inputs} datagrams; {est.extra['diverged']} divergences, each "
            "reported unhealthy. Finding: LinAlgError out of NavFilter.feed (the app replaces the filter)",
        )
    )
    files = _fuzz_files(n_files)
    figs += _fuzz_figures("parameter and mission files", files, None, "files")
    fault_figs, ok, total = _faults()
    figs += fault_figs
    figs.append(
        Figure(
            "faults survived",
            ok,
            f"of {total}",
            f"{total}",
            ok == total,
            "each fault above with its defined reaction",
        )
    )
    figs += _records()
    figs += _load(float(os.environ.get("OBFN_LOAD_S", 10)))
    return figs
