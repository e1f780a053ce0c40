"""obfn-sil paper: the paper's campaign (cases abrupt, incipient, low-gain; PPATC, PPATC-paper, ATC,
PID, PID-matched and the ablation rows PPATC-no-robust, PPATC-no-rbf), plus the thrust-saturation
and loop-rate sweeps. Writes DIR/results.json and PNG figures.

Every run is judged on the one yardstick (ground_tools/yardstick.py): the true error against the
funnel declared before the run (FunnelSpec's, ρ0 from the fixed initial offset, engaged at 0,
never moved); PPATC's re-arms are counted as violations. results.json carries, per case and
controller, the interface fields of issue 16 (declared_funnel, violations, rearms,
max_true_error_after_convergence) beside the tracking metrics.

The loop: --loop ideal (default) is the paper's idealisation, instantaneous thrust and the exact
state without delay; --loop realistic is the plant's default thruster lag (50 ms) and one tick of
state delay. --lag-ms and --delay-ticks override either.

Rows: by default every controller label is flown; --controllers picks some, and --ablate robust
and/or rbf adds the ablation rows (PPATC-no-robust: use_robust_term=False; PPATC-no-rbf:
use_rbf=False) to the ones picked.

example:
  obfn-sil paper --case all --out out/paper
  obfn-sil paper --case all --loop realistic --out out/paper-realistic
  obfn-sil paper --case abrupt --controllers PPATC PID-matched --ablate robust rbf --no-sweeps
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from autopilot.allocation import ThrustAllocator
from autopilot.control import ControllerKind, FunnelSpec
from autopilot.control.funnel import inverse_slope
from autopilot.vehicle.params import DEFAULT_VEHICLE, DOF_NAMES
from ground_tools.metrics import TrackingMetrics, tracking_metrics
from ground_tools.plots import plot_control, plot_errors, plot_sweep, plot_trajectory
from sil_plant.experiments.campaign import (
    ABLATIONS,
    CONTROLLER_LABELS,
    DEFAULT_LOOP_RATE_HZ,
    LOOPS,
    Flight,
    PaperCase,
    RunSpec,
    fly_many,
)

SATURATION_SCALES = (1.0, 0.8, 0.65, 0.5, 0.4, 0.3)
SWEEP_RATES_HZ = (50.0, 100.0, 150.0, 200.0, 300.0, 400.0)
SETTLED_Z = 0.45  # where PPATC's error settles, z = e/ρ (design.md: (1 − δ)/2 for δ = 0.1)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--case", choices=[c.value for c in PaperCase] + ["all"], default="all")
    parser.add_argument(
        "--controllers",
        nargs="+",
        choices=list(CONTROLLER_LABELS),
        default=list(CONTROLLER_LABELS),
        help="rows to fly (default: all)",
    )
    parser.add_argument(
        "--ablate",
        nargs="+",
        choices=sorted(ABLATIONS),
        default=[],
        help="add PPATC without its robust term and/or without its RBF network",
    )
    parser.add_argument(
        "--loop",
        choices=sorted(LOOPS),
        default="ideal",
        help="ideal: the paper's (no lag, no delay); realistic: 50 ms thruster lag, 1 tick delay",
    )
    parser.add_argument(
        "--lag-ms", type=float, default=None, help="thruster time constant, ms (overrides --loop)"
    )
    parser.add_argument("--delay-ticks", type=int, default=None, help="state delay, ticks (overrides --loop)")
    parser.add_argument(
        "--rho-inf",
        type=float,
        default=None,
        help="ρ∞ of the flown and declared funnel, m and rad for all six DOFs (default FunnelSpec's)",
    )
    parser.add_argument("--out", type=Path, default=Path("out/paper"), help="output folder (created)")
    parser.add_argument("--duration", type=float, default=60.0, help="simulated seconds per run")
    parser.add_argument("--rate", type=float, default=DEFAULT_LOOP_RATE_HZ, help="controller loop rate, Hz")
    parser.add_argument("--seed", type=int, default=1, help="seeds current and model error")
    parser.add_argument("--workers", type=int, default=2, help="parallel processes")
    parser.add_argument("--no-sweeps", action="store_true", help="skip the saturation and loop-rate sweeps")
    parser.add_argument("--sweep-duration", type=float, default=45.0, help="simulated seconds per sweep run")


def holds(m: TrackingMetrics, rho_inf: float) -> bool:
    """The funnel held the whole run and the steady error stayed inside ρ∞."""
    return m.funnel_violations == 0 and max(m.max_abs_error_after_convergence) < rho_inf


def flight_holds(f: Flight) -> bool:
    """The yardstick held (0 violations, re-arms included) and the steady error stayed inside ρ∞."""
    return f.verdict.held and max(f.verdict.max_true_error_after_convergence) < min(
        f.verdict.declared.rho_inf
    )


def loop_of(args: argparse.Namespace) -> dict:
    """The loop flown: --loop's lag and delay, each overridden by --lag-ms / --delay-ticks."""
    base = LOOPS[args.loop]
    lag = base.lag_s if args.lag_ms is None else args.lag_ms / 1e3
    delay = base.delay_ticks if args.delay_ticks is None else args.delay_ticks
    return {"lag_s": float(lag), "delay_ticks": int(delay)}


