"""Four vehicles in lockstep on one machine (issue 20): wall time of scenarios/fleet/four_vehicles.toml.

The real thing: four plants and four autopilots as eight processes, each vehicle on its own CAN bus
and sensor link, all held at the same frames by the runner (one ground-station link per vehicle),
each flying the paper's spiral to its own target, vehicle 3 with a 50 % loss of T-1. The scenario's
[isolation] flies it a second time without that fault and compares the other three vehicles' truth
records bit for bit: the wall time covers both flights, set-up included. The host's load
(/proc/loadavg, 1 min) is recorded beside it: on a shared two-core machine it is most of the figure.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from bench.harness import Figure
from sil_plant.scenarios.scenario_file import load_suite_scenario
from sil_plant.scenarios.scenario_runner import run_scenario

TITLE = "Four vehicles in lockstep, one faulted, isolation checked (issue 20)"
SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "fleet" / "four_vehicles.toml"


def run() -> list[Figure]:
    sc = load_suite_scenario(SCENARIO)
    n = len(sc.fleet())
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench-swarm-") as tmp:
        t0 = time.perf_counter()
        result = run_scenario(sc, Path(tmp) / sc.name)
        wall = time.perf_counter() - t0
    load1 = os.getloadavg()[0]
    isolated = [c for c in result.checks if c.label.startswith("isolation:")]
    return [
        Figure(
            f"{n} vehicles, two flights of {sc.run.duration_s:g} s (with and without the fault): wall time",
            wall,
            "s",
            "",
            None,
            f"{n} vehicles x {sc.run.duration_s:g} s at {sc.run.rate_hz:g} Hz, flown twice, set-up included; "
            f"load (1 min) {load0:.1f} before, {load1:.1f} after",
        ),
        Figure(
            "vehicle-seconds simulated per wall second",
            2 * n * result.t_end / wall,
            "x",
            "",
            None,
            "both flights' simulated seconds summed over the vehicles, per wall second",
        ),
        Figure(
            "scenario checks passed (isolation included)",
            float(result.passed),
            "1 if all",
            "all",
            result.passed and len(isolated) == n,
            f"{sum(c.passed for c in result.checks)}/{len(result.checks)} checks, {len(isolated)} isolation checks",
        ),
    ]
