"""A short lockstep spiral with perfect sensors: `obfn-plant` and `obfn-autopilot` as two processes,
on whatever thruster bus the arguments (or python-can's environment) name.

One source for both sides of test_vcan_sil.py: the reference over udp_multicast, run on the host
before the VM boots (`python tests/vcan/sil_spiral.py --reference`, vcan/run.py's host step), and
the run over socketcan on vcan0 inside it. The reference goes to $OBFN_VCAN_SHARE/reference/ (the
results share: the guest sees it too).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from obfn_protocol.record_log import read_record_log
from thruster_bus.bus import free_udp_port

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "scenarios" / "paper_abrupt.toml"
RATE_HZ = 400.0  # the paper's loop rate, as tests/test_sil_e2e.py runs it
DURATION_S = 1.0  # 400 lockstep ticks: armed from the first, and short under emulation (~30 ticks/s)
WALL_TIMEOUT_S = 600.0  # one emulated CPU: a tick costs tens of ms there


@dataclass(frozen=True)
class SpiralRun:
    truth: np.ndarray  # the plant's record, one row per frame (sil_plant.cli.TRUTH_DTYPE)
    log: np.ndarray  # the autopilot's tick log (autopilot.app.LOG_DTYPE)
    plant_out: str
    autopilot_out: str
    wall_s: float


def write_mission(path: Path) -> Path:
    """The paper's spiral as standard mission items (QGC WPL). Imported here, not at the top: the
    mission modules pull in the autopilot's MAVLink side (scipy.stats among it), ~25 s of imports
    under emulation that the guest's test process is spared by reusing the reference's file."""
    from autopilot.guidance.mission import paper_spiral_items
    from obfn_protocol.mission import to_wpl

    path.write_text(to_wpl(paper_spiral_items(1.0)), encoding="ascii")
    return path


def run_spiral(
    workdir: Path, bus_args: tuple[str, ...] = (), mission: Path | None = None, duration_s: float = DURATION_S
) -> SpiralRun:
    """Both processes to the end of `duration_s` simulated seconds, flying `mission` (default: the
    paper's spiral, written to workdir); AssertionError if either fails."""
    workdir.mkdir(parents=True, exist_ok=True)
    mission = mission or write_mission(workdir / "mission.waypoints")
    common = [
        "--sensor-port",
        str(free_udp_port()),
        "--sensors",
        "perfect",
        "--duration",
        str(duration_s),
        "--lockstep",
        "--rate",
        str(RATE_HZ),
        *bus_args,
    ]
    t0 = time.monotonic()
    procs: list[subprocess.Popen] = []
    try:
        autopilot = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "autopilot.cli",
                *common,
                "--mission",
                str(mission),
                "--arm",
                "auto",
                "--no-mavlink",
                "--fault-allocation",
                "paper",
                "--log",
                str(workdir / "autopilot.bin"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=ROOT,
        )
        procs.append(autopilot)
        plant = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "sil_plant.cli",
                *common,
                "--scenario",
                str(SCENARIO),
                "--truth-port",
                "0",
                "--record",
                str(workdir / "truth.bin"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=ROOT,
        )
        procs.append(plant)
        plant_out, _ = plant.communicate(timeout=WALL_TIMEOUT_S)
        autopilot_out, _ = autopilot.communicate(timeout=60.0)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    wall = time.monotonic() - t0
    assert plant.returncode == 0, plant_out
    assert autopilot.returncode == 0, autopilot_out
    truth, _ = read_record_log(workdir / "truth.bin")
    log, _ = read_record_log(workdir / "autopilot.bin")
    return SpiralRun(truth, log, plant_out, autopilot_out, wall)


def reference_dir() -> Path:
    share = os.environ.get("OBFN_VCAN_SHARE")
    if not share:
        raise RuntimeError("OBFN_VCAN_SHARE is not set (vcan/run.py sets it)")
    return Path(share) / "reference"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="the short lockstep spiral over udp_multicast (the reference)"
    )
    parser.add_argument("--reference", action="store_true", required=True)
    parser.parse_args(argv)
    out = reference_dir()
    run = run_spiral(out, ("--can-interface", "udp_multicast", "--can-port", str(free_udp_port())))
    print(
        f"sil_spiral: reference over udp_multicast, {len(run.truth)} frames in {run.wall_s:.1f} s wall -> {out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
