"""obfn-sil feasibility: the tightest funnel the vehicle holds, against the loop it flies (issue 16,
item 4). Writes DIR/feasibility.json and DIR/feasibility.png, and prints a table.

What is measured. For each loop (thruster lag, state delay, sensors, loop rate) the abrupt case
(seed 1, PPATC with its DEFAULT gains, in process: sil_plant/experiments/campaign.py) is flown with a ladder of
ρ∞, tightest first; a rung is held when the run has 0 violations of its declared funnel (the
true error against FunnelSpec's k and δ with that ρ∞, ρ0 from the fixed initial offset, engaged at
t = 0, never moved) and 0 re-arms (ground_tools/yardstick.py). The first rung held, scanning from
the tightest, is the loop's tightest ρ∞ held; wider rungs are not flown (the answer is the
tightest held, and a wider rung is not assumed held: `--full-ladder` flies them all). A run stops
at its first violation or re-arm, since only held / not held is asked.

Scaling across DOFs: rung L is ρ∞ = L mm in x, y, z and L mrad in φ, θ, ψ (the paper's own
convention, one ρ∞ = 0.0035 for all six), so 1 mm of position is weighed as 1 mrad of attitude.
ρ0_min is raised to 2 ρ∞ where the default 0.05 would not exceed it.

The points. A full factorial (4 lags x 4 delays x 2 sensor modes x 3 rates) is too slow here, so
one factor is varied at a time around the realistic baseline (50 ms lag, 1 tick of state delay,
perfect sensors, 400 Hz), and the ideal loop (no lag, no delay) is flown as well. A delay is in
ticks of the loop it belongs to (1 tick is 2.5 ms at 400 Hz, 10 ms at 100 Hz).

Sensors: "perfect" is the exact state; "default" is the plant's default sensor suite through the
vehicle's navigation filter and pipeline (sil_plant/experiments/campaign.py: `RecordConverter` → NavFilter →
Pipeline with ESTIMATED_STATE_LOOP, the funnel sized from the filter's σ), flown with the
baseline's 50 ms lag at 400 Hz and no added state delay (the estimate's age is the sensors' own).
Its declared funnel engages at campaign.NAV_ENGAGE_S (15 s, once the filter has settled) with
δ = 1 and ρ0 = 3ρ∞ (`campaign.declared_funnel`): a run that ends before then judges no sample and
holds nothing. The ladder goes on past 50 mm for it (the filter's 3σ in x and y is about 0.1 m).

example:
  obfn-sil feasibility --out out/feasibility --duration 45 --workers 1
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

from autopilot.control import ControllerKind
from sil_plant.experiments.campaign import PLANT_DEFAULT_LAG_S, Flight, PaperCase, RunSpec, fly_many

# past 50: the default sensors' rungs (the filter's 3σ in x and y is about 90-120 mm); a loop that
# holds a tighter rung never flies them
LADDER_MM = (1.0, 1.5, 2.0, 2.5, 3.5, 5.0, 7.0, 10.0, 15.0, 25.0, 50.0, 75.0, 100.0, 150.0, 250.0)
LAGS_MS = (0.0, 25.0, 50.0, 100.0)
DELAYS_TICKS = (0, 1, 2, 4)
RATES_HZ = (100.0, 200.0, 400.0)
SENSORS = ("perfect", "default")
NOT_IN_PROCESS: dict[str, str] = {}  # sensor modes the in-process loop cannot fly (none now)


@dataclass(frozen=True)
class Point:
    """One loop: thruster lag (s), state delay (ticks), sensors, loop rate (Hz); `factor` names what
    it varies ("ideal", "baseline", "lag", "delay", "sensors", "rate")."""

    factor: str
    lag_s: float
    delay_ticks: int
    sensors: str
    rate_hz: float

    def as_json(self) -> dict:
        return {
            "factor": self.factor,
            "thruster_lag_s": self.lag_s,
            "state_delay_ticks": self.delay_ticks,
            "state_delay_s": self.delay_ticks / self.rate_hz,
            "sensors": self.sensors,
            "loop_rate_hz": self.rate_hz,
        }


BASELINE = Point("baseline", PLANT_DEFAULT_LAG_S, 1, "perfect", 400.0)


def points(lags_ms=LAGS_MS, delays=DELAYS_TICKS, sensors=SENSORS, rates=RATES_HZ) -> list[Point]:
    """The ideal loop, the baseline, and one factor at a time around the baseline (no duplicates)."""
    out = [Point("ideal", 0.0, 0, "perfect", 400.0), BASELINE]
    out += [replace(BASELINE, factor="lag", lag_s=ms / 1e3) for ms in lags_ms]
    out += [replace(BASELINE, factor="delay", delay_ticks=d) for d in delays]
    out += [
        replace(
            BASELINE, factor="sensors", sensors=s, delay_ticks=0 if s == "default" else BASELINE.delay_ticks
        )
        for s in sensors
    ]
    out += [replace(BASELINE, factor="rate", rate_hz=f) for f in rates]
    return out


def _same_loop(a: Point, b: Point) -> bool:
    return (a.lag_s, a.delay_ticks, a.sensors, a.rate_hz) == (b.lag_s, b.delay_ticks, b.sensors, b.rate_hz)


def spec_for(p: Point, rung_mm: float, duration_s: float, seed: int = 1) -> RunSpec:
    return RunSpec(
        PaperCase.ABRUPT,
        ControllerKind.PPATC,
        loop_rate_hz=p.rate_hz,
        duration_s=duration_s,
        seed=seed,
        lag_s=p.lag_s,
        delay_ticks=p.delay_ticks,
        sensors=p.sensors,
        rho_inf=rung_mm / 1e3,
        stop_on_violation=True,
    )


def _rung_json(rung_mm: float, f: Flight) -> dict:
    v = f.verdict
    return {
        "rho_inf_mm": rung_mm,
        "held": v.held,
        "violations": v.violations,
        "rearms": v.rearms,
        "first_violation_s": v.first_violation_s,
        "samples_judged": v.samples,
        "flown_to_s": float(f.record.t[-1]),
        "max_true_error_after_convergence": list(v.max_true_error_after_convergence),
    }


def sweep(
    pts: list[Point],
    ladder_mm=LADDER_MM,
    duration_s: float = 45.0,
    workers: int = 1,
    seed: int = 1,
    full_ladder: bool = False,
    progress: bool = False,
) -> dict:
    """Every point's ladder; returns the feasibility document (see `main`)."""
    ladder = sorted(float(v) for v in ladder_mm)
    unique: list[Point] = []  # loops to fly (the baseline recurs in every factor)
    for p in pts:
        if p.sensors in NOT_IN_PROCESS:
            continue
        if not any(_same_loop(p, u) for u in unique):
            unique.append(p)
    rungs: dict[int, list[dict]] = {i: [] for i in range(len(unique))}
    pending = list(range(len(unique)))
    step = 0
    # rung by rung over all loops still unanswered, so the pool is kept busy with independent runs
    while pending and step < len(ladder):
        specs = [spec_for(unique[i], ladder[step], duration_s, seed) for i in pending]
        if progress:
            print(f"  rung {ladder[step]:g} mm: {len(specs)} run(s)", flush=True)
        flights = fly_many(specs, workers=workers)
        still = []
        for i, f in zip(pending, flights):
            rungs[i].append(_rung_json(ladder[step], f))
            if full_ladder or not f.verdict.held:
                still.append(i)
        pending = still
        step += 1
    rows = []
    for p in pts:
        row = p.as_json()
        if p.sensors in NOT_IN_PROCESS:
            row.update(rungs=[], tightest_held_mm=None, not_run=NOT_IN_PROCESS[p.sensors])
        else:
            i = next(j for j, u in enumerate(unique) if _same_loop(p, u))
            held = [r["rho_inf_mm"] for r in rungs[i] if r["held"]]
            row.update(rungs=rungs[i], tightest_held_mm=min(held) if held else None, not_run=None)
        rows.append(row)
    return {
        "case": "abrupt",
        "seed": seed,
        "controller": "PPATC (default gains)",
        "duration_s": duration_s,
        "ladder_mm": ladder,
        "scaling": "rung L: rho_inf = L mm in x, y, z and L mrad in roll, pitch, yaw",
        "held_means": "0 violations of the declared funnel (engaged at 0, never moved) and 0 re-arms",
        "baseline": BASELINE.as_json(),
        "points": rows,
    }


