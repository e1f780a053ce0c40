"""Load while the spiral is flown (issue 9): ten ground stations and a junk flood at the autopilot's
ground-station port, against quiet flights of the same spiral.

A flight is `obfn-autopilot` and `obfn-plant` as two processes (`python -m autopilot.cli`,
`python -m sil_plant.cli`), --realtime at 400 Hz over udp_multicast CAN and the sensor link, both
under SCHED_FIFO where the host allows it (`--rt-priority`), flying the paper's spiral
(`paper_spiral_items`) in the paper's world (scenarios/paper_abrupt.toml without its thruster
fault) with perfect sensors: the controller gets the plant's exact state, so the tracking error
shows timing (how old that state is when the tick runs, how late its command lands), not estimator
noise. The autopilot has one MAVLink link, udpin on a port of its own (`--no-default-links`:
nothing else on the host hears it), and every flight one ground station, the bench's own (a 1 Hz
heartbeat). The autopilot starts first, the plant once the autopilot answers that station, so
every flight begins alike (armed on the first frames, the vehicle where the paper puts it). A
loaded flight adds, from the plant's first frame to past its last, a child process
(`testkit.robustness.procs.load_process`, as bench_robustness uses) with ten pymavlink ground
stations at that port (a heartbeat and ten parameter reads a second each) and 1000 junk datagrams
a second. Quiet and loaded flights alternate (quiet, loaded, quiet, loaded) so that what else the
host does falls on both, and before each pair bench_robustness's empty loop measures the host's
own jitter floor.

Measured: loop jitter (tick start minus deadline), overruns and tick compute time from the
autopilot's `--timing-json` (every tick of its run, including the second or two before the plant's
first frame); the tracking error from ground truth, the plant's record of every frame (`--record`)
against the reference the autopilot flew (its tick log, `--log`), both read with
`obfn_protocol.record_log.read_record_log`, e = η − η_d as `ground_tools.run_record.RunRecord` defines it,
over the spiral after its first SETTLE_S seconds. The two processes run on their own clocks; the
bench maps one onto the other from what it hears: the plant's truth port (HIL_STATE_QUATERNION,
plant time) and the autopilot's telemetry with microsecond stamps (FUNNEL,
SERVO_OUTPUT_RAW, ESC_*), each clock's zero the lower envelope of arrival (CLOCK_MONOTONIC, one
per host) minus stamp. With perfect sensors each tick's η is one plant frame's (float32 on the
wire), so the age of the state a tick used is measured too.

The quiet flights are also compared with one another (the largest over the smallest of their
jitter p99, overruns and position RMS): two flights of the same condition differ by that much on this host,
the resolution against which the 10 % margin is read.

Environment: OBFN_LOAD_SPIRAL_S (30) seconds of the spiral per flight (the plant's --duration is
one more); OBFN_LOAD_ROUNDS (3) quiet/loaded pairs.
"""

from __future__ import annotations

import json
import math
import os
import select
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from autopilot.guidance.mission import paper_spiral_items
from bench.harness import Figure, sil_flags
from ground_tools.run_record import RunRecord
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import to_wpl
from obfn_protocol.record_log import read_record_log
from sil_plant.scenarios.scenario_file import to_toml
from thruster_bus.bus import free_udp_port

TITLE = "Load while flying the spiral: 10 ground stations and a junk flood against quiet (issue 9)"

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper_abrupt.toml"
RATE_HZ = 400.0
SPIRAL_S = float(os.environ.get("OBFN_LOAD_SPIRAL_S", "30"))
ROUNDS = int(os.environ.get("OBFN_LOAD_ROUNDS", "3"))
LEAD_S = 1.0  # plant time before the spiral: the autopilot arms and starts it on the first frames
EMPTY_S = 5.0  # seconds of the empty loop (the host's floor) before each pair of flights
SETTLE_S = 10.0  # of the spiral before the error counts: the controller's transient after engagement
RT_PRIORITY = 20  # SCHED_FIFO for both processes (as bench_robustness's loop), where the host allows
N_GCS, JUNK_PER_S = 10, 1000
TARGET_RATIO = 1.1  # "within 10 % of the quiet run"
BENCH_SYSTEM = 250  # the bench's own ground station
START_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class Tracking:
    """Position and attitude error from ground truth over the measured window."""

    rms: tuple[float, ...]  # per DOF (m, rad)
    max: tuple[float, ...]  # per DOF
    pos_rms: float  # of ‖(x, y, z) error‖, m
    pos_max: float
    window_s: float  # seconds of the spiral measured
    state_age_s: float  # median age of the exact state a tick used (sensor path plus tick phase)
    funnel_rearms: int  # samples outside the funnel in the window (each re-armed it)


