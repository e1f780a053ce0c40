"""`obfn-sil montecarlo SPEC.toml [--workers N] [--scheduler ADDRESS] --out DIR` (issue 18).

A campaign over the product of fault type × thruster × onset × severity × current seed ×
model-error seed × controller (any subset; the others keep their defaults), or N random draws.
Runs are numbered in a fixed order (the product's, or the draw's index); run i's random choices
and its seeds come from `SeedSequence(seed, spawn_key=(i,))`, and the batched kernel gives a
vehicle the same result bit for bit whatever batch it flies in, so the results depend neither on
how runs are chunked nor on how many workers run them.

Tasks are chunks of `chunk_size` consecutive runs (one kernel batch per controller in the chunk;
PPATC and its ablations, ATC and the stock PID are batched; PID-matched, PPATC-paper and every run
with `sensors = "default"` fly `campaign.fly` one run at a time, sil_plant/fleet/scalar.py, with the
same seeds, fault and metrics: the `engine` column says which). The engine is Dask distributed: an
embedded `LocalCluster` (processes, one thread each, `--workers` of them) or the scheduler at
`--scheduler ADDRESS`; a worker lost mid-run has its chunk redone by the scheduler. The client
writes each finished chunk to DIR/chunks/NNNN.parquet (so workers need no shared file system) and
skips chunks already there on a re-run (resume); at the end DIR/runs.parquet (one row per run, every
yardstick metric) and DIR/summary.json (the probability of holding the declared funnel per
controller, per thruster and per fault onset, with Wilson 95 % intervals). `--workers 0` runs the
chunks in this process, without Dask.

Spec (TOML):

    [campaign]
    duration_s = 60.0        # per run
    loop = "realistic"       # or "ideal"
    gains = "abrupt"         # or "low-gain" (λ and K2 halved)
    chunk_size = 64
    seed = 2026              # the campaign's base seed
    sensors = "perfect"      # or "default": IMU, compass, depth, DVL, USBL through the navigation
                             # filter, judged on ρ∞ = 3σ of the filter (NAV_RHO_INF); ~1 ms a tick
    [grid]                   # any subset; a missing key keeps its default (first value shown)
    controller = ["PPATC", "PPATC-no-robust", "ATC"]
    fault = ["abrupt", "incipient", "off", "intermittent", "none"]
    thruster = [1, 2, 3]     # 1..8
    onset_s = [30.0]
    severity = [0.5]         # the loss k of eqs. (32)/(33)
    current_seed = [1, 2]    # default: drawn from the run's seed
    model_seed = [1, 2]      # default: drawn from the run's seed
    # or, instead of [grid]:
    [draws]
    n = 1000
    controller = ["PPATC"]   # lists are choices, {min, max} tables uniform ranges
    fault = ["abrupt", "incipient"]
    thruster = [1, 2, 3, 4, 5, 6, 7, 8]
    onset_s = {min = 5.0, max = 50.0}
    severity = {min = 0.2, max = 0.8}
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import itertools
import json
import math
import os
import sys
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from autopilot.pipeline import DOF_AXES  # x, y, z, roll, pitch, yaw: η's components
from sil_plant.experiments.campaign import LOOPS, SENSOR_MODES, PaperCase
from sil_plant.fleet.kernel import FAULT_KINDS, FleetConfig, FleetKernel, VehicleSpec
from sil_plant.fleet.scalar import fly_vehicles

GRID_KEYS = ("controller", "fault", "thruster", "onset_s", "severity", "current_seed", "model_seed")
DEFAULTS = {"controller": "PPATC", "fault": "abrupt", "thruster": 1, "onset_s": 30.0, "severity": 0.5}
Z95 = 1.959963984540054


@dataclass(frozen=True)
class Run:
    index: int
    controller: str
    fault: str
    thruster: int  # 1-based, as MAV_CMD_INJECT_FAILURE's instance
    onset_s: float
    severity: float
    current_seed: int
    model_seed: int


@dataclass(frozen=True)
class Campaign:
    duration_s: float = 60.0
    loop: str = "realistic"
    gains: str = "abrupt"
    chunk_size: int = 64
    seed: int = 0
    sensors: str = "perfect"  # or "default": the sensor suite through the navigation filter

    def fleet_config(self, label: str) -> FleetConfig:
        """The loop a run of `label` flies. Default sensors: no state delay on top of the sensors'
        own (`RunSpec`), the funnel declared from the filter's σ (`FleetConfig.run_spec`)."""
        loop = LOOPS[self.loop]
        return FleetConfig(
            duration_s=self.duration_s,
            lag_s=loop.lag_s,
            delay_ticks=0 if self.sensors == "default" else loop.delay_ticks,
            label=label,
            case=PaperCase(self.gains),
            sensors=self.sensors,
        )


