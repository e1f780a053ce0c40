"""SocketCAN vcan (issue 10): wall time of `make test-vcan` from a warm cache and from nothing, and
command-to-ESC latency on a real vcan0 inside the VM beside udp_multicast.

The VM is software-emulated (qemu TCG, one CPU, no KVM on this kind of machine): Python runs there
some 10-30x slower than on the host, so its latencies say what the emulated SIL sees, not what
SocketCAN costs on hardware. For a like-for-like view the guest measures udp_multicast too, on
the same emulated CPU, and the host measures udp_multicast at the same command rate. Latency is
bench/bench_bus.py's method (its ESC process and paced sender: a sequence number in cmd[0..1],
stamped on `send` and when the last of the eight ESC nodes has handed it to its backend), at
20 Hz: the guest cannot keep the autopilot's 400 Hz (one command through eight ESC nodes costs it
about 6.5 ms of CPU), and at 50 Hz its queue already grew (p50 about 50 ms on a loaded host).

    python -m bench.run vcan                        (about 8 minutes: two make runs and one boot)
    python -m bench.bench_vcan --latency OUT.json   (what the guest runs)
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import bench_bus
from bench.harness import Figure
from thruster_bus.bus import (
    MULTICAST_GROUP,
    VCAN_CHANNEL,
    BusConfig,
    BusKind,
    free_udp_port,
    open_bus,
)
from thruster_bus.commander import ThrusterCommander
from thruster_bus.messages import COMMAND_SCALE
from vcan import image as vcan_image
from vcan import run as vcan_run

TITLE = "SocketCAN vcan through the test VM (issue 10)"

ROOT = Path(__file__).resolve().parents[1]
WARM_TARGET_S = 180.0
RATE_HZ = 20.0
SECONDS = 15.0
SPAWN_TIMEOUT_S = 120.0
DRAIN_S = 3.0
_GUEST_LINE = re.compile(r"guest: job started ([\d.]+) s after boot, ran ([\d.]+) s")


def latency_ms(
    config: BusConfig, rate_hz: float = RATE_HZ, seconds: float = SECONDS
) -> tuple[np.ndarray, int]:
    """Command-to-ESC latencies (ms) of `rate_hz * seconds` paced commands, and how many were lost."""
    n = int(rate_hz * seconds)
    ctx = multiprocessing.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    parent_end, child_end = ctx.Pipe()
    child = ctx.Process(
        target=bench_bus._esc_process, args=(config, n + 1000, ready, stop, child_end), daemon=True
    )
    child.start()
    ap = ThrusterCommander(open_bus(config))
    t_send = np.zeros(n, dtype=np.int64)
    try:
        if not ready.wait(SPAWN_TIMEOUT_S):
            raise RuntimeError("ESC process did not start")
        for _ in range(int(rate_hz)):  # a second of zero commands first (their code is filtered out)
            ap.send(np.zeros(8))
            ap.poll(timeout=1.0 / rate_hz)
        bench_bus._send_paced(ap, 0, n, rate_hz, t_send, spin=False)
        drained = time.monotonic() + DRAIN_S  # the last commands may still be queued in the guest
        while time.monotonic() < drained:
            ap.poll(timeout=0.1)
    finally:
        stop.set()
        got = parent_end.recv() if parent_end.poll(60) else (np.zeros(0, np.int64), np.zeros(0, np.int64))
        child.join(10)
        ap.close()
    seq_rx, t_rx = got
    keep = (seq_rx >= 0) & (seq_rx < n) & (seq_rx != COMMAND_SCALE * bench_bus._BASE + COMMAND_SCALE)
    first = np.full(n, -1, dtype=np.int64)
    first[seq_rx[keep][::-1]] = t_rx[keep][::-1]
    ok = first >= 0
    return (first[ok] - t_send[ok]) * 1e-6, int(n - np.count_nonzero(ok))


def _summary(lat: np.ndarray, lost: int) -> dict[str, float]:
    return {
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "lost": lost,
        "n": int(lat.size),
    }


def guest_main(out: Path) -> int:
    """Inside the VM: vcan0 and udp_multicast on the same emulated CPU, written to `out` as JSON."""
    vcan = _summary(*latency_ms(BusConfig(BusKind.SOCKETCAN, VCAN_CHANNEL)))
    udp = _summary(*latency_ms(BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, free_udp_port())))
    out.write_text(json.dumps({"socketcan": vcan, "udp_multicast": udp}))
    return 0


def _load() -> str:
    return f"load average {os.getloadavg()[0]:.1f}"


def _time_make(extra: list[str]) -> tuple[float, str, tuple[float, float] | None]:
    """Wall time of `make test-vcan` (it must pass), its host load, and the guest's (boot, job) s."""
    load = _load()
    t0 = time.monotonic()
    done = subprocess.run(
        ["make", "test-vcan", *extra], cwd=ROOT, capture_output=True, text=True, check=False
    )
    wall = time.monotonic() - t0
    if done.returncode != 0:
        raise RuntimeError(
            f"make test-vcan {' '.join(extra)} failed:\n{done.stdout[-3000:]}\n{done.stderr[-2000:]}"
        )
    m = _GUEST_LINE.search(done.stdout)
    return wall, load, (float(m[1]), float(m[2])) if m else None


