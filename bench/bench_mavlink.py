"""MAVLink vehicle side (issue 6): mission upload time, telemetry rate, and the CPU cost of poll().

The vehicle (a `MavlinkServer` over the stand-in vehicle) runs here in obfn-autopilot's real-time
loop configuration: `autopilot.loop.FixedRateLoop` at LOOP_HZ with `SocketWait(server)` between
ticks (as autopilot/cli.py builds it), the tick polling the server. The ground station is a
pymavlink `mavutil` connection in a child process, as a real one would be. Upload time is measured
by the ground station from its MISSION_COUNT to the vehicle's MISSION_ACK. The mission protocol is
stop-and-wait (one MISSION_REQUEST_INT, one MISSION_ITEM_INT): "polled only in the tick" (the same
loop sleeping between ticks, as it did before) takes at least one tick per item; the autopilot's
loop answers each item as it arrives; "polled back to back" shows what the protocol code itself
costs. The CPU figures count the tick's poll() and the services between ticks.

Whole process: the real obfn-autopilot beside obfn-plant in real time (perfect sensors, default
MAVLink links, udp_multicast CAN), its CPU time from /proc over a window, disarmed (idle: the loop,
estimator and telemetry run, no mission flown) and armed in AUTO on the paper's spiral.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import time
from enum import Enum

import numpy as np

from bench.harness import Figure, sil_flags
from obfn_protocol.mission_messages import item_int_message

TITLE = "MAVLink vehicle side: missions, telemetry, poll cost (issue 6)"

LOOP_HZ = 400.0
UPLOAD_SIZES = (1, 100, 1000)
STREAM_SECONDS = 5.0
STREAM_WINDOWS = 3


def _items(n: int):
    from obfn_protocol.mission import MissionItem
    from testkit.mavlink_harness import mavlink

    return [
        MissionItem(
            mavlink.MAV_CMD_NAV_WAYPOINT,
            mavlink.MAV_FRAME_LOCAL_NED,
            1.0,
            0.5,
            0.0,
            math.nan,
            10_000 * k,
            -5_000 * k,
            float(k % 100),
        )
        for k in range(n)
    ]


def _ground_station(conn) -> None:
    """Child process: two GCS sockets; uploads on request; counts telemetry."""
    from testkit.mavlink_harness import Gcs

    g = [Gcs("udpin:127.0.0.1:0"), Gcs("udpin:127.0.0.1:0", system=254)]
    conn.send([x.port for x in g])
    for x in g:  # a udpin station answers once it has heard the vehicle
        while (m := x.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5)) is None:
            pass
    while True:
        order = conn.recv()
        if order[0] == "stop":
            return
        if order[0] == "upload":
            items = _items(order[1])
            gcs = g[0]
            t0 = time.perf_counter()
            gcs.mav.mission_count_send(1, 1, len(items), 0)
            while True:
                m = gcs.conn.recv_match(
                    type=["MISSION_REQUEST_INT", "MISSION_ACK"], blocking=True, timeout=10
                )
                if m is None:
                    conn.send(("upload", math.inf, -1))
                    break
                if m.get_type() == "MISSION_ACK":
                    conn.send(("upload", time.perf_counter() - t0, m.type))
                    break
                it = items[m.seq]
                gcs.mav.send(item_int_message(it, 1, 1, m.seq))
        if order[0] == "count":
            for x in g:  # what queued up during the uploads is not part of the rate
                while x.conn.recv_msg() is not None:
                    pass
            counts = [0, 0]
            t_end = time.monotonic() + order[1]
            next_hb = 0.0
            while time.monotonic() < t_end:
                if time.monotonic() >= next_hb:
                    next_hb = time.monotonic() + 1.0
                    for x in g:
                        x.heartbeat()
                idle = True
                for k, x in enumerate(g):
                    while (m := x.conn.recv_msg()) is not None:
                        idle = False
                        if m.get_type() != "BAD_DATA":
                            counts[k] += 1
                if idle:
                    time.sleep(0.001)
            conn.send(("count", counts))


class Mode(Enum):
    LOOP = "obfn-autopilot's 400 Hz loop"  # FixedRateLoop + SocketWait(server): input serviced as it arrives
    TICK_ONLY = (
        "400 Hz, polled only in the tick"  # the same loop sleeping between ticks (before issue 6's fix)
    )
    BACK_TO_BACK = "polled back to back"  # no tick: what the protocol code itself costs


class _Cpu:
    """Thread CPU time of the tick's poll() (in all, and each in a preallocated ring for the
    percentiles) and of the services between ticks."""

    def __init__(self, capacity: int) -> None:
        self.polls = np.zeros(capacity)
        self.n = 0
        self.poll_s = 0.0
        self.service_s = 0.0

    def poll_cost(self) -> np.ndarray:
        return self.polls[: min(self.n, self.polls.shape[0])]


def _run_until(server, vehicle, conn, mode: Mode, cpu: _Cpu | None = None):
    """Run the vehicle as `mode` says until the child answers; returns its answer."""
    from autopilot.loop import FixedRateLoop, SocketWait

    if mode is Mode.BACK_TO_BACK:
        while not conn.poll():
            now = time.monotonic()
            vehicle.time_s = now
            server.poll(now)
        return conn.recv()

    class TimedWait(SocketWait):
        def service(self, now: float) -> int:
            c0 = time.thread_time()
            handled = super().service(now)
            if cpu is not None:
                cpu.service_s += time.thread_time() - c0
            return handled

    def tick(now: float) -> None:
        vehicle.time_s = now
        c0 = time.thread_time()
        server.poll(now)
        if cpu is not None:
            dt = time.thread_time() - c0
            cpu.polls[cpu.n % cpu.polls.shape[0]] = dt
            cpu.poll_s += dt
            cpu.n += 1

    between = TimedWait(server) if mode is Mode.LOOP else None
    FixedRateLoop(LOOP_HZ, between=between).run(tick, conn.poll)
    return conn.recv()


PROCESS_WARMUP_S = 6.0  # start-up, surface calibration and arming before the window opens
PROCESS_WINDOW_S = 10.0


def _cpu_seconds(pid: int) -> float:
    """utime + stime of a process (/proc/PID/stat fields 14-15, in clock ticks)."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _autopilot_cpu(armed: bool) -> float:
    """obfn-autopilot's CPU over PROCESS_WINDOW_S of real time, as a fraction of one core."""
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    from autopilot.guidance.mission import paper_spiral_items
    from obfn_protocol.mission import to_wpl

    with tempfile.TemporaryDirectory() as d:
        mission = Path(d) / "spiral.waypoints"
        mission.write_text(to_wpl(paper_spiral_items(1.0)), encoding="ascii")
        common = sil_flags(
            True, LOOP_HZ, "perfect", "--duration", str(PROCESS_WARMUP_S + PROCESS_WINDOW_S + 5.0)
        )
        arm = ["--mission", str(mission), "--arm", "auto"] if armed else []
        files = ["--param-file", str(Path(d) / "p.parm"), "--mission-file", str(Path(d) / "m.waypoints")]
        quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
        ap = subprocess.Popen([sys.executable, "-m", "autopilot.cli", *common, *arm, *files], **quiet)
        plant = subprocess.Popen(
            [sys.executable, "-m", "sil_plant.cli", *common, "--truth-port", "0"], **quiet
        )
        try:
            time.sleep(PROCESS_WARMUP_S)  # a benchmark's window, not a wait for an event
            c0, t0 = _cpu_seconds(ap.pid), time.monotonic()
            time.sleep(PROCESS_WINDOW_S)
            return (_cpu_seconds(ap.pid) - c0) / (time.monotonic() - t0)
        finally:
            for p in (ap, plant):
                p.kill()
                p.wait(10)


