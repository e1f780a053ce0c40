"""The batched kernel against the single-vehicle loop (issue 18): vehicle-ticks per second on one
core, time per vehicle-tick and peak memory, B = 1, 16, 256, 1024, 4096 (the linear-scaling table),
perfect sensors, realistic loop (50 ms lag, 1 tick of delay); and the 1000-node deployment.

Each measurement runs in a fresh interpreter of its own (one process at a time, so one core):
the single-vehicle loop is `campaign.fly` (the vehicle's `Pipeline` and the scalar `Plant`),
flown before and after the kernel runs and averaged, so both see the same machine load; the
kernel flies B vehicles (seeds 0..B−1, the paper's abrupt fault on T-1 at 30 s, so not within
these short flights) for `SIM_S` of simulated time at 400 Hz. Peak RSS is the child's
ru_maxrss (interpreter, numpy and scipy included: B = 1 gives the baseline).

The 1000-node figure against issue 18's target is the command itself, timed whole:
`obfn-sil fleet --grid 25x40 --spacing 5 --duration 60 --workers 2` (deploy.plan: 60 s spirals
to the grid, 10 % faulted, the ESC fault detector on; two Dask worker processes, one per core;
start-up, the cluster, the flight, nodes.csv and the figures included), with the CPU time of all
its processes and the share of the host's CPU time the hypervisor stole meanwhile (/proc/stat):
on this shared VM the wall includes the steal, the CPU time does not. Beside it, the same batch
in one process stepped for `NODE_TICKS` ticks after a first one (numba's cache loaded) and
extrapolated to the 24 001 ticks of 60 s at 400 Hz: without the ESC fault detector and, over
`DETECT_TICKS`, with it (`detect.FaultWatch`, what `fault_detected` costs).

The default sensors and the navigation filter are not batched: `sil_plant.fleet.scalar` flies
such nodes one at a time through `campaign.fly`; its vehicle-ticks per second over the single-vehicle
loop's (perfect sensors) is the figure against issue 18's ≥ 30× target for the filter.

Where healthy nodes lose the funnel: the grid's first `SATURATION_NODES` nodes flown 60 s without
faults, the allocator's saturation flag read every tick; for each node that lost the declared
funnel, the time from its last saturated tick to its first violation.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

import numpy as np

from bench.harness import Figure

TITLE = "Fleet: batched kernel vs the single-vehicle loop (issue 18)"
SIM_S = 2.0
SIZES = (1, 16, 256, 1024, 4096)
NODE_TICKS = 800
DETECT_TICKS = NODE_TICKS  # the Status round compiled (health_compiled): as cheap to measure as without
FULL_TICKS = 24001  # 60 s at 400 Hz
DEPLOYMENT = ("--grid", "25x40", "--spacing", "5", "--duration", "60", "--workers", "2")
TARGET = 100.0

_SINGLE = """
import json, resource, time
from sil_plant.experiments import campaign
from sil_plant.experiments.campaign import LOOPS, PaperCase, RunSpec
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


_NAV = """
import json, time
from sil_plant.fleet.kernel import FleetConfig, VehicleSpec
from sil_plant.fleet.scalar import fly_vehicles
cfg = FleetConfig(duration_s={sim}, delay_ticks=0, sensors="default")
vehicles = [VehicleSpec(seed=s) for s in range({B})]
t0 = time.perf_counter(); fly_vehicles(vehicles, cfg); wall = time.perf_counter() - t0
n = round(cfg.duration_s * cfg.loop_rate_hz) + 1
print(json.dumps({{"rate": {B} * n / wall, "wall": wall}}))
"""
NAV_SIM_S = 5.0
NAV_B = 2
NAV_TARGET = 30.0


_NODES = """
import json, resource, time
from sil_plant.experiments.campaign import LOOPS
from sil_plant.fleet import deploy
from sil_plant.fleet.kernel import FleetConfig, FleetKernel
loop = LOOPS["realistic"]
vehicles = deploy.plan(deploy.grid_targets(25, 40, 5.0, (0.0, 0.0, 0.0), 30.0), 0.0, 60.0, 0.1, 0)
cfg = FleetConfig(duration_s=60.0, lag_s=loop.lag_s, delay_ticks=loop.delay_ticks, detect={detect})
k = FleetKernel(vehicles, cfg)
k.step()
t0 = time.perf_counter(); c0 = time.process_time()
for _ in range({ticks}):
    k.step()
wall = time.perf_counter() - t0; cpu = time.process_time() - c0
print(json.dumps({{"wall_tick": wall / {ticks}, "cpu_tick": cpu / {ticks},
                  "rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}}))
"""