def _spec_kwargs(args: argparse.Namespace) -> dict:
    kw = dict(loop_rate_hz=args.rate, seed=args.seed, **loop_of(args))
    if getattr(args, "rho_inf", None) is not None:
        kw["rho_inf"] = args.rho_inf
    return kw


def _labels(args: argparse.Namespace) -> list[str]:
    labels = list(dict.fromkeys(args.controllers))
    for key in args.ablate:
        if ABLATIONS[key] not in labels:
            labels.append(ABLATIONS[key])
    return labels


def zoh_rate_estimate(spec: FunnelSpec, k2: float) -> float:
    """f > r·K2/2 with r = (∂S⁻¹/∂z)/ρ∞ at the settled z (design.md's zero-order-hold estimate)."""
    a, b = -spec.delta[0], 1.0
    r = float(inverse_slope(np.array([SETTLED_Z]), np.array([a]), np.array([b]))[0]) / spec.rho_inf[0]
    return r * k2 / 2.0


def _table(case: str, rows: dict[str, tuple[TrackingMetrics, Flight]]) -> str:
    lines = [
        f"case {case}",
        f"  {'controller':<16} {'violations':>10} {'re-arms':>7} {'first':>8} {'max|e| conv':>12} "
        f"{'overshoot':>10} {'t to band':>10} {'peak |τ|':>9} {'μ̂ max':>7}",
    ]
    for name, (m, f) in rows.items():
        v = f.verdict
        ttb = [t for t in m.time_to_band]
        ttb_s = "never" if any(t is None for t in ttb) else f"{max(ttb):.1f} s"
        first = "-" if v.first_violation_s is None else f"{v.first_violation_s:.1f} s"
        mu = None if f.spec.controller is ControllerKind.PID else f.record.mu_hat
        mu_s = "-" if mu is None else f"{float(mu.max()):.3g}"
        lines.append(
            f"  {name:<16} {v.violations:>10d} {v.rearms:>7d} {first:>8} "
            f"{1e3 * max(v.max_true_error_after_convergence):>7.2f} mm|mrad"
            f" {1e3 * max(m.overshoot):>5.2f} mm|mrad {ttb_s:>10} {max(m.peak_force):>7.1f} N|N·m {mu_s:>7}"
        )
    return "\n".join(lines)


