"""Where the real-time tick and the lockstep frame go (issue 19): CPU per tick, section by section.

Two flights of `obfn-autopilot` and `obfn-plant` as two processes (`python -m autopilot.cli`,
`python -m sil_plant.cli`, run through this module's `child` entry point), the default sensor suite
(scenarios/default_usbl_outage.toml, the navigation filter), 400 Hz, the paper's spiral:

* real time: both --realtime, the autopilot streaming MAVLink on one udpout link of its own (as
  `obfn-autopilot` does by default, on a port nobody else uses);
* lockstep: both --lockstep over udp_multicast CAN and the sensor link.

Each flight runs twice. Unprofiled, the child wraps the process's loop (`FixedRateLoop.run`,
`run_lockstep`, `PlantProcess.run_lockstep`) with the loop thread's CPU clock (`time.thread_time`)
and the process's (`time.process_time`, every thread: the log writer too), so start-up (imports,
numba's cache) is left out: CPU per tick and per frame, and the autopilot's share of a core in real
time (process CPU over wall time, loop only). Profiled, the same loop runs under cProfile on the
thread's CPU clock; each section below is a function's cumulative time (as called from where the
section says) per tick, as a share of the profiled loop, times the unprofiled CPU per tick: cProfile
slows small Python functions more than numpy or the kernel, so the shares are the profile's, the
totals the clean run's. The host is shared: the CPU clocks leave out the time other work took the
core, which is why they are used rather than wall time.

`OBFN_BENCH_PROFILE_S` (default 10) seconds of flight each.
"""

from __future__ import annotations

import cProfile
import json
import os
import pstats
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from autopilot.guidance.mission import paper_spiral_items
from bench.harness import Figure, finish_sil_pair, sil_flags
from obfn_protocol.mission import to_wpl
from thruster_bus.bus import free_udp_port

TITLE = "Where the tick and the lockstep frame go: CPU per tick by section (issue 19)"

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "default_usbl_outage.toml"
RATE_HZ = 400.0
PROFILE_S = float(os.environ.get("OBFN_BENCH_PROFILE_S", "10"))
CORE_TARGET = 12.0  # % of a core, obfn-autopilot at 400 Hz in real time
TICK_TARGET_S = 250e-6  # real-time tick compute p50
LOCKSTEP_TARGET = 1500.0  # ticks/s with the default sensors


@dataclass(frozen=True)
class Section:
    """A function's cumulative time, from every caller or from the callers named (file, function)."""

    label: str
    file: str  # path suffix, e.g. "autopilot/pipeline.py"; "a|b": either
    func: str
    callers: tuple[tuple[str, str], ...] = ()


_TICK = ("autopilot/app.py", "tick")
_RECV = "can/bus.py|thruster_bus/bus.py"  # python-can's BusABC.recv, or LeanUdpMulticastBus.recv over it
_SEND = ("thruster_bus/commander.py", "send")
_APOLL = ("thruster_bus/transport.py", "poll")
AUTOPILOT_SECTIONS = (
    Section("sensor link: read and parse datagrams", "autopilot/sensor_link.py", "poll"),
    Section("sensor link: hand over records", "autopilot/sensor_link.py", "take"),
    Section("estimator (front end, filter predict/update, alignment)", "autopilot/pipeline.py", "estimate"),
    Section("mode manager: pre-arm checks, autostart", "autopilot/mode_manager.py", "autostart_tick"),
    Section("guidance (reference)", "autopilot/pipeline.py", "_reference"),
    Section("controller (PPATC)", "autopilot/pipeline.py", "_control"),
    Section("allocation", "autopilot/pipeline.py", "_allocate"),
    Section("CAN out: RawCommand encode", "thruster_bus/messages.py", "encode_raw_command", (_SEND,)),
    Section("CAN out: framing and python-can send", "thruster_bus/transport.py", "broadcast", (_SEND,)),
    Section("CAN out: health bookkeeping", "thruster_bus/health.py", "on_command", (_SEND,)),
    Section("CAN in: python-can receive", _RECV, "recv", (_APOLL,)),
    Section("CAN in: reassembly", "thruster_bus/transport.py", "feed", (_APOLL,)),
    Section("CAN in: ESC Status decode, health", "thruster_bus/transport.py", "_dispatch", (_APOLL,)),
    Section("failsafe checks", "autopilot/app.py", "_check_failsafes", (_TICK,)),
    Section("MAVLink: telemetry and input", "autopilot/mavlink/server.py", "poll"),
    Section("log row", "autopilot/app.py", "_log_row", (_TICK,)),
    Section("tick timer marks", "autopilot/loop.py", "mark"),
    Section("select() between ticks", "select", "select"),
)