def _run_seeds(base: int, index: int) -> tuple[np.random.Generator, int, int]:
    ss = np.random.SeedSequence(base, spawn_key=(index,))
    current, model = (int(v) for v in ss.generate_state(2, dtype=np.uint32))
    return np.random.default_rng(ss), current, model


def load_spec(path: str | Path) -> tuple[Campaign, list[Run]]:
    doc = tomllib.loads(Path(path).read_text())
    return parse_spec(doc)


def parse_spec(doc: dict) -> tuple[Campaign, list[Run]]:
    c = dict(doc.get("campaign", {}))
    unknown = set(c) - {"duration_s", "loop", "gains", "chunk_size", "seed", "sensors"}
    if unknown:
        raise ValueError(f"unknown [campaign] keys {sorted(unknown)}")
    camp = Campaign(**c)
    if camp.loop not in LOOPS:
        raise ValueError(f"loop must be one of {sorted(LOOPS)}, got {camp.loop!r}")
    if camp.sensors not in SENSOR_MODES:
        raise ValueError(f"sensors must be one of {SENSOR_MODES}, got {camp.sensors!r}")
    PaperCase(camp.gains)
    if camp.chunk_size < 1:
        raise ValueError("chunk_size must be at least 1")
    if ("grid" in doc) == ("draws" in doc):
        raise ValueError("a spec has either a [grid] or a [draws] table")
    runs = _grid(camp, doc["grid"]) if "grid" in doc else _draws(camp, doc["draws"])
    for r in runs:
        _check(r)
    return camp, runs


def _check(r: Run) -> None:
    if r.fault not in FAULT_KINDS:
        raise ValueError(f"fault must be one of {sorted(FAULT_KINDS)}, got {r.fault!r}")
    if not 1 <= r.thruster <= 8:
        raise ValueError(f"thruster must be 1..8, got {r.thruster!r}")
    if not 0.0 <= r.severity <= 1.0:
        raise ValueError(f"severity must lie in [0, 1], got {r.severity!r}")
    from sil_plant.experiments.campaign import CONTROLLER_LABELS

    if r.controller not in CONTROLLER_LABELS:
        raise ValueError(f"controller must be one of {CONTROLLER_LABELS}, got {r.controller!r}")


def _grid(camp: Campaign, grid: dict) -> list[Run]:
    unknown = set(grid) - set(GRID_KEYS)
    if unknown:
        raise ValueError(f"unknown [grid] keys {sorted(unknown)}")
    axes = []
    for key in GRID_KEYS:
        values = grid.get(key)
        if values is None:
            values = [DEFAULTS.get(key)]
        elif not isinstance(values, list) or not values:
            raise ValueError(f"[grid] {key} must be a non-empty list")
        axes.append(values)
    runs = []
    for i, combo in enumerate(itertools.product(*axes)):
        v = dict(zip(GRID_KEYS, combo))
        _, cur, mod = _run_seeds(camp.seed, i)
        runs.append(
            Run(
                i,
                str(v["controller"]),
                str(v["fault"]),
                int(v["thruster"]),
                float(v["onset_s"]),
                float(v["severity"]),
                cur if v["current_seed"] is None else int(v["current_seed"]),
                mod if v["model_seed"] is None else int(v["model_seed"]),
            )
        )
    return runs


def _draws(camp: Campaign, draws: dict) -> list[Run]:
    n = int(draws.get("n", 0))
    if n < 1:
        raise ValueError("[draws] n must be at least 1")
    runs = []
    for i in range(n):
        rng, cur, mod = _run_seeds(camp.seed, i)

        def pick(key, rng=rng):
            spec = draws.get(key, [DEFAULTS[key]])
            if isinstance(spec, dict):
                return float(rng.uniform(float(spec["min"]), float(spec["max"])))
            return spec[int(rng.integers(len(spec)))]

        runs.append(
            Run(
                i,
                str(pick("controller")),
                str(pick("fault")),
                int(pick("thruster")),
                float(pick("onset_s")),
                float(pick("severity")),
                cur,
                mod,
            )
        )
    return runs


# ---------------------------------------------------------------------------------------- one chunk
def _vehicle(r: Run) -> VehicleSpec:
    return VehicleSpec(
        seed=r.current_seed,
        fault_kind=FAULT_KINDS[r.fault],
        fault_thruster=r.thruster - 1,
        fault_onset_s=r.onset_s,
        fault_loss=r.severity,
        model_seed=r.model_seed,
        current_seed=r.current_seed,
    )