def run() -> list[Figure]:
    figures: list[Figure] = []
    missing = vcan_image.missing_host_packages()
    (ROOT / ".cache").mkdir(exist_ok=True)  # a fresh clone has none yet
    cold_cache = Path(tempfile.mkdtemp(prefix="vcan-cold-", dir=ROOT / ".cache"))
    try:
        cold, load, _ = _time_make([f"VCAN_CACHE={cold_cache}"])
    finally:
        shutil.rmtree(cold_cache, ignore_errors=True)
    what = f"installing {' '.join(missing)} from Debian, " if missing else "host packages already installed; "
    figures.append(
        Figure(
            "make test-vcan from nothing",
            cold,
            "s",
            "",
            None,
            f"{what}kernel download, unpack, initramfs, boot, tests/vcan ({load})",
        )
    )
    vcan_image.ensure_image(ROOT / ".cache" / "vcan")
    warm, load, guest = _time_make([])
    figures.append(
        Figure(
            "make test-vcan, warm cache",
            warm,
            "s",
            f"<= {WARM_TARGET_S:.0f} s",
            warm <= WARM_TARGET_S,
            f"host reference run, boot, the whole tests/vcan suite in the guest, power-off ({load})",
        )
    )
    if guest is not None:
        figures.append(
            Figure(
                "guest boot to job",
                guest[0],
                "s",
                "",
                None,
                "kernel, modules, 9p root and overlay, vcan0 up (guest uptime at job start)",
            )
        )
        figures.append(
            Figure("guest job (tests/vcan)", guest[1], "s", "", None, "pytest in the guest, emulated")
        )

    cache = ROOT / ".cache" / "vcan"
    img = vcan_image.ensure_image(cache)
    run_dir = vcan_run.new_run_dir(cache)
    vcan_run.precompile()
    outcome = vcan_run.run_vm(
        ".venv/bin/python -m bench.bench_vcan --latency /run/obfn-vcan/latency.json",
        run_dir,
        img,
        vcan_run.VmConfig(),
    )
    if not outcome.verdict.ok:
        raise RuntimeError(f"the latency run in the guest failed: {outcome.message}")
    inside = json.loads((run_dir / "latency.json").read_text())
    outside = _summary(*latency_ms(BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, free_udp_port())))
    emulated = "inside the VM (software-emulated CPU, not real time)"
    for label, where, result in (
        ("socketcan vcan0, guest", emulated, inside["socketcan"]),
        ("udp_multicast, guest", emulated, inside["udp_multicast"]),
        ("udp_multicast, host", "on the host, for comparison", outside),
    ):
        for q in ("p50", "p99"):
            figures.append(
                Figure(
                    f"command-to-ESC latency {q}, {label}",
                    result[f"{q}_ms"],
                    "ms",
                    "",
                    None,
                    f"{RATE_HZ:g} Hz for {SECONDS:g} s, {result['n']} commands, {result['lost']} lost; "
                    f"{where}",
                )
            )
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="the guest side of bench_vcan")
    parser.add_argument("--latency", type=Path, required=True, help="write the guest's latencies here (JSON)")
    return guest_main(parser.parse_args(argv).latency)


if __name__ == "__main__":
    raise SystemExit(main())