@dataclass(frozen=True)
class Flight:
    """One flight's figures."""

    loaded: bool
    jitter_p99_s: float
    jitter_max_s: float
    compute_p50_s: float
    compute_p99_s: float
    overruns: int
    missed: int
    ticks: int
    tracking: Tracking
    failsafe_ticks: int  # ticks with a failsafe active while on the spiral
    realtime: bool  # both processes under SCHED_FIFO
    rcvbuf_errors: (
        int  # UDP datagrams this host's kernel dropped for a full receive buffer, during the flight
    )
    heartbeats_min_per_s: float = math.nan  # loaded: heartbeats heard by the station that heard fewest
    answered: float = math.nan  # loaded: share of the stations' parameter reads answered


class ClockWatch:
    """The bench's ground station and truth listener, on a thread: sends a heartbeat a second to the
    autopilot's udpin port and keeps, for each process, the least arrival time (monotonic) minus
    the time stamp of its messages: that process's clock zero on this host's monotonic clock, late
    by at most its quickest path from stamp to socket."""

    def __init__(self, gcs_port: int) -> None:
        self.target = ("127.0.0.1", gcs_port)
        self.truth = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.truth.bind(("127.0.0.1", 0))
        self.gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.gcs.bind(("127.0.0.1", 0))
        self.truth_port = int(self.truth.getsockname()[1])
        self.plant_zero = math.inf
        self.autopilot_zero = math.inf
        self.heard = threading.Event()  # the autopilot has answered
        self.plant_heard = threading.Event()  # the plant's loop is running
        self._out = mavlink.MAVLink(
            None, srcSystem=BENCH_SYSTEM, srcComponent=mavlink.MAV_COMP_ID_MISSIONPLANNER
        )
        self._parse = {self.truth: mavlink.MAVLink(None), self.gcs: mavlink.MAVLink(None)}
        for p in self._parse.values():
            p.robust_parsing = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="clock-watch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_heartbeat = 0.0
        socks = [self.truth, self.gcs]
        while not self._stop.is_set():
            if time.monotonic() >= next_heartbeat:
                next_heartbeat = time.monotonic() + 1.0
                hb = self._out.heartbeat_encode(
                    mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
                )
                self.gcs.sendto(hb.pack(self._out), self.target)
            for s in select.select(socks, (), (), 0.1)[0]:
                try:
                    data = s.recv(65536)
                except OSError:
                    continue
                arrival = time.monotonic()
                for m in self._parse[s].parse_buffer(data) or ():
                    stamp = getattr(m, "time_usec", None)
                    if stamp is None or m.get_type() == "BAD_DATA":
                        continue
                    if s is self.truth:
                        self.plant_zero = min(self.plant_zero, arrival - stamp * 1e-6)
                        self.plant_heard.set()
                    else:
                        self.autopilot_zero = min(self.autopilot_zero, arrival - stamp * 1e-6)
                        self.heard.set()

    @property
    def offset_s(self) -> float:
        """Autopilot time minus plant time for one instant."""
        return self.plant_zero - self.autopilot_zero

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.truth.close()
        self.gcs.close()


def _world(tmp: Path) -> Path:
    """The paper's world without its thruster fault: the spiral flown, nothing else."""
    doc = tomllib.loads(PAPER.read_text(encoding="utf-8"))
    doc.pop("faults", None)
    doc["name"] = "paper-spiral-no-fault"
    path = tmp / "world.toml"
    path.write_text(to_toml(doc) + "\n", encoding="utf-8")
    return path


def _spawn(args: list[str], console: Path) -> subprocess.Popen:
    with open(console, "w", encoding="utf-8") as out:  # the child keeps its own descriptor
        return subprocess.Popen(
            [sys.executable, "-m", *args],
            stdout=out,
            stderr=subprocess.STDOUT,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )


def _fifo(p: subprocess.Popen) -> bool:
    try:
        return os.sched_getscheduler(p.pid) == os.SCHED_FIFO
    except OSError:
        return False