def _row(
    r: Run, engine: str, violations, outside, rearms, first, max_err, final_err, energy, mu, sat, nav
) -> dict:
    row = asdict(r)
    row.update(
        engine=engine,
        violations=int(violations),
        outside_samples=int(outside),
        rearms=int(rearms),
        first_violation_s=float(first) if first is not None and math.isfinite(first) else math.nan,
        held=bool(violations == 0),
    )
    for name, v in zip(DOF_AXES, max_err):
        row[f"max_err_{name}"] = float(v)
    row["final_position_error_m"] = float(np.linalg.norm(np.asarray(final_err)[:3]))
    row["energy_J"] = float(energy)
    row["mu_hat_end"] = float(mu)
    row["saturated_ticks"] = int(sat)
    row["nav_error_m"] = float(nav)  # default sensors: the filter's position error at the end
    return row


def run_chunk(runs: list[Run], camp: Campaign) -> list[dict]:
    """One task: the chunk's runs, one kernel batch per batched controller (the others, and every
    run with the default sensors, one vehicle at a time: sil_plant/fleet/scalar.py); rows in
    index order."""
    rows: dict[int, dict] = {}
    for label in sorted({r.controller for r in runs}):
        group = [r for r in runs if r.controller == label]
        cfg = camp.fleet_config(label)
        batched = cfg.batched
        vehicles = [_vehicle(r) for r in group]
        res = FleetKernel(vehicles, cfg).run() if batched else fly_vehicles(vehicles, cfg)
        for b, r in enumerate(group):
            rows[r.index] = _row(
                r,
                "kernel" if batched else "scalar",
                res.violations[b],
                res.outside[b],
                res.rearms[b],
                res.first_violation_s[b],
                res.max_error_after_convergence[b],
                res.final_error[b],
                res.energy_J[b],
                res.mu_hat[b],
                res.saturated_ticks[b],
                math.nan if res.nav_error_m is None else res.nav_error_m[b],
            )
    return [rows[r.index] for r in sorted(runs, key=lambda r: r.index)]


# ---------------------------------------------------------------------------------------- summary
def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for k successes in n trials."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarise(rows: list[dict]) -> dict:
    """P(hold) per controller, per controller and thruster, onset and fault, Wilson 95 %."""

    def table(keys: tuple[str, ...]) -> list[dict]:
        groups: dict[tuple, list[bool]] = {}
        for r in rows:
            groups.setdefault(tuple(r[k] for k in keys), []).append(bool(r["held"]))
        out = []
        for key in sorted(groups):
            held = groups[key]
            n, k = len(held), sum(held)
            lo, hi = wilson(k, n)
            entry = dict(zip(keys, key))
            entry.update(runs=n, held=k, p_hold=k / n, wilson95=[lo, hi])
            out.append(entry)
        return out

    return {
        "runs": len(rows),
        "p_hold_by_controller": table(("controller",)),
        "p_hold_by_controller_thruster": table(("controller", "thruster")),
        "p_hold_by_controller_onset": table(("controller", "onset_s")),
        "p_hold_by_controller_fault": table(("controller", "fault")),
        "interval": "Wilson score, 95 %",
        "held_means": "no sample of the true error outside the funnel declared before the run, no re-arm",
    }


# ---------------------------------------------------------------------------------------- the driver
def _chunks(runs: list[Run], size: int) -> list[list[Run]]:
    return [runs[i : i + size] for i in range(0, len(runs), size)]


def _spec_key(camp: Campaign, runs: list[Run]) -> str:
    h = hashlib.sha256(json.dumps([asdict(camp), [asdict(r) for r in runs]]).encode()).hexdigest()
    return h[:16]


