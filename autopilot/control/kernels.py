"""The funnel's per-step arithmetic compiled with numba (issue 19): eqs. (5), (10), (11), (13) and
R⁻¹L of eq. (15) for six DOFs in one call, where `Funnel.evaluate` made some thirty numpy calls on
6-vectors. The formulas and their derivation are `funnel.py`'s (its module docstring); this is their
one statement, `Funnel.evaluate` calls it and keeps the edge events (re-arming) in Python. eq. (5)
itself is `obfn_protocol.funnel.performance`, compiled as it is. Compiled once per machine and
cached beside this file (`warm()`, the Makefile's $(WARM)).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from obfn_protocol import funnel as protocol_funnel

_jit = numba.njit(cache=True)
_performance = _jit(protocol_funnel.performance)
N_TERMS = 8  # rows of `funnel_terms`' out: ρ, lower, upper, ε, ε̇, r, s, R⁻¹L


@_jit
def funnel_terms(
    t, t0, rho0, rho_inf, k, a, b, half_width, edge, e, e_dot, eta_d_ddot, lam, outside, out
) -> bool:
    """The funnel at time t for the error e, ė (module docstring of `funnel.py`):

        ρ, ρ̇, ρ̈ (5);  z = e/ρ,  p = z − a,  q = b − z;  ε = ½ ln(p/q) (10);  v = ė − e ρ̇/ρ,
        r = ½(b − a)/(p q ρ),  ε̇ = r v (11);  s = λ ε + ε̇ (13);
        R⁻¹L = (λ + (p − q) v/(p q ρ) − ρ̇/ρ) v − ė ρ̇/ρ − e (ρ̈/ρ − (ρ̇/ρ)²) − η̈_d        (15)

    into out's rows [ρ, aρ, bρ, ε, ε̇, r, s, R⁻¹L]. First the edge test per DOF, outside[i] ←
    p q ≤ edge[i] (false for NaN): if any DOF is at its edge, returns True with out unwritten (the
    caller re-arms those and calls again); else False."""
    rho, rho_d, rho_dd = _performance(t - t0, rho0, rho_inf, k)
    n = e.shape[0]
    at_edge = False
    for i in range(n):
        z = e[i] / rho[i]
        o = (z - a[i]) * (b[i] - z) <= edge[i]
        outside[i] = o
        at_edge = at_edge or o
    if at_edge:
        return True
    for i in range(n):
        z = e[i] / rho[i]
        p = z - a[i]
        q = b[i] - z
        ratio = rho_d[i] / rho[i]  # ρ̇/ρ
        v = e_dot[i] - e[i] * ratio
        pq_rho = p * q * rho[i]
        r = half_width[i] / pq_rho
        eps_dot = r * v
        eps = 0.5 * math.log(p / q)
        out[0, i] = rho[i]
        out[1, i] = a[i] * rho[i]
        out[2, i] = b[i] * rho[i]
        out[3, i] = eps
        out[4, i] = eps_dot
        out[5, i] = r
        out[6, i] = lam[i] * eps + eps_dot
        out[7, i] = (
            (lam[i] + (p - q) * v / pq_rho - ratio) * v
            - e_dot[i] * ratio
            - e[i] * (rho_dd[i] / rho[i] - ratio * ratio)
            - eta_d_ddot[i]
        )
    return False


_loaded = False


def load() -> None:
    """`warm()` once per process (a Funnel's constructor calls it: the cache is read at start-up)."""
    global _loaded
    if not _loaded:
        warm()
        _loaded = True


def warm() -> None:
    """Compile (or load from the cache) the kernels for the types the funnel calls them with."""
    v = np.ones(6)
    funnel_terms(
        0.0,
        v,
        v,
        v,
        v,
        -v,
        v,
        v,
        v * 0.0,
        v * 0.0,
        v,
        v,
        v,
        np.zeros(6, dtype=np.bool_),
        np.empty((N_TERMS, 6)),
    )