def _child(code: str) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


_SATURATION = """
import json
import numpy as np
from sil_plant.experiments.campaign import LOOPS
from sil_plant.fleet import deploy
from sil_plant.fleet.kernel import FleetConfig, FleetKernel
loop = LOOPS["realistic"]
vehicles = deploy.plan(deploy.grid_targets(25, 40, 5.0, (0.0, 0.0, 0.0), 30.0), 0.0, 60.0, 0.0, 0)[:{n}]
k = FleetKernel(vehicles, FleetConfig(duration_s=60.0, lag_s=loop.lag_s, delay_ticks=loop.delay_ticks))
last_sat = np.full(k.B, -np.inf)
lag = np.full(k.B, np.nan)
speed = np.zeros(k.B)
prev = k.sat_ticks.copy()
while k.tick < k.n_ticks:
    k.step()
    t = (k.tick - 1) * k.dt
    last_sat = np.where(k.sat_ticks != prev, t, last_sat)
    prev = k.sat_ticks.copy()
    speed = np.maximum(speed, np.abs(k.speed))
    first = np.fmin(k.first_out, k.first_rearm)
    new = np.isfinite(first) & np.isnan(lag)
    lag[new] = first[new] - last_sat[new]
lost = np.isfinite(lag)
print(json.dumps({{"n": k.B, "lost": int(lost.sum()), "lags": sorted(lag[lost].tolist()),
                  "speed_max": float(speed.max()), "speed_p50": float(np.median(speed))}}))
"""
SATURATION_NODES = 120


_DEPLOY = """
import json, resource, subprocess, sys, time
argv = json.loads(sys.argv[1])
t0 = time.perf_counter()
done = subprocess.run(argv, capture_output=True, text=True, check=True)
wall = time.perf_counter() - t0
use = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"wall": wall, "rss_kib": use.ru_maxrss, "cpu": use.ru_utime + use.ru_stime,
                  "summary": done.stdout.strip().splitlines()[-1]}))
"""


def _cpu_times() -> list[int]:
    """The host's CPU time counters, all CPUs (/proc/stat: user nice system idle iowait irq softirq
    steal ...), in clock ticks."""
    with open("/proc/stat") as f:
        return [int(v) for v in f.readline().split()[1:9]]


def _steal_share(before: list[int], after: list[int]) -> float:
    """The share of the CPUs' time the hypervisor gave to others between two `_cpu_times`."""
    delta = [b - a for a, b in zip(before, after)]
    return delta[7] / max(sum(delta), 1)