def _fly(tmp: Path, loaded: bool) -> Flight:
    """One real-time flight of the spiral, quiet or loaded. The autopilot starts first; the plant
    (whose --duration is the flight's) once the autopilot answers the bench's station, so every
    flight begins alike: the autopilot arms on the first frames, the vehicle where the paper puts
    it. The autopilot is stopped (SIGTERM: zero thrust, timing written) when the plant, and in a loaded
    flight the stations, have finished."""
    from testkit.robustness.procs import SPAWN, load_process

    items = paper_spiral_items(1.0)
    mission = tmp / "mission.waypoints"
    mission.write_text(to_wpl(items), encoding="ascii")
    world = _world(tmp)
    gcs_port = free_udp_port()
    watch = ClockWatch(gcs_port)
    duration = LEAD_S + SPIRAL_S
    common = sil_flags(True, RATE_HZ, "perfect", "--rt-priority", str(RT_PRIORITY))
    ap = _spawn(
        [
            "autopilot.cli",
            *common,
            "--mission",
            str(mission),
            "--arm",
            "auto",
            "--no-default-links",
            "--mavlink",
            f"udpin:127.0.0.1:{gcs_port}",
            "--timing-json",
            str(tmp / "timing.json"),
            "--log",
            str(tmp / "autopilot.bin"),
        ],
        tmp / "autopilot.out",
    )
    plant = None
    heard, asked, answered = SPAWN.Array("q", N_GCS), SPAWN.Array("q", N_GCS), SPAWN.Array("q", N_GCS)
    child = None
    load_s = 0  # whole seconds, from the plant's first frames to just past its last (the autopilot waits)
    drops = _udp_rcvbuf_errors()
    try:
        if not watch.heard.wait(START_TIMEOUT_S):
            raise RuntimeError(f"the autopilot never answered:\n{_consoles(tmp)}")
        plant = _spawn(
            [
                "sil_plant.cli",
                *common,
                "--duration",
                str(duration),
                "--scenario",
                str(world),
                "--truth-port",
                str(watch.truth_port),
                "--record",
                str(tmp / "truth.bin"),
            ],
            tmp / "plant.out",
        )
        if not watch.plant_heard.wait(START_TIMEOUT_S):
            raise RuntimeError(f"the plant never sent its truth:\n{_consoles(tmp)}")
        realtime = _fifo(ap) and _fifo(plant)
        if loaded:  # the spiral's first SETTLE_S seconds cover the child's start-up
            load_s = math.ceil(watch.plant_zero + duration - time.monotonic())
            ready = SPAWN.Event()
            child = SPAWN.Process(
                target=load_process,
                args=(gcs_port, load_s, N_GCS, JUNK_PER_S, ready, heard, asked, answered),
                daemon=True,
            )
            child.start()
            ready.wait(START_TIMEOUT_S)
        if plant.wait(timeout=duration + START_TIMEOUT_S) or ap.poll() is not None:
            raise RuntimeError(f"the SIL run failed:\n{_consoles(tmp)}")
        if child is not None:
            child.join(load_s + START_TIMEOUT_S)  # the stations' last second still hears the autopilot
        offset = watch.offset_s
        drops = _udp_rcvbuf_errors() - drops
    finally:
        for p in (plant, ap):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(10.0)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        if child is not None and child.is_alive():
            child.terminate()
            child.join(10.0)
        watch.close()
    timing = json.loads((tmp / "timing.json").read_text())
    truth, _ = read_record_log(tmp / "truth.bin")
    log, _ = read_record_log(tmp / "autopilot.bin")
    tracking, failsafe = _tracking(truth, log, offset, len(items) - 1)
    hb_rate = min(heard) / load_s if loaded else math.nan
    answer_rate = sum(answered) / max(sum(asked), 1) if loaded else math.nan
    return Flight(
        loaded,
        timing["jitter"]["p99"],
        timing["jitter"]["max"],
        timing["compute"]["p50"],
        timing["compute"]["p99"],
        timing["overruns"],
        timing["missed"],
        timing["ticks"],
        tracking,
        failsafe,
        realtime,
        drops,
        hb_rate,
        answer_rate,
    )


def _udp_rcvbuf_errors() -> int:
    """The kernel's count of UDP datagrams dropped because a socket's receive buffer was full."""
    rows = [ln.split() for ln in Path("/proc/net/snmp").read_text().splitlines() if ln.startswith("Udp:")]
    return int(rows[1][rows[0].index("RcvbufErrors")])


def _consoles(tmp: Path) -> str:
    return "\n".join(
        f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}" for p in sorted(tmp.glob("*.out"))
    )


