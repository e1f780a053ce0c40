"""The autopilot runtime (issue 5): tick cost per stage, real-time jitter and overruns, lockstep speed.

* Tick cost: the app in one process on the plant (`testkit.loopback`: the real sensor link over
  UDP, thrusters straight to the plant), at the default 400 Hz, on the paper's spiral, perfect
  sensors (PPATC on the exact state) and the default suite (the navigation filter).
* Real time: obfn-plant and obfn-autopilot as two processes, both --realtime at 400 Hz, the
  default sensor suite, for OBFN_BENCH_RT_S seconds (default 60); jitter is the tick's start
  minus its deadline on the monotonic clock, from the autopilot's own `--timing-json`. Before
  each run an empty 400 Hz loop under the same scheduling measures what the host itself gives.
* Lockstep: the two processes over udp_multicast CAN and the sensor link, perfect sensors, the
  paper's spiral; frames (= autopilot ticks) per wall second from the plant's `--stats-json`, and
  the autopilot's tick in that run from its `--timing-json`.
* Lockstep bounds: design.md's lockstep is serial (the plant integrates to t_k+1 only once
  the command for t_k has come), so one frame costs at least the plant's own work (from its
  `--stats-json`: integrating, ESC telemetry, the sensor frame) plus the autopilot's tick. Below
  both, the paper campaign's in-process loop (`sil_plant.experiments.campaign.run`: the same plant, PPATC and
  allocator, one process, no I/O, no estimator or ESC nodes) on one core; that tick plus the
  transport floor below is a frame's least possible length.
* Lockstep transport floor: the same exchange with nothing computed, two processes passing one
  frame's traffic back and forth: the plant's perfect-sensor frames of the spiral's first seconds
  (encoded beforehand by `SensorLinkSender`, sent byte for byte) over UDP one way, a RawCommand's
  three CAN frames over udp_multicast (hop_limit 0) the other. What the transports alone allow; the
  rest of a lockstep frame is the two programs.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
import numpy as np

from autopilot.app import AutopilotConfig, EstimatorKind, FaultAllocation, estimator_funnel
from autopilot.control import ControllerKind, PPATCGains
from autopilot.estimation import SensorProcessing
from autopilot.guidance.mission import paper_spiral_items
from autopilot.loop import CORE_STAGES, Stage
from bench.bench_robustness import _empty_loop
from bench.harness import Figure, finish_sil_pair, sil_flags
from obfn_protocol.mission import to_wpl
from obfn_protocol.modes import FlightMode
from sil_plant.experiments.campaign import PaperCase, RunSpec
from sil_plant.experiments.campaign import run as campaign_run
from sil_plant.io.sensor_link import SensorLinkSender
from sil_plant.scenarios.scenario import load_scenario, with_sensor_mode
from sil_plant.world.plant import Plant
from sil_plant.world.sensors import SensorMode
from testkit.loopback import Loopback
from thruster_bus.bus import MULTICAST_GROUP, BusConfig, BusKind, free_udp_port, open_bus

TITLE = "Autopilot runtime: tick cost, real-time jitter, lockstep speed (issue 5)"

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper_abrupt.toml"
DEFAULT_SUITE = ROOT / "scenarios" / "default_usbl_outage.toml"
RATE_HZ = 400.0
CALIBRATED = SensorProcessing(surface_calibration_s=1.0)  # the pressure sensor calibrated at the surface
TICK_COST_S = 20.0
RT_S = float(os.environ.get("OBFN_BENCH_RT_S", "60"))
LOCKSTEP_S = float(os.environ.get("OBFN_BENCH_LOCKSTEP_S", "20"))
CORE_TARGET_S = 0.3e-3
JITTER_TARGET_S = 0.5e-3
LOCKSTEP_TARGET = 2500.0
RT_PRIORITY = 50  # SCHED_FIFO for both processes in the second real-time run (needs CAP_SYS_NICE)
FLOOR_FRAMES = 5000
FLOOR_LOOP_S = 10.0  # the empty loop before each real-time run
RAW_COMMAND_FRAMES = 3  # eight int14 values, tail bytes and the transfer CRC in classic CAN frames
_FLOOR_ID = 0x1F000002


def _tick_costs(perfect: bool):
    """Timer summary of the app flying the spiral in process for TICK_COST_S simulated seconds."""
    sc = load_scenario(PAPER if perfect else DEFAULT_SUITE)
    if perfect:
        app = AutopilotConfig(
            estimator=EstimatorKind.PERFECT,
            fault_allocation=FaultAllocation.PAPER,
            sensor_processing=CALIBRATED,
        )
        items = paper_spiral_items(1.0)
    else:
        app = AutopilotConfig(
            estimator=EstimatorKind.NAV_FILTER,
            gains=PPATCGains(funnel=estimator_funnel()),
            sensor_processing=CALIBRATED,
        )
        items = paper_spiral_items(1.0)[1:]
    lb = Loopback(sc.plant, app, sc.outages)
    try:
        lb.app.mission_changed(items)
        lb.app.autostart = FlightMode.AUTO
        for _ in range(int(TICK_COST_S * RATE_HZ)):
            lb.step()
        assert lb.app.armed, lb.app.prearm_failures()
        return lb.timer.summary()
    finally:
        lb.close()


def _stage_figures(label: str, s) -> list[Figure]:
    figs = [
        Figure(
            f"{label}: estimator + guidance + controller + allocation, median",
            s.core.p50_s * 1e6,
            "µs",
            "<= 300 µs",
            s.core.p50_s <= CORE_TARGET_S,
            "per tick, in process at 400 Hz on the spiral",
        ),
        Figure(
            f"{label}: estimator + guidance + controller + allocation, p99",
            s.core.p99_s * 1e6,
            "µs",
            meaning="per tick",
        ),
    ]
    for st in Stage:
        p = s.stage(st)
        figs.append(
            Figure(
                f"{label}: {st.name.lower()} p50 / p99",
                round(p.p50_s * 1e6, 1),
                "µs",
                meaning=f"p99 {p.p99_s * 1e6:.1f} µs" + (" (core)" if st in CORE_STAGES else ""),
            )
        )
    return figs


def _spawn(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def _two_processes(
    tmp: Path,
    realtime: bool,
    duration: float,
    sensors: str,
    scenario: Path,
    items,
    extra: tuple[str, ...] = (),
    priority: int = 0,
) -> tuple[dict, dict]:
    mission = tmp / "mission.waypoints"
    mission.write_text(to_wpl(items), encoding="ascii")
    common = sil_flags(
        realtime, RATE_HZ, sensors, "--duration", str(duration), "--rt-priority", str(priority)
    )
    ap = _spawn(
        [
            "autopilot.cli",
            *common,
            "--mission",
            str(mission),
            "--arm",
            "auto",
            "--no-mavlink",
            "--timing-json",
            str(tmp / "timing.json"),
            *extra,
        ]
    )
    plant = _spawn(
        [
            "sil_plant.cli",
            *common,
            "--scenario",
            str(scenario),
            "--truth-port",
            "0",
            "--stats-json",
            str(tmp / "stats.json"),
        ]
    )
    finish_sil_pair(plant, ap, duration * 20 + 120, 60)
    return json.loads((tmp / "timing.json").read_text()), json.loads((tmp / "stats.json").read_text())


def _floor_autopilot(config: BusConfig, port: int, ready) -> None:
    """The autopilot's side of the floor: each datagram answered with RAW_COMMAND_FRAMES frames."""
    bus = open_bus(config)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    frames = [
        can.Message(arbitration_id=_FLOOR_ID, data=bytes([k, 0, 0, 0, 0, 0, 0, 0]), is_extended_id=True)
        for k in range(RAW_COMMAND_FRAMES)
    ]
    ready.set()
    try:
        while sock.recv(2048) != b"stop":
            for f in frames:
                bus.send(f, timeout=0)
            while bus.recv(0.0) is not None:  # its own frames, looped back by multicast
                pass
    finally:
        sock.close()
        bus.shutdown()


