"""Eq. (1) compiled for the hot path (issue 19): ẋ = f(x, τ) and the plant's RK4 step.

Built from `terms.py`, the one source of the vehicle's kinematics and kinetics terms: `numba.njit`
compiles a copy of each of those functions (the Python function stays as it is, `model.py` calls
it). Same operations in the same order, no fastmath: the compiled derivative equals
`VehicleModel`'s Python arithmetic bit for bit (tests/test_kernels.py, also against the same code
run as Python with NUMBA_DISABLE_JIT). Imported only where they are called (`VehicleModel.
state_derivative`, `rk4_step`: the plant and the navigation filter), so a process that never
integrates eq. (1) does not load numba. Compiled once per machine and cached beside this file
(numba's `cache=True`; `warm()` after installing).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from autopilot.vehicle import terms

_jit = numba.njit(cache=True)
SCRATCH = 6  # floats of `state_derivative`'s optional scratch

_safe_cos_c = _jit(terms._safe_cos)
_rotation_entries_c = _jit(terms._rotation_entries)
_coriolis_terms_c = _jit(terms._coriolis_terms)
_restoring_terms_c = _jit(terms._restoring_terms)
_euler_rate_entries_c = _jit(terms._euler_rate_entries)
_inverse_euler_rate_entries_c = _jit(terms._inverse_euler_rate_entries)
_body_velocity_from_c = _jit(terms._body_velocity_from)
_earth_velocity_c = _jit(terms._earth_velocity)
_earth_acceleration_c = _jit(terms._earth_acceleration)


def as_kernel_array(a: np.ndarray) -> np.ndarray:
    """a as the kernels are compiled for (float64, C-contiguous, writable): the array itself when
    it already is one, else a copy. A read-only array would be a new type, compiled anew."""
    a = np.asarray(a, dtype=float)
    if a.flags.writeable and a.flags.c_contiguous:
        return a
    return np.array(a, dtype=float, order="C")


def warm() -> None:
    """Compile (or load from the cache) every kernel for the argument types the project uses,
    so a process's first tick does not pay for it (the Makefile calls this after installing)."""
    x, tau, cur, work = np.zeros(12), np.zeros(6), np.zeros(3), np.zeros((5, 12))
    params = (np.eye(12), np.eye(6), np.zeros(6), np.zeros(6), np.zeros(4))  # VehicleModel's layout
    state_derivative(x, tau, cur, params, np.empty(12))
    earth_velocity(x, np.empty(6))
    rk4_step(x, tau, cur, 0.001, params, work)
    rk4_step(x, tau, cur, 0.001, params, work, np.empty(SCRATCH))
    for with_A in (True, False):
        earth_frame_force(
            tau, tau, tau, params, np.eye(6), with_A, np.zeros((4, 12)), np.empty(SCRATCH), np.empty(6)
        )


@_jit
def _attitude(phi, theta, psi):
    """The attitude's trig, R's entries and T's (Fossen 2011, eq. 2.40) that eq. (1)'s terms share:
    (cos φ, sin φ, cos θ, sin θ, R, T), T from cos θ kept off zero (`terms._safe_cos`)."""
    cphi, sphi = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    rot = _rotation_entries_c(cphi, sphi, cth, sth, math.cos(psi), math.sin(psi))
    return cphi, sphi, cth, sth, rot, _euler_rate_entries_c(cphi, sphi, sth, _safe_cos_c(theta))


@_jit
def earth_velocity(x, out) -> None:
    """out[:6] ← η̇ = J(η)ν for x = [η; ν] (eq. 2.40), as `state_derivative` forms its out[:6]."""
    cphi, sphi, _, _, rot, t = _attitude(x[3], x[4], x[5])
    nu = (x[6], x[7], x[8], x[9], x[10], x[11])
    out[0], out[1], out[2], out[3], out[4], out[5] = _earth_velocity_c(rot, cphi, sphi, t, nu)