def _tracking(truth: np.ndarray, log: np.ndarray, offset: float, spiral_seq: int) -> tuple[Tracking, int]:
    """Truth against the flown reference over [spiral start + SETTLE_S, the end of the flight] on the
    autopilot's clock (plant time + offset); and the ticks on the spiral with a failsafe active."""
    on_spiral = (log["leg"] == spiral_seq) & (log["armed"] == 1)
    if not on_spiral.any():
        raise RuntimeError("the autopilot never flew the spiral leg")
    t_log = log["t"]
    lo, hi = (
        float(t_log[on_spiral][0]) + SETTLE_S,
        min(float(t_log[on_spiral][-1]), float(truth["t"][-1]) + offset),
    )
    t = truth["t"] + offset
    w = (t >= lo) & (t <= hi)
    if not w.any():
        raise RuntimeError(f"no truth in the window [{lo:.2f}, {hi:.2f}] s (offset {offset:.4f} s)")
    eta_d = np.column_stack([np.interp(t[w], t_log, log["eta_d"][:, d]) for d in range(6)])
    nan = np.full((int(w.sum()), 6), np.nan)
    run = RunRecord("flight", t[w], truth["eta"][w], eta_d, nan, nan, nan, nan, nan, np.full(6, np.nan), lo)
    e = run.error
    pos = np.linalg.norm(e[:, :3], axis=1)
    # the exact state each tick used: its η is a plant frame's (float32 on the wire): the nearest frame
    lw = (t_log >= lo) & (t_log <= hi)
    k = np.clip(np.searchsorted(truth["t"], t_log[lw] - offset), 8, truth.shape[0] - 1)
    cand = k[:, None] + np.arange(-8, 1)[None, :]
    dist = np.abs(truth["eta"][cand] - log["eta"][lw][:, None, :]).sum(axis=2)
    used = cand[np.arange(cand.shape[0]), dist.argmin(axis=1)]
    age = float(np.median(t_log[lw] - (truth["t"][used] + offset)))
    tr = Tracking(
        tuple(float(v) for v in np.sqrt(np.mean(e**2, axis=0))),
        tuple(float(v) for v in np.abs(e).max(axis=0)),
        float(np.sqrt(np.mean(pos**2))),
        float(pos.max()),
        hi - lo,
        age,
        int(log["funnel_events"][lw][-1] - log["funnel_events"][lw][0]),
    )
    flown = on_spiral & (t_log <= hi)
    return tr, int((log["failsafe"][flown] != 0).sum())


def _mean(xs: list[float]) -> float:
    return float(np.mean(xs))


def _ratio(loaded: float, quiet: float) -> float:
    return loaded / quiet if quiet > 0 else (1.0 if loaded == 0 else math.inf)


@dataclass(frozen=True)
class Condition:
    """One condition's figures over its flights: p50/p99 the flights' means, max the worst, counts
    summed, RMS pooled over the flights' samples (their windows are equal)."""

    jitter_p99_s: float
    jitter_max_s: float
    compute_p50_s: float
    compute_p99_s: float
    overruns: int
    missed: int
    ticks: int
    pos_rms: float
    pos_max: float
    window_s: float
    state_age_s: float
    funnel_rearms: int
    failsafe_ticks: int
    rcvbuf_errors: int
    per_flight: str  # each flight's jitter p99 and position RMS, for the spread

    @classmethod
    def of(cls, flights: list[Flight]) -> Condition:
        tr = [f.tracking for f in flights]
        spread = "; ".join(
            f"{f.jitter_p99_s * 1e6:.0f} µs, {f.tracking.pos_rms * 1e3:.1f} mm" for f in flights
        )
        return cls(
            _mean([f.jitter_p99_s for f in flights]),
            max(f.jitter_max_s for f in flights),
            _mean([f.compute_p50_s for f in flights]),
            _mean([f.compute_p99_s for f in flights]),
            sum(f.overruns for f in flights),
            sum(f.missed for f in flights),
            sum(f.ticks for f in flights),
            math.sqrt(_mean([t.pos_rms**2 for t in tr])),
            max(t.pos_max for t in tr),
            _mean([t.window_s for t in tr]),
            _mean([t.state_age_s for t in tr]),
            sum(t.funnel_rearms for t in tr),
            sum(f.failsafe_ticks for f in flights),
            sum(f.rcvbuf_errors for f in flights),
            spread,
        )