def _sensor_frames(n: int) -> list[bytes]:
    """The plant's first `n` perfect-sensor datagrams at RATE_HZ in the paper's world."""
    plant = Plant(with_sensor_mode(load_scenario(PAPER), SensorMode.PERFECT).plant)
    sender = SensorLinkSender(("127.0.0.1", free_udp_port()), None)  # nobody listens there
    try:
        frames = []
        for k in range(n):
            sender.send_frame(plant.t, plant.sensor_frame())
            frames.append(sender.last_frame)
            plant.advance_to((k + 1) / RATE_HZ)
        return frames
    finally:
        sender.close()


def lockstep_floor() -> tuple[float, float]:
    """Frames per wall second of the lockstep's traffic alone (the module docstring), and the
    sensor datagrams' median size in bytes."""
    frames = _sensor_frames(FLOOR_FRAMES)
    config = BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, free_udp_port())
    port = free_udp_port()
    ctx = multiprocessing.get_context("spawn")
    ready = ctx.Event()
    child = ctx.Process(target=_floor_autopilot, args=(config, port, ready), daemon=True)
    child.start()
    bus = open_bus(config)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        if not ready.wait(60):
            raise RuntimeError("the floor's autopilot side did not start")
        t0 = time.perf_counter()
        for datagram in frames:
            sock.sendto(datagram, ("127.0.0.1", port))
            got = 0
            while got < RAW_COMMAND_FRAMES:
                if bus.recv(10.0) is None:
                    raise RuntimeError("the floor's autopilot side stopped answering")
                got += 1
        elapsed = time.perf_counter() - t0
        sock.sendto(b"stop", ("127.0.0.1", port))
    finally:
        sock.close()
        bus.shutdown()
        child.join(10)
        if child.is_alive():
            child.kill()
    return len(frames) / elapsed, float(np.median([len(f) for f in frames]))


