"""The one yardstick (issue 16): ground truth against a funnel declared before the run, never moved.

A `DeclaredFunnel` fixes, per DOF, ρ0, k, ρ∞ and δ of eqs. (5)-(6), and the engagement time t_e
(s, on the clock of the record being judged). It is written down before a run starts (from the
run's spec, never from anything the run does) and judged after it:

    ρ_i(t) = (ρ0_i − ρ∞_i) e^(−k_i (t − t_e)) + ρ∞_i                                   (5)
    −δ_i ρ_i < e_i < ρ_i  if e_i(t_e) ≥ 0,   −ρ_i < e_i < δ_i ρ_i  otherwise             (6)

(the formulas are `obfn_protocol.funnel`'s, the ones the vehicle flies)
with e = η − η_d the TRUE error (the plant's pose against the reference the vehicle flew), angles
wrapped. The branch of eq. (6) is the sign of the true error at the first sample at or after t_e,
except in its tie band |e_i(t_e)| < δ_i ρ∞_i: there e(t_e) lies inside both branches even at the
funnel's final width and its sign is noise (0.1 µm for a vehicle started from rest or a hold), so
eq. (6) admits both, and the DOF holds if its whole flight lies inside one of them (the verdict
names which). Truth only: nothing the vehicle says picks the branch, and a vehicle whose error
crosses from one branch's narrow side to the other's fails both.

A re-arm (the vehicle moving its own funnel because its error reached the edge) is an event, not
a pardon: `judge` counts the re-arms after t_e that it is handed, and `violations` adds them to the
(sample, DOF) pairs outside the declared funnel, so a run with a re-arm can never pass a
"violations = 0" check. Samples before t_e are not judged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from obfn_protocol.dof import N_DOF
from obfn_protocol.funnel import branch_bounds, performance

CONVERGED_FRACTION = 0.1  # converged when ρ(t) − ρ∞ < 10 % of ρ∞ in every DOF


def _six(name: str, value: float | tuple[float, ...] | list[float] | np.ndarray) -> tuple[float, ...]:
    values = np.asarray(value, dtype=float)
    if values.ndim == 0:
        values = np.full(N_DOF, float(values))
    if values.shape != (N_DOF,) or not np.all(np.isfinite(values)):
        raise ValueError(f"declared funnel: {name} must be one finite number or six, got {value!r}")
    return tuple(float(v) for v in values)


@dataclass(frozen=True)
class DeclaredFunnel:
    """ρ0, k, ρ∞, δ per DOF (m for x, y, z; rad for φ, θ, ψ; k in 1/s) and the engagement time (s)."""

    rho0: tuple[float, ...]
    k: tuple[float, ...]
    rho_inf: tuple[float, ...]
    delta: tuple[float, ...]
    engaged_at_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("rho0", "k", "rho_inf", "delta"):
            object.__setattr__(self, name, _six(name, getattr(self, name)))
        if min(self.rho_inf) <= 0 or min(self.k) < 0:
            raise ValueError("declared funnel: rho_inf must be positive and k non-negative")
        if any(r0 < ri for r0, ri in zip(self.rho0, self.rho_inf)):
            raise ValueError("declared funnel: rho0 must be at least rho_inf in every DOF (eq. 5 decreases)")
        if not all(0.0 < d <= 1.0 for d in self.delta):
            raise ValueError(f"declared funnel: delta must lie in (0, 1], got {self.delta}")
        if not math.isfinite(self.engaged_at_s):
            raise ValueError("declared funnel: engaged_at_s must be finite")

    def at(self, engaged_at_s: float) -> DeclaredFunnel:
        """The same funnel engaged at another instant (a record on another clock)."""
        return DeclaredFunnel(self.rho0, self.k, self.rho_inf, self.delta, float(engaged_at_s))

    def rho(self, t: np.ndarray) -> np.ndarray:
        """ρ(t) of eq. (5), (N, 6); before t_e it is ρ0."""
        dt = np.maximum(np.asarray(t, dtype=float) - self.engaged_at_s, 0.0)[:, None]
        r0, ri, k = (np.asarray(v) for v in (self.rho0, self.rho_inf, self.k))
        return performance(dt, r0, ri, k)[0]

    def bounds(self, t: np.ndarray, e0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) of eq. (6) at t, (N, 6) each, on the branch of the error e0 at t_e."""
        rho = self.rho(t)
        a, b = branch_bounds(np.asarray(self.delta), np.asarray(e0))
        return a * rho, b * rho

    @property
    def t_converged(self) -> float:
        """When ρ(t) comes within 10 % of ρ∞ in every DOF (s, on the record's clock)."""
        r0, ri, k = (np.asarray(v) for v in (self.rho0, self.rho_inf, self.k))
        gap = np.maximum(r0 - ri, 1e-300) / (CONVERGED_FRACTION * ri)
        with np.errstate(divide="ignore"):
            wait = np.where(gap > 1.0, np.log(gap) / np.where(k > 0, k, np.nan), 0.0)
        worst = float(np.nanmax(wait)) if np.isfinite(wait).all() else math.inf
        return self.engaged_at_s + max(worst, 0.0)

    def as_json(self) -> dict:
        return {
            "rho0": list(self.rho0),
            "k": list(self.k),
            "rho_inf": list(self.rho_inf),
            "delta": list(self.delta),
            "engaged_at_s": self.engaged_at_s,
        }

    @classmethod
    def from_json(cls, doc: dict) -> DeclaredFunnel:
        return cls(doc["rho0"], doc["k"], doc["rho_inf"], doc["delta"], float(doc["engaged_at_s"]))


