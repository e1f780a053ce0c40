"""`report TLOG` and `plot TLOG --out DIR`: the campaign's metrics and figures from a real run.

The numbers are `ground_tools.metrics.tracking_metrics` of the tlog's `RunRecord` (the same
definitions and JSON keys as the campaign's results.json), plus what the tlog adds: samples,
ρ∞ and where it came from, the convergence time, fault onsets. The figures are
`ground_tools.plots`' (each DOF's error in its funnel, the 3-D trajectory against the reference,
thruster commands), fault onsets marked.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from autopilot.vehicle.params import DOF_NAMES
from ground_tools.connection import json_safe
from ground_tools.metrics import tracking_metrics
from ground_tools.plots import ERROR_UNITS, plot_commands, plot_errors, plot_trajectory
from ground_tools.tlog import TlogRun


def report(run: TlogRun) -> dict:
    rec = run.record
    metrics = tracking_metrics(rec).as_json()
    return json_safe({
        **metrics,
        "samples": int(rec.t.shape[0]),
        "t_start_s": float(rec.t[0]),
        "t_end_s": float(rec.t[-1]),
        "rho_inf": [float(v) for v in rec.rho_inf],
        "rho_inf_source": str(run.rho_inf_source),
        "funnel_source": str(run.funnel_source),
        "t_converged": rec.t_converged,
        "converged": run.converged,
        "fault_onsets": [{"t_s": t, "thruster": k + 1} for t, k in rec.fault_onsets],
        "peak_force_note": "delivered force is not in the telemetry",
    })


def format_report(r: dict) -> str:
    lines = [
        f"funnel: {r['funnel_source']}",
        f"{r['samples']} samples, t = {r['t_start_s']:.2f} .. {r['t_end_s']:.2f} s; ρ∞ from {r['rho_inf_source']}; "
        + (f"funnel within 10 % of ρ∞ from t = {r['t_converged']:.2f} s" if r["converged"] else "funnel never within 10 % of ρ∞"),
        f"funnel violations: {r['funnel_violations']}"
        + (f" (first at t = {r['first_violation_s']:.2f} s)" if r["first_violation_s"] is not None else ""),
        f"{'DOF':<7} {'unit':<4} {'ρ∞':>10} {'max|e| conv':>12} {'overshoot':>11} {'t to band':>10}",
    ]  # fmt: skip
    for i, name in enumerate(DOF_NAMES):
        ttb = r["time_to_band"][i]
        lines.append(f"{name:<7} {ERROR_UNITS[i]:<4} {r['rho_inf'][i]:>10.3g} {r['max_abs_error_after_convergence'][i]:>12.4g} "
                     f"{r['overshoot'][i]:>11.4g} {'never' if ttb is None else f'{ttb:.2f} s':>10}")  # fmt: skip
    for onset in r["fault_onsets"]:
        lines.append(f"fault onset: thruster {onset['thruster']} at t = {onset['t_s']:.2f} s")
    return "\n".join(lines)


def plot_run(run: TlogRun, out: Path) -> list[Path]:
    """errors.png, trajectory.png (when the log has the pose), commands.png in `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rec = run.record
    paths = [plot_errors([rec], out / "errors.png", f"Tracking error in its funnel, {rec.label}")]
    if run.has_pose:
        paths.append(plot_trajectory([rec], out / "trajectory.png", f"3-D trajectory, {rec.label}"))
    if np.isfinite(rec.commands).any():
        paths.append(plot_commands(rec, out / "commands.png", f"Thruster commands, {rec.label}"))
    return paths
