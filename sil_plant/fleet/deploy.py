"""`obfn-sil fleet --grid RxC --spacing M [--targets FILE.csv] --duration S [--fault-rate P]
[--sensors perfect|default] [--workers N] [--scheduler ADDRESS] --out DIR`: a survey deployment
flown through the batched kernel (issue 18), split into `--workers` batches of at least
MIN_NODES_PER_WORKER nodes flown in parallel on Dask (a local cluster, or `--scheduler`'s); the
result does not depend on the split.

Targets: an R x C grid of seabed points `--spacing` metres apart, centred under the drop point
(`--drop X,Y,Z`, NED), at `--depth` metres; or the rows (x, y, z) of a CSV with those headers.
Each node flies its own spiral to its target: the paper's helix (radius 2 m, ω = −0.1 rad/s,
heading fixed) descending from the drop depth to the target's depth over the flight's duration and
ending exactly over the target, so its centre is set back from the target by the radius (the node
is released at its spiral's start, 2 cm off it, on its glide, as in the campaign). Faults: each
node independently with probability `--fault-rate`, an abrupt (eq. 32) or incipient (eq. 33) 50 %
loss of a random thruster at a random time in the middle 60 % of the flight (`--seed` seeds the
draws and each node's own plant seed). All nodes fly together through the batched kernel in the
realistic loop (50 ms thruster lag, one tick of state delay), perfect sensors. `--sensors default`:
each node's IMU, compass, depth, DVL and USBL through its own navigation filter, no extra tick of
delay (the estimate's age is the sensors'), judged on its truth against ρ∞ = 3σ of the filter
(`campaign.NAV_RHO_INF`, engaged at 15 s); the filter is not batched, so these nodes fly one at a
time (sil_plant/fleet/scalar.py, about a millisecond per node-tick), one node per task.

Writes DIR/nodes.csv (node, target_x, target_y, target_z, landed_error_m, violations, rearms,
fault, fault_thruster, fault_onset_s, fault_detected, detection_s, false_alarm, energy_J, held,
nav_error_m: the filter's position error at the end, default sensors only),
DIR/summary.json and the figures: landing_error_map.png (each target coloured by its landed error,
circled where the node lost its funnel), error_cdf.png, funnel_lost.png (violations per node over
the grid).

fault_detected: the vehicle's own ESC health monitor (`detect.FaultWatch`: thruster_bus.health's
HealthMonitor fed the commands and the ESC Status the node's autopilot would get) flagged the
faulted thruster after its onset (1) or not (0; always 0 for a healthy node); detection_s: onset
to flag; false_alarm: another thruster flagged. `--no-detect` leaves the three empty (the Status
rounds, 8 per node per 50 ms, are judged compiled: ~0.3 ms a tick at 1000 nodes, ~3 % of it).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from autopilot.guidance.helix import Helix
from sil_plant.experiments.campaign import LOOPS
from sil_plant.fleet.kernel import FleetConfig, FleetKernel, FleetResult, VehicleSpec
from sil_plant.fleet.scalar import fly_vehicles
from sil_plant.world.thrusters import FaultKind

RADIUS_M = 2.0
RATE_RAD_S = -0.1


def grid_targets(
    rows: int, cols: int, spacing: float, drop: tuple[float, float, float], depth: float
) -> np.ndarray:
    """(R·C, 3) targets, row-major, centred under the drop point."""
    xs = drop[0] + (np.arange(rows) - 0.5 * (rows - 1)) * spacing
    ys = drop[1] + (np.arange(cols) - 0.5 * (cols - 1)) * spacing
    return np.array([(x, y, depth) for x in xs for y in ys], dtype=float)


def read_targets(path: str | Path) -> np.ndarray:
    with open(path, newline="") as f:
        rows = [(float(r["x"]), float(r["y"]), float(r["z"])) for r in csv.DictReader(f)]
    if not rows:
        raise ValueError(f"{path}: no targets (a CSV with columns x, y, z)")
    return np.array(rows)


def spiral_to(target: np.ndarray, drop_z: float, duration_s: float) -> Helix:
    """The paper's helix, descending from drop_z to the target's depth in duration_s, ending over it."""
    phase = 0.5 * math.pi
    end = phase + RATE_RAD_S * duration_s
    return Helix(
        centre_north_m=float(target[0] - RADIUS_M * math.cos(end)),
        centre_east_m=float(target[1] - RADIUS_M * math.sin(end)),
        radius_m=RADIUS_M,
        rate_rad_s=RATE_RAD_S,
        phase_rad=phase,
        start_depth_m=float(drop_z),
        descent_rate_m_s=float((target[2] - drop_z) / duration_s),
        duration_s=float(duration_s),
    )


def plan(
    targets: np.ndarray, drop_z: float, duration_s: float, fault_rate: float, seed: int
) -> list[VehicleSpec]:
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    vehicles = []
    for n, tgt in enumerate(targets):
        faulty = rng.random() < fault_rate
        kind = FaultKind(rng.choice([FaultKind.ABRUPT, FaultKind.INCIPIENT])) if faulty else FaultKind.NONE
        thruster = int(rng.integers(8))
        onset = float(rng.uniform(0.2, 0.8) * duration_s)
        node_seed = int(np.random.SeedSequence(seed, spawn_key=(n,)).generate_state(1)[0])
        vehicles.append(
            VehicleSpec(
                seed=node_seed,
                fault_kind=kind,
                fault_thruster=thruster,
                fault_onset_s=onset if faulty else math.inf,
                fault_loss=0.5,
                helix=spiral_to(tgt, drop_z, duration_s),
            )
        )
    return vehicles


def _figures(
    out: Path, targets: np.ndarray, landed: np.ndarray, lost: np.ndarray, violations: np.ndarray
) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    fig, ax = plt.subplots(figsize=(6, 5))
    sc = ax.scatter(targets[:, 1], targets[:, 0], c=landed * 1e3, cmap="viridis", s=60)
    if lost.any():
        ax.scatter(
            targets[lost, 1],
            targets[lost, 0],
            s=160,
            facecolors="none",
            edgecolors="red",
            label="funnel lost",
        )
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), frameon=False)
    fig.colorbar(sc, ax=ax, label="landed error (mm)")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("Landing error over the survey grid")
    ax.set_aspect("equal", adjustable="datalim")
    fig.tight_layout()
    fig.savefig(out / "landing_error_map.png", dpi=110)
    plt.close(fig)
    names.append("landing_error_map.png")

    fig, ax = plt.subplots(figsize=(6, 4))
    x = np.sort(landed * 1e3)
    ax.step(x, np.arange(1, x.size + 1) / x.size, where="post")
    ax.set_xlabel("landed error (mm)")
    ax.set_ylabel("fraction of nodes")
    ax.set_title("Landing error CDF")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "error_cdf.png", dpi=110)
    plt.close(fig)
    names.append("error_cdf.png")

    fig, ax = plt.subplots(figsize=(6, 5))
    sc = ax.scatter(
        targets[:, 1], targets[:, 0], c=np.log10(1 + violations), cmap="Reds", s=60, edgecolors="k"
    )
    fig.colorbar(sc, ax=ax, label="log10(1 + violations)")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"Nodes that lost their funnel: {int(lost.sum())} of {lost.size}")
    ax.set_aspect("equal", adjustable="datalim")
    fig.tight_layout()
    fig.savefig(out / "funnel_lost.png", dpi=110)
    plt.close(fig)
    names.append("funnel_lost.png")
    return names


def deployment_config(duration_s: float, detect: bool = True, sensors: str = "perfect") -> FleetConfig:
    """The realistic loop every node flies: 50 ms thruster lag and one tick of state delay with
    perfect sensors; with the default sensors the estimate's own age instead of that tick."""
    loop = LOOPS["realistic"]
    delay = loop.delay_ticks if sensors == "perfect" else 0
    return FleetConfig(
        duration_s=duration_s, lag_s=loop.lag_s, delay_ticks=delay, detect=detect, sensors=sensors
    )