def _write_rows(path: Path, rows: list[dict]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    tmp = path.with_suffix(".tmp")
    pq.write_table(pa.Table.from_pylist(rows), tmp)
    tmp.replace(path)


def read_rows(path: str | Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


# Dask's nanny starts each worker with MALLOC_TRIM_THRESHOLD_=65536, which fixes glibc's heap
# thresholds: every tick's temporaries of a 250-vehicle batch (a few hundred kB) are then returned
# to the kernel and faulted in again. The 10 000-run campaign took 72.5 M page faults and 354 s of
# system time (of 4 055 s of CPU) that way. The kernel's arrays are the same size every tick, so
# glibc's own (dynamic) thresholds keep them; the threads stay at one per worker. A nanny also
# writes its pre-spawn variables into the environment of the process that runs it, which a worker
# would inherit, so a cluster started earlier in this process (Dask's defaults) is undone here too.
WORKER_PRE_SPAWN_ENV = {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1}
_HEAP_VARIABLE = "MALLOC_TRIM_THRESHOLD_"


@contextlib.contextmanager
def _client(workers: int, scheduler: str | None):
    import dask.config
    from dask.distributed import Client, LocalCluster

    if scheduler:
        with Client(scheduler) as client:
            yield client
        return
    inherited = os.environ.pop(_HEAP_VARIABLE, None)
    try:
        with (
            dask.config.set({"distributed.nanny.pre-spawn-environ": WORKER_PRE_SPAWN_ENV}),
            LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address=None,
            ) as cluster,
            Client(cluster) as client,
        ):
            yield client
    finally:
        if inherited is not None:
            os.environ[_HEAP_VARIABLE] = inherited


def run_campaign(
    camp: Campaign,
    runs: list[Run],
    out: str | Path,
    workers: int = 2,
    scheduler: str | None = None,
    client=None,
    progress: bool = True,
    on_chunk=None,
) -> dict:
    """Every chunk not already in DIR/chunks, then runs.parquet and summary.json. `client`: an
    existing dask Client (tests); `on_chunk(n_done, client)`: called after each chunk is stored."""
    out = Path(out)
    chunk_dir = out / "chunks"
    chunk_dir.mkdir(parents=True, exist_ok=True)
    key = _spec_key(camp, runs)
    stamp = chunk_dir / "spec.json"
    if stamp.exists() and json.loads(stamp.read_text()).get("key") != key:
        raise ValueError(f"{chunk_dir} holds chunks of another spec: use another --out or remove it")
    stamp.write_text(json.dumps({"key": key, "runs": len(runs), "chunk_size": camp.chunk_size}))
    chunks = _chunks(runs, camp.chunk_size)
    todo = [i for i in range(len(chunks)) if not (chunk_dir / f"{i:04d}.parquet").exists()]
    skipped = len(chunks) - len(todo)
    bar = None
    if progress:
        from obfn_protocol.progress import progress_bar

        bar = progress_bar(
            total=len(runs),
            desc="runs",
            unit="run",
            initial=sum(len(chunks[i]) for i in range(len(chunks)) if i not in todo),
        )
    done = 0
    try:
        if todo and workers <= 0 and client is None and scheduler is None:
            for i in todo:
                _write_rows(chunk_dir / f"{i:04d}.parquet", run_chunk(chunks[i], camp))
                done += 1
                if bar is not None:
                    bar.update(len(chunks[i]))
                if on_chunk is not None:
                    on_chunk(done, None)
        elif todo:
            from dask.distributed import as_completed

            ctx = contextlib.nullcontext(client) if client is not None else _client(workers, scheduler)
            with ctx as cl:
                futures = {
                    cl.submit(run_chunk, chunks[i], camp, key=f"obfn-mc-{key}-{i:04d}", pure=False): i
                    for i in todo
                }
                for fut in as_completed(futures):
                    i = futures[fut]
                    _write_rows(chunk_dir / f"{i:04d}.parquet", fut.result())
                    done += 1
                    if bar is not None:
                        bar.update(len(chunks[i]))
                    if on_chunk is not None:
                        on_chunk(done, cl)
    finally:
        if bar is not None:
            bar.close()
    rows = [row for i in range(len(chunks)) for row in read_rows(chunk_dir / f"{i:04d}.parquet")]
    rows.sort(key=lambda r: r["index"])
    _write_rows(out / "runs.parquet", rows)
    summary = summarise(rows)
    summary.update(
        campaign=asdict(camp), chunks=len(chunks), chunks_skipped=skipped, chunks_run=len(todo), spec_key=key
    )
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", help="the campaign's TOML spec (see above)")
    p.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1, help="local Dask workers (0: in process)"
    )
    p.add_argument(
        "--scheduler", default=None, help="address of an existing Dask scheduler (tcp://host:8786)"
    )
    p.add_argument("--out", required=True, help="output directory (runs.parquet, summary.json, chunks/)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    try:
        camp, runs = load_spec(args.spec)
    except (OSError, ValueError, TypeError, tomllib.TOMLDecodeError) as exc:
        print(f"obfn-sil montecarlo: {args.spec}: {exc}", file=sys.stderr)
        return 2
    summary = run_campaign(camp, runs, args.out, args.workers, args.scheduler, progress=not args.no_progress)
    for entry in summary["p_hold_by_controller"]:
        lo, hi = entry["wilson95"]
        print(
            f"{entry['controller']}: held {entry['held']}/{entry['runs']} "
            f"(p = {entry['p_hold']:.3f}, 95 % {lo:.3f}-{hi:.3f})"
        )
    print(
        f"{summary['runs']} runs, {summary['chunks_run']} chunks run, {summary['chunks_skipped']} resumed: {args.out}"
    )
    return 0
