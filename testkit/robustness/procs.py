"""Child processes for the kill tests, started with multiprocessing's spawn context (a fresh
interpreter each). They report through shared memory (`multiprocessing.Value`/`Array`, owned by
the parent) and events, which survive the child's SIGKILL, so the parent knows exactly what the
child had done when it died.

`kill(process)` is SIGKILL and a join: no clean-up runs in the child.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import signal
import threading
import time
from pathlib import Path

SPAWN = multiprocessing.get_context("spawn")
N = 8
LOOP_HZ = 400.0


def kill(process) -> None:
    os.kill(process.pid, signal.SIGKILL)
    process.join(10.0)


def esc_process(
    port: int, times, ready, commanded, zeroed, stop, rt_priority: int = 0, realtime=None
) -> None:
    """The plant's eight simulated ESC nodes over a ThrusterBank on the udp_multicast bus, on the
    wall clock, polled every millisecond. times[k] is when ESC k last received a command (the
    node's own stamp, which its 200 ms time-out counts from), times[N + k] when the time-out set
    its output to zero, times[2N + k] when the poll before that one began (the ESC's last chance
    to stop earlier: it must lie before the time-out, or the stop came a poll late). With
    `rt_priority`, it runs under SCHED_FIFO if allowed (`obfn-plant --rt-priority` does the same);
    `realtime` says whether it does."""
    from autopilot.loop import set_realtime_priority
    from autopilot.vehicle.params import ThrusterSpec
    from sil_plant.io.escs import BankEscBackend
    from sil_plant.world.thrusters import ThrusterBank
    from thruster_bus.bus import MULTICAST_GROUP, BusConfig, BusKind, open_bus
    from thruster_bus.esc_node import SimulatedEscs

    running = [False] * N
    stopped = [False] * N
    polls = [0.0, 0.0]  # when the previous and the present poll began

    class Watched(BankEscBackend):
        def set_command(self, index: int, value: float) -> None:
            super().set_command(index, value)
            now = time.monotonic()
            if value != 0.0:
                running[index] = True
                if all(running):
                    commanded.set()
            elif running[index]:
                running[index], stopped[index] = False, True
                times[N + index] = now
                times[2 * N + index] = polls[0]
                if all(stopped):
                    zeroed.set()

    if rt_priority and realtime is not None:
        realtime.value = set_realtime_priority(rt_priority) is None
    bank = ThrusterBank(ThrusterSpec(), N)
    escs = SimulatedEscs(
        open_bus(BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, port)), Watched(bank), clock=time.monotonic
    )
    ready.set()
    while not stop.is_set():
        polls[0], polls[1] = polls[1], time.monotonic()
        escs.poll(timeout=0.001)
        for k, node in enumerate(escs.nodes):
            if node.last_command_time > -math.inf:  # -inf once the time-out has stopped it
                times[k] = node.last_command_time
    escs.close()


def sender_process(port: int, ready) -> None:
    """The autopilot's side of the bus: a ThrusterCommander sending half thrust on every tick of a
    400 Hz deadline loop (`autopilot.loop.FixedRateLoop`), until killed."""
    import numpy as np

    from autopilot.loop import FixedRateLoop
    from thruster_bus.bus import MULTICAST_GROUP, BusConfig, BusKind, open_bus
    from thruster_bus.commander import ThrusterCommander

    commander = ThrusterCommander(open_bus(BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, port)))
    u = np.full(N, 0.5)

    def tick(now: float) -> None:
        commander.poll()
        commander.send(u)

    ready.set()
    FixedRateLoop(LOOP_HZ).run(tick, stop=lambda: False)


def record_log_process(path: str, rows, reached, marker: int) -> None:
    """The autopilot's tick log (`open_log` as the app opens it: a DataFlash log for `.bin`, with the
    app's LOG_DTYPE and block size), one row per tick at 400 Hz, row k with t = k; `rows` counts rows
    handed to the log."""
    from autopilot.app import LOG_DTYPE
    from autopilot.loop import FixedRateLoop, open_log
    from obfn_protocol.dataflash import AUTOPILOT_MESSAGES

    log = open_log(Path(path), LOG_DTYPE, AUTOPILOT_MESSAGES, meta={"rate_hz": LOOP_HZ})

    def tick(now: float) -> None:
        k = rows.value
        log.row()["t"] = float(k)
        rows.value = k + 1
        if k + 1 == marker:
            reached.set()

    FixedRateLoop(LOOP_HZ).run(tick, stop=lambda: False)


def can_log_process(path: str, port: int, logged, ready, reached, marker: int) -> None:
    """The whole-bus recorder (`thruster_bus.recorder.BusRecorder`) with one more listener behind
    its writer: `logged` counts the frames the writer had finished with."""
    import can

    from thruster_bus.bus import MULTICAST_GROUP, BusConfig, BusKind
    from thruster_bus.recorder import BusRecorder

    class Count(can.Listener):
        def on_message_received(self, msg: can.Message) -> None:
            logged.value += 1
            if logged.value == marker:
                reached.set()

    recorder = BusRecorder(BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, port), path)
    recorder.notifier.add_listener(Count())  # called after the writer, for every frame
    ready.set()
    while True:
        reached.wait(3600)


def tlog_process(path: str, port, logged, written, ready, reached, marker: int) -> None:
    """A ground station (`ground_tools.connection.Connection`, udpin) recording a tlog of what the
    vehicle streams; `logged` counts frames handed to the tlog writer, `written` its bytes."""
    from ground_tools.connection import Connection

    conn = Connection.open("udpin:127.0.0.1:0", tlog=Path(path))
    port.value = conn.local_port
    ready.set()
    tlog = conn.tlog
    assert tlog is not None
    while True:
        if conn.poll(0.5) is not None:
            logged.value = tlog.frames
            written.value = tlog._file.tell()  # bytes given to the writer, flushed or not
            if logged.value >= marker:
                reached.set()


def atomic_writer_process(directory: str, writes, started, between, pause_before_rename: bool) -> None:
    """Rewrites a parameter file and a mission file with `autopilot.mavlink.storage.atomic_write`,
    alternating two versions of each, as fast as it can (`writes` counts completed writes). With
    `pause_before_rename`, the first write stops between its fsync and its rename (`between` set)."""
    from autopilot.mavlink import storage
    from obfn_protocol.mission import to_wpl

    params, missions = param_versions(), mission_versions()
    d = Path(directory)
    if pause_before_rename:
        replace = os.replace

        def stalled(src, dst):  # the crash window: data on disk under the temporary name
            between.set()
            threading.Event().wait()  # until killed
            replace(src, dst)

        storage.os.replace = stalled  # type: ignore[attr-defined]
    started.set()
    k = 0
    while True:
        storage.atomic_write(d / "vehicle.parm", params[k % 2].encode("ascii"))
        storage.atomic_write(d / "mission.waypoints", to_wpl(missions[k % 2]).encode("ascii"))
        k += 1
        writes.value = k


def param_versions() -> tuple[str, str]:
    """Two complete parameter files that differ in every float parameter."""
    from autopilot.params_store import ParamStore

    out = []
    for share in (0.25, 0.75):
        store = ParamStore()
        for d in store:
            if d.type is float:
                store.set(d.name, d.minimum + share * (d.maximum - d.minimum))
        out.append(store.to_text())
    return out[0], out[1]


def mission_versions() -> tuple[tuple, tuple]:
    """Two valid missions of different lengths."""
    from obfn_protocol.dialect import obfn as mavlink
    from obfn_protocol.mission import MissionItem

    def items(n: int, depth: float) -> tuple:
        return tuple(
            MissionItem(
                mavlink.MAV_CMD_NAV_WAYPOINT,
                mavlink.MAV_FRAME_LOCAL_NED,
                1.0,
                0.5,
                0.0,
                0.0,
                10_000 * k,
                -5_000 * k,
                depth,
            )
            for k in range(n)
        )

    return items(3, 5.0), items(40, 12.0)


def load_process(
    port: int, seconds: float, n_gcs: int, junk_per_s: int, ready, heartbeats, asked, answered
) -> None:
    """`n_gcs` pymavlink ground stations talking to the vehicle's udpin port (a heartbeat a second,
    ten parameter reads a second each) and a junk sender at `junk_per_s` datagrams a second, for
    `seconds`; per station, heartbeats heard and reads asked and answered."""
    import random
    import socket

    from testkit.mavlink_harness import Gcs, mavlink

    gcs = [Gcs(f"udpout:127.0.0.1:{port}", system=200 + k) for k in range(n_gcs)]
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = random.Random(3)
    ready.set()
    t0 = time.monotonic()
    sent_junk = 0
    k = 0
    while (t := time.monotonic() - t0) < seconds:
        while sent_junk < t * junk_per_s:
            junk.sendto(rng.randbytes(rng.randint(1, 300)), ("127.0.0.1", port))
            sent_junk += 1
        if k % 10 == 0:  # every 10 ms one station asks (ten reads a second each)
            i = (k // 10) % n_gcs
            if (k // 10) % (10 * n_gcs) < n_gcs:
                gcs[i].heartbeat()
            gcs[i].mav.param_request_read_send(1, 1, b"PPA_K2", -1)
            asked[i] += 1
        for i, g in enumerate(gcs):
            while (m := g.recv()) is not None:
                heartbeats[i] += m.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT
                answered[i] += m.get_msgId() == mavlink.MAVLINK_MSG_ID_PARAM_VALUE
        k += 1
        time.sleep(0.001)  # the generator's own pace: one round a millisecond