def _in_process_speed() -> float:
    """Ticks per wall second of the paper's spiral with PPATC in one process, no I/O."""
    t0 = time.perf_counter()
    record = campaign_run(RunSpec(PaperCase.ABRUPT, ControllerKind.PPATC, RATE_HZ, LOCKSTEP_S))
    return record.t.shape[0] / (time.perf_counter() - t0)


def run() -> list[Figure]:
    figs: list[Figure] = []
    figs += _stage_figures("perfect sensors", _tick_costs(True))
    figs += _stage_figures("default sensors", _tick_costs(False))
    for priority, how in ((0, "normal scheduling"), (RT_PRIORITY, f"SCHED_FIFO {RT_PRIORITY}")):
        floor = _empty_loop(FLOOR_LOOP_S, priority)
        with tempfile.TemporaryDirectory() as d:
            rt, _ = _two_processes(
                Path(d), True, RT_S, "default", DEFAULT_SUITE, paper_spiral_items(1.0)[1:], priority=priority
            )
        j = rt["jitter"]
        where = f"{how}, {RT_S:g} s, {rt['ticks']} ticks, two processes at 400 Hz, default sensors"
        figs += [
            Figure(
                f"real time ({how}): jitter p50",
                j["p50"] * 1e6,
                "µs",
                meaning=f"start of tick − deadline; {where}",
            ),
            Figure(
                f"real time ({how}): jitter p99",
                j["p99"] * 1e6,
                "µs",
                "<= 500 µs",
                j["p99"] <= JITTER_TARGET_S,
                f"this host's floor just before, a 400 Hz loop doing nothing for {FLOOR_LOOP_S:g} s under the "
                f"same scheduling (bench_robustness's empty loop): p99 {floor.jitter_p99_us:.0f} µs, "
                f"{floor.overruns} overruns",
            ),
            Figure(f"real time ({how}): jitter max", j["max"] * 1e6, "µs"),
            Figure(
                f"real time ({how}): overruns",
                rt["overruns"],
                "ticks",
                "0",
                rt["overruns"] == 0,
                f"ticks that ended after the next deadline ({rt['missed']} deadlines skipped)",
            ),
            Figure(
                f"real time ({how}): tick compute p50",
                rt["compute"]["p50"] * 1e6,
                "µs",
                meaning=f"p99 {rt['compute']['p99'] * 1e6:.0f} µs, max {rt['compute']['max'] * 1e6:.0f} µs",
            ),
        ]
    with tempfile.TemporaryDirectory() as d:
        timing, stats = _two_processes(
            Path(d),
            False,
            LOCKSTEP_S,
            "perfect",
            PAPER,
            paper_spiral_items(1.0),
            ("--fault-allocation", "paper"),
        )
    speed = stats["ticks_per_wall_s"]
    floor, datagram_bytes = lockstep_floor()
    in_process = _in_process_speed()
    tick = timing["compute"]["p50"]
    plant_work = stats["frame_work"]["p50"]
    serial = tick + plant_work
    bound = 1.0 / (1.0 / in_process + 1.0 / floor)
    per_frame = 1.0 / speed
    figs += [
        Figure(
            f"lockstep at {RATE_HZ:g} Hz",
            speed,
            "ticks/s",
            ">= 2500 ticks/s",
            speed >= LOCKSTEP_TARGET,
            f"two processes over udp_multicast CAN and the sensor link, perfect sensors, {LOCKSTEP_S:g} s of the "
            f"spiral ({speed / RATE_HZ:.1f}x real time): {per_frame * 1e6:.0f} µs a frame, of which the "
            f"autopilot's tick (sensors to log, p50) {tick * 1e6:.0f} µs, the plant's own work (below) "
            f"{plant_work * 1e6:.0f} µs, the transports (floor below) {1e6 / floor:.0f} µs, and reading each "
            f"other's messages and the wake-ups the rest",
        ),
        Figure(
            "lockstep transport floor",
            floor,
            "frames/s",
            "",
            None,
            f"{FLOOR_FRAMES} frames of the lockstep's traffic with nothing computed: the plant's "
            f"perfect-sensor datagrams (median {datagram_bytes:.0f} bytes) one way, {RAW_COMMAND_FRAMES} "
            f"udp_multicast CAN frames back, two processes; "
            f"{1e6 / floor:.0f} µs of the 400 µs a frame that 2500 ticks/s allows",
        ),
        Figure(
            "lockstep: the plant's frame work p50",
            plant_work * 1e6,
            "µs",
            "",
            None,
            f"from the command in hand to the next sensor frame sent (RK4 to t_k+1, ESC telemetry, the "
            f"sensor frame), in the lockstep run above; p99 {stats['frame_work']['p99'] * 1e6:.0f} µs",
        ),
        Figure(
            "lockstep compute bound",
            1.0 / serial,
            "ticks/s",
            "",
            None,
            f"1 / (the plant's frame work + the autopilot's tick, p50s: {plant_work * 1e6:.0f} + "
            f"{tick * 1e6:.0f} µs): the most the two programs allow one after the other, with the "
            f"transports and wake-ups free",
        ),
        Figure(
            "in-process loop, one core",
            in_process,
            "ticks/s",
            "",
            None,
            f"sil_plant.experiments.campaign.run, the paper's spiral with PPATC for {LOCKSTEP_S:g} s at {RATE_HZ:g} Hz: the "
            f"plant, controller and allocator alone in one process ({1e6 / in_process:.0f} µs a tick), "
            f"no sensor link, CAN, ESC nodes or estimator",
        ),
        Figure(
            "lockstep lower bound",
            bound,
            "ticks/s",
            "",
            None,
            f"1 / (the in-process tick + the transport floor: {1e6 / in_process:.0f} + {1e6 / floor:.0f} µs): "
            f"the lockstep is serial, so no frame is shorter than the arithmetic alone plus the traffic alone, "
            f"before any message is encoded or read; {LOCKSTEP_TARGET:g} ticks/s needs "
            f"{1e6 / LOCKSTEP_TARGET:.0f} µs",
        ),
    ]
    return figs
