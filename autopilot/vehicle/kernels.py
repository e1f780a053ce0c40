"""Eq. (1)'s float functions, and their compiled kernels for the hot path (issue 19).

The functions below are the one source of the vehicle's kinematics and kinetics terms (Fossen
2011's equation numbers beside each); `model.py` calls them as Python, and `state_derivative` and
`rk4_step` here are numba-compiled from the very same functions (`numba.njit` compiles a copy of
each, the Python function stays as it is). Same operations in the same order, no fastmath: the
compiled derivative equals `VehicleModel`'s Python arithmetic bit for bit (tests/test_kernels.py).

Compiled once per machine and cached beside this file (numba's `cache=True`); a fresh clone's
first run compiles them in a few seconds.
"""

from __future__ import annotations

import math

import numba
import numpy as np

COS_THETA_MIN = 1e-3

_jit = numba.njit(cache=True)


@_jit  # compiled itself: the Python `_euler_rate_entries` and its compiled twin both call it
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


def _euler_rate_entries(cphi: float, sphi: float, theta: float) -> tuple[float, float, float, float, float]:
    """The five non-trivial entries of T_Θ (Fossen 2011, eq. 2.29), guarded at θ = ±90°:
    (sφ tθ, cφ tθ, sφ/cθ, cφ/cθ) plus 1/cθ, with T = [[1, sφtθ, cφtθ], [0, cφ, −sφ], [0, sφ/cθ, cφ/cθ]]."""
    cth = _safe_cos(theta)
    tth = math.sin(theta) / cth
    sec = 1.0 / cth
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


_rotation_entries_c = _jit(_rotation_entries)
_coriolis_terms_c = _jit(_coriolis_terms)
_restoring_terms_c = _jit(_restoring_terms)
_euler_rate_entries_c = _jit(_euler_rate_entries)


def pack_params(
    momentum: np.ndarray,
    M_inv: np.ndarray,
    d_lin: np.ndarray,
    d_quad: np.ndarray,
    g_coeffs: tuple[float, float, float, float],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What the kernels read, as contiguous arrays: the momentum map [M_RB 0; 0 M_A] (12 x 12),
    M⁻¹, the diagonals of D_L and D_NL, and the four constants of g (eq. 4.6)."""
    return tuple(
        np.ascontiguousarray(a, dtype=float) for a in (momentum, M_inv, d_lin, d_quad, np.asarray(g_coeffs))
    )


@_jit
def state_derivative(x, tau, cur, params, out) -> None:
    """out ← ẋ for x = [η; ν]: η̇ = J(η)ν (eq. 2.40), ν_r = ν − [Rᵀ v_c; 0], and eq. (1)
    ν̇ = M⁻¹(τ − C_RB(ν)ν − C_A(ν_r)ν_r − D(ν_r)ν_r − g(η)) (eqs. 3.46, 4.6, §6.4)."""
    phi, theta, psi = x[3], x[4], x[5]
    u, v, w, p, q, r = x[6], x[7], x[8], x[9], x[10], x[11]
    cphi, sphi = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rotation_entries_c(
        cphi, sphi, cth, sth, math.cos(psi), math.sin(psi)
    )
    t01, t02, t21, t22, _ = _euler_rate_entries_c(cphi, sphi, theta)
    cx, cy, cz = cur[0], cur[1], cur[2]
    ur = u - (r00 * cx + r10 * cy + r20 * cz)
    vr = v - (r01 * cx + r11 * cy + r21 * cz)
    wr = w - (r02 * cx + r12 * cy + r22 * cz)
    nus = np.empty(12)
    nus[0], nus[1], nus[2], nus[3], nus[4], nus[5] = u, v, w, p, q, r
    nus[6], nus[7], nus[8], nus[9], nus[10], nus[11] = ur, vr, wr, p, q, r
    momentum, M_inv, d_lin, d_quad, gc = params
    pm = momentum @ nus  # [M_RB ν; M_A ν_r]
    crb = _coriolis_terms_c((pm[0], pm[1], pm[2], pm[3], pm[4], pm[5]), (u, v, w, p, q, r))
    ca = _coriolis_terms_c((pm[6], pm[7], pm[8], pm[9], pm[10], pm[11]), (ur, vr, wr, p, q, r))
    g = _restoring_terms_c((gc[0], gc[1], gc[2], gc[3]), cphi, sphi, cth, sth)
    rest = np.empty(6)
    for i in range(6):
        nr = nus[6 + i]
        lost = crb[i] + ca[i] + (d_lin[i] + d_quad[i] * abs(nr)) * nr + g[i]
        rest[i] = tau[i] - lost
    out[0] = r00 * u + r01 * v + r02 * w
    out[1] = r10 * u + r11 * v + r12 * w
    out[2] = r20 * u + r21 * v + r22 * w
    out[3] = p + t01 * q + t02 * r
    out[4] = cphi * q - sphi * r
    out[5] = t21 * q + t22 * r
    out[6:] = M_inv @ rest


@_jit
def rk4_step(x, tau, cur, h, params, work) -> None:
    """x ← x + h/6 (k1 + 2 k2 + 2 k3 + k4), τ and the current held over the step (classical RK4;
    the plant's integrator). work: a (5, 12) scratch array."""
    k1, k2, k3, k4, xs = work[0], work[1], work[2], work[3], work[4]
    state_derivative(x, tau, cur, params, k1)
    xs[:] = x + (0.5 * h) * k1
    state_derivative(xs, tau, cur, params, k2)
    xs[:] = x + (0.5 * h) * k2
    state_derivative(xs, tau, cur, params, k3)
    xs[:] = x + h * k3
    state_derivative(xs, tau, cur, params, k4)
    k2 += k3
    k2 *= 2.0
    k1 += k4
    k1 += k2
    k1 *= h / 6.0
    x += k1
