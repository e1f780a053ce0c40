"""`report TLOG [--truth TRUTH]` and `plot TLOG --out DIR`: a real run on the one yardstick, and its figures.

The report judges the error against a funnel DECLARED from the run's parameters as they were set
(PARAM_VALUE PPA_RHO_INF, PPA_RHO_K, PPA_DELTA in the tlog, each else FunnelSpec's default; ρ0 =
FunnelSpec's ρ0_min, at least ρ∞), engaged at the first FUNNEL sample of the mission, and never
moved (`ground_tools.yardstick`). The vehicle's own bounds in the FUNNEL stream are never the
yardstick (PPATC re-arms them at the edge, so an error measured against them is always inside);
what they show is read as events: a growth of a DOF's funnel half-width between two samples is a
re-arm (eq. 5 only shrinks), counted, timed, and a violation like a sample outside.

Which error is judged:
- without --truth, the error the vehicle estimated and reported (FUNNEL data[0:6]): labelled
  "estimated error";
- with --truth PATH (the plant's truth record, `obfn-plant --record`, read by
  `obfn_protocol.record_log.read_record_log`), the true error: the plant's pose at each FUNNEL sample's
  instant against the reference the vehicle flew there (η_d = η − e of the tlog: its pose telemetry,
  interpolated to the sample, minus the reported error). The truth is on the plant's clock; in
  lockstep that is the vehicle's (sil_plant.scenarios.scenario_runner.on_vehicle_clock), in real time the
  two differ by the sensor link's offset, which a tlog does not carry: judge a real-time run with
  `obfn-sil run`, which reads it from the autopilot's log.

The other numbers are `ground_tools.metrics.tracking_metrics` of the same error drawn in the
declared funnel (overshoot, time to band), plus what the tlog adds: samples, ρ∞ and where it came
from, fault onsets. The figures are `ground_tools.plots`' (each DOF's error in the funnel the
vehicle streamed, the 3-D trajectory against the reference, thruster commands), fault onsets marked.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from ground_tools.connection import json_safe
from ground_tools.metrics import tracking_metrics
from ground_tools.plots import ERROR_UNITS, plot_commands, plot_errors, plot_trajectory
from ground_tools.tlog import MIN_DELTA, RhoInfSource, TlogRun
from ground_tools.yardstick import DeclaredFunnel, judge, wrap_angles
from obfn_protocol import params as P
from obfn_protocol.dof import DOF_NAMES
from obfn_protocol.funnel import FunnelSpec

GROWTH_TOLERANCE = 1e-3  # relative growth of a streamed half-width that is a re-arm (float32 on the wire)
ESTIMATED = "estimated error (the vehicle's FUNNEL stream)"
TRUE = "true error (plant truth against the reference flown)"


def declared_funnel(run: TlogRun) -> DeclaredFunnel:
    """The funnel the run's parameters declare, engaged at the first FUNNEL sample (module doc)."""
    spec = FunnelSpec()
    p = run.params
    rho_inf = p.get(P.PPA_RHO_INF.name, spec.rho_inf[0])
    k = p.get(P.PPA_RHO_K.name, spec.k[0])
    delta = min(max(p.get(P.PPA_DELTA.name, spec.delta[0]), MIN_DELTA), 1.0)
    rho0 = tuple(max(r0, rho_inf) for r0 in spec.rho0_min)
    return DeclaredFunnel(rho0, k, rho_inf, delta, float(run.record.t[0]))


def rearm_times(run: TlogRun) -> np.ndarray:
    """Times of the re-arms the FUNNEL stream shows: a sample where a DOF's half-width grew, one per DOF."""
    rec = run.record
    half = np.maximum(rec.upper, -rec.lower)
    grew = np.diff(half, axis=0) > GROWTH_TOLERANCE * np.abs(half[:-1])
    return np.repeat(rec.t[1:], grew.sum(axis=1))


