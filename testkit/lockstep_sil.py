"""One lockstep flight of `obfn-plant` and `obfn-autopilot` as two processes, the way the end-to-end
tests fly it (tests/test_sil_e2e.py, tests/test_timing_emulation.py): a private udp_multicast CAN
port and a free sensor-link port, the autopilot armed in AUTO on a mission file at its first chance
(`--arm auto`) with MAVLink off, and both records read back. Each child's console goes to a pipe
read to the end; a child still running when the flight ends or fails is killed.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from obfn_protocol.record_log import read_record_log
from thruster_bus.bus import free_udp_port

PLANT_TIMEOUT_S = 240.0  # wall seconds for the plant to fly the whole duration
AUTOPILOT_TIMEOUT_S = 30.0  # and for the autopilot to stop after it


@dataclass(frozen=True)
class LockstepRun:
    truth: np.ndarray  # the plant's record, one row per frame (sil_plant.cli.TRUTH_DTYPE)
    log: np.ndarray  # the autopilot's tick log (autopilot.app.LOG_DTYPE)
    plant_out: str
    autopilot_out: str
    stats: dict  # the plant's --stats-json


def private_link_args() -> list[str]:
    """The flags both processes of one SIL get for links of their own: the thruster bus on
    udp_multicast at a free port, the sensor link at another."""
    return [
        "--can-interface",
        "udp_multicast",
        "--can-port",
        str(free_udp_port()),
        "--sensor-port",
        str(free_udp_port()),
    ]


def start_child(module: str, args: Sequence[str]) -> subprocess.Popen:
    """`python -m module args`, its console (stdout and stderr) on one text pipe."""
    return subprocess.Popen(
        [sys.executable, "-m", module, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def fly_lockstep(
    d: Path,
    scenario: Path,
    mission: Path,
    duration_s: float,
    rate_hz: float,
    sensors: str = "perfect",
    autopilot_args: Sequence[str] = (),
    plant_timeout_s: float = PLANT_TIMEOUT_S,
) -> LockstepRun:
    """Fly `scenario` (the plant's world file) for duration_s simulated seconds at rate_hz with the
    autopilot on `mission` (a QGC WPL file), both writing their records into the directory d;
    `sensors`: the autopilot's and the plant's --sensors; autopilot_args: more autopilot flags.
    RuntimeError with the console of a process that exits other than 0."""
    common = [
        *private_link_args(),
        "--sensors",
        sensors,
        "--duration",
        str(duration_s),
        "--lockstep",
        "--rate",
        str(rate_hz),
    ]
    autopilot_log, truth, stats = d / "autopilot.bin", d / "truth.bin", d / "stats.json"
    procs: list[subprocess.Popen] = []
    try:
        autopilot = start_child(
            "autopilot.cli",
            [*common, "--mission", str(mission), "--arm", "auto", "--no-mavlink", "--log", str(autopilot_log)]
            + list(autopilot_args),
        )
        procs.append(autopilot)
        plant = start_child(
            "sil_plant.cli",
            [
                *common,
                "--scenario",
                str(scenario),
                "--truth-port",
                "0",
                "--record",
                str(truth),
                "--stats-json",
                str(stats),
            ],
        )
        procs.append(plant)
        plant_out, _ = plant.communicate(timeout=plant_timeout_s)
        autopilot_out, _ = autopilot.communicate(timeout=AUTOPILOT_TIMEOUT_S)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    for name, p, out in (("plant", plant, plant_out), ("autopilot", autopilot, autopilot_out)):
        if p.returncode != 0:
            raise RuntimeError(f"the {name} exited {p.returncode}:\n{out}")
    return LockstepRun(
        read_record_log(truth)[0],
        read_record_log(autopilot_log)[0],
        plant_out,
        autopilot_out,
        json.loads(stats.read_text()),
    )