def table(doc: dict) -> str:
    lines = [
        f"tightest ρ∞ held (mm | mrad), abrupt case, seed {doc['seed']}, {doc['duration_s']:g} s, "
        f"ladder {', '.join(f'{v:g}' for v in doc['ladder_mm'])}",
        f"  {'factor':<9} {'lag ms':>6} {'delay':>9} {'sensors':>8} {'rate Hz':>7} {'tightest held':>14}  rungs",
    ]
    for row in doc["points"]:
        held = row["tightest_held_mm"]
        if row["not_run"]:
            held_s, rungs = "not run", row["not_run"]
        else:
            held_s = "none" if held is None else f"{held:g}"
            rungs = " ".join(f"{r['rho_inf_mm']:g}:{'ok' if r['held'] else 'x'}" for r in row["rungs"])
        delay = f"{row['state_delay_ticks']} ({1e3 * row['state_delay_s']:.1f} ms)"
        lines.append(
            f"  {row['factor']:<9} {1e3 * row['thruster_lag_s']:>6g} {delay:>9} {row['sensors']:>8} "
            f"{row['loop_rate_hz']:>7g} {held_s:>14}  {rungs}"
        )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("out/feasibility"), help="output folder (created)")
    parser.add_argument(
        "--duration", type=float, default=45.0, help="simulated seconds per run (fault at 30 s)"
    )
    parser.add_argument("--workers", type=int, default=1, help="parallel processes")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--ladder", type=float, nargs="+", default=list(LADDER_MM), help="ρ∞ rungs, mm | mrad"
    )
    parser.add_argument("--lags-ms", type=float, nargs="+", default=list(LAGS_MS))
    parser.add_argument("--delays", type=int, nargs="+", default=list(DELAYS_TICKS))
    parser.add_argument("--rates", type=float, nargs="+", default=list(RATES_HZ))
    parser.add_argument("--sensors", nargs="+", choices=list(SENSORS), default=list(SENSORS))
    parser.add_argument(
        "--full-ladder", action="store_true", help="fly every rung, not only up to the first held"
    )


def main(args: argparse.Namespace) -> int:
    if args.workers < 1 or args.duration <= 0 or not args.ladder or min(args.ladder) <= 0:
        print("obfn-sil feasibility: --workers ≥ 1, --duration > 0 and positive --ladder rungs are needed")
        return 2
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    pts = points(args.lags_ms, args.delays, args.sensors, args.rates)
    t0 = time.perf_counter()
    doc = sweep(pts, args.ladder, args.duration, args.workers, args.seed, args.full_ladder, progress=True)
    doc["wall_time_s"] = time.perf_counter() - t0
    path = out / "feasibility.json"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(path)
    from ground_tools.plots import plot_feasibility

    fig = plot_feasibility(doc, out / "feasibility.png")
    print(table(doc))
    print(f"feasibility: {path}; figure: {fig}; {doc['wall_time_s']:.0f} s wall on {args.workers} worker(s)")
    return 0
