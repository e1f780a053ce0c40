"""The float functions of eq. (1)'s terms, written once (Fossen 2011's equation numbers beside
each): `model.py` calls them as Python, `kernels.py` compiles the same functions with numba.
Plain floats and tuples only, so both can (sil_plant/fleet calls the same compiled copies).
The kinematics' entries are plain arithmetic, so the batched fleet's numpy code also calls them on
arrays, one entry per vehicle (their array overloads).
"""

from __future__ import annotations

import math
from typing import TypeVar, overload

import numpy as np

COS_THETA_MIN = 1e-3

Real = TypeVar("Real", float, np.ndarray)  # a float, or one float per vehicle of a batch
# The entries of R (row-major), of T (`_euler_rate_entries`) and a 6-vector, as floats or arrays.
# The functions used on arrays have a float and an array overload: numba's typed `njit` keeps a
# plain function's signature for its compiled copy, which a TypeVar would leave unsolved there.
_R = tuple[float, float, float, float, float, float, float, float, float]
_RA = tuple[
    np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray
]
_T = tuple[float, float, float, float, float]
_TA = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
_V6 = tuple[float, float, float, float, float, float]
_V6A = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _safe_cos(theta: float) -> float:
    c = math.cos(theta)
    if abs(c) < COS_THETA_MIN:
        return COS_THETA_MIN if c >= 0.0 else -COS_THETA_MIN
    return c


@overload
def _rotation_entries(cphi: float, sphi: float, cth: float, sth: float, cpsi: float, spsi: float) -> _R: ...
@overload
def _rotation_entries(
    cphi: np.ndarray, sphi: np.ndarray, cth: np.ndarray, sth: np.ndarray, cpsi: np.ndarray, spsi: np.ndarray
) -> _RA: ...
def _rotation_entries(
    cphi: Real, sphi: Real, cth: Real, sth: Real, cpsi: Real, spsi: Real
) -> tuple[Real, Real, Real, Real, Real, Real, Real, Real, Real]:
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


@overload
def _euler_rate_entries(cphi: float, sphi: float, sth: float, cth_safe: float) -> _T: ...
@overload
def _euler_rate_entries(cphi: np.ndarray, sphi: np.ndarray, sth: np.ndarray, cth_safe: np.ndarray) -> _TA: ...
def _euler_rate_entries(
    cphi: Real, sphi: Real, sth: Real, cth_safe: Real
) -> tuple[Real, Real, Real, Real, Real]:
    """The five non-trivial entries of T_Θ (Fossen 2011, eq. 2.29), guarded at θ = ±90° (cth_safe
    = `_safe_cos(θ)`): (sφ tθ, cφ tθ, sφ/cθ, cφ/cθ) plus 1/cθ, with
    T = [[1, sφtθ, cφtθ], [0, cφ, −sφ], [0, sφ/cθ, cφ/cθ]]."""
    tth = sth / cth_safe
    sec = 1.0 / cth_safe
    return sphi * tth, cphi * tth, sphi * sec, cphi * sec, sec


def _inverse_euler_rate_entries(
    cphi: float, sphi: float, sth: float, sec: float
) -> tuple[float, float, float]:
    """The three non-trivial entries (−sθ, cθ sφ, cθ cφ) of T⁻¹ = [[1, 0, −sθ], [0, cφ, cθsφ],
    [0, −sφ, cθcφ]], the exact inverse of eq. 2.29 (Fossen 2011) at the same guarded
    cθ = 1/sec (sec: `_euler_rate_entries`'s last entry)."""
    c_safe = 1.0 / sec
    return -sth, c_safe * sphi, c_safe * cphi


def _body_velocity_from(
    rot: _R,
    cphi: float,
    sphi: float,
    t_inv: tuple[float, float, float],
    y: _V6,
) -> _V6:
    """J⁻¹(η) y = [Rᵀ y₁; T⁻¹ y₂] (the inverse of Fossen 2011, eq. 2.40; ν = J⁻¹ η̇) from R's
    entries and T⁻¹'s (t_inv: `_inverse_euler_rate_entries`)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
    m02, m12, m22 = t_inv
    y0, y1, y2, y3, y4, y5 = y
    return (
        r00 * y0 + r10 * y1 + r20 * y2,
        r01 * y0 + r11 * y1 + r21 * y2,
        r02 * y0 + r12 * y1 + r22 * y2,
        y3 + m02 * y5,
        cphi * y4 + m12 * y5,
        -sphi * y4 + m22 * y5,
    )


@overload
def _earth_velocity(rot: _R, cphi: float, sphi: float, t: _T, nu: _V6) -> _V6: ...
@overload
def _earth_velocity(rot: _RA, cphi: np.ndarray, sphi: np.ndarray, t: _TA, nu: _V6A) -> _V6A: ...
def _earth_velocity(
    rot: tuple[Real, Real, Real, Real, Real, Real, Real, Real, Real],
    cphi: Real,
    sphi: Real,
    t: tuple[Real, Real, Real, Real, Real],
    nu: tuple[Real, Real, Real, Real, Real, Real],
) -> tuple[Real, Real, Real, Real, Real, Real]:
    """η̇ = J(η) ν = [R ν₁; T ν₂] (Fossen 2011, eq. 2.40) from R's entries and T's (t:
    `_euler_rate_entries`)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
    t01, t02, t21, t22, _ = t
    u, v, w, p, q, r = nu
    return (
        r00 * u + r01 * v + r02 * w,
        r10 * u + r11 * v + r12 * w,
        r20 * u + r21 * v + r22 * w,
        p + t01 * q + t02 * r,
        cphi * q - sphi * r,
        t21 * q + t22 * r,
    )


def _earth_acceleration(rot: _R, cphi: float, sphi: float, sth: float, t: _T, nu: _V6, nu_dot: _V6) -> _V6:
    """η̈ = J ν̇ + J̇ ν (the paper's eq. 14 with ν̇ of eq. 1 gives its A): J̇ν = [R (ω × ν₁); Ṫ ω],
    Ṫ = ∂T/∂φ φ̇ + ∂T/∂θ θ̇ (differentiating eq. 2.29, as `model.kinematics_rate`), with
    θ̇ = cφ q − sφ r and φ̇ = p + tθ (sφ q + cφ r); t: `_euler_rate_entries` at the guarded cθ."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
    t01, t02, t21, t22, sec = t
    u, v, w, p, q, r = nu
    a0, a1, a2, a3, a4, a5 = nu_dot
    tth = sth * sec
    ox, oy, oz = q * w - r * v, r * u - p * w, p * v - q * u
    ca, cb = cphi * q - sphi * r, sphi * q + cphi * r  # θ̇ = ca, φ̇ = p + tθ cb
    phi_dot = p + tth * cb
    return (
        r00 * a0 + r01 * a1 + r02 * a2 + r00 * ox + r01 * oy + r02 * oz,
        r10 * a0 + r11 * a1 + r12 * a2 + r10 * ox + r11 * oy + r12 * oz,
        r20 * a0 + r21 * a1 + r22 * a2 + r20 * ox + r21 * oy + r22 * oz,
        a3 + t01 * a4 + t02 * a5 + phi_dot * tth * ca + ca * sec * sec * cb,
        cphi * a4 - sphi * a5 - phi_dot * cb,
        t21 * a4 + t22 * a5 + phi_dot * sec * ca + ca * sec * tth * cb,
    )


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