@dataclass(frozen=True)
class Verdict:
    """A run judged on the yardstick. `violations` = samples × DOF outside + re-arms after t_e."""

    declared: DeclaredFunnel
    outside: int  # (sample, DOF) pairs of the true error outside the declared funnel
    rearms: int  # re-arm events after engagement (each one counts as a violation)
    first_violation_s: float | None  # first sample outside, or first re-arm, whichever is earlier
    max_true_error_after_convergence: tuple[float, ...]  # max |e_i| for t ≥ t_converged (m, rad)
    samples: int  # samples judged (t ≥ t_e)
    branch: tuple[int, ...] = (0,) * N_DOF  # eq. (6)'s branch judged per DOF: +1, -1 (0: nothing judged)
    tie_dofs: tuple[int, ...] = ()  # DOFs in the tie band |e(t_e)| < δρ∞: judged on the branch they held best

    @property
    def violations(self) -> int:
        return self.outside + self.rearms

    @property
    def held(self) -> bool:
        return self.violations == 0 and self.samples > 0

    def as_json(self) -> dict:
        """The fields every results.json carries (issue 16's interface)."""
        return {
            "declared_funnel": self.declared.as_json(),
            "violations": self.violations,
            "outside_samples": self.outside,
            "rearms": self.rearms,
            "first_violation_s": self.first_violation_s,
            "max_true_error_after_convergence": list(self.max_true_error_after_convergence),
            "samples_judged": self.samples,
            "branch": list(self.branch),
            "branch_tie_dofs": list(self.tie_dofs),
        }


def wrap_angles(e: np.ndarray) -> np.ndarray:
    """e with its columns 3..5 (φ, θ, ψ) wrapped to [−π, π) (a new array)."""
    out = np.array(e, dtype=float, copy=True)
    out[:, 3:] = (out[:, 3:] + math.pi) % (2.0 * math.pi) - math.pi
    return out


def _outside(declared: DeclaredFunnel, t: np.ndarray, e: np.ndarray, sign: np.ndarray) -> np.ndarray:
    """(N, 6): samples outside the declared funnel on the branches `sign` (NaN is outside)."""
    lower, upper = declared.bounds(t, sign.astype(float))
    return ~((e > lower) & (e < upper))


def judge(
    t: np.ndarray,
    e: np.ndarray,
    declared: DeclaredFunnel,
    rearm_times: np.ndarray | tuple[float, ...] = (),
) -> Verdict:
    """The true error e (N, 6) at times t (N,) against the declared funnel; re-arms at rearm_times."""
    t = np.asarray(t, dtype=float)
    e = np.asarray(e, dtype=float)
    if t.ndim != 1 or e.shape != (t.size, N_DOF):
        raise ValueError(f"judge: t must be (N,) and e (N, 6), got {t.shape} and {e.shape}")
    w = t >= declared.engaged_at_s
    tw, ew = t[w], e[w]
    rearms = np.asarray(rearm_times, dtype=float)
    rearms = rearms[rearms >= declared.engaged_at_s]
    if not tw.size:
        return Verdict(
            declared,
            0,
            int(rearms.size),
            float(rearms.min()) if rearms.size else None,
            (math.nan,) * N_DOF,
            0,
        )
    sign = np.where(ew[0] >= 0.0, 1, -1)
    bad = _outside(declared, tw, ew, sign)
    tie = np.abs(ew[0]) < np.asarray(declared.delta) * np.asarray(declared.rho_inf)
    if tie.any():  # eq. (6) admits both branches: each tied DOF on the one its flight held better
        other = _outside(declared, tw, ew, -sign)
        flip = tie & (other.sum(axis=0) < bad.sum(axis=0))
        sign = np.where(flip, -sign, sign)
        bad = np.where(flip, other, bad)
    rows = np.flatnonzero(bad.any(axis=1))
    firsts = ([float(tw[rows[0]])] if rows.size else []) + ([float(rearms.min())] if rearms.size else [])
    after = tw >= declared.t_converged
    peak = np.abs(ew[after]).max(axis=0) if after.any() else np.full(N_DOF, math.nan)
    return Verdict(
        declared,
        int(bad.sum()),
        int(rearms.size),
        min(firsts) if firsts else None,
        tuple(float(v) for v in peak),
        int(tw.size),
        tuple(int(b) for b in sign),
        tuple(int(d) for d in np.flatnonzero(tie)),
    )
