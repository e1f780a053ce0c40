"""The kill and fault runs, measured: the tests assert on what these return, the benchmark reports it.

Each starts real child processes (`procs`), kills one with SIGKILL at a known point and reads back
what survived. Waits are on events with time-outs.
"""

from __future__ import annotations

import io
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from multiprocessing.context import SpawnProcess
from multiprocessing.sharedctypes import Synchronized
from multiprocessing.synchronize import Event
from pathlib import Path

import can
import numpy as np

from autopilot.mavlink.links import LinkSpec
from autopilot.mavlink.server import MavlinkConfig, MavlinkServer
from autopilot.params_store import ParamStore
from obfn_protocol.events import WireEvent
from obfn_protocol.events import decode as decode_event
from obfn_protocol.mavconn import open_connection
from obfn_protocol.mission import from_wpl
from obfn_protocol.params import ParamFileError
from obfn_protocol.record_log import read_record_log
from testkit.lockstep_sil import private_link_args
from testkit.mavlink_harness import StandInVehicle
from thruster_bus.bus import MULTICAST_GROUP, BusConfig, BusKind, free_udp_port, open_bus
from thruster_bus.messages import NODE_STATUS, NodeStatus
from thruster_bus.transport import Transport

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from obfn_protocol.dialect import obfn as mavlink

from .procs import (
    SPAWN,
    N,
    atomic_writer_process,
    can_log_process,
    esc_process,
    kill,
    mission_versions,
    param_versions,
    record_log_process,
    sender_process,
    tlog_process,
)

MAVLOGDUMP = Path(sys.executable).parent / "mavlogdump.py"  # pymavlink's, installed beside the interpreter
BLOCK_ROWS = 400  # RecordLog's default block, which the app uses: one second at 400 Hz


@dataclass(frozen=True)
class SenderKill:
    last_command: np.ndarray  # per ESC, s before the kill was asked for (negative: one landed just after)
    zeroed: np.ndarray  # per ESC, s after the kill
    realtime: bool  # the ESC process ran under SCHED_FIFO
    poll_before: np.ndarray  # per ESC, s after the kill: when the poll before the stopping one began


def sender_kill(rt_priority: int = 10, timeout_s: float = 60.0) -> SenderKill:
    """The ESC nodes (over the plant's thruster bank) and the autopilot's commander at 400 Hz, two
    processes on udp_multicast; SIGKILL the commander and time each ESC's stop. The ESC process
    asks for SCHED_FIFO `rt_priority` (0: normal scheduling), as a real-time plant would."""
    port = free_udp_port()
    times, realtime = SPAWN.Array("d", 3 * N), SPAWN.Value("b", 0)
    ready, commanded, zeroed, stop, sending = (SPAWN.Event() for _ in range(5))
    escs = SPAWN.Process(
        target=esc_process,
        args=(port, times, ready, commanded, zeroed, stop, rt_priority, realtime),
        daemon=True,
    )
    escs.start()
    sender = SPAWN.Process(target=sender_process, args=(port, sending), daemon=True)
    try:
        if not ready.wait(timeout_s):
            raise RuntimeError("ESC process did not start")
        sender.start()
        if not commanded.wait(timeout_s):
            raise RuntimeError("the commands never reached all eight ESCs")
        kill_at = time.monotonic()
        kill(sender)
        if not zeroed.wait(5.0):
            raise RuntimeError("some ESC kept its command after the sender died")
        return SenderKill(
            kill_at - np.array(times[:N]),
            np.array(times[N : 2 * N]) - kill_at,
            bool(realtime.value),
            np.array(times[2 * N :]) - kill_at,
        )
    finally:
        stop.set()
        if sender.is_alive():
            kill(sender)
        escs.join(10.0)
        if escs.is_alive():
            kill(escs)


@dataclass(frozen=True)
class Kept:
    """What a killed writer had written (`written`) and what is on disk and readable (`on_disk`)."""

    written: int
    on_disk: int
    in_order: bool  # the records read back are whole, consecutive and in order
    bytes_written: int = 0
    bytes_on_disk: int = 0

    @property
    def lost(self) -> int:
        return self.written - self.on_disk


def record_log_kill(directory: Path, timeout_s: float = 60.0) -> Kept:
    """The autopilot's tick log at 400 Hz, killed mid-block (two and a half blocks in)."""
    path = directory / "autopilot.bin"
    rows, reached = SPAWN.Value("q", 0), SPAWN.Event()
    marker = 2 * BLOCK_ROWS + BLOCK_ROWS // 2
    child = SPAWN.Process(target=record_log_process, args=(str(path), rows, reached, marker), daemon=True)
    child.start()
    try:
        if not reached.wait(timeout_s):
            raise RuntimeError("the log child did not get going")
    finally:
        kill(child)
    on_disk, _ = read_record_log(path)
    in_order = bool(np.array_equal(on_disk["t"], np.arange(len(on_disk), dtype=float)))
    return Kept(rows.value, len(on_disk), in_order)


