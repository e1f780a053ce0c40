"""Tracking metrics of one run, as the paper's Figures 4-20 are read (and results.json reports).

Definitions (per DOF i, e = η − η_d, angles wrapped):
- funnel_violations: number of (sample, DOF) pairs with e_i outside (lower_i, upper_i), the bounds
  the record carries. Those must be a funnel declared before the run (the demo and `obfn-gcs report`
  draw `ground_tools.yardstick.DeclaredFunnel.bounds`), never the vehicle's own re-armed ones, and
  this count has no re-arms in it: a pass/fail check is `ground_tools.yardstick.judge`'s
  `violations` (samples outside + re-arms after engagement), not this field.
- max_abs_error_after_convergence: max |e_i| over t ≥ t_converged, where ρ(t) has come within
  10 % of ρ∞ (m, rad).
- overshoot: the largest excursion past zero to the side opposite the error's start, max(0,
  −s_i·e_i) with s_i the sign of the first e_i larger than ρ∞_i/10 (an error that starts at zero,
  as on a mission's first tick, takes its side from where it first goes); 0 for an error that never
  gets that large (m, rad); eq. (6) allows δ_i·ρ_i(t) of it.
- time_to_band: first time after which |e_i| < ρ∞_i holds to the end of the run (s); None when the
  last sample is still outside.
- peak_force: max |τ_i| delivered (N, N·m).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ground_tools.run_record import RunRecord


@dataclass(frozen=True)
class TrackingMetrics:
    funnel_violations: int
    max_abs_error_after_convergence: tuple[float, ...]
    overshoot: tuple[float, ...]
    time_to_band: tuple[float | None, ...]
    peak_force: tuple[float, ...]
    first_violation_s: float | None

    def as_json(self) -> dict:
        return {
            "funnel_violations": self.funnel_violations,
            "max_abs_error_after_convergence": list(self.max_abs_error_after_convergence),
            "overshoot": list(self.overshoot),
            "time_to_band": list(self.time_to_band),
            "peak_force": list(self.peak_force),
            "first_violation_s": self.first_violation_s,
        }


def _time_to_band(t: np.ndarray, inside: np.ndarray) -> float | None:
    """First time after which `inside` stays true to the end."""
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    return float(t[0]) if outside.size == 0 else float(t[outside[-1] + 1])


def _overshoot(e: np.ndarray, rho_inf: np.ndarray) -> np.ndarray:
    """Per DOF: the excursion past zero opposite the side the error starts on (module doc)."""
    out = np.zeros(e.shape[1])
    for i in range(e.shape[1]):
        big = np.flatnonzero(np.abs(e[:, i]) > 0.1 * rho_inf[i])
        if big.size:
            k = big[0]
            out[i] = max(0.0, float((-np.sign(e[k, i]) * e[k:, i]).max()))
    return out


def tracking_metrics(run: RunRecord) -> TrackingMetrics:
    e = run.error
    t = run.t
    outside = (e >= run.upper) | (e <= run.lower)
    any_outside = np.flatnonzero(outside.any(axis=1))
    after = t >= run.t_converged
    if not after.any():
        raise ValueError(
            f"run {run.label!r} ends at {t[-1]:.1f} s, before convergence at {run.t_converged:.1f} s"
        )
    overshoot = _overshoot(e, run.rho_inf)
    band = np.abs(e) < run.rho_inf
    return TrackingMetrics(
        funnel_violations=int(outside.sum()),
        max_abs_error_after_convergence=tuple(float(v) for v in np.abs(e[after]).max(axis=0)),
        overshoot=tuple(float(v) for v in overshoot),
        time_to_band=tuple(_time_to_band(t, band[:, i]) for i in range(6)),
        peak_force=tuple(float(v) for v in np.abs(run.tau).max(axis=0)),
        first_violation_s=float(t[any_outside[0]]) if any_outside.size else None,
    )
