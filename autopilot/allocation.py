"""Thrust allocation: body force and moment τ (6) -> eight thruster commands in [-1, 1].

The paper's control law (20) asks for H⁻¹ with H = M_η0⁻¹B0 (6 x 8), which has no inverse; the
controller asks for the body force τ and this module finds the thrusts f with B0 f = τ
(design.md, "Known slips"). It goes beyond the paper (faults left to the RBF network) and ArduSub
(a fixed matrix) in three ways:

1. Weighted pseudo-inverse (Fossen 2011, control allocation by the generalised inverse) on the
   effective matrix of the paper's eq. (2), B = B0 (I − K) = B0 diag(health): `health` is each
   thruster's effectiveness 1 − k_i ∈ [0, 1] (the share of its commanded thrust it delivers, as
   the ESC health detector estimates it). f0 = P τ, P = D^½ (B D^½)⁺, D = diag(weights) over the
   thrusters with health > 0: the commanded thrust of least Σ f_i²/w_i whose delivered thrust
   B f = B0 (health · f) is τ. A health of 0 drops the thruster's column (its thrust and command
   are exactly 0); a fraction shortens its column, so the thruster is still commanded (and can be
   judged by the detector again) while the others make up what it no longer gives. If the
   remaining columns lose rank, P is the least-squares pseudo-inverse: the achieved τ is the
   orthogonal projection of the demand onto what the remaining thrusters can produce, and
   `AllocationResult.full_rank` is False. P, the null-space basis and the envelope below are
   built once per health vector and cached (the envelope's facet normals once per set of
   working thrusters: scaling a column keeps its direction).
2. Null space (PX4's sequential desaturation, done exactly): 8 thrusters, rank 6, leave a
   2-dimensional null space N. If f0 leaves [-max_reverse, +max_forward], f = f0 + N z with the
   least weighted norm inside the limits: the projection of z = 0 onto a polygon of 16 half-planes,
   found among a fixed candidate set (the origin, the foot on each constraint line, each vertex)
   whose thrusts are one precomputed affine map of τ.
3. Scaling by priority groups: if the demand lies outside the attainable set (a zonotope,
   Durham's "attainable moment subset" of B, kept as its facets h·τ <= d), the groups are kept in
   order, each scaled along its own direction by the largest factor that still fits:
   `DEFAULT_PRIORITY` keeps heave, roll and pitch first (attitude and depth: a vehicle that rolls
   over or broaches is lost, one that falls behind on its path is not), then surge, sway and yaw.
   Within a group the direction is exact. On the default frame the groups use disjoint thrusters
   (vertical vs horizontal), so the order matters only under a general B0 or a fault.

Never a command outside [-1, 1]; a τ or health with NaN, inf or the wrong shape is a ValueError
(the controller is responsible for never producing one; the loop decides what to do).

Per-DOF maximum force and moment (issue 2), default vehicle (T200 @ 20 V: +65.7 N / -49.5 N),
each axis alone with the other five held at zero, by linear programming over the thrust limits
(`ThrustAllocator.dof_limits`; `python -m autopilot.allocation` prints this table):

    | DOF   | unit | max +  | max -  | paper Remark 5 |
    |-------|------|--------|--------|----------------|
    | surge | N    | 185.8  | -140.1 | 370            |
    | sway  | N    | 140.1  | -140.1 | 370            |
    | heave | N    | 262.8  | -198.1 | 370            |
    | roll  | N·m  | 79.2   | -79.2  | 370            |
    | pitch | N·m  | 99.0   | -99.0  | 370            |
    | yaw   | N·m  | 98.1   | -98.1  | 370            |

Every axis is below the paper's 370 N / N·m (the paper's thrusters are not given): forces reach
38-71 % of it and moments 21-27 % (+z heave is down, the vertical thrusters' stronger
direction). design.md reports a steady spiral demand under 30 N; on this model the current's
Munk moment loads pitch with ~40 N·m in gusts (peaks ~80 N·m of demand), which is why the
vertical thrusters sit at the hull's ends and the T200 runs at 20 V. The campaign's saturation
sweep measures where the funnel stops holding.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from functools import lru_cache
from itertools import combinations
from typing import Any

import numpy as np
from scipy.optimize import linprog

from autopilot.vehicle.frame import allocation_matrix
from autopilot.vehicle.params import DEFAULT_VEHICLE, DOF_NAMES, DOF_UNITS, ThrusterSpec, VehicleParams

# Index groups into (surge, sway, heave, roll, pitch, yaw), highest priority first.
DEFAULT_PRIORITY: tuple[tuple[int, ...], ...] = ((2, 3, 4), (0, 1, 5))
_HEALTH_CACHE_SIZE = 16
_RANK_TOL = 1e-9  # relative to the largest singular value
_ONE = 1.0 - 1e-10  # a scale this close to 1 is rounding in the facets, not saturation
_MAX_NULL_DIM = 3  # candidate count grows as C(2n, k); 8 thrusters of rank 6 need 2


class AllocationStage(Enum):
    PSEUDO_INVERSE = "pseudo-inverse"  # f0 = P τ was inside the limits
    NULL_SPACE = "null-space"  # f0 saturated; a null-space shift met the demand exactly
    SCALED = "scaled"  # the demand was outside the envelope; groups scaled down


@dataclass(frozen=True)
class AllocationResult:
    """One allocation. `saturated` is False exactly when achieved_tau equals the demand (to
    rounding); in the least-squares case (not full_rank) the scales refer to the demand's
    projection onto what the working thrusters can produce."""

    commands: np.ndarray  # (n,) in [-1, 1]; ThrusterSpec.thrust_N(commands) == thrust_N
    thrust_N: np.ndarray  # (n,) thrust commanded from each thruster [N] (a healthy one's output)
    achieved_tau: np.ndarray  # (6,) B0 @ (health · thrust_N): what the thrusters deliver [N, N·m]
    saturated: bool  # achieved_tau differs from the demand (scaled, or rank lost)
    scale: float  # smallest group factor: 1 = the demand's direction kept in full
    stage: AllocationStage
    group_scales: tuple[float, ...]  # factor per priority group, in priority order
    full_rank: bool  # False: the healthy columns cannot span all six DOF (least squares)


@dataclass(frozen=True)
class DofLimits:
    """Largest positive and most negative force/moment per DOF, each axis alone."""

    upper: np.ndarray  # (6,) >= 0
    lower: np.ndarray  # (6,) <= 0

    @property
    def symmetric(self) -> np.ndarray:
        """min(upper, -lower): what each DOF can give in both directions."""
        return np.minimum(self.upper, -self.lower)


@dataclass(frozen=True)
class _Layout:
    """Everything that depends on the health vector only (built on a cache miss)."""

    B: np.ndarray  # (6, n) effective matrix B0 diag(health), eq. (2)
    P: np.ndarray  # (n, 6) weighted pseudo-inverse
    rank: int
    H: np.ndarray  # (F, 6) unit facet normals of the attainable set
    d: np.ndarray  # (F,) facet offsets, h·τ <= d
    H_groups: np.ndarray  # (F*G, 6): (H_groups @ τ)[f*G + g] = h_f · (τ's group-g part)
    # The C null-space candidates, affine in τ: [f; z] = cand_A τ + cand_c, laid out (n+k, C):
    # n rows of thrust, then k rows of null coordinates (|z|² = the weighted-norm excess).
    cand_A: np.ndarray  # ((n+k)*C, 6)
    cand_c: np.ndarray  # ((n+k)*C,)
    n_cand: int
    null_dim: int  # k


def _as_vector(value: object, n: int, what: str) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != (n,):
        raise ValueError(f"{what} must have shape ({n},), got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{what} must be finite, got {array}")
    return array


@lru_cache(maxsize=64)
def _subsets(n: int, size: int) -> np.ndarray:
    """All index subsets of range(n) with `size` members, one per row."""
    subsets = np.array(list(combinations(range(n), size)), dtype=int).reshape(-1, size)
    subsets.setflags(write=False)
    return subsets


def _unique_directions(normals: np.ndarray) -> np.ndarray:
    """Rows up to sign, each made unit with its first non-zero entry positive, duplicates dropped."""
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    first = np.argmax(np.abs(normals) > 1e-9, axis=1)
    normals = normals * np.sign(normals[np.arange(len(normals)), first])[:, None]
    _, keep = np.unique(np.round(normals, 9), axis=0, return_index=True)
    return normals[np.sort(keep)]


class ThrustAllocator:
    """τ -> thruster commands for one frame (B0, 6 x n with at most 3 redundant columns) and one
    thruster class (limits). Weights (n, positive, default 1) are a standing preference; health
    (per call) is each thruster's effectiveness, a column scaling of B0 (eq. 2). Layouts are cached
    per health vector (the 16 most recent) and envelopes per set of working thrusters, so an ESC
    feed should send health in steps, not a value that drifts every tick. One allocator per loop:
    allocate() reuses a scratch buffer.
    """

    def __init__(
        self,
        B0: np.ndarray,
        spec: ThrusterSpec,
        weights: np.ndarray | None = None,
        priority: tuple[tuple[int, ...], ...] = DEFAULT_PRIORITY,
    ) -> None:
        B = np.array(B0, dtype=float)
        if B.ndim != 2 or B.shape[0] != 6 or B.shape[1] < 6 or not np.isfinite(B).all():
            raise ValueError(f"B0 must be a finite 6 x n matrix with n >= 6, got shape {B.shape}")
        n = B.shape[1]
        if n - np.linalg.matrix_rank(B) > _MAX_NULL_DIM:
            raise ValueError(f"B0 has a null space of more than {_MAX_NULL_DIM} dimensions")
        w = np.ones(n) if weights is None else _as_vector(weights, n, "weights")
        if np.any(w <= 0):
            raise ValueError("weights must be positive (use health 0 to remove a thruster)")
        flat = sorted(i for group in priority for i in group)
        if flat != list(range(6)):
            raise ValueError(f"priority must partition the DOF indices 0..5, got {priority}")
        B.setflags(write=False)
        self.B0 = B
        self.spec = spec
        self.n = n
        self.weights = w
        self.priority = tuple(tuple(g) for g in priority)
        self._upper = np.full(n, spec.max_forward_N)
        self._lower = np.full(n, -spec.max_reverse_N)
        self._hi, self._lo = float(spec.max_forward_N), -float(spec.max_reverse_N)
        # f·(1/max_forward) and f·(1/max_reverse): for f >= 0 the first is wanted, for f < 0 the
        # second; with max_forward >= max_reverse that is always the minimum, else the maximum.
        self._pick = np.minimum if spec.max_forward_N >= spec.max_reverse_N else np.maximum
        self._inv_fwd = 1.0 / spec.max_forward_N
        self._inv_rev = 1.0 / spec.max_reverse_N
        self._mid = 0.5 * (spec.max_forward_N - spec.max_reverse_N)
        self._half_tol = 0.5 * (spec.max_forward_N + spec.max_reverse_N) + 1e-9 * (1.0 + spec.max_forward_N)
        self._groups = np.zeros((6, len(self.priority)))  # column g selects group g's DOF
        for g, group in enumerate(self.priority):
            self._groups[list(group), g] = 1.0
        self._ones = (1.0,) * len(self.priority)
        self._ratio = np.empty(0)  # scratch for the scaling ratios, sized per layout
        self._cache: dict[bytes, _Layout] = {}
        self._facet_cache: dict[bytes, np.ndarray] = {}  # facet normals by active set (<= 2^n)
        self._healthy = self._build(np.ones(n))

    @classmethod
    def for_vehicle(cls, params: VehicleParams = DEFAULT_VEHICLE, **kwargs: Any) -> ThrustAllocator:
        return cls(allocation_matrix(params.frame), params.thruster, **kwargs)

    # ---------------------------------------------------------------- cached layout

    def _layout(self, health: np.ndarray | None) -> _Layout:
        if health is None:
            return self._healthy
        h = np.asarray(health, dtype=float)
        if h.shape != (self.n,):
            raise ValueError(f"health must have shape ({self.n},), got {h.shape}")
        key = h.tobytes()
        layout = self._cache.get(key)
        if layout is None:
            if not np.isfinite(h).all() or np.any(h < 0.0) or np.any(h > 1.0):
                raise ValueError(f"health weights must be finite and in [0, 1], got {h}")
            layout = self._build(h)
            if len(self._cache) >= _HEALTH_CACHE_SIZE:
                del self._cache[next(iter(self._cache))]
            self._cache[key] = layout
        return layout

    def _build(self, health: np.ndarray) -> _Layout:
        n = self.n
        B = self.B0 * health  # eq. (2): B0 (I − K), the thrust each column delivers per commanded N
        active = health > 0.0
        sw = np.sqrt(self.weights[active])
        # Weighted pseudo-inverse and null space from one SVD of the working columns of B D^½.
        U, sv, Vt = np.linalg.svd(B[:, active] * sw, full_matrices=True)
        rank = int(np.sum(sv > _RANK_TOL * sv[0])) if sv.size else 0
        Ur, Vr = U[:, :rank], Vt[:rank].T
        P = np.zeros((n, 6))
        P[active] = sw[:, None] * (Vr / sv[:rank]) @ Ur.T  # D^½ (B D^½)⁺, 0 for removed rows
        N = np.zeros((n, Vt.shape[0] - rank))
        N[active] = sw[:, None] * Vt[rank:].T  # null basis, orthonormal in u = D^-½ f
        H = self._facet_cache.get(active.tobytes())
        if H is None:  # facet normals depend on which thrusters are in, not on their effectiveness
            H = self._facet_normals(self.B0[:, active])
            self._facet_cache[active.tobytes()] = H
        # Zonotope {B f : lo <= f <= hi}: centre c = B (hi+lo)/2, generators g_i = B_i (hi_i−lo_i)/2,
        # so the facet with normal h has d = h·c + Σ|h·g_i|.
        Ba = B[:, active]
        HB = H @ Ba
        d = HB @ ((self._upper[active] + self._lower[active]) / 2.0) + np.abs(HB) @ (
            (self._upper[active] - self._lower[active]) / 2.0
        )
        A, c, n_cand = self._candidates(P, N)
        H_groups = (H[:, None, :] * self._groups.T[None, :, :]).reshape(-1, 6)
        self._ratio = np.empty(max(len(d), self._ratio.size))
        B.setflags(write=False)
        return _Layout(B, P, rank, H, d, H_groups, A, c, n_cand, N.shape[1])

    @staticmethod
    def _facet_normals(B: np.ndarray) -> np.ndarray:
        """Unit facet normals (both signs, in 6-D) of a zonotope whose generators are the columns
        of B (scaled by any positive factors): in the r-dimensional range of B a facet normal is
        orthogonal to r-1 independent generators."""
        if B.shape[1] == 0:
            return np.zeros((0, 6))
        U, sv, _ = np.linalg.svd(B, full_matrices=False)
        r = int(np.sum(sv > _RANK_TOL * sv[0]))
        if r == 0:
            return np.zeros((0, 6))
        U = U[:, :r]  # orthonormal basis of the attainable subspace
        G = U.T @ B  # (r, m) generator directions in range coordinates
        if r == 1:
            normals = np.array([[1.0]])
        else:
            subsets = _subsets(G.shape[1], r - 1)
            stack = np.transpose(G[:, subsets], (1, 2, 0))  # (s, r-1, r)
            _, sv, Vt = np.linalg.svd(stack)
            good = sv[:, -1] > _RANK_TOL * np.abs(G).max()
            normals = _unique_directions(Vt[good, -1, :])
        return np.vstack([normals, -normals]) @ U.T

    def _candidates(self, P: np.ndarray, N: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Null-space candidates z_S = N_S⁺ (bound_S − f0_S) for every independent set S of at
        most k constraint lines N_i·z = bound_i − f0_i (plus z = 0): the least-norm point of the
        feasible polygon is one of them. Each is stored as an affine map of τ (f0 = P τ)."""
        n, k = N.shape
        rows = [i for i in range(n) if np.linalg.norm(N[i]) > 1e-9]
        line_row = np.repeat(rows, 2)
        line_bound = np.empty(line_row.size)
        line_bound[0::2], line_bound[1::2] = self._upper[rows], self._lower[rows]
        Z_list = [np.zeros((1, k, 6))]
        z_list = [np.zeros((1, k))]
        for size in range(1, k + 1):
            sets = _subsets(line_row.size, size)
            if sets.size == 0:
                break
            NS = N[line_row[sets]]  # (m, size, k)
            gram = NS @ np.transpose(NS, (0, 2, 1))
            ok = np.abs(np.linalg.det(gram)) > 1e-12 * np.abs(gram).max() ** size
            sets, NS, gram = sets[ok], NS[ok], gram[ok]
            K = np.transpose(NS, (0, 2, 1)) @ np.linalg.inv(gram)  # (m, k, size) = N_S⁺
            Z_list.append(-K @ P[line_row[sets]])  # z = K (bound_S − P_S τ)
            z_list.append(np.einsum("mks,ms->mk", K, line_bound[sets]))
        Z = np.concatenate(Z_list)
        z0 = np.concatenate(z_list)
        A = P[None] + N[None] @ Z  # (C, n, 6): f = (P + N Z) τ + N z0
        c = z0 @ N.T
        C = Z.shape[0]
        # One (n+k, C) layout, thrusts then null coordinates: one matvec per call, and the
        # reductions run over the short axis.
        stacked = np.concatenate([A, Z], axis=1).transpose(1, 0, 2)  # (n+k, C, 6)
        offsets = np.concatenate([c, z0], axis=1).T  # (n+k, C)
        return np.ascontiguousarray(stacked).reshape(-1, 6), np.ascontiguousarray(offsets).reshape(-1), C

    # ---------------------------------------------------------------- hot path

    def allocate(self, tau: np.ndarray, health: np.ndarray | None = None) -> AllocationResult:
        """Thruster commands for the demand τ [N, N·m] under the thrusters' effectiveness `health`
        (default all 1): the delivered B0 (health · f) meets τ where it can."""
        tau = np.asarray(tau, dtype=float)
        if tau.shape != (6,) or not np.isfinite(tau).all():
            raise ValueError(f"tau must be 6 finite numbers [N, N·m], got {tau!r}")
        L = self._layout(health)
        ones = self._ones
        if L.rank == 0:  # every thruster removed: nothing to allocate
            zero = np.zeros(self.n)
            none_kept = (0.0,) * len(ones)
            return AllocationResult(
                zero, zero.copy(), np.zeros(6), bool(tau.any()), 0.0, AllocationStage.SCALED, none_kept, False
            )
        f = L.P @ tau
        if f.max() <= self._hi and f.min() >= self._lo:
            return self._result(f, tau, AllocationStage.PSEUDO_INVERSE, ones, L)
        # Scale each group along its direction, in priority order, to stay in the envelope:
        # s_g = max s with h·(p + s τ_g) <= d on every facet, p = what earlier groups took.
        HG = (L.H_groups @ tau).reshape(-1, len(ones))  # (F, G)
        slack = L.d.copy()  # d − h·p
        thr = 1e-10 * np.abs(tau).max()  # h·τ_g below this is rounding, not a constraint
        ratio = self._ratio[: slack.size]
        scales = np.ones(len(ones))
        for g in range(len(ones)):
            den = HG[:, g]
            ratio.fill(np.inf)
            np.divide(slack, den, out=ratio, where=den > thr)
            s = float(ratio.min())
            s = 1.0 if s >= _ONE else max(0.0, s)  # a demand on the boundary is met, not scaled
            scales[g] = s
            slack -= s * den
        if scales.min() < 1.0:
            stage = AllocationStage.SCALED
            tau_star = tau * (self._groups @ scales)
        else:
            stage = AllocationStage.NULL_SPACE
            tau_star = tau
        # Least-weighted-norm null-space shift inside the limits: the candidate of least |z|
        # among those within the limits (or the least violating one, after rounding).
        Y = (L.cand_A @ tau_star + L.cand_c).reshape(-1, L.n_cand)
        F = Y[: self.n]
        excess = np.abs(F - self._mid).max(axis=0)  # all thrusters share one limit pair
        feasible = excess <= self._half_tol
        if L.null_dim and feasible.any():
            norm2 = np.square(Y[self.n :]).sum(axis=0)
            norm2[~feasible] = np.inf
            best = int(norm2.argmin())
        else:
            best = int(excess.argmin())
        f = F[:, best].clip(self._lo, self._hi)
        return self._result(f, tau, stage, tuple(scales.tolist()), L)

    def _result(
        self, f: np.ndarray, tau: np.ndarray, stage: AllocationStage, scales: tuple[float, ...], L: _Layout
    ) -> AllocationResult:
        # Inverse of ThrusterSpec.thrust_N: f/max_forward for f >= 0, f/max_reverse for f < 0.
        commands = self._pick(f * self._inv_fwd, f * self._inv_rev)
        achieved = L.B @ f
        full_rank = L.rank == 6
        saturated = stage is AllocationStage.SCALED
        if not full_rank and not saturated:
            saturated = bool(np.abs(achieved - tau).max() > 1e-9 * (1.0 + np.abs(tau).max()))
        return AllocationResult(commands, f, achieved, saturated, min(scales), stage, scales, full_rank)

    # ---------------------------------------------------------------- envelope

    def max_scale(self, tau: np.ndarray, health: np.ndarray | None = None) -> float:
        """Largest s with s·τ attainable (uncapped; inf for τ = 0), from the cached facets."""
        tau = _as_vector(tau, 6, "tau")
        L = self._layout(health)
        proj = L.H @ tau
        pos = proj > 1e-12 * max(np.abs(tau).max(), 1e-300)
        return float(np.min(L.d[pos] / proj[pos])) if pos.any() else np.inf

    def dof_limits(self, health: np.ndarray | None = None) -> DofLimits:
        """Each DOF's largest positive and negative force/moment with the other five held at
        zero, by linear programming over the thrust limits on the effective B0 diag(health)
        (removed thrusters held at 0)."""
        h = np.ones(self.n) if health is None else _as_vector(health, self.n, "health")
        self._layout(h)  # validates the range
        B = self.B0 * h
        bounds = [(lo, hi) if hk > 0 else (0.0, 0.0) for lo, hi, hk in zip(self._lower, self._upper, h)]
        limits = np.zeros((2, 6))
        for j in range(6):
            others = np.delete(B, j, axis=0)
            for row, sign in enumerate((1.0, -1.0)):
                res = linprog(-sign * B[j], A_eq=others, b_eq=np.zeros(5), bounds=bounds, method="highs")
                if res.status != 0:
                    raise RuntimeError(f"linprog failed for DOF {DOF_NAMES[j]}: {res.message}")
                limits[row, j] = float(B[j] @ res.x)
        return DofLimits(upper=limits[0], lower=limits[1])


def format_dof_table(limits: DofLimits, paper_N: float = 370.0) -> str:
    """The module docstring's table, from computed limits."""
    lines = [
        "| DOF   | unit | max +  | max -  | paper Remark 5 |",
        "|-------|------|--------|--------|----------------|",
    ]
    for name, unit, up, lo in zip(DOF_NAMES, DOF_UNITS, limits.upper, limits.lower):
        lines.append(f"| {name:<5} | {unit:<4} | {up:<6.1f} | {lo:<6.1f} | {paper_N:<14.0f} |")
    return "\n".join(lines)


def main() -> None:
    allocator = ThrustAllocator.for_vehicle(DEFAULT_VEHICLE)
    print(f"{DEFAULT_VEHICLE.thruster.name}: each DOF alone, thrust limits by linear programming")
    print(format_dof_table(allocator.dof_limits()))


if __name__ == "__main__":
    main()