def _spread(values: list[float]) -> float:
    """Largest over smallest: how far apart flights of one condition are."""
    return _ratio(max(values), min(values))


def _dofs(flights: list[Flight], field: str, how) -> str:
    """Per DOF over the flights, mm for x, y, z and mrad for φ, θ, ψ."""
    v = how(np.array([getattr(f.tracking, field) for f in flights]), axis=0) * 1e3
    return ", ".join(f"{n} {x:.2f}" for n, x in zip(("x", "y", "z", "φ", "θ", "ψ"), v, strict=True))


def run() -> list[Figure]:
    from bench.bench_robustness import _empty_loop

    flights: list[Flight] = []
    floors = []
    load_avg = os.getloadavg()[0]
    for _ in range(ROUNDS):
        floors.append(_empty_loop(EMPTY_S))
        for loaded in (False, True):
            with tempfile.TemporaryDirectory(prefix="obfn-load-") as d:
                flights.append(_fly(Path(d), loaded))
            load_avg = max(load_avg, os.getloadavg()[0])
    qf, lf = [f for f in flights if not f.loaded], [f for f in flights if f.loaded]
    q, ld = Condition.of(qf), Condition.of(lf)
    floor_p99 = _mean([r.jitter_p99_us for r in floors])
    floor_over = sum(r.overruns for r in floors)
    fifo = (
        f"both processes under SCHED_FIFO {RT_PRIORITY}"
        if all(f.realtime for f in flights)
        else "normal scheduling (SCHED_FIFO refused in some flight)"
    )
    host = (
        f"{fifo}; host load average up to {load_avg:.1f} on {os.cpu_count()} cores shared with other work; "
        f"{ROUNDS} quiet and {ROUNDS} loaded flights interleaved, {LEAD_S + SPIRAL_S:g} s of plant time each"
    )
    load = (
        f"{N_GCS} ground stations (a heartbeat and 10 parameter reads a second each) and {JUNK_PER_S} junk "
        "datagrams/s at the autopilot's udpin port, generated on the same two cores"
    )
    r_jit = _ratio(ld.jitter_p99_s, q.jitter_p99_s)
    r_over = _ratio(ld.overruns, q.overruns)
    r_rms = _ratio(ld.pos_rms, q.pos_rms)
    r_max = _ratio(ld.pos_max, q.pos_max)
    within = f"≤ {TARGET_RATIO:g} (within 10 % of quiet)"
    floor_note = (
        f"the host's floor (empty loop p99) was {floor_p99:.0f} µs: where quiet and loaded are near it, "
        "their ratio measures the host more than the autopilot; per flight (jitter p99, position RMS): "
        f"quiet {q.per_flight}; loaded {ld.per_flight}"
    )
    window = (
        f"ground truth against the flown reference, ‖position error‖ over the spiral after its first "
        f"{SETTLE_S:g} s ({q.window_s:.1f} s a flight); perfect sensors, so the error is timing's, not the "
        "estimator's"
    )
    aa_jit = _spread([f.jitter_p99_s for f in qf])
    aa_rms = _spread([f.tracking.pos_rms for f in qf])
    aa_over = _spread([f.overruns for f in qf])
    aa = (
        f"the {len(qf)} quiet flights against one another (largest over smallest): what two flights of one "
        "condition differ by on this host, so the resolution the 10 % margin is read against"
    )
    hb = min(f.heartbeats_min_per_s for f in lf)
    answered = min(f.answered for f in lf)
    return [
        Figure(
            "empty loop jitter p99 (this host's floor)",
            floor_p99,
            "µs",
            "",
            None,
            f"a 400 Hz FixedRateLoop doing nothing, in the bench process under SCHED_FIFO, {EMPTY_S:g} s before "
            f"each quiet/loaded pair (bench_robustness's empty loop): {floor_over} overruns of "
            f"{int(ROUNDS * EMPTY_S * RATE_HZ)} ticks",
        ),
        Figure(
            "spiral, quiet: loop jitter p99",
            q.jitter_p99_s * 1e6,
            "µs",
            "",
            None,
            f"obfn-autopilot's tick start minus deadline (--timing-json, every tick of its run), real time at "
            f"400 Hz with obfn-plant and one ground station; max {q.jitter_max_s * 1e3:.0f} ms; {host}",
        ),
        Figure(
            "spiral, loaded: loop jitter p99",
            ld.jitter_p99_s * 1e6,
            "µs",
            "",
            None,
            f"{load}; max {ld.jitter_max_s * 1e3:.0f} ms",
        ),
        Figure("loaded / quiet: loop jitter p99", r_jit, "×", within, r_jit <= TARGET_RATIO, floor_note),
        Figure(
            "spiral, quiet: overruns",
            q.overruns,
            "ticks",
            "",
            None,
            f"ticks that ended after the next deadline, of {q.ticks}; {q.missed} deadlines skipped",
        ),
        Figure(
            "spiral, loaded: overruns",
            ld.overruns,
            "ticks",
            "",
            None,
            f"of {ld.ticks}; {ld.missed} deadlines skipped",
        ),
        Figure(
            "loaded / quiet: overruns",
            r_over,
            "×",
            within,
            r_over <= TARGET_RATIO,
            "the issue's third timing figure against quiet; most are stalls of the host (the tick's own loop "
            "statistics for telemetry, TickTimer.recent over the last second once a second, take about 0.15 ms)",
        ),
        Figure(
            "spiral, quiet: tick compute p99",
            q.compute_p99_s * 1e6,
            "µs",
            "",
            None,
            f"the whole tick (sensors to log); p50 {q.compute_p50_s * 1e6:.0f} µs",
        ),
        Figure(
            "spiral, loaded: tick compute p99",
            ld.compute_p99_s * 1e6,
            "µs",
            "",
            None,
            f"p50 {ld.compute_p50_s * 1e6:.0f} µs; input is served between ticks (SocketWait), telemetry to "
            "11 stations instead of 1 in the tick",
        ),
        Figure(
            "spiral, quiet: position error RMS",
            q.pos_rms * 1e3,
            "mm",
            "",
            None,
            f"{window}; RMS per DOF (mm, mrad) {_dofs(qf, 'rms', np.mean)}; the state a tick used was "
            f"{q.state_age_s * 1e3:.1f} ms old (median; set by the two loops' phase); {q.funnel_rearms} samples "
            f"outside the funnel (each re-arms it), {q.failsafe_ticks} failsafe ticks",
        ),
        Figure(
            "spiral, loaded: position error RMS",
            ld.pos_rms * 1e3,
            "mm",
            "",
            None,
            f"RMS per DOF {_dofs(lf, 'rms', np.mean)}; state {ld.state_age_s * 1e3:.1f} ms old; "
            f"{ld.funnel_rearms} samples outside the funnel, {ld.failsafe_ticks} failsafe ticks",
        ),
        Figure(
            "loaded / quiet: position error RMS",
            r_rms,
            "×",
            within,
            r_rms <= TARGET_RATIO,
            "in real time on this host the funnel (ρ∞ 3.5 mm) is left and re-armed in quiet flights too "
            "(counts above), so these errors stay well above ρ∞ in both conditions",
        ),
        Figure(
            "spiral, quiet: position error max",
            q.pos_max * 1e3,
            "mm",
            "",
            None,
            f"max |e| per DOF {_dofs(qf, 'max', np.max)}",
        ),
        Figure(
            "spiral, loaded: position error max",
            ld.pos_max * 1e3,
            "mm",
            "",
            None,
            f"max |e| per DOF {_dofs(lf, 'max', np.max)}",
        ),
        Figure(
            "loaded / quiet: position error max",
            r_max,
            "×",
            within,
            r_max <= TARGET_RATIO,
            "a maximum follows the single worst stall of the host in either condition",
        ),
        Figure("quiet / quiet: loop jitter p99", aa_jit, "×", "", None, aa),
        Figure("quiet / quiet: overruns", aa_over, "×", "", None, aa),
        Figure("quiet / quiet: position error RMS", aa_rms, "×", "", None, aa),
        Figure(
            "loaded: heartbeats heard per ground station",
            hb,
            "per s (min of 10)",
            "≥ 0.9",
            hb >= 0.9,
            "every station still hears the 1 Hz heartbeat (worst flight; a station's first second has none)",
        ),
        Figure(
            "loaded: parameter reads answered",
            answered * 100,
            "%",
            "≥ 99",
            answered >= 0.99,
            f"PARAM_REQUEST_READ → PARAM_VALUE, all stations (worst flight); the kernel dropped "
            f"{ld.rcvbuf_errors} UDP datagrams for full receive buffers in the loaded flights, "
            f"{q.rcvbuf_errors} in the quiet",
        ),
    ]