@_jit
def state_derivative(x, tau, cur, params, out, scratch=None) -> None:
    """out ← ẋ for x = [η; ν]: η̇ = J(η)ν (eq. 2.40), ν_r = ν − [Rᵀ v_c; 0], and eq. (1)
    ν̇ = M⁻¹(τ − C_RB(ν)ν − C_A(ν_r)ν_r − D(ν_r)ν_r − g(η)) (eqs. 3.46, 4.6, §6.4). params: the
    momentum map [M_RB 0; 0 M_A] (12 x 12), M⁻¹, the diagonals of D_L and D_NL and the four
    constants of g, as `VehicleModel` holds them. scratch: None (the products by BLAS, as the
    single-vehicle plant has them), or a (SCRATCH,) array for the batched kernel's loop over
    vehicles: then nothing is allocated and the two products are sums over j in order."""
    u, v, w, p, q, r = x[6], x[7], x[8], x[9], x[10], x[11]
    cphi, sphi, cth, sth, rot, t = _attitude(x[3], x[4], x[5])
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
    cx, cy, cz = cur[0], cur[1], cur[2]
    ur = u - (r00 * cx + r10 * cy + r20 * cz)
    vr = v - (r01 * cx + r11 * cy + r21 * cz)
    wr = w - (r02 * cx + r12 * cy + r22 * cz)
    nu = (u, v, w, p, q, r)
    nu_r = (ur, vr, wr, p, q, r)
    momentum, M_inv, d_lin, d_quad, gc = params
    if scratch is None:
        nus = np.empty(12)
        nus[0], nus[1], nus[2], nus[3], nus[4], nus[5] = nu
        nus[6], nus[7], nus[8], nus[9], nus[10], nus[11] = nu_r
        pm = momentum @ nus  # [M_RB ν; M_A ν_r]
        a = (pm[0], pm[1], pm[2], pm[3], pm[4], pm[5])
        b = (pm[6], pm[7], pm[8], pm[9], pm[10], pm[11])
    else:  # [M_RB 0; 0 M_A] has zero off-diagonal blocks (VehicleModel): each half from its own
        a = _block_times(momentum, 0, nu)  # block is the full row's value (its other six terms
        b = _block_times(momentum, 6, nu_r)  # add zeros)
    crb = _coriolis_terms_c(a, nu)
    ca = _coriolis_terms_c(b, nu_r)
    g = _restoring_terms_c((gc[0], gc[1], gc[2], gc[3]), cphi, sphi, cth, sth)
    rest = np.empty(6) if scratch is None else scratch[:6]
    for i in range(6):
        nr = nu_r[i]
        lost = crb[i] + ca[i] + (d_lin[i] + d_quad[i] * abs(nr)) * nr + g[i]
        rest[i] = tau[i] - lost
    out[0], out[1], out[2], out[3], out[4], out[5] = _earth_velocity_c(rot, cphi, sphi, t, nu)
    if scratch is None:
        out[6:] = M_inv @ rest
    else:
        out[6], out[7], out[8], out[9], out[10], out[11] = _block_times(
            M_inv, 0, (rest[0], rest[1], rest[2], rest[3], rest[4], rest[5])
        )


@_jit
def _block_times(M, r0, v):
    """(Σ_j M[r0 + i, r0 + j] v[j] for i = 0..5): the 6 x 6 diagonal block of M from row and
    column r0 times the six floats v, each row summed over j in order from 0.0, written out term
    by term (a loop over j compiles to one four times slower)."""
    a0, a1, a2, a3, a4, a5 = v
    return (
        _row6(M, r0, r0, a0, a1, a2, a3, a4, a5),
        _row6(M, r0 + 1, r0, a0, a1, a2, a3, a4, a5),
        _row6(M, r0 + 2, r0, a0, a1, a2, a3, a4, a5),
        _row6(M, r0 + 3, r0, a0, a1, a2, a3, a4, a5),
        _row6(M, r0 + 4, r0, a0, a1, a2, a3, a4, a5),
        _row6(M, r0 + 5, r0, a0, a1, a2, a3, a4, a5),
    )


@_jit
def _row6(M, k, c, a0, a1, a2, a3, a4, a5) -> float:
    """Σ_j M[k, c + j] a_j over j = 0..5 in order, from 0.0."""
    return (
        0.0
        + M[k, c] * a0
        + M[k, c + 1] * a1
        + M[k, c + 2] * a2
        + M[k, c + 3] * a3
        + M[k, c + 4] * a4
        + M[k, c + 5] * a5
    )


@_jit
def _axpy_into(x, a, k, out) -> None:
    """out ← x + a k elementwise (what `x + a * k` computes, without its two temporaries)."""
    for i in range(x.shape[0]):
        out[i] = x[i] + a * k[i]