def can_log_kill(directory: Path, frames: int = 1000, timeout_s: float = 60.0) -> Kept:
    """The whole-bus recorder, fed NodeStatus frames (uptime = sequence number) at about 2 kHz,
    killed while frames still come."""
    path = directory / "can.log"
    port = free_udp_port()
    logged, ready, reached = SPAWN.Value("q", 0), SPAWN.Event(), SPAWN.Event()
    child = SPAWN.Process(
        target=can_log_process, args=(str(path), port, logged, ready, reached, frames), daemon=True
    )
    child.start()
    tx = Transport(open_bus(BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, port)), [10])
    try:
        if not ready.wait(timeout_s):
            raise RuntimeError("the recorder did not start")
        uptime = 0
        while not reached.is_set() and uptime < 50 * frames:
            tx.broadcast(NODE_STATUS, NodeStatus(uptime).encode(), 10, 30)
            uptime += 1
            tx.poll(timeout=0.0005)
        for _ in range(200):  # still sending when the kill comes
            tx.broadcast(NODE_STATUS, NodeStatus(uptime).encode(), 10, 30)
            uptime += 1
    finally:
        kill(child)
        tx.close()
    read = list(can.LogReader(str(path)))  # raises on a line it cannot parse
    uptimes = [NodeStatus.decode(bytes(f.data[:-1])).uptime_sec for f in read]
    return Kept(logged.value, len(read), uptimes == list(range(len(uptimes))))