_PPOLL = ("thruster_bus/transport.py", "poll")
PLANT_SECTIONS = (
    Section("RK4 steps (eq. 1, thrusters, current)", "sil_plant/world/plant.py", "_step"),
    Section(
        "sensor models", "sil_plant/world/sensors.py", "poll", (("sil_plant/world/plant.py", "advance_to"),)
    ),
    Section("truth", "sil_plant/world/plant.py", "truth"),
    Section("thruster bank: the RawCommand's eight values", "sil_plant/cli.py", "flush"),
    Section("ESC nodes: RawCommand decode, hear", "thruster_bus/esc_node.py", "_on_command"),
    Section("CAN in: python-can receive", _RECV, "recv", (_PPOLL,)),
    Section("CAN in: reassembly", "thruster_bus/transport.py", "feed", (_PPOLL,)),
    Section("ESC telemetry: Status, NodeStatus encode and send", "thruster_bus/esc_node.py", "tick"),
    Section("sensor frame: the plant's measurements", "sil_plant/world/plant.py", "sensor_frame"),
    Section("sensor frame: MAVLink encode and send", "sil_plant/io/sensor_link.py", "send_frame"),
)


# -- the child: one process's loop, timed (and profiled) -------------------------------------------


def _child(argv: list[str]) -> int:
    """`python -m bench.bench_profile child OUT.json PROFILE(0|1) MODULE ARGS...`"""
    out, profile, module, args = Path(argv[0]), argv[1] == "1", argv[2], argv[3:]
    prof = cProfile.Profile(time.thread_time) if profile else None
    seen: dict[str, float] = {}

    def timed(fn):
        def wrapper(*a, **k):
            w0, c0, p0 = time.perf_counter(), time.thread_time(), time.process_time()
            if prof is not None:
                prof.enable()
            try:
                return fn(*a, **k)
            finally:
                if prof is not None:
                    prof.disable()
                seen.update(
                    wall_s=time.perf_counter() - w0,
                    thread_cpu_s=time.thread_time() - c0,
                    process_cpu_s=time.process_time() - p0,
                )

        return wrapper

    if module == "autopilot.cli":
        import autopilot.cli as cli
        from autopilot.loop import FixedRateLoop

        cli.run_lockstep = timed(cli.run_lockstep)  # type: ignore[assignment]
        FixedRateLoop.run = timed(FixedRateLoop.run)  # type: ignore[method-assign]
        rc = cli.main(args)
    elif module == "sil_plant.cli":
        import sil_plant.cli as pcli

        pcli.PlantProcess.run_lockstep = timed(pcli.PlantProcess.run_lockstep)  # type: ignore[method-assign]
        pcli.PlantProcess.run_realtime = timed(pcli.PlantProcess.run_realtime)  # type: ignore[method-assign]
        rc = pcli.main(args)
    else:
        raise SystemExit(f"child: unknown module {module}")
    if prof is not None:
        prof.dump_stats(str(out.with_suffix(".prof")))
    out.write_text(json.dumps(seen))
    return rc


# -- the parent --------------------------------------------------------------------------------------