@_jit
def rk4_step(x, tau, cur, h, params, work, scratch=None) -> None:
    """x ← x + h/6 (k1 + 2 k2 + 2 k3 + k4), τ and the current held over the step (classical RK4;
    the plant's integrator). work: a (5, 12) scratch array; scratch: as `state_derivative`'s
    (given, the step allocates nothing)."""
    k1, k2, k3, k4, xs = work[0], work[1], work[2], work[3], work[4]
    if scratch is None:
        state_derivative(x, tau, cur, params, k1)
        xs[:] = x + (0.5 * h) * k1
        state_derivative(xs, tau, cur, params, k2)
        xs[:] = x + (0.5 * h) * k2
        state_derivative(xs, tau, cur, params, k3)
        xs[:] = x + h * k3
        state_derivative(xs, tau, cur, params, k4)
    else:
        state_derivative(x, tau, cur, params, k1, scratch)
        _axpy_into(x, 0.5 * h, k1, xs)
        state_derivative(xs, tau, cur, params, k2, scratch)
        _axpy_into(x, 0.5 * h, k2, xs)
        state_derivative(xs, tau, cur, params, k3, scratch)
        _axpy_into(x, h, k3, xs)
        state_derivative(xs, tau, cur, params, k4, scratch)
    # k2 += k3, k2 *= 2, k1 += k4, k1 += k2, k1 *= h/6, x += k1: the same operations in one pass
    sixth = h / 6.0
    for i in range(x.shape[0]):
        x[i] += ((k1[i] + k4[i]) + (k2[i] + k3[i]) * 2.0) * sixth


@_jit
def body_force_direction(eta, eta_dot, a, params, with_A, work, scratch, z) -> None:
    """z ← J⁻¹(a − A) for one vehicle (with_A False: J⁻¹ a), the part of τ = M_η (a − A) = M J⁻¹(a − A)
    that depends on the state (`VehicleModel.earth_frame_terms`; the nominal model, no current):
    ν = J⁻¹ η̇, ν̇ = M⁻¹(−C(ν)ν − D(ν)ν − g(η)) from eq. (1) (`state_derivative`, τ = 0, no current),
    A = J ν̇ + J̇ν (eq. 14), J⁻¹ = diag(Rᵀ, T⁻¹). eta, eta_dot, a: any (6,) float views; work:
    a (3, 12) scratch; scratch: `state_derivative`'s (SCRATCH,)."""
    cphi, sphi, _, sth, rot, t = _attitude(eta[3], eta[4], eta[5])
    t_inv = _inverse_euler_rate_entries_c(cphi, sphi, sth, t[4])
    if with_A:
        x, xdot, zero = work[0], work[1], work[2]
        ed = (eta_dot[0], eta_dot[1], eta_dot[2], eta_dot[3], eta_dot[4], eta_dot[5])
        nu = _body_velocity_from_c(rot, cphi, sphi, t_inv, ed)
        for i in range(6):
            x[i] = eta[i]
            x[6 + i] = nu[i]
            zero[i] = 0.0
        state_derivative(x, zero[:6], zero[6:9], params, xdot, scratch)
        nu_dot = (xdot[6], xdot[7], xdot[8], xdot[9], xdot[10], xdot[11])
        A = _earth_acceleration_c(rot, cphi, sphi, sth, t, nu, nu_dot)
        y = (a[0] - A[0], a[1] - A[1], a[2] - A[2], a[3] - A[3], a[4] - A[4], a[5] - A[5])
    else:
        y = (a[0], a[1], a[2], a[3], a[4], a[5])
    zb = _body_velocity_from_c(rot, cphi, sphi, t_inv, y)
    for i in range(6):
        z[i] = zb[i]


@_jit
def earth_frame_force(eta, eta_dot, a, params, M, with_A, work, scratch, out) -> None:
    """out ← τ = M_η (a − A) = M J⁻¹(a − A) for one vehicle (with_A False: M J⁻¹ a, the PID's
    M_η a): the body force a control law that asks η̈ = a needs (eq. 14, `VehicleModel.
    earth_frame_terms`), M (6, 6) the model's mass matrix. work: (4, 12) scratch."""
    z = work[3, :6]
    body_force_direction(eta, eta_dot, a, params, with_A, work, scratch, z)
    out[0], out[1], out[2], out[3], out[4], out[5] = _block_times(M, 0, (z[0], z[1], z[2], z[3], z[4], z[5]))