def fly_deployment(
    vehicles: list[VehicleSpec], duration_s: float, detect: bool = True, sensors: str = "perfect"
):
    """The nodes through the batched kernel, or one at a time where it does not fly their loop."""
    cfg = deployment_config(duration_s, detect, sensors)
    return FleetKernel(vehicles, cfg).run() if cfg.batched else fly_vehicles(vehicles, cfg)


MIN_NODES_PER_WORKER = 100  # smaller batches fly in process: a worker's start-up would cost more
# one vehicle at a time (the default sensors) costs a single vehicle's loop: a node is worth a task
MIN_NODES_PER_WORKER_SCALAR = 1


def fly_batches(
    vehicles: list[VehicleSpec],
    duration_s: float,
    detect: bool,
    workers: int,
    scheduler: str | None = None,
    min_per_worker: int | None = None,
    sensors: str = "perfect",
) -> FleetResult:
    """The deployment split into consecutive batches, one Dask task each (an embedded LocalCluster
    of `workers` processes, or the cluster at `scheduler`), merged in order. Vehicles do not
    interact and each flies bit for bit as it would alone (tests/test_fleet_kernel.py), so the
    result is the one-batch result whatever the split. One batch without a scheduler: in process."""
    if min_per_worker is None:
        batched = deployment_config(duration_s, detect, sensors).batched
        min_per_worker = MIN_NODES_PER_WORKER if batched else MIN_NODES_PER_WORKER_SCALAR
    n = max(1, min(workers, len(vehicles) // max(min_per_worker, 1)))
    if n == 1 and scheduler is None:
        return fly_deployment(vehicles, duration_s, detect, sensors)
    from sil_plant.fleet.montecarlo import _client

    bounds = [len(vehicles) * k // n for k in range(n + 1)]
    with _client(n, scheduler) as client:
        futures = [
            client.submit(fly_deployment, vehicles[a:b], duration_s, detect, sensors, pure=False)
            for a, b in itertools.pairwise(bounds)
        ]
        return FleetResult.concat(client.gather(futures))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--grid", default="10x10", help="rows x columns of targets, e.g. 10x10")
    p.add_argument("--spacing", type=float, default=5.0, help="grid spacing (m)")
    p.add_argument(
        "--targets", default=None, help="CSV of targets (columns x, y, z; NED, m) instead of --grid"
    )
    p.add_argument("--drop", default="0,0,0", help="drop point X,Y,Z (NED, m)")
    p.add_argument("--depth", type=float, default=30.0, help="target depth for --grid (m)")
    p.add_argument("--duration", type=float, default=60.0, help="flight time to the targets (s)")
    p.add_argument(
        "--fault-rate", type=float, default=0.1, help="probability that a node has a thruster fault"
    )
    p.add_argument("--sensors", default="perfect", choices=("perfect", "default"))
    p.add_argument(
        "--scheduler", default=None, help="fly the batches on this Dask scheduler (tcp://host:8786)"
    )
    p.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help=f"batches flown in parallel by a local Dask cluster (at least {MIN_NODES_PER_WORKER} nodes each)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--no-detect", dest="detect", action="store_false", help="skip the ESC fault detector (faster)"
    )
    p.add_argument("--out", required=True)


def main(args: argparse.Namespace) -> int:
    try:
        drop = tuple(float(v) for v in args.drop.split(","))
        if len(drop) != 3:
            raise ValueError("--drop takes X,Y,Z")
        if args.targets:
            targets = read_targets(args.targets)
        else:
            r, c = (int(v) for v in args.grid.lower().split("x"))
            if r < 1 or c < 1:
                raise ValueError("--grid needs positive rows and columns")
            targets = grid_targets(r, c, args.spacing, drop, args.depth)
        if not 0.0 <= args.fault_rate <= 1.0:
            raise ValueError("--fault-rate is a probability")
        if not args.duration > 0:
            raise ValueError("--duration must be positive")
    except (OSError, ValueError, KeyError) as exc:
        print(f"obfn-sil fleet: {exc}", file=sys.stderr)
        return 2
    vehicles = plan(targets, drop[2], args.duration, args.fault_rate, args.seed)
    t0 = time.perf_counter()
    res = fly_batches(
        vehicles, args.duration, args.detect, args.workers, args.scheduler, sensors=args.sensors
    )
    wall = time.perf_counter() - t0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    landed = np.linalg.norm(res.final_error[:, :3], axis=1)
    violations = res.violations
    lost = violations > 0
    with open(out / "nodes.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "node",
                "target_x",
                "target_y",
                "target_z",
                "landed_error_m",
                "violations",
                "rearms",
                "fault",
                "fault_thruster",
                "fault_onset_s",
                "fault_detected",
                "detection_s",
                "false_alarm",
                "energy_J",
                "held",
                "nav_error_m",
            ]
        )
        detected, delays, alarms = res.fault_detected, res.detection_delay_s, res.false_alarm
        for n, (v, tgt) in enumerate(zip(vehicles, targets)):
            faulty = v.fault_kind is not FaultKind.NONE
            det: list[str | int] = ["", "", ""]
            if detected is not None and delays is not None and alarms is not None:
                delay = float(delays[n])
                det = [int(detected[n]), f"{delay:.4f}" if math.isfinite(delay) else "", int(alarms[n])]
            w.writerow(
                [
                    n,
                    f"{tgt[0]:.3f}",
                    f"{tgt[1]:.3f}",
                    f"{tgt[2]:.3f}",
                    f"{landed[n]:.6g}",
                    int(violations[n]),
                    int(res.rearms[n]),
                    v.fault_kind.name.lower() if faulty else "none",
                    v.fault_thruster + 1 if faulty else "",
                    f"{v.fault_onset_s:.3f}" if faulty else "",
                    *det,
                    f"{res.energy_J[n]:.1f}",
                    int(not lost[n]),
                    "" if res.nav_error_m is None else f"{res.nav_error_m[n]:.6g}",
                ]
            )
    figures = _figures(out, targets, landed, lost, violations)
    faulty_nodes = np.array([v.fault_kind is not FaultKind.NONE for v in vehicles])
    summary = {
        "nodes": len(vehicles),
        "duration_s": args.duration,
        "loop": "realistic",
        "sensors": args.sensors,
        "engine": "kernel"
        if deployment_config(args.duration, args.detect, args.sensors).batched
        else "scalar",
        "wall_s": wall,
        "faulty_nodes": int(faulty_nodes.sum()),
        "held": int((~lost).sum()),
        "held_faulty": int((~lost & faulty_nodes).sum()),
        "landed_error_m": {
            "median": float(np.median(landed)),
            "p95": float(np.percentile(landed, 95)),
            "max": float(landed.max()),
        },
        "energy_J_mean": float(res.energy_J.mean()),
        "fault_detected": None if detected is None else int((detected & faulty_nodes).sum()),
        "false_alarms": None if alarms is None else int(alarms.sum()),
        "figures": figures,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(
        f"{len(vehicles)} nodes, {args.duration:g} s in {wall:.1f} s wall: {summary['held']} held their funnel "
        f"({summary['faulty_nodes']} with a fault); landed error median {summary['landed_error_m']['median'] * 1e3:.2f} mm, "
        f"max {summary['landed_error_m']['max'] * 1e3:.2f} mm -> {out}"
    )
    return 0