def _flight(tmp: Path, realtime: bool, profile: bool) -> dict:
    """One two-process flight; the children's loop clocks, timing and stats."""
    items = paper_spiral_items(1.0)[1:]
    mission = tmp / "mission.waypoints"
    mission.write_text(to_wpl(items), encoding="ascii")
    common = sil_flags(realtime, RATE_HZ, "default", "--duration", str(PROFILE_S))
    mav = (
        ["--no-default-links", "--mavlink", f"udpout:127.0.0.1:{free_udp_port()}"]
        if realtime
        else ["--no-mavlink"]
    )
    flag = "1" if profile else "0"
    me = [sys.executable, "-m", "bench.bench_profile", "child"]

    def spawn(out: str, module: str, *args: str) -> subprocess.Popen:
        """One child under `_child`: its loop's clocks to tmp/out, profiled or not."""
        return subprocess.Popen(
            [*me, str(tmp / out), flag, module, *common, *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )

    ap = spawn(
        "ap.json",
        "autopilot.cli",
        "--mission",
        str(mission),
        "--arm",
        "auto",
        *mav,
        "--timing-json",
        str(tmp / "timing.json"),
    )
    plant = spawn(
        "plant.json",
        "sil_plant.cli",
        "--scenario",
        str(SCENARIO),
        "--truth-port",
        "0",
        "--stats-json",
        str(tmp / "stats.json"),
    )
    finish_sil_pair(plant, ap, PROFILE_S * 200 + 120, 120)
    res = {
        "ap": json.loads((tmp / "ap.json").read_text()),
        "plant": json.loads((tmp / "plant.json").read_text()),
        "timing": json.loads((tmp / "timing.json").read_text()),
        "stats": json.loads((tmp / "stats.json").read_text()),
    }
    if profile:
        res["ap_stats"] = pstats.Stats(str(tmp / "ap.prof")).stats  # type: ignore[attr-defined]
        res["plant_stats"] = pstats.Stats(str(tmp / "plant.prof")).stats  # type: ignore[attr-defined]
    return res


def _norm(path: str) -> str:
    return path.replace(os.sep, "/")


def _matches(key: tuple, file: str, func: str) -> bool:
    return key[2] == func and any(_norm(key[0]).endswith(f) for f in file.split("|"))


def _section_s(stats: dict, s: Section) -> float:
    """Cumulative profiled seconds of a section (the named callers only, when named)."""
    total = 0.0
    for key, (_cc, _nc, _tt, ct, callers) in stats.items():
        if s.file == "select":
            if key[0] == "~" and key[2] == "<built-in method select.select>":
                total += ct
            continue
        if not _matches(key, s.file, s.func):
            continue
        if not s.callers:
            total += ct
            continue
        for ckey, cval in callers.items():
            if any(_matches(ckey, f, fn) for f, fn in s.callers):
                total += cval[3]
    return total


def _loop_s(stats: dict) -> float:
    """The profiled loop's CPU: the largest cumulative time of a function entered once."""
    return max(ct for (cc, _nc, _tt, ct, _c) in stats.values() if cc == 1)


def _breakdown(
    prefix: str, stats: dict, sections: tuple[Section, ...], clean_per_tick_s: float, ticks: int
) -> list[Figure]:
    loop = _loop_s(stats)
    scale = clean_per_tick_s / (loop / ticks)
    figs = []
    accounted = 0.0
    for s in sections:
        sec = _section_s(stats, s)
        accounted += sec
        us = sec / ticks * scale * 1e6
        figs.append(
            Figure(
                f"{prefix}: {s.label}",
                round(us, 1),
                "µs/tick",
                meaning=f"{100 * sec / loop:.1f} % of the loop's CPU (profiled {sec / ticks * 1e6:.0f} µs/tick)",
            )
        )
    rest = max(loop - accounted, 0.0)
    figs.append(
        Figure(
            f"{prefix}: everything else in the loop",
            round(rest / ticks * scale * 1e6, 1),
            "µs/tick",
            meaning=f"{100 * rest / loop:.1f} %: the loop itself, the tick's own lines, numpy calls between stages",
        )
    )
    return figs


def _ticks(res: dict) -> int:
    return int(res["timing"]["ticks"])


def run() -> list[Figure]:
    figs: list[Figure] = []
    with tempfile.TemporaryDirectory() as d:
        rt = _flight(Path(d), True, False)
    with tempfile.TemporaryDirectory() as d:
        rt_p = _flight(Path(d), True, True)
    with tempfile.TemporaryDirectory() as d:
        ls = _flight(Path(d), False, False)
    with tempfile.TemporaryDirectory() as d:
        ls_p = _flight(Path(d), False, True)
    load = os.getloadavg()[0]
    where = f"load average {load:.1f} at the end on {os.cpu_count()} cores"

    # real time
    ap = rt["ap"]
    ticks = _ticks(rt)
    per_tick = ap["thread_cpu_s"] / ticks
    # per tick run, at 400 of them a second: a loaded host makes the loop skip deadlines (overruns),
    # and a skipped tick costs nothing, so CPU over wall time alone would flatter it
    core = 100.0 * ap["process_cpu_s"] / ticks * RATE_HZ
    measured = 100.0 * ap["process_cpu_s"] / ap["wall_s"]
    compute = rt["timing"]["compute"]["p50"]
    figs += [
        Figure(
            "real time: obfn-autopilot CPU",
            core,
            "% of a core",
            f"<= {CORE_TARGET:g} %",
            core <= CORE_TARGET,
            f"process CPU (every thread) in its loop per tick run, times 400 ticks/s; {PROFILE_S:g} s at 400 Hz, "
            f"default sensors, one MAVLink udpout link, beside obfn-plant ({ticks} ticks run in "
            f"{ap['wall_s']:.1f} s, {rt['timing']['overruns']} overruns; CPU over wall time {measured:.1f} %); {where}",
        ),
        Figure(
            "real time: tick compute p50",
            compute * 1e6,
            "µs",
            f"<= {TICK_TARGET_S * 1e6:g} µs",
            compute <= TICK_TARGET_S,
            f"wall time of the tick (the loop's TickTimer), p99 {rt['timing']['compute']['p99'] * 1e6:.0f} µs",
        ),
        Figure(
            "real time: the loop thread's CPU per tick",
            per_tick * 1e6,
            "µs/tick",
            meaning="the tick and what the loop does between ticks (waits, the spin before each deadline)",
        ),
    ]
    figs += _breakdown("real time, autopilot", rt_p["ap_stats"], AUTOPILOT_SECTIONS, per_tick, _ticks(rt_p))

    # lockstep
    speed = ls["stats"]["ticks_per_wall_s"]
    frames = _ticks(ls)
    ap_tick = ls["ap"]["thread_cpu_s"] / frames
    plant_frame = ls["plant"]["thread_cpu_s"] / max(int(ls["stats"]["frames"]), 1)
    wall = 1.0 / speed
    figs += [
        Figure(
            "lockstep, default sensors",
            speed,
            "ticks/s",
            f">= {LOCKSTEP_TARGET:g} ticks/s",
            speed >= LOCKSTEP_TARGET,
            f"two processes, {PROFILE_S:g} s of the spiral: {wall * 1e6:.0f} µs a frame, of which the autopilot's "
            f"loop CPU {ap_tick * 1e6:.0f} µs, the plant's {plant_frame * 1e6:.0f} µs, and neither computing "
            f"(the transports' latency, wake-ups, the host's other work) {max(wall - ap_tick - plant_frame, 0) * 1e6:.0f} µs; "
            f"{where}",
        ),
        Figure("lockstep: autopilot loop CPU per frame", ap_tick * 1e6, "µs/frame"),
        Figure("lockstep: plant loop CPU per frame", plant_frame * 1e6, "µs/frame"),
    ]
    figs += _breakdown("lockstep, autopilot", ls_p["ap_stats"], AUTOPILOT_SECTIONS, ap_tick, _ticks(ls_p))
    figs += _breakdown(
        "lockstep, plant",
        ls_p["plant_stats"],
        PLANT_SECTIONS,
        plant_frame,
        max(int(ls_p["stats"]["frames"]), 1),
    )
    return figs


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "child":
        raise SystemExit(_child(sys.argv[2:]))
    raise SystemExit("python -m bench.run profile")
