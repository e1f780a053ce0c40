"""Wall time of `obfn-sil demo` and of each suite scenario over the full SIL (issue 8).

Every run is the real thing: plant and autopilot as two processes in lockstep, as fast as they go,
driven over MAVLink by the ground station. Wall time includes start-up (both interpreters, the
first heartbeat, the upload, arming); the speed-up is simulated seconds per wall second.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from bench.harness import Figure
from sil_plant.experiments.demo import run_demo
from sil_plant.scenarios.scenario_file import load_suite_scenario
from sil_plant.scenarios.scenario_runner import run_scenario

TITLE = "Demo and scenario suite over the full SIL (issue 8)"
SUITE = Path(__file__).resolve().parents[1] / "scenarios" / "suite"
DEMO_SPIRAL_S = 60.0
DEMO_TARGET_S = 300.0


def run() -> list[Figure]:
    figures: list[Figure] = []
    with tempfile.TemporaryDirectory(prefix="bench-demo-") as tmp:
        t0 = time.perf_counter()
        runs = run_demo(Path(tmp) / "demo", DEMO_SPIRAL_S, show_progress=False)
        wall = time.perf_counter() - t0
        simulated = sum(r.result.t_end for r in runs)
        figures.append(
            Figure(
                "demo wall time (PPATC + ATC)",
                wall,
                "s",
                f"<= {DEMO_TARGET_S:g} s",
                wall <= DEMO_TARGET_S,
                f"both runs of a {DEMO_SPIRAL_S:g} s spiral at 400 Hz with CAN logging, set-up included",
            )
        )
        figures.append(
            Figure(
                "demo speed-up over real time",
                simulated / wall,
                "x",
                "",
                None,
                "simulated seconds per wall second over the two demo runs, set-up included",
            )
        )
        total = 0.0
        for path in sorted(SUITE.glob("*.toml")):
            sc = load_suite_scenario(path)
            t1 = time.perf_counter()
            result = run_scenario(sc, Path(tmp) / sc.name)
            w = time.perf_counter() - t1
            total += w
            figures.append(
                Figure(
                    f"scenario {sc.name}",
                    w,
                    "s",
                    "",
                    None,
                    f"{sc.run.duration_s:g} s simulated at {sc.run.rate_hz:g} Hz, {result.speedup:.2f}x "
                    f"real time, {'passed' if result.passed else 'FAILED'}",
                )
            )
        figures.append(
            Figure(
                "suite wall time",
                total,
                "s",
                "<= 180 s",
                total <= 180.0,
                "every scenarios/suite file in turn, as CI runs them",
            )
        )
    return figures