def true_error(run: TlogRun, truth: np.ndarray) -> np.ndarray:
    """(N, 6): the truth's pose at the FUNNEL instants (interpolated between the plant's frames;
    exact in lockstep) against the tlog's reference η_d; NaN where the truth does not cover."""
    rec = run.record
    t = rec.t
    tt = truth["t"]
    eta = np.column_stack([np.interp(t, tt, truth["eta"][:, d]) for d in range(6)])
    eta[(t < tt[0]) | (t > tt[-1])] = math.nan
    return wrap_angles(eta - rec.eta_d)


def report(run: TlogRun, truth: np.ndarray | None = None) -> dict:
    rec = run.record
    declared = declared_funnel(run)
    e = rec.error if truth is None else true_error(run, truth)
    rearms = rearm_times(run)
    verdict = judge(rec.t, e, declared, rearms)
    lower, upper = declared.bounds(rec.t, np.asarray(verdict.branch, dtype=float))
    drawn = replace(
        rec,
        eta=rec.eta_d + e,
        upper=upper,
        lower=lower,
        rho_inf=np.asarray(declared.rho_inf),
        t_converged=declared.t_converged,
    )
    metrics = tracking_metrics(drawn) if rec.t[-1] >= declared.t_converged else None
    return json_safe(
        {
            "error": ESTIMATED if truth is None else TRUE,
            **verdict.as_json(),
            "rearm_times_s": [float(t) for t in rearms],
            "overshoot": list(metrics.overshoot) if metrics else [None] * 6,
            "time_to_band": list(metrics.time_to_band) if metrics else [None] * 6,
            "peak_force": [None] * 6,
            "samples": int(rec.t.shape[0]),
            "t_start_s": float(rec.t[0]),
            "t_end_s": float(rec.t[-1]),
            "rho_inf": [float(v) for v in declared.rho_inf],
            "rho_inf_source": str(
                RhoInfSource.PARAMETER if P.PPA_RHO_INF.name in run.params else RhoInfSource.DEFAULT
            ),
            "funnel_source": str(run.funnel_source),
            "t_converged": declared.t_converged,
            "converged": bool(rec.t[-1] >= declared.t_converged),
            "fault_onsets": [{"t_s": t, "thruster": k + 1} for t, k in rec.fault_onsets],
            "peak_force_note": "delivered force is not in the telemetry",
        }
    )


def format_report(r: dict) -> str:
    f = r["declared_funnel"]
    one = lambda v: f"{v[0]:g}" if len(set(v)) == 1 else "/".join(f"{x:g}" for x in v)
    first = f" (first at t = {r['first_violation_s']:.2f} s)" if r["first_violation_s"] is not None else ""
    lines = [
        f"judged: {r['error']}, against the funnel declared from the run's parameters (ρ0 {one(f['rho0'])}, "
        f"k {one(f['k'])}, ρ∞ {one(f['rho_inf'])} from {r['rho_inf_source']}, δ {one(f['delta'])}), engaged at "
        f"t = {f['engaged_at_s']:.2f} s (the first FUNNEL sample), never moved",
        f"{r['samples']} samples, t = {r['t_start_s']:.2f} .. {r['t_end_s']:.2f} s; "
        + (
            f"the declared funnel within 10 % of ρ∞ from t = {r['t_converged']:.2f} s"
            if r["converged"]
            else f"the declared funnel reaches 10 % of ρ∞ at t = {r['t_converged']:.2f} s, after the log"
        ),
        f"violations: {r['violations']} ({r['outside_samples']} samples x DOF outside, {r['rearms']} re-arms of the "
        f"vehicle's funnel){first}",
        f"vehicle's funnel: {r['funnel_source']} (not a yardstick)",
        f"{'DOF':<7} {'unit':<4} {'ρ∞':>10} {'max|e| conv':>12} {'overshoot':>11} {'t to band':>10}",
    ]
    for i, name in enumerate(DOF_NAMES):
        ttb, peak, over = r["time_to_band"][i], r["max_true_error_after_convergence"][i], r["overshoot"][i]
        lines.append(
            f"{name:<7} {ERROR_UNITS[i]:<4} {r['rho_inf'][i]:>10.3g} "
            f"{'n/a' if peak is None else f'{peak:.4g}':>12} {'n/a' if over is None else f'{over:.4g}':>11} "
            f"{'never' if ttb is None else f'{ttb:.2f} s':>10}"
        )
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