def _deployment() -> dict:
    """The 1000-node command run whole, from a child of its own so that no other process's peak
    counts: wall s, peak RSS KiB of its largest process, CPU s of all its processes, its summary
    line, and the share of the host's CPU time stolen by the hypervisor meanwhile."""
    before = _cpu_times()
    with tempfile.TemporaryDirectory() as out:
        argv = [sys.executable, "-m", "sil_plant.sil_cli", "fleet", *DEPLOYMENT, "--out", out]
        done = subprocess.run(
            [sys.executable, "-c", _DEPLOY, json.dumps(argv)],
            capture_output=True,
            text=True,
            check=True,
        )
    r = json.loads(done.stdout.strip().splitlines()[-1])
    r["steal"] = _steal_share(before, _cpu_times())
    return r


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
        figures.append(
            Figure(
                f"kernel B = {B} time per vehicle-tick",
                1e6 / r["rate"],
                "µs",
                meaning="wall time of the flight over B x ticks: flat in B is linear scaling in time",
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
    nav = _child(_NAV.format(sim=NAV_SIM_S, B=NAV_B))
    nav_speedup = nav["rate"] / single
    figures.append(
        Figure(
            "default sensors and navigation filter, one vehicle at a time: speed-up",
            nav_speedup,
            "x",
            target=f">= {NAV_TARGET:g}x",
            met=nav_speedup >= NAV_TARGET,
            meaning=f"sil_plant.fleet.scalar ({NAV_B} vehicles, {NAV_SIM_S:g} s each: "
            f"{nav['rate']:.0f} vehicle-ticks/s, {1e6 / nav['rate']:.0f} µs each) over the single-vehicle "
            "loop with perfect sensors above: the filter is not batched, so a node costs a single vehicle's loop",
        )
    )
    deployed = _deployment()
    wall, rss, summary = deployed["wall"], deployed["rss_kib"] / 1024.0, deployed["summary"]
    load_cmd = _load()
    figures.append(
        Figure(
            "obfn-sil fleet, 1000 nodes, 60 s at 400 Hz: wall",
            wall,
            "s",
            target="<= 90 s",
            met=wall <= 90.0,
            meaning=f"`obfn-sil fleet {' '.join(DEPLOYMENT)}` timed whole (start-up, cluster, flight, "
            f"files); it printed: {summary}; loadavg {load_after} → {load_cmd}",
        )
    )
    figures.append(
        Figure(
            "obfn-sil fleet, 1000 nodes: CPU time of its processes",
            deployed["cpu"],
            "s",
            meaning=f"user + system of the command and every process it started (the two workers); half of "
            f"it, {deployed['cpu'] / 2:.0f} s, is the wall two whole cores kept busy would take",
        )
    )
    figures.append(
        Figure(
            "obfn-sil fleet, 1000 nodes: CPU time stolen by the host",
            100.0 * deployed["steal"],
            "% of the CPUs' time",
            meaning="/proc/stat's steal over the run: time this VM's two vCPUs were ready but the hypervisor "
            "ran others; the wall above includes it, the CPU time does not",
        )
    )
    figures.append(
        Figure(
            "obfn-sil fleet, 1000 nodes: peak RSS of its largest process",
            rss,
            "MiB",
            target="<= 2048 MiB",
            met=rss <= 2048.0,
            meaning="ru_maxrss of the largest of its processes (each worker holds half the nodes)",
        )
    )
    sat = _child(_SATURATION.format(n=SATURATION_NODES))
    lags = np.asarray(sat["lags"])
    figures.append(
        Figure(
            "healthy nodes that lost the funnel",
            sat["lost"],
            f"of {sat['n']}",
            meaning=f"the first {sat['n']} nodes of the 25x40 grid flown 60 s without faults (perfect sensors, "
            f"realistic loop, 3.5 mm funnel); the current's largest speed per node: median "
            f"{sat['speed_p50']:.2f}, max {sat['speed_max']:.2f} m/s",
        )
    )
    figures.append(
        Figure(
            "lost funnels: last saturated tick to the first violation, max",
            float(lags.max() * 1e3) if lags.size else 0.0,
            "ms",
            meaning=f"per node that lost it, the time from the allocator's last saturated tick to its first "
            f"violation: {int((lags == 0).sum())} at a saturated tick, {int(((lags > 0) & (lags <= 0.005)).sum())} "
            f"within 5 ms, {int((lags > 0.005).sum())} later",
        )
    )
    nodes = _child(_NODES.format(detect=False, ticks=NODE_TICKS))
    detect = _child(_NODES.format(detect=True, ticks=DETECT_TICKS))
    load_end = _load()
    for name, r, ticks in (("", nodes, NODE_TICKS), (" with fault detection", detect, DETECT_TICKS)):
        projected = r["wall_tick"] * FULL_TICKS
        figures.append(
            Figure(
                f"1000 nodes, 60 s at 400 Hz{name}: projected wall",
                projected,
                "s",
                meaning=f"{ticks} ticks of the deployment's batch measured, x {FULL_TICKS} / {ticks}; one "
                f"process; cpu {r['cpu_tick'] * FULL_TICKS:.0f} s; loadavg {load_after} → {load_end}",
            )
        )
        figures.append(
            Figure(
                f"1000 nodes{name}: peak RSS",
                r["rss_kib"] / 1024.0,
                "MiB",
                meaning="whole process after those ticks (metrics streamed: no histories kept)",
            )
        )
    return figures