def tlog_kill(directory: Path, frames: int = 3000, timeout_s: float = 60.0) -> Kept:
    """A ground station's tlog of what the vehicle streams (as fast as it can), killed after
    `frames` frames; read back with pymavlink's mavlogdump.py."""
    path = directory / "dive.tlog"
    port, logged, written = SPAWN.Value("i", 0), SPAWN.Value("q", 0), SPAWN.Value("q", 0)
    ready, reached = SPAWN.Event(), SPAWN.Event()
    child = SPAWN.Process(
        target=tlog_process, args=(str(path), port, logged, written, ready, reached, frames), daemon=True
    )
    child.start()
    server = None
    try:
        if not ready.wait(timeout_s):
            raise RuntimeError("the ground station did not start")
        server = MavlinkServer(
            StandInVehicle(), MavlinkConfig(links=(LinkSpec.parse(f"udpout:127.0.0.1:{port.value}"),))
        )
        now = 0.0
        while not reached.is_set():
            if now > 600.0:
                raise RuntimeError("the ground station logged too little")
            now += 0.01
            server.poll(now)
            reached.wait(0.0002)
    finally:
        kill(child)
        if server is not None:
            server.close()
    dump = subprocess.run(
        [sys.executable, str(MAVLOGDUMP), "--dialect", "common", "--no-bad-data", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    lines = dump.stdout.splitlines()
    stamps = [ln.split(": ", 1)[0] for ln in lines]
    return Kept(logged.value, len(lines), stamps == sorted(stamps), written.value, path.stat().st_size)


@dataclass(frozen=True)
class _Writer:
    """`atomic_writer_process` running (spawned, daemon), with its write counter, its started event
    and its between-fsync-and-rename event; held as one, so that none is collected (and unlinked)
    before the child has opened it."""

    process: SpawnProcess
    writes: Synchronized[int]
    started: Event
    between: Event

    @classmethod
    def start(cls, directory: Path, stall_before_rename: bool) -> _Writer:
        writes, started, between = SPAWN.Value("q", 0), SPAWN.Event(), SPAWN.Event()
        process = SPAWN.Process(
            target=atomic_writer_process,
            args=(str(directory), writes, started, between, stall_before_rename),
            daemon=True,
        )
        process.start()
        return cls(process, writes, started, between)


def rewrite_kill(directory: Path, kill_after: int, timeout_s: float = 60.0) -> bool:
    """A process rewriting a parameter file and a mission file atomically, killed after
    `kill_after` writes; True if both load, each as one of the two versions written."""
    w = _Writer.start(directory, stall_before_rename=False)
    try:
        if not w.started.wait(timeout_s):
            raise RuntimeError("the writer did not start")
        deadline = time.monotonic() + timeout_s
        while w.writes.value < kill_after:  # the kill lands wherever the writer is then
            if time.monotonic() > deadline or not w.process.is_alive() or w.between.wait(0.0001):
                raise RuntimeError("the writer stalled")
    finally:
        kill(w.process)
    store = ParamStore()
    try:
        store.load_file(directory / "vehicle.parm")
        mission = from_wpl((directory / "mission.waypoints").read_text(), "mission.waypoints")
    except (ParamFileError, ValueError, OSError):
        return False
    same = any(
        len(mission) == len(m) and all(a.same_as(b) for a, b in zip(mission, m)) for m in mission_versions()
    )
    return store.to_text() in param_versions() and same


def stalled_rename_kill(directory: Path, timeout_s: float = 60.0) -> None:
    """A writer killed between the fsync of its temporary file and the rename."""
    w = _Writer.start(directory, stall_before_rename=True)
    try:
        if not w.between.wait(timeout_s):
            raise RuntimeError("the writer never reached its rename")
    finally:
        kill(w.process)


TLOG_BUFFER = io.DEFAULT_BUFFER_SIZE  # ground_tools' TlogWriter: a plain buffered binary file


# --- the two-process SIL in real time ---------------------------------------------------------------
ROOT = Path(__file__).resolve().parents[2]
DETECT_S = 0.5  # AutopilotConfig.sensor_timeout_s (0.25 s) + the 10 Hz failsafe check + delivery, with margin
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


@dataclass
class Sil:
    workdir: Path
    gcs: mavutil.mavfile
    common: list[str]
    plant: subprocess.Popen | None = None
    autopilot: subprocess.Popen | None = None
    heard: list[tuple[float, mavlink.MAVLink_message]] = field(default_factory=list)
    plants: int = 0

    @classmethod
    def start(cls, workdir: Path) -> Sil:
        """Plant and autopilot in real time (default sensors, 200 Hz) on fresh ports, the autopilot
        to arm in HOLD as soon as it can, streaming MAVLink to this ground station."""
        gcs = open_connection("udpin:127.0.0.1:0")  # the OBFN dialect: EVENT and the rest of common
        common = [
            *private_link_args(),
            "--realtime",
            "--sensors",
            "default",
            "--rate",
            "200",
        ]
        s = cls(workdir, gcs, common)
        out = (workdir / "autopilot.out").open("w")
        s.autopilot = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "autopilot.cli",
                *common,
                "--arm",
                "hold",
                "--surface-calibration",
                "1.0",
                "--no-default-links",
                "--mavlink",
                f"udpout:127.0.0.1:{gcs.port.getsockname()[1]}",
            ],
            cwd=ROOT,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
        s.start_plant()
        return s

    def arm(self, timeout_s: float = 90.0) -> bool:
        """Wait for a HEARTBEAT with the armed bit."""
        return (
            self.listen(
                timeout_s,
                lambda m: (
                    m.get_type() == "HEARTBEAT"
                    and m.type == mavlink.MAV_TYPE_SUBMARINE
                    and m.base_mode & ARMED
                ),
            )
            is not None
        )

    def start_plant(self) -> None:
        self.plants += 1
        out = (self.workdir / f"plant{self.plants}.out").open("w")
        self.plant = subprocess.Popen(
            [sys.executable, "-m", "sil_plant.cli", *self.common, "--truth-port", "0"],
            cwd=ROOT,
            stdout=out,
            stderr=subprocess.STDOUT,
        )

    def listen(self, seconds: float, until=lambda m: False) -> mavlink.MAVLink_message | None:
        """Record what the vehicle says for `seconds` or until a message matches."""
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            m = self.gcs.recv_match(blocking=True, timeout=min(left, 0.5))
            if m is None or m.get_type() == "BAD_DATA":
                continue
            self.heard.append((time.monotonic(), m))
            if until(m):
                return m
        return None

    def texts(self, after: float = -1.0) -> list[tuple[float, str]]:
        return [(t, m.text) for t, m in self.heard if t > after and m.get_type() == "STATUSTEXT"]

    def events(self, after: float = -1.0) -> list[tuple[float, WireEvent]]:
        """The typed events heard (EVENT, decoded by `obfn_protocol.events`) after `after`."""
        return [(t, decode_event(m)) for t, m in self.heard if t > after and m.get_type() == "EVENT"]

    def close(self) -> None:
        for p in (self.plant, self.autopilot):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(10)
        self.gcs.close()


def plant_kill(workdir: Path) -> tuple[float, bool]:
    """The SIL armed in HOLD; SIGKILL the plant: ms until the failsafe STATUSTEXT; then a plant
    restarted: whether the failsafe clears within 20 s."""
    s = Sil.start(workdir)
    try:
        if not s.arm():
            return math.nan, False
        s.listen(1.0)
        assert s.plant is not None
        s.plant.kill()
        s.plant.wait(10)
        killed = time.monotonic()
        s.listen(2.0)
        after = [t - killed for t, text in s.texts(killed) if text.startswith("Failsafe: ")]
        s.start_plant()
        cleared = s.listen(
            10.0, lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("Failsafe cleared")
        )
        return (after[0] * 1e3 if after else math.nan), cleared is not None
    finally:
        s.close()
