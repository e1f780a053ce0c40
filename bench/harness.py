"""Benchmark harness: figures into bench/results.json, rendered as BENCHMARKS.md.

A benchmark module `bench/bench_NAME.py` defines:
    TITLE: str                      # what it measures, e.g. "Plant step (issue 2)"
    def run() -> list[Figure]: ...  # measures and returns its figures
`python -m bench.run [NAME ...]` runs all (or the named) modules and merges their figures into
results.json, keyed by module name, so a partial run keeps the others' figures.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
RESULTS = BENCH_DIR / "results.json"
REPORT = BENCH_DIR.parent / "BENCHMARKS.md"


@dataclass(frozen=True)
class Figure:
    name: str
    value: float
    unit: str
    target: str = ""  # the goal, e.g. "<= 100 µs"; "" if none
    met: bool | None = None  # None when there is no target
    meaning: str = ""  # one sentence: what the number is


def sil_flags(realtime: bool, rate_hz: float, sensors: str, *more: str) -> list[str]:
    """The flags obfn-plant and obfn-autopilot share for one two-process run: the timing, loop
    rate and sensor suite, and a sensor-link and udp_multicast CAN port of its own."""
    from thruster_bus.bus import free_udp_port

    return [
        "--realtime" if realtime else "--lockstep",
        "--rate",
        str(rate_hz),
        "--sensors",
        sensors,
        "--sensor-port",
        str(free_udp_port()),
        "--can-interface",
        "udp_multicast",
        "--can-port",
        str(free_udp_port()),
        *more,
    ]


def machine() -> dict[str, str]:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": str(os.cpu_count()),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
    }


def _git_rev() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            cwd=BENCH_DIR,
            check=False,
        ).stdout.strip()
    except OSError:
        return ""


def load() -> dict:
    if RESULTS.exists():
        return json.loads(RESULTS.read_text())
    return {"benchmarks": {}}


def record(module: str, title: str, figures: list[Figure], command: str) -> dict:
    data = load()
    data["benchmarks"][module] = {
        "title": title,
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "commit": _git_rev(),
        "machine": machine(),
        "command": command,
        "figures": [asdict(f) for f in figures],
    }
    tmp = RESULTS.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2, ensure_ascii=False) + "\n")
    tmp.replace(RESULTS)
    return data


def _fmt(v: float) -> str:
    if v == 0 or 0.01 <= abs(v) < 1e6:
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return f"{v:.3e}"


def render(data: dict) -> str:
    lines = [
        "# Benchmarks",
        "",
        "Made by `make bench` (`python -m bench.run`), which writes `bench/results.json` and this file.",
        "Each section names the machine, the date and the command that made its figures;",
        "'met' compares a figure with the goal its issue names.",
        "",
        "Read the tail figures (p99, max, overruns) with this machine in mind: a 2-core VM whose host",
        "stalls every process, SCHED_FIFO or not, for 10-200 ms, at times several a second. A 400 Hz loop",
        "that does nothing has a jitter p99 of 0.8 to 9.7 ms here from one run to the next",
        "(bench_robustness, bench_load: 'empty loop'), so a p99 target below that cannot be shown on",
        "this host, and two runs of the same condition can differ by more than 10 %. Medians and",
        "CPU-time figures are not affected that way.",
        "",
    ]
    for _module, entry in sorted(data["benchmarks"].items()):
        m = entry["machine"]
        lines += [
            f"## {entry['title']}",
            "",
            f"`{entry['command']}` — {entry['date']}, commit {entry['commit'] or '?'}; "
            f"{m['cpu']}, {m['cores']} cores, Python {m['python']}.",
            "",
            "| figure | value | unit | target | met | meaning |",
            "|---|---|---|---|---|---|",
        ]
        for f in entry["figures"]:
            met = "" if f["met"] is None else ("yes" if f["met"] else "**no**")
            lines.append(
                f"| {f['name']} | {_fmt(f['value'])} | {f['unit']} | {f['target']} | {met} | {f['meaning']} |"
            )
        lines.append("")
    return "\n".join(lines)


def write_report(data: dict) -> None:
    REPORT.write_text(render(data))


def finish_sil_pair(
    plant: subprocess.Popen, ap: subprocess.Popen, plant_timeout_s: float, ap_timeout_s: float
) -> tuple[str, str]:
    """Wait for a benchmark's plant, then its autopilot; kill whichever is left on the way out.
    Their outputs, or RuntimeError with both when either failed."""
    try:
        out_plant, _ = plant.communicate(timeout=plant_timeout_s)
        out_ap, _ = ap.communicate(timeout=ap_timeout_s)
        if plant.returncode or ap.returncode:
            raise RuntimeError(f"SIL run failed:\n{out_plant}\n{out_ap}")
    finally:
        for p in (ap, plant):
            if p.poll() is None:
                p.kill()
                p.communicate()
    return out_plant, out_ap