def _campaign(args: argparse.Namespace, out: Path) -> dict:
    cases = list(PaperCase) if args.case == "all" else [PaperCase(args.case)]
    labels = _labels(args)
    specs = [
        RunSpec.for_label(label, c, duration_s=args.duration, **_spec_kwargs(args))
        for c in cases
        for label in labels
    ]
    loop = loop_of(args)
    print(
        f"loop flown: {specs[0].loop} (thruster lag {1e3 * loop['lag_s']:g} ms, state delay "
        f"{loop['delay_ticks']} tick(s) at {args.rate:g} Hz, perfect sensors)"
    )
    t0 = time.perf_counter()
    flights = fly_many(specs, workers=args.workers, progress=True)
    wall = time.perf_counter() - t0
    results: dict = {"cases": {}}
    for case in cases:
        recs = [(s, f) for s, f in zip(specs, flights) if s.case is case]
        rows = {s.label: (tracking_metrics(f.record), f) for s, f in recs}
        doc = {}
        for name, (m, f) in rows.items():
            entry = m.as_json()
            entry.update(f.as_json())  # the yardstick's fields (its first_violation_s counts re-arms)
            mu = None if f.spec.controller is ControllerKind.PID else f.record.mu_hat
            entry["mu_hat_max"] = None if mu is None else float(mu.max())
            doc[name] = entry
        results["cases"][case.value] = doc
        print(_table(case.value, rows))
        runs = [f.record for _, f in recs]
        plot_errors(runs, out / f"errors_{case.value}.png", f"Tracking error, {case.value} fault on T-1")
        plot_trajectory(runs, out / f"trajectory_{case.value}.png", f"3-D trajectory, {case.value} case")
        first = recs[0][1].record
        plot_control(
            first,
            out / f"control_{case.value}_{recs[0][0].label}.png",
            f"Control input, {recs[0][0].label}, {case.value} case",
        )
    results["wall_time_s"] = wall
    print(
        f"campaign: {len(specs)} runs of {args.duration:g} s in {wall:.1f} s wall on {args.workers} workers"
    )
    return results


def _saturation_sweep(args: argparse.Namespace, out: Path) -> dict:
    specs = [
        RunSpec(
            PaperCase.ABRUPT,
            ControllerKind.PPATC,
            duration_s=args.sweep_duration,
            thrust_scale=s,
            **_spec_kwargs(args),
        )
        for s in SATURATION_SCALES
    ]
    flights = fly_many(specs, workers=args.workers, progress=True)
    limits = ThrustAllocator.for_vehicle(DEFAULT_VEHICLE).dof_limits().symmetric
    rho_inf = min(flights[0].verdict.declared.rho_inf)
    rows = []
    for s, f in zip(specs, flights):
        m = tracking_metrics(f.record)
        rows.append(
            {
                "thrust_scale": s.thrust_scale,
                "dof_capacity": [float(v) for v in s.thrust_scale * limits],
                "funnel_violations": m.funnel_violations,
                "violations": f.verdict.violations,
                "rearms": f.verdict.rearms,
                "max_abs_error_after_convergence": max(m.max_abs_error_after_convergence),
                "peak_force": list(m.peak_force),
                "holds": flight_holds(f),
            }
        )
    held = [row for row in rows if row["holds"]]
    lowest = min(held, key=lambda row: row["thrust_scale"]) if held else None
    plot_sweep(
        np.array([row["thrust_scale"] for row in rows]) * limits.min(),
        np.array([row["max_abs_error_after_convergence"] for row in rows]),
        out / "sweep_saturation.png",
        "smallest per-DOF capacity (N·m)",
        "max |e| after convergence (m, rad)",
        "PPATC, abrupt case: thrust saturation",
        rho_inf,
    )
    print("saturation sweep (PPATC, abrupt):")
    for row in rows:
        cap = ", ".join(f"{n} {c:.0f}" for n, c in zip(DOF_NAMES, row["dof_capacity"]))
        print(
            f"  scale {row['thrust_scale']:.2f}: capacity {cap}; violations {row['funnel_violations']}, "
            f"re-arms {row['rearms']}, max|e| {1e3 * row['max_abs_error_after_convergence']:.2f} mm -> "
            f"{'holds' if row['holds'] else 'LOST'}"
        )
    return {
        "runs": rows,
        "lowest_scale_holding": None if lowest is None else lowest["thrust_scale"],
        "lowest_capacity_holding": None if lowest is None else lowest["dof_capacity"],
        "paper_remark5_N": 370.0,
    }