def run() -> list[Figure]:
    figures = _server_figures()
    idle, flying = _autopilot_cpu(False), _autopilot_cpu(True)
    where = (
        f"obfn-autopilot beside obfn-plant in real time at {LOOP_HZ:g} Hz, perfect sensors, default links; "
    )
    figures += [
        Figure(
            "obfn-autopilot CPU, idle (disarmed)",
            100.0 * idle,
            "% of a core",
            "",
            None,
            where + f"/proc utime+stime over {PROCESS_WINDOW_S:g} s; loop, estimator, telemetry, CAN",
        ),
        Figure(
            "obfn-autopilot CPU, flying (AUTO, spiral)",
            100.0 * flying,
            "% of a core",
            "",
            None,
            where + "the same, armed: guidance, PPATC and allocation on top",
        ),
    ]
    return figures


def _server_figures() -> list[Figure]:
    from autopilot.mavlink import LinkSpec, MavlinkConfig, MavlinkServer
    from obfn_protocol.modes import FlightMode
    from testkit.mavlink_harness import StandInVehicle, mavlink

    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_ground_station, args=(child,), daemon=True)
    proc.start()
    ports = parent.recv()
    vehicle = StandInVehicle(armed=True, mode=FlightMode.AUTO)
    links = tuple(LinkSpec.parse(f"udpout:127.0.0.1:{p}") for p in ports)
    server = MavlinkServer(vehicle, MavlinkConfig(links=links))
    figures: list[Figure] = []
    try:
        while not all(link.sent for link in server.links):
            server.poll(time.monotonic())
        for mode in Mode:
            label = mode.value
            for n in UPLOAD_SIZES:
                parent.send(("upload", n))
                _, seconds, result = _run_until(server, vehicle, parent, mode)
                assert result == mavlink.MAV_MISSION_ACCEPTED and len(server.mission) == n
                target = "<= 1 s" if n == 1000 and mode is Mode.LOOP else ""
                figures.append(
                    Figure(
                        f"upload {n} items, {label}",
                        seconds,
                        "s",
                        target,
                        (seconds <= 1.0) if target else None,
                        f"MISSION_COUNT to MISSION_ACK for {n} LOCAL_NED waypoints, pymavlink GCS in another process",
                    )
                )
        windows = []  # (cpu fraction, poll durations, per-link counts) per window
        for _ in range(STREAM_WINDOWS):
            meter = _Cpu(int(LOOP_HZ * (STREAM_SECONDS + 1.0)))
            parent.send(("count", STREAM_SECONDS))
            t0 = time.monotonic()
            _, counts = _run_until(server, vehicle, parent, Mode.LOOP, meter)
            d = meter.poll_cost()
            windows.append(((meter.poll_s + meter.service_s) / (time.monotonic() - t0), d, counts))
        windows.sort(key=lambda w: w[0])
        cpu, d, counts = windows[len(windows) // 2]  # the median window: this machine is shared
        figures += [
            Figure(
                "telemetry per link",
                counts[0] / STREAM_SECONDS,
                "msg/s",
                "",
                None,
                "messages a GCS receives at default rates (HEARTBEAT 1 Hz ... ATTITUDE 10 Hz)",
            ),
            Figure(
                "telemetry, both default links",
                sum(counts) / STREAM_SECONDS,
                "msg/s",
                "",
                None,
                "the GCS link and the API link together",
            ),
            Figure(
                "MAVLink CPU at 400 Hz, streaming",
                100.0 * cpu,
                "% of a core",
                "<= 5 %",
                cpu <= 0.05,
                f"thread CPU time in the tick's poll() and the services between ticks over wall time, median "
                f"of {STREAM_WINDOWS} windows of {STREAM_SECONDS:g} s; armed in AUTO, two links, GCS heartbeats",
            ),
            Figure(
                "MAVLink CPU, least disturbed window",
                100.0 * windows[0][0],
                "% of a core",
                "",
                None,
                "the same, the lowest window (other work on the machine only adds)",
            ),
            Figure(
                "poll() mean", 1e6 * float(d.mean()), "µs", "", None, "CPU time of one poll() (median window)"
            ),
            Figure(
                "poll() p99",
                1e6 * float(np.percentile(d, 99)),
                "µs",
                "",
                None,
                "99th percentile of one poll()'s CPU time (ticks that send telemetry)",
            ),
        ]
    finally:
        parent.send(("stop",))
        proc.join(5)
        server.close()
    return figures
