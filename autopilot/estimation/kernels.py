"""The navigation filter's per-tick arithmetic compiled with numba (issue 19).

Each function here is the one statement of its step; `process_model` and `nav_filter` call them
and keep the decisions (gates, resets, counters) in Python. Per tick this replaces some thirty
small numpy calls, each costing more in CPython's dispatch than its arithmetic, by three or four
compiled calls. Written for float64 C-contiguous arrays, as the filter preallocates them;
compiled once per machine and cached beside this file (`warm()`, called by the Makefile).

Equations: the process model f(x, τ) of `process_model` (η̇ = J(η)ν, Fossen 2011 eq. 2.40;
ν̇ = eq. (1) with the estimated current, + d), its Euler step and F = I + dt ∂f/∂x, and the EKF
update K = P Hᵀ S⁻¹, S = H P Hᵀ + R, x ← x + K y, P ← P − K S Kᵀ (Simon 2006, eq. 13.47).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from autopilot.estimation import state_layout
from autopilot.vehicle import kernels as vehicle_kernels

_jit = numba.njit(cache=True)

wrap_angle = _jit(state_layout.wrap_angle)
_ROLL, _YAW = state_layout.ROLL, state_layout.YAW


@_jit
def wrap_state(x) -> None:
    """`state_layout.wrap_state` on the compiled `wrap_angle`."""
    x[_ROLL] = wrap_angle(x[_ROLL])
    x[_YAW] = wrap_angle(x[_YAW])


FD_COLUMNS = np.array(state_layout.FD_COLUMNS, dtype=np.int64)


@_jit
def derivative(x, tau, cur, params, out) -> None:
    """out ← f(x, τ): out[:12] = [J(η)ν; ν̇] of eq. (1) with the horizontal current v_c = x[15:17]
    (`vehicle.kernels.state_derivative`), ν̇₁ += d = x[17:20]; out[12:] (b_g, v_c, d: random
    walks) is left as it is, zero. cur: a (3,) scratch for [v_N, v_E, 0]."""
    cur[0] = x[15]
    cur[1] = x[16]
    cur[2] = 0.0
    vehicle_kernels.state_derivative(x[:12], tau, cur, params, out[:12])
    out[6] += x[17]
    out[7] += x[18]
    out[8] += x[19]


@_jit
def refresh_jacobian(x, xdot, Fc, tau, params, col, ncols, h, work) -> int:
    """`ncols` of ∂f/∂x's dependent columns (FD_COLUMNS), from column index `col` on in turn, by
    forward differences of f (step h) about x, where f = xdot. work: a (3, N) scratch (x + h e_c,
    f there, the current). Returns the next column index."""
    xp, fp, cur = work[0], work[1], work[2, :3]
    ncol = FD_COLUMNS.shape[0]
    for _ in range(ncols):
        c = FD_COLUMNS[col]
        col = (col + 1) % ncol
        xp[:] = x
        xp[c] += h
        derivative(xp, tau, cur, params, fp)
        for i in range(12):
            Fc[i, c] = (fp[i] - xdot[i]) / h
    return col


@_jit
def predict_x(x, xdot, Fc, F, Q, qc2, tau, dt, params, col, ncols, h, work) -> int:
    """One Euler step of the process model: ẋ = f(x, τ), `ncols` Jacobian columns refreshed
    (`refresh_jacobian`), F = I + dt ∂f/∂x, Q = diag(q²) dt, x ← x + dt ẋ (roll and yaw
    wrapped). Returns the next Jacobian column index."""
    derivative(x, tau, work[2, :3], params, xdot)
    col = refresh_jacobian(x, xdot, Fc, tau, params, col, ncols, h, work)
    n = x.shape[0]
    for i in range(n):
        for j in range(n):
            F[i, j] = Fc[i, j] * dt
        F[i, i] += 1.0
        Q[i, i] = qc2[i] * dt
        x[i] += xdot[i] * dt
    wrap_state(x)
    return col


@_jit
def innovation(P, H, R, y, b0, lag, qc2, PHt, S, Sinv, Sinv_y) -> float:
    """S = H P Hᵀ + R, S⁻¹, S⁻¹ y and the NIS yᵀ S⁻¹ y; P Hᵀ kept in PHt for `correct`.

    b0 ≥ 0: H selects the states b0 … b0+m−1 (h(x) = x[block]); P Hᵀ is then P's columns and
    diag(q²)·lag is added to S (the process noise since the sample was taken, `NavFilter._direct`).
    b0 < 0: H is dense (the IMU), lag is not used."""
    n, m = P.shape[0], y.shape[0]
    if b0 >= 0:
        for i in range(n):
            for j in range(m):
                PHt[i, j] = P[i, b0 + j]
        for i in range(m):
            for j in range(m):
                S[i, j] = PHt[b0 + i, j] + R[i, j]
            if lag > 0.0:
                S[i, i] += qc2[b0 + i] * lag
    else:
        PHt[:, :] = P @ H.T
        S[:, :] = H @ PHt + R
    if m == 1:
        Sinv[0, 0] = 1.0 / S[0, 0]
    else:
        Sinv[:, :] = np.linalg.inv(S)
    nis = 0.0
    for i in range(m):
        acc = 0.0
        for j in range(m):
            acc += Sinv[i, j] * y[j]
        Sinv_y[i] = acc
        nis += y[i] * acc
    return nis


@_jit
def correct(x, P, A, H, b0, PHt, Sinv, Sinv_y, K, HA) -> None:
    """The update after `innovation` accepted it: K = P Hᵀ S⁻¹, x ← x + P Hᵀ S⁻¹ y (roll, yaw
    wrapped), the tick's error transition A ← A − K H A (for later delayed fusion, `delay_line`),
    P ← P − K (P Hᵀ)ᵀ. K and HA: (N, m) and (m, N) scratch."""
    m = Sinv_y.shape[0]
    K[:, :] = PHt @ Sinv
    x += PHt @ Sinv_y
    wrap_state(x)
    if b0 >= 0:
        HA[:, :] = A[b0 : b0 + m, :]
    else:
        HA[:, :] = H @ A
    A -= K @ HA
    P -= K @ PHt.T


@_jit
def symmetrize(P) -> None:
    """P ← (P + Pᵀ)/2 in place (the updates' P − K S Kᵀ drifts from symmetry by rounding)."""
    n = P.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            m = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = m
            P[j, i] = m


@_jit
def imu_model(x, xdot, hx, H, g) -> None:
    """h(x) and ∂h/∂x of the IMU at the body origin: gyro ω + b_g, accelerometer
    ν̇₁ + ω×v + g(sθ, −cθ sφ, −cθ cφ) (= ν̇₁ + ω×v − Rᵀ g e₃), ν̇₁ = xdot[6:9]; H's gravity, S(ω)
    and −S(v) columns (φ, θ, ψ, u, v, w, p, q, r) written, its constant ones left as set."""
    cphi, sphi = math.cos(x[3]), math.sin(x[3])
    cth, sth = math.cos(x[4]), math.sin(x[4])
    u, v, w, p, q, r = x[6], x[7], x[8], x[9], x[10], x[11]
    for i in range(3):
        hx[i] = x[9 + i] + x[12 + i]
    hx[3] = xdot[6] + q * w - r * v + g * sth
    hx[4] = xdot[7] + r * u - p * w - g * cth * sphi
    hx[5] = xdot[8] + p * v - q * u - g * cth * cphi
    H[3, 3], H[3, 4], H[3, 5], H[3, 6], H[3, 7], H[3, 8] = 0.0, g * cth, 0.0, 0.0, -r, q
    H[3, 9], H[3, 10], H[3, 11] = 0.0, w, -v
    H[4, 3], H[4, 4], H[4, 5], H[4, 6], H[4, 7], H[4, 8] = -g * cth * cphi, g * sth * sphi, 0.0, r, 0.0, -p
    H[4, 9], H[4, 10], H[4, 11] = -w, 0.0, u
    H[5, 3], H[5, 4], H[5, 5], H[5, 6], H[5, 7], H[5, 8] = g * cth * sphi, g * sth * cphi, 0.0, -q, p, 0.0
    H[5, 9], H[5, 10], H[5, 11] = v, -u, 0.0


@_jit
def within(v, limit) -> bool:
    """Every component finite and within ±limit (a sensor's full scale; NaN fails)."""
    for i in range(v.shape[0]):  # noqa: SIM110 (compiled: a loop, not a generator)
        if not abs(v[i]) <= limit:
            return False
    return True


@_jit
def outputs(x, P, Fc, yaw_extra_var, eta, eta_dot, cov, G) -> None:
    """η = x[:6], η̇ = J(η)ν (eq. 2.40) and Cov[η; η̇] = G P[:12,:12] Gᵀ with
    G = [[I, 0], [∂(Jν)/∂η, J]] (∂(Jν)/∂η = Fc[:6, :6]), plus yaw_extra_var on yaw's variance.
    G: a (12, 12) scratch whose upper half is [I, 0]."""
    cphi, sphi = math.cos(x[3]), math.sin(x[3])
    cth, sth = math.cos(x[4]), math.sin(x[4])
    R = vehicle_kernels._rotation_entries_c(cphi, sphi, cth, sth, math.cos(x[5]), math.sin(x[5]))
    t01, t02, t21, t22, _ = vehicle_kernels._euler_rate_entries_c(
        cphi, sphi, sth, vehicle_kernels._safe_cos_c(x[4])
    )
    T = (1.0, t01, t02, 0.0, cphi, -sphi, 0.0, t21, t22)
    for i in range(6):
        for j in range(6):
            G[6 + i, j] = Fc[i, j]
            G[6 + i, 6 + j] = 0.0
    for i in range(3):
        for j in range(3):
            G[6 + i, 6 + j] = R[3 * i + j]
            G[9 + i, 9 + j] = T[3 * i + j]
    for i in range(6):
        eta[i] = x[i]
        acc = 0.0
        for j in range(6):
            acc += G[6 + i, 6 + j] * x[6 + j]
        eta_dot[i] = acc
    cov[:, :] = G @ np.ascontiguousarray(P[:12, :12]) @ G.T
    cov[5, 5] += yaw_extra_var


_loaded = False


def load() -> None:
    """`warm()` once per process: a filter's constructor calls it, so that loading the compiled
    code from the cache (about a second) happens at start-up, not at the loop's first fused sample."""
    global _loaded
    if not _loaded:
        warm()
        _loaded = True


def warm() -> None:
    """Compile (or load from the cache) every kernel for the types the filter calls them with."""
    from autopilot.vehicle.model import VehicleModel
    from autopilot.vehicle.params import DEFAULT_VEHICLE

    params = VehicleModel(DEFAULT_VEHICLE)._kernel_params
    n = state_layout.N_STATE
    x, P, F = np.zeros(n), np.eye(n), np.eye(n)
    predict_x(
        x,
        np.zeros(n),
        np.zeros((n, n)),
        F,
        np.zeros((n, n)),
        np.ones(n),
        np.zeros(6),
        0.01,
        params,
        0,
        1,
        1e-6,
        np.zeros((3, n)),
    )
    for m, b0 in ((6, -1), (1, 5), (3, 6)):
        H = np.zeros((m, n))
        PHt, S, Sinv, y, K, HA = (
            np.zeros((n, m)),
            np.zeros((m, m)),
            np.zeros((m, m)),
            np.zeros(m),
            np.zeros((n, m)),
            np.zeros((m, n)),
        )
        innovation(P, H, np.eye(m), y, b0, 0.0, np.ones(n), PHt, S, Sinv, np.zeros(m))
        correct(x, P, np.eye(n), H, b0, PHt, Sinv, np.zeros(m), K, HA)
    imu_model(x, np.zeros(n), np.zeros(6), np.zeros((6, n)), 9.81)
    within(np.zeros(3), 1.0)
    symmetrize(P)
    outputs(x, P, np.zeros((n, n)), 0.0, np.zeros(6), np.zeros(6), np.zeros((12, 12)), np.eye(12))
