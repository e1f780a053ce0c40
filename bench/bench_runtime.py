"""The autopilot runtime (issue 5): tick cost per stage, real-time jitter and overruns, lockstep speed.

* Tick cost: the app in one process on the plant (`sil_plant.loopback`: the real sensor link over
  UDP, thrusters straight to the plant), at the default 400 Hz, on the paper's spiral, perfect
  sensors (PPATC on the exact state) and the default suite (the navigation filter).
* Real time: obfn-plant and obfn-autopilot as two processes, both --realtime at 400 Hz, the
  default sensor suite, for OBFN_BENCH_RT_S seconds (default 60); jitter is the tick's start
  minus its deadline on the monotonic clock, from the autopilot's own `--timing-json`.
* Lockstep: the two processes over udp_multicast CAN and the sensor link, perfect sensors, the
  paper's spiral; frames (= autopilot ticks) per wall second from the plant's `--stats-json`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from autopilot.app import AutopilotConfig, EstimatorKind, FaultAllocation, estimator_funnel
from autopilot.control import PPATCGains
from autopilot.guidance.mission import paper_spiral_items
from autopilot.loop import CORE_STAGES, Stage
from autopilot.mavlink.mission import to_wpl
from autopilot.modes import FlightMode
from autopilot.sensor_link import SensorLinkConfig
from bench.harness import Figure, sil_flags
from sil_plant.loopback import Loopback
from sil_plant.scenario import load_scenario

TITLE = "Autopilot runtime: tick cost, real-time jitter, lockstep speed (issue 5)"

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper_abrupt.toml"
DEFAULT_SUITE = ROOT / "scenarios" / "default_usbl_outage.toml"
RATE_HZ = 400.0
TICK_COST_S = 20.0
RT_S = float(os.environ.get("OBFN_BENCH_RT_S", "60"))
LOCKSTEP_S = float(os.environ.get("OBFN_BENCH_LOCKSTEP_S", "20"))
CORE_TARGET_S = 0.3e-3
JITTER_TARGET_S = 0.5e-3
LOCKSTEP_TARGET = 2500.0
RT_PRIORITY = 50  # SCHED_FIFO for both processes in the second real-time run (needs CAP_SYS_NICE)


def _tick_costs(perfect: bool):
    """Timer summary of the app flying the spiral in process for TICK_COST_S simulated seconds."""
    sc = load_scenario(PAPER if perfect else DEFAULT_SUITE)
    if perfect:
        app = AutopilotConfig(estimator=EstimatorKind.PERFECT, fault_allocation=FaultAllocation.PAPER)
        items = paper_spiral_items(1.0)
    else:
        app = AutopilotConfig(estimator=EstimatorKind.NAV_FILTER, gains=PPATCGains(funnel=estimator_funnel()))
        items = paper_spiral_items(1.0)[1:]
    lb = Loopback(sc.plant, app, sc.outages, SensorLinkConfig(surface_calibration_s=1.0))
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
    figs = [Figure(f"{label}: estimator + guidance + controller + allocation, median", s.core.p50_s * 1e6, "µs",
                   "<= 300 µs", s.core.p50_s <= CORE_TARGET_S, "per tick, in process at 400 Hz on the spiral"),
            Figure(f"{label}: estimator + guidance + controller + allocation, p99", s.core.p99_s * 1e6, "µs",
                   meaning="per tick")]  # fmt: skip
    for st in Stage:
        p = s.stage(st)
        figs.append(Figure(f"{label}: {st.name.lower()} p50 / p99", round(p.p50_s * 1e6, 1), "µs",
                           meaning=f"p99 {p.p99_s * 1e6:.1f} µs" + (" (core)" if st in CORE_STAGES else "")))
    return figs


def _spawn(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _two_processes(tmp: Path, realtime: bool, duration: float, sensors: str, scenario: Path, items,
                   extra: tuple[str, ...] = (), priority: int = 0) -> tuple[dict, dict]:
    mission = tmp / "mission.waypoints"
    mission.write_text(to_wpl(items), encoding="ascii")
    common = sil_flags(realtime, RATE_HZ, sensors, "--duration", str(duration), "--rt-priority", str(priority))
    ap = _spawn(["autopilot.cli", *common, "--mission", str(mission), "--arm", "auto", "--no-mavlink",
                 "--timing-json", str(tmp / "timing.json"), *extra])
    plant = _spawn(["sil_plant.cli", *common, "--scenario", str(scenario), "--truth-port", "0",
                    "--stats-json", str(tmp / "stats.json")])
    try:
        out_plant, _ = plant.communicate(timeout=duration * 20 + 120)
        out_ap, _ = ap.communicate(timeout=60)
        if plant.returncode or ap.returncode:
            raise RuntimeError(f"SIL run failed:\n{out_plant}\n{out_ap}")
    finally:
        for p in (ap, plant):
            if p.poll() is None:
                p.kill()
                p.communicate()
    return json.loads((tmp / "timing.json").read_text()), json.loads((tmp / "stats.json").read_text())


def run() -> list[Figure]:
    figs: list[Figure] = []
    figs += _stage_figures("perfect sensors", _tick_costs(True))
    figs += _stage_figures("default sensors", _tick_costs(False))
    for priority, how in ((0, "normal scheduling"), (RT_PRIORITY, f"SCHED_FIFO {RT_PRIORITY}")):
        with tempfile.TemporaryDirectory() as d:
            rt, _ = _two_processes(Path(d), True, RT_S, "default", DEFAULT_SUITE, paper_spiral_items(1.0)[1:],
                                   priority=priority)
        j = rt["jitter"]
        where = f"{how}, {RT_S:g} s, {rt['ticks']} ticks, two processes at 400 Hz, default sensors"
        figs += [
            Figure(f"real time ({how}): jitter p50", j["p50"] * 1e6, "µs",
                   meaning=f"start of tick − deadline; {where}"),
            Figure(f"real time ({how}): jitter p99", j["p99"] * 1e6, "µs", "<= 500 µs", j["p99"] <= JITTER_TARGET_S),
            Figure(f"real time ({how}): jitter max", j["max"] * 1e6, "µs"),
            Figure(f"real time ({how}): overruns", rt["overruns"], "ticks", "0", rt["overruns"] == 0,
                   f"ticks that ended after the next deadline ({rt['missed']} deadlines skipped)"),
            Figure(f"real time ({how}): tick compute p50", rt["compute"]["p50"] * 1e6, "µs",
                   meaning=f"p99 {rt['compute']['p99'] * 1e6:.0f} µs, max {rt['compute']['max'] * 1e6:.0f} µs"),
        ]
    for rate in (RATE_HZ,):
        with tempfile.TemporaryDirectory() as d:
            _, stats = _two_processes(Path(d), False, LOCKSTEP_S, "perfect", PAPER, paper_spiral_items(1.0),
                                      ("--fault-allocation", "paper"))
        speed = stats["ticks_per_wall_s"]
        figs.append(Figure(f"lockstep at {rate:g} Hz", speed, "ticks/s", ">= 2500 ticks/s", speed >= LOCKSTEP_TARGET,
                           f"two processes over udp_multicast CAN and the sensor link, perfect sensors, "
                           f"{LOCKSTEP_S:g} s of the spiral ({speed / rate:.1f}x real time)"))
    return figs
