"""The float functions of eq. (1)'s terms, written once (Fossen 2011's equation numbers beside
each): `model.py` calls them as Python, `kernels.py` compiles the same functions with numba.
Plain floats and tuples only, so both can.
"""

from __future__ import annotations

import math

COS_THETA_MIN = 1e-3


def _safe_cos(theta: float) -> float:
    c = math.cos(theta)
    if abs(c) < COS_THETA_MIN:
        return COS_THETA_MIN if c >= 0.0 else -COS_THETA_MIN
    return c


def _rotation_entries(
    cphi: float, sphi: float, cth: float, sth: float, cpsi: float, spsi: float
) -> tuple[float, float, float, float, float, float, float, float, float]:
    """Row-major entries of R_b^n(Θ) from the angles' cosines and sines (Fossen 2011, eq. 2.18)."""
    return (
        cpsi * cth,
        -spsi * cphi + cpsi * sth * sphi,
        spsi * sphi + cpsi * cphi * sth,
        spsi * cth,
        cpsi * cphi + sphi * sth * spsi,
        -cpsi * sphi + sth * spsi * cphi,
        -sth,
        cth * sphi,
        cth * cphi,
    )


def _euler_rate_entries(
    cphi: float, sphi: float, sth: float, cth_safe: float
) -> tuple[float, float, float, float, float]:
    """The five non-trivial entries of T_Θ (Fossen 2011, eq. 2.29), guarded at θ = ±90° (cth_safe
    = `_safe_cos(θ)`): (sφ tθ, cφ tθ, sφ/cθ, cφ/cθ) plus 1/cθ, with
    T = [[1, sφtθ, cφtθ], [0, cφ, −sφ], [0, sφ/cθ, cφ/cθ]]."""
    tth = sth / cth_safe
    sec = 1.0 / cth_safe
    return sphi * tth, cphi * tth, sphi * sec, cphi * sec, sec


def _coriolis_terms(
    pa: tuple[float, ...], nu: tuple[float, ...]
) -> tuple[float, float, float, float, float, float]:
    """C(ν) ν of eq. 3.46 from [a; b] = M ν (pa, 6 floats) and ν: [ν₂ × a; ν₁ × a + ν₂ × b]."""
    a0, a1, a2, b0, b1, b2 = pa
    u, v, w, p, q, r = nu
    return (
        q * a2 - r * a1,
        r * a0 - p * a2,
        p * a1 - q * a0,
        v * a2 - w * a1 + q * b2 - r * b1,
        w * a0 - u * a2 + r * b0 - p * b2,
        u * a1 - v * a0 + p * b1 - q * b0,
    )


def _restoring_terms(
    coeffs: tuple[float, float, float, float], cphi: float, sphi: float, cth: float, sth: float
) -> tuple[float, float, float, float, float, float]:
    """g(η) for a submerged body (Fossen 2011, eq. 4.6) from the constants and the attitude."""
    wb, xw, yw, zw = coeffs
    return (
        wb * sth,
        -wb * cth * sphi,
        -wb * cth * cphi,
        -yw * cth * cphi + zw * cth * sphi,
        zw * sth + xw * cth * cphi,
        -xw * cth * sphi - yw * sth,
    )
