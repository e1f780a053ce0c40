"""The prescribed-performance funnel: eqs. (5)-(13) and the L, R of eq. (15), for six DOFs at once.

Per DOF the funnel keeps z = e/ρ inside (a, b): (a, b) = (−δ, 1) when e(0) ≥ 0 and (−1, δ) when
e(0) < 0 (eq. 6). Both branches of eq. (7) and their inverse (eq. 10) are then one formula:

    S(ε) = a + (b − a)/(1 + e^(−2ε)),        ε = S⁻¹(z) = ½ ln((z − a)/(b − z))

Derivatives (eq. 11, and our own derivation of eq. 15's L; the paper's L prints "e ρ̈²" where
d/dt(e ρ̇/ρ) gives −e ρ̇²/ρ², see design.md). With p = z − a, q = b − z:

    g  = ∂S⁻¹/∂z = ½(b − a)/(p q) > 0,      g' = g (p − q)/(p q)
    r  = g/ρ,   v = ė − e ρ̇/ρ,   ż = v/ρ,   ε̇ = r v                                   (11)
    ṙ  = g' ż/ρ − g ρ̇/ρ² = r [(p − q) v/(p q ρ) − ρ̇/ρ]
    ε̈  = ṙ v + r (ë − ė ρ̇/ρ − e ρ̈/ρ + e ρ̇²/ρ²),   ë = η̈ − η̈_d                       (12)
    s  = λ ε + ε̇                                                                      (13)
    ṡ  = L + R η̈,  R = diag(r),
    L  = (λ r + ṙ) v − r (ė ρ̇ + e ρ̈ − e ρ̇²/ρ)/ρ − r η̈_d                               (15)

The controller needs R⁻¹L, returned directly (no division by r).

Engagement and the funnel edge. `engage` sets, per DOF, t0 = t, the branch from sign(e) and
ρ0 = max(|e|/z_engage, ρ0_min), so the error starts at |z| = z_engage or nearer the middle. A
sample with z outside [a + m(b − a), b − m(b − a)] (m = edge_margin: the funnel's edge, where r is
~1/m times its nominal value) is a funnel event: it is counted and that DOF is re-engaged at that
instant by the same rule, so z is back at |z| ≤ z_engage in the very sample that left. ε, r and L
therefore stay finite whatever the error does; the price is that the re-armed DOF's funnel starts
wide again and shrinks at the rate k.

Moving the floor (`retarget`, the navigation-following funnel of autopilot/pipeline.py). ρ∞ is
changed at t with ρ continuous: each DOF is re-based on its ρ(t), so from t on ρ follows eq. (5)
from ρ(t) to the new ρ∞ at the same rate k, growing when the new floor is above ρ(t) (ρ̇ > 0: z
moves towards the centre, the safe side) and shrinking no faster than k when it is below. ρ̇
jumps, ρ does not: ε and s stay continuous and ε̇ takes one bounded step. It is not an edge event
(nothing is counted) and keeps each DOF's branch. `reset` returns to the spec's ρ∞.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot.vehicle.kernels import as_kernel_array
from obfn_protocol.funnel import FunnelSpec, branch_bounds, edge_product, engaged_rho0, performance

_UNSET = math.nan


def transform(eps: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """S(ε), both branches of eq. (7)."""
    return a + (b - a) / (1.0 + np.exp(-2.0 * eps))


def inverse(z: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """ε = S⁻¹(z), both branches of eq. (10); z must lie in (a, b)."""
    return 0.5 * np.log((z - a) / (b - z))


def inverse_slope(z: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """∂S⁻¹/∂z = ½(b − a)/((z − a)(b − z)), positive inside the funnel (the r_i > 0 of eq. 11)."""
    return 0.5 * (b - a) / ((z - a) * (b - z))


@dataclass(frozen=True, slots=True)
class FunnelTerms:
    """One evaluation of the funnel (all (6,)): bounds on e, ε, ε̇, r, s and R⁻¹L."""

    rho: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    eps: np.ndarray
    eps_dot: np.ndarray
    r: np.ndarray
    s: np.ndarray
    r_inv_L: np.ndarray


@dataclass(frozen=True, slots=True)
class Engagement:
    """What an engagement sets, per entry: t0, ρ0, the branch (a, b), ½(b − a) and the edge product,
    from the spec's ρ0_min and δ (per DOF, broadcast to the entries), z_engage and edge margin.
    Any shape: (6,) for a vehicle's funnel, (6, B) for the fleet's (sil_plant.fleet.kernel)."""

    t0: np.ndarray
    rho0: np.ndarray
    a: np.ndarray
    b: np.ndarray
    half_width: np.ndarray
    edge: np.ndarray
    rho0_min: np.ndarray
    delta: np.ndarray
    z_engage: float
    edge_margin: float

    def engage(self, t: float, e: np.ndarray, mask: np.ndarray) -> None:
        """(Re-)engage the entries in mask at t from e: branch from sign(e) (eq. 6), ρ0 =
        max(|e|/z_engage, ρ0_min)."""
        em = e[mask]
        rho0 = engaged_rho0(em, self.z_engage, np.broadcast_to(self.rho0_min, mask.shape)[mask])
        a, b = branch_bounds(np.broadcast_to(self.delta, mask.shape)[mask], em)
        width = b - a
        self.t0[mask] = t
        self.rho0[mask] = rho0
        self.a[mask] = a
        self.b[mask] = b
        self.half_width[mask] = 0.5 * width
        self.edge[mask] = edge_product(width, self.edge_margin)


class Funnel:
    """Per-DOF funnel state (t0, ρ0, branch) with engagement, edge events and eqs. (5)-(15)."""

    def __init__(self, spec: FunnelSpec) -> None:
        self.spec = spec
        self._rho_inf = np.array(spec.rho_inf)
        self._k = np.array(spec.k)
        self._delta = np.array(spec.delta)
        self._rho0_min = np.array(spec.rho0_min)
        self._t0 = np.full(6, _UNSET)
        self._rho0 = np.full(6, _UNSET)
        self._a = np.full(6, -1.0)
        self._b = np.ones(6)
        self._half_width = np.ones(6)  # ½(b − a)
        self._edge = np.zeros(6)  # the edge test p q > m(b − a)·(1 − m)(b − a), see evaluate
        self._engagement = Engagement(
            self._t0,
            self._rho0,
            self._a,
            self._b,
            self._half_width,
            self._edge,
            self._rho0_min,
            self._delta,
            spec.z_engage,
            spec.edge_margin,
        )
        self.events = np.zeros(6, dtype=np.int64)  # funnel events per DOF since the last reset
        self.events_total = 0  # their sum
        self.engaged = False  # set by reset
        from autopilot.control import kernels  # numba: loaded by a process that flies a funnel

        kernels.load()
        self._kernels = kernels
        self._outside = np.zeros(6, dtype=bool)  # evaluate's edge test, per DOF

    @property
    def rho0(self) -> np.ndarray:
        """ρ0 per DOF of the current engagement (a copy)."""
        return self._rho0.copy()

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(a, b) per DOF of the current engagement (copies)."""
        return self._a.copy(), self._b.copy()

    @property
    def rho_inf(self) -> np.ndarray:
        """ρ∞ per DOF flown now (the spec's, or the one `retarget` moved it to; a copy)."""
        return self._rho_inf.copy()

    def reset(self, t: float, e: np.ndarray) -> None:
        """Engage all six DOFs at t from the error e on the spec's ρ∞ and clear the event counts."""
        self._rho_inf[:] = self.spec.rho_inf
        self.events[:] = 0
        self.events_total = 0
        self.engage(t, e, np.ones(6, dtype=bool))
        self.engaged = True

    def engage(self, t: float, e: np.ndarray, mask: np.ndarray) -> None:
        """(Re-)engage the DOFs in mask: t0 = t, branch from sign(e), ρ0 = max(|e|/z_engage, ρ0_min)."""
        self._engagement.engage(t, e, mask)

    def retarget(self, t: float, rho_inf: np.ndarray) -> None:
        """ρ∞ moved to rho_inf from t on, ρ continuous (eq. 5 re-based on ρ(t)); not an event."""
        rho = performance(t - self._t0, self._rho0, self._rho_inf, self._k)[0]
        self._t0[:] = t
        self._rho0[:] = rho
        self._rho_inf[:] = rho_inf

    def outside(self, t: float, e: np.ndarray) -> np.ndarray:
        """Per DOF: e at time t lies at or beyond the funnel's edge (the test `evaluate` re-arms on)."""
        rho = performance(t - self._t0, self._rho0, self._rho_inf, self._k)[0]  # eq. (5)
        z = e / rho
        return (z - self._a) * (self._b - z) <= self._edge

    def rearm(self, t: float, e: np.ndarray, mask: np.ndarray) -> None:
        """Re-engage the DOFs in mask at t from e and count each as an event."""
        self.events += mask
        self.events_total = int(self.events.sum())
        self.engage(t, e, mask)

    def evaluate(
        self, t: float, e: np.ndarray, e_dot: np.ndarray, eta_d_ddot: np.ndarray, lam: np.ndarray
    ) -> FunnelTerms:
        """ρ, ε, ε̇, r, s and R⁻¹L at time t (eqs. 5, 10, 11, 13, 15; compiled, `kernels.
        funnel_terms`); counts and re-arms edge events.

        Edge test: p + q = b − a, so p, q > m(b − a) (z inside the margin) exactly when
        p q > m(1 − m)(b − a)²; the comparison is false for NaN, which never re-arms.
        """
        k, as_array = self._kernels, as_kernel_array
        e, e_dot, eta_d_ddot = as_array(e), as_array(e_dot), as_array(eta_d_ddot)
        out = np.empty((k.N_TERMS, 6))
        args = (self._t0, self._rho0, self._rho_inf, self._k, self._a, self._b, self._half_width, self._edge)
        if k.funnel_terms(t, *args, e, e_dot, eta_d_ddot, lam, self._outside, out):
            self.rearm(t, e, self._outside.copy())  # back to |z| <= z_engage: inside on the next call
            if k.funnel_terms(t, *args, e, e_dot, eta_d_ddot, lam, self._outside, out):
                out.fill(math.nan)  # an error no funnel holds: the controller refuses a non-finite force
        return FunnelTerms(*out)