def _rate_sweep(args: argparse.Namespace, out: Path) -> dict:
    variants = (("PPATC", True), ("PPATC, paper K2 (no cap)", False))
    kw = _spec_kwargs(args)
    kw.pop("loop_rate_hz")
    specs = [
        RunSpec(
            PaperCase.ABRUPT,
            ControllerKind.PPATC,
            loop_rate_hz=f,
            duration_s=args.sweep_duration,
            limit_k2=cap,
            **kw,
        )
        for _, cap in variants
        for f in SWEEP_RATES_HZ
    ]
    flights = fly_many(specs, workers=args.workers, progress=True)
    spec = FunnelSpec()
    rho_inf = min(flights[0].verdict.declared.rho_inf)
    result: dict = {
        "rates_hz": list(SWEEP_RATES_HZ),
        "zoh_estimate_hz": zoh_rate_estimate(spec, 0.6),
        "default_rate_hz": DEFAULT_LOOP_RATE_HZ,
        "variants": {},
    }
    print(
        f"loop-rate sweep (abrupt case); zero-order-hold estimate f > r·K2/2 = {result['zoh_estimate_hz']:.0f} Hz"
    )
    curves = []
    for v, (name, _) in enumerate(variants):
        rows = []
        for f, fl in zip(SWEEP_RATES_HZ, flights[v * len(SWEEP_RATES_HZ) : (v + 1) * len(SWEEP_RATES_HZ)]):
            m = tracking_metrics(fl.record)
            rows.append(
                {
                    "rate_hz": f,
                    "funnel_violations": m.funnel_violations,
                    "violations": fl.verdict.violations,
                    "rearms": fl.verdict.rearms,
                    "max_abs_error_after_convergence": max(m.max_abs_error_after_convergence),
                    "holds": flight_holds(fl),
                }
            )
        # the lowest rate from which every higher rate also holds
        lowest = None
        for row in reversed(rows):
            if not row["holds"]:
                break
            lowest = row["rate_hz"]
        result["variants"][name] = {"runs": rows, "lowest_rate_holding_hz": lowest}
        curves.append(np.array([row["max_abs_error_after_convergence"] for row in rows]))
        print(
            f"  {name}: "
            + ", ".join(f"{row['rate_hz']:.0f} Hz {'ok' if row['holds'] else 'LOST'}" for row in rows)
            + f"; lowest holding {lowest} Hz"
        )
    plot_sweep(
        np.array(SWEEP_RATES_HZ),
        curves[1],
        out / "sweep_rate.png",
        "loop rate (Hz)",
        "max |e| after convergence (m, rad)",
        "PPATC with the paper's K2: loop rate",
        rho_inf,
    )
    return result


def main(args: argparse.Namespace) -> int:
    out: Path = args.out
    if args.workers < 1:
        print("obfn-sil paper: --workers must be at least 1")
        return 2
    try:
        RunSpec(PaperCase.ABRUPT, ControllerKind.PPATC, duration_s=args.duration, **_spec_kwargs(args))
    except ValueError as exc:
        print(f"obfn-sil paper: {exc}")
        return 2
    out.mkdir(parents=True, exist_ok=True)
    results = _campaign(args, out)
    loop = loop_of(args)
    results["config"] = {
        "loop_rate_hz": args.rate,
        "duration_s": args.duration,
        "seed": args.seed,
        "loop": RunSpec(PaperCase.ABRUPT, ControllerKind.PPATC, **loop).loop,
        "thruster_lag_s": loop["lag_s"],
        "state_delay_ticks": loop["delay_ticks"],
        "sensors": "perfect",
        "rho_inf": args.rho_inf,
        "controllers": _labels(args),
        "yardstick": "true error against the funnel declared before the run (engaged at 0, "
        "never moved); violations = samples x DOF outside + re-arms",
        "units": "errors m and rad, forces N and N·m, times s",
    }
    if not args.no_sweeps:
        results["sweeps"] = {"saturation": _saturation_sweep(args, out), "loop_rate": _rate_sweep(args, out)}
    path = out / "results.json"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(results, indent=2) + "\n")
    tmp.replace(path)
    print(f"results: {path}; figures: {sorted(p.name for p in out.glob('*.png'))}")
    return 0
