"""The batched kernel against the single-vehicle loop (issue 18): vehicle-ticks per second on one
core and peak memory, B = 1 to 4096, perfect sensors, realistic loop (50 ms lag, 1 tick of delay).

Each measurement runs in a fresh interpreter of its own (one process at a time, so one core):
the single-vehicle loop is `campaign.fly` (the vehicle's `Pipeline` and the scalar `Plant`),
flown before and after the kernel runs and averaged, so both see the same machine load; the
kernel flies B vehicles (seeds 0..B−1, the paper's abrupt fault on T-1 at 30 s, so not within
these short flights) for `SIM_S` of simulated time at 400 Hz. Peak RSS is the child's
ru_maxrss (interpreter, numpy and scipy included: B = 1 gives the baseline).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

from bench.harness import Figure

TITLE = "Fleet: batched kernel vs the single-vehicle loop (issue 18)"
SIM_S = 2.0
SIZES = (1, 64, 256, 1024, 4096)
TARGET = 100.0

_SINGLE = """
import json, resource, time
from sil_plant import campaign
from sil_plant.campaign import LOOPS, PaperCase, RunSpec
loop = LOOPS["realistic"]
spec = RunSpec.for_label("PPATC", PaperCase.ABRUPT, duration_s={sim}, lag_s=loop.lag_s, delay_ticks=loop.delay_ticks)
t0 = time.perf_counter(); campaign.fly(spec); wall = time.perf_counter() - t0
n = round(spec.duration_s * spec.loop_rate_hz) + 1
print(json.dumps({{"rate": n / wall, "rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}}))
"""

_FLEET = """
import json, resource, time
from sil_plant.fleet.kernel import FleetConfig, FleetKernel, VehicleSpec
k = FleetKernel([VehicleSpec(seed=s) for s in range({B})], FleetConfig(duration_s={sim}))
t0 = time.perf_counter(); k.run(); wall = time.perf_counter() - t0
print(json.dumps({{"rate": {B} * k.n_ticks / wall, "wall": wall,
                  "rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}}))
"""


def _child(code: str) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def _load() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def run() -> list[Figure]:
    load_before = _load()
    single_a = _child(_SINGLE.format(sim=SIM_S))
    fleet = {B: _child(_FLEET.format(B=B, sim=SIM_S)) for B in SIZES}
    single_b = _child(_SINGLE.format(sim=SIM_S))
    load_after = _load()
    single = 0.5 * (single_a["rate"] + single_b["rate"])
    figures = [
        Figure(
            "single-vehicle loop (campaign.fly)",
            single,
            "ticks/s",
            meaning=f"mean of a run before and after the kernel's; loadavg {load_before} → {load_after}",
        )
    ]
    base_rss = fleet[SIZES[0]]["rss_kib"]
    for B in SIZES:
        r = fleet[B]
        speedup = r["rate"] / single
        figures.append(
            Figure(
                f"kernel B = {B}",
                r["rate"],
                "vehicle-ticks/s",
                meaning=f"{speedup:.3g}x the single-vehicle loop; {SIM_S:g} s simulated in {r['wall']:.1f} s wall",
            )
        )
        figures.append(
            Figure(
                f"kernel B = {B} speed-up",
                speedup,
                "x",
                target=f">= {TARGET:g}x" if max(SIZES) == B else "",
                met=(speedup >= TARGET) if max(SIZES) == B else None,
                meaning="vehicle-ticks/s over the single-vehicle loop's ticks/s, one core",
            )
        )
        per = (r["rss_kib"] - base_rss) / max(B - 1, 1)
        figures.append(
            Figure(
                f"kernel B = {B} peak RSS",
                r["rss_kib"] / 1024.0,
                "MiB",
                meaning=f"whole process; {per:.3g} KiB per vehicle above B = 1"
                if B > 1
                else "whole process: the baseline",
            )
        )
    return figures
