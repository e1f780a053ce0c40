"""The batched kernel's compiled loops over the vehicle axis (issue 18): numba, `cache=True`.

`advance` is `Plant.advance_to` for B vehicles at once: per vehicle, per internal step, the
thrusters' exact first-order lag and step mean (`ThrusterBank.step`), its fault's k(t) at the
step's midpoint (`ThrusterFault.loss_at`, eqs. 32/33, OFF, intermittent), τ = B0 T, one RK4 step
of eq. (1) — `autopilot.vehicle.kernels.rk4_step` itself, with that vehicle's own truth
parameters (the one source of the equation, the same compiled code the single-vehicle plant
runs) — and the Gauss–Markov current of eq. (31) stepped exactly after it.

The current's standard normals are drawn in Python from each vehicle's own generator (numba has
no numpy `Generator`) and handed in as a (B, n) buffer; the loop reads column `nxt` onwards, one
column per internal step, as `CurrentModel` reads its stream one draw per step.

Each vehicle is stepped on its own (no operation mixes two vehicles), so a vehicle's result does
not depend on the batch it is in. `warm()` compiles (or loads from numba's cache) for the types
the kernel uses; call it after installing, as `autopilot.vehicle.kernels.warm()` is.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from autopilot.vehicle.kernels import SCRATCH, body_force_direction, earth_velocity, rk4_step
from sil_plant.world.thrusters import FaultKind

_jit = numba.njit(cache=True)

_ABRUPT = int(FaultKind.ABRUPT)
_INCIPIENT = int(FaultKind.INCIPIENT)
_OFF = int(FaultKind.OFF)
_INTERMITTENT = int(FaultKind.INTERMITTENT)
_NONE = int(FaultKind.NONE)


@_jit
def loss_at(kind, onset, loss, tau_s, period, duty, t) -> float:
    """k(t) ∈ [0, 1] of one thruster fault (`ThrusterFault.loss_at`: eq. 32 abrupt, eq. 33
    incipient, intermittent on/off at its duty, OFF)."""
    if kind == _NONE or t < onset:
        return 0.0
    if kind == _ABRUPT:
        return loss
    if kind == _INCIPIENT:
        return loss * (1.0 - math.exp(-(t - onset) / tau_s))
    if kind == _INTERMITTENT:
        phase = np.fmod(t - onset, period)  # C fmod, exact as math.fmod
        return 1.0 if phase < duty * period else 0.0
    return 1.0


@_jit
def advance(
    x,  # (B, 12) truth [η; ν], updated in place
    response,  # (B, 8) thrusters' response, updated in place
    target,  # (B, 8) thrusters' target thrust
    faults,  # (B, 6) kind, onset, loss, tau, period, duty
    f_idx,  # (B,) faulted thruster
    speed,  # (B,) current speed, updated in place
    normals,  # (B, n) standard normals of each vehicle's current stream
    nxt,  # first unread column of normals
    cur,  # (6,) direction (3), enabled, μ, stationary mean; (4,) below: noise variance, bound
    cur2,  # (2,) noise variance, bound
    B0,  # (6, 8) thruster geometry
    mom,  # (B, 12, 12) truth momentum maps
    minv,  # (B, 6, 6) truth M⁻¹
    dl,  # (B, 6)
    dq,  # (B, 6)
    gc,  # (B, 4)
    t0,  # plant time now
    t,  # advance to
    h,  # internal step
    tc,  # thrusters' time constant
    eps,  # the plant's step tolerance
) -> int:
    """Plant.advance_to(t) for every vehicle: whole internal steps of h, then one shorter step to
    reach t exactly. Returns the new `nxt` (columns of `normals` consumed: one per step)."""
    n = int((t - t0) / h + eps)
    steps = np.empty(n + 1)
    starts = np.empty(n + 1)
    t_plant = t0
    for k in range(1, n + 1):
        steps[k - 1] = h
        starts[k - 1] = t_plant
        t_plant = t0 + k * h
    m = n
    rest = t - t_plant
    if rest > eps * h:
        steps[n] = rest
        starts[n] = t_plant
        m = n + 1
    B = x.shape[0]
    enabled = cur[3] != 0.0
    mu, mean_v, noise_var, bound = cur[4], cur[5], cur2[0], cur2[1]
    work = np.empty((5, 12))
    scratch = np.empty(SCRATCH)
    tau = np.empty(6)
    c = np.zeros(3)
    mean = np.empty(8)
    # the factors every vehicle's step s shares: the lag's decay and mean gain, the current's
    # decay, drift and noise scale (the same expressions, evaluated once per step instead of per vehicle)
    alphas, gains = np.empty(m), np.empty(m)
    decays, drifts, sigmas = np.empty(m), np.empty(m), np.empty(m)
    for s in range(m):
        dt = steps[s]
        if tc > 0.0:
            alphas[s] = math.exp(-dt / tc)
            gains[s] = tc / dt * (1.0 - alphas[s])
        if enabled:
            a = math.exp(-mu * dt)
            decays[s] = a
            drifts[s] = (1.0 - a) * mean_v
            sigmas[s] = math.sqrt(noise_var * (1.0 - a * a) / (2.0 * mu))
    for b in range(B):
        xb = x[b]
        params = (mom[b], minv[b], dl[b], dq[b], gc[b])
        for s in range(m):
            dt = steps[s]
            ts = starts[s]
            # ThrusterBank.step: exact lag, the step's mean response, the fault at the midpoint
            if tc > 0.0:
                alpha = alphas[s]
                gain = gains[s]
                for i in range(8):
                    decay = response[b, i] - target[b, i]
                    mean[i] = decay * gain + target[b, i]
                    response[b, i] = target[b, i] + decay * alpha
            else:
                for i in range(8):
                    response[b, i] = target[b, i]
                    mean[i] = target[b, i]
            fb = faults[b]
            if int(fb[0]) != _NONE:
                k_loss = loss_at(int(fb[0]), fb[1], fb[2], fb[3], fb[4], fb[5], ts + 0.5 * dt)
                mean[f_idx[b]] *= 1.0 - k_loss
            for r in range(6):
                acc = 0.0
                for j in range(8):
                    acc += B0[r, j] * mean[j]
                tau[r] = acc
            if enabled:
                for r in range(3):
                    c[r] = cur[r] * speed[b]
            rk4_step(xb, tau, c, dt, params, work, scratch)
            if enabled:  # CurrentModel.step: eq. (31) exact over dt
                v = decays[s] * speed[b] + drifts[s] + sigmas[s] * normals[b, nxt + s]
                speed[b] = -bound if v < -bound else (bound if v > bound else v)
    return nxt + (m if enabled else 0)


@_jit
def earth_rates(x, out) -> None:
    """out[:, b] ← η̇ = J(η)ν of every vehicle's truth x[b] = [η; ν] (eq. 2.40, the vehicle's own
    `kernels.earth_velocity`); x (B, 12), out (6, B)."""
    row = np.empty(6)
    for b in range(x.shape[0]):
        earth_velocity(x[b], row)
        for i in range(6):
            out[i, b] = row[i]


@_jit
def dense_matvec(M, v, out) -> None:
    """out[:, b] ← M v[:, b] for every vehicle b, M (n, m) shared: each row summed over j in order
    from M[i, 0] v[0] (`kernel._matvec`'s arithmetic, written once here as a loop; the vehicle
    loop innermost, contiguous, so that it vectorises)."""
    n, m = M.shape
    B = v.shape[1]
    for i in range(n):
        a = M[i, 0]
        for b in range(B):
            out[i, b] = a * v[0, b]
        for j in range(1, m):
            a = M[i, j]
            for b in range(B):
                out[i, b] += a * v[j, b]


@_jit
def csr_matvec(starts, cols, vals, v, out) -> None:
    """out[:, b] ← M v[:, b] for every vehicle b, M (n, m) shared, given by its non-zero entries
    row by row (row i: vals[starts[i]:starts[i + 1]] at columns cols[...], in column order); each
    row summed over them in order (the dense sum accumulated over j in order, a zero term adding
    nothing); a row with none gives 0.0. The vehicle loop innermost (it vectorises)."""
    B = v.shape[1]
    for i in range(starts.shape[0] - 1):
        lo, hi = starts[i], starts[i + 1]
        if hi == lo:
            for b in range(B):
                out[i, b] = 0.0
            continue
        a, c = vals[lo], cols[lo]
        for b in range(B):
            out[i, b] = a * v[c, b]
        for k in range(lo + 1, hi):
            a, c = vals[k], cols[k]
            for b in range(B):
                out[i, b] += a * v[c, b]


def csr(M: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """M's non-zero entries row by row, as `csr_matvec` takes them (starts, cols, vals)."""
    rows, cols = np.nonzero(M)  # row-major: each row's columns in order
    starts = np.searchsorted(rows, np.arange(M.shape[0] + 1)).astype(np.int64)
    return starts, cols.astype(np.int64), np.ascontiguousarray(M[rows, cols], dtype=float)


@_jit
def rbf_exponent(c, c_sq, inv2b2, e, e_dot, sums, out) -> None:
    """out[j, b] ← min(c_j Σx − (c_sq_j + inv2b2 Σx²), 0) for x = [e; ė] of every vehicle b: the
    exponent of h(x) (eq. 18, `RbfNetwork.basis`) for centres that are one value per node
    (c_j·x = c_j Σx), each sum over x's twelve rows in order (as `kernel._rowsum`); NaN stays NaN.
    c, c_sq (J,), e and ė (6, B), sums (2, B) scratch, out (J, B)."""
    n, B = e.shape
    sx, sxx = sums[0], sums[1]
    for b in range(B):
        sx[b] = e[0, b]
        sxx[b] = e[0, b] * e[0, b]
    for i in range(1, 2 * n):
        rows, r = (e, i) if i < n else (e_dot, i - n)
        for b in range(B):
            v = rows[r, b]
            sx[b] += v
            sxx[b] += v * v
    for j in range(c.shape[0]):
        for b in range(B):
            a = c[j] * sx[b] - (c_sq[j] + inv2b2 * sxx[b])
            out[j, b] = 0.0 if a > 0.0 else a


@_jit
def rbf_output(W, h, out) -> None:
    """out[i, b] ← D̂ = Ŵᵀh (eq. 19) for every vehicle: Σ_j h[j, b] W[j, i, b] over the nodes in
    order from j = 0 (the vehicle loop innermost). W (J, 6, B), h (J, B), out (6, B)."""
    J, n, B = W.shape
    for i in range(n):
        for b in range(B):
            out[i, b] = h[0, b] * W[0, i, b]
        for j in range(1, J):
            for b in range(B):
                out[i, b] += h[j, b] * W[j, i, b]


@_jit
def rbf_adapt(W, h, gain, decay, s) -> None:
    """Ŵ ← Ŵ decay + h (gain s) elementwise (eqs. 21/36 exact over the tick, `RbfNetwork.adapt`):
    W (J, 6, B), h (J, B), gain and decay (6,), s (6, B)."""
    J, n, B = W.shape
    for j in range(J):
        for i in range(n):
            g, d = gain[i], decay[i]
            for b in range(B):
                W[j, i, b] = W[j, i, b] * d + h[j, b] * (g * s[i, b])


@_jit
def helix_references(t, cn, ce, R, w, phase, z0, desc, t0, dur, psi, eta_d, dot, ddot) -> None:
    """`Helix.reference(t)` (fixed heading) for every vehicle b: η_d, η̇_d, η̈_d into (6, B) each,
    from each vehicle's helix parameters (B,). Before its start and after its duration a helix
    holds its end point at rest."""
    for b in range(cn.shape[0]):
        tau = t - t0[b]
        moving = True
        if tau < 0.0:
            tau, moving = 0.0, False
        elif tau > dur[b]:
            tau, moving = dur[b], False
        bearing = phase[b] + w[b] * tau
        c, s = math.cos(bearing), math.sin(bearing)
        r = R[b]
        eta_d[0, b] = cn[b] + r * c
        eta_d[1, b] = ce[b] + r * s
        eta_d[2, b] = z0[b] + desc[b] * tau
        eta_d[3, b] = 0.0
        eta_d[4, b] = 0.0
        eta_d[5, b] = psi[b]
        for i in range(6):
            dot[i, b] = 0.0
            ddot[i, b] = 0.0
        if moving:
            dot[0, b] = -r * w[b] * s
            dot[1, b] = r * w[b] * c
            dot[2, b] = desc[b]
            ddot[0, b] = -r * w[b] * w[b] * c
            ddot[1, b] = -r * w[b] * w[b] * s


@_jit
def earth_frame_force(eta, eta_dot, a, params, m_starts, m_cols, m_vals, with_A, out) -> None:
    """out[:, b] ← τ = M J⁻¹ (a − A) for every vehicle b (`VehicleModel.earth_frame_terms`, the
    nominal model, no current): J⁻¹(a − A) per vehicle by `kernels.body_force_direction` (the
    single vehicle's own kernel, `VehicleModel.earth_frame_force`), then M times all of them by
    `csr_matvec`.
    eta, eta_dot, a: (6, B); params: the nominal model's `_kernel_params`; m_*: M (6 x 6) as `csr`
    gives it; with_A False:
    τ = M J⁻¹ a (the PID's M_η a)."""
    B = eta.shape[1]
    work = np.zeros((3, 12))
    scratch = np.empty(SCRATCH)
    z = np.empty((6, B))  # J⁻¹(a − A) per vehicle
    zb = np.empty(6)
    for b in range(B):
        body_force_direction(eta[:, b], eta_dot[:, b], a[:, b], params, with_A, work, scratch, zb)
        for i in range(6):
            z[i, b] = zb[i]
    csr_matvec(m_starts, m_cols, m_vals, z, out)


def warm() -> None:
    """Compile (or load from the cache) every loop here for the kernel's types."""
    B = 1
    dense_matvec(np.eye(6), np.zeros((6, B)), np.empty((6, B)))
    csr_matvec(*csr(np.eye(6)), np.zeros((6, B)), np.empty((6, B)))
    rbf_output(np.zeros((7, 6, B)), np.zeros((7, B)), np.empty((6, B)))
    rbf_exponent(
        np.zeros(7), np.zeros(7), 1.0, np.zeros((6, B)), np.zeros((6, B)), np.empty((2, B)), np.empty((7, B))
    )
    one, six = np.zeros(B), np.empty((6, B))
    helix_references(0.0, one, one, one, one, one, one, one, one, one, one, six, six.copy(), six.copy())
    rbf_adapt(np.zeros((7, 6, B)), np.zeros((7, B)), np.zeros(6), np.zeros(6), np.zeros((6, B)))
    earth_rates(np.zeros((B, 12)), np.empty((6, B)))
    params = (np.eye(12), np.eye(6), np.zeros(6), np.zeros(6), np.zeros(4))  # VehicleModel's layout
    for with_A in (True, False):
        earth_frame_force(
            np.zeros((6, B)),
            np.zeros((6, B)),
            np.zeros((6, B)),
            params,
            *csr(np.eye(6)),
            with_A,
            np.empty((6, B)),
        )
    advance(
        np.zeros((B, 12)),
        np.zeros((B, 8)),
        np.zeros((B, 8)),
        np.zeros((B, 6)),
        np.zeros(B, dtype=np.int64),
        np.zeros(B),
        np.zeros((B, 4)),
        0,
        np.array([1.0, 0.0, 0.0, 1.0, 0.1, 0.0]),
        np.array([0.01, 1.0]),
        np.zeros((6, 8)),
        np.tile(np.eye(12), (B, 1, 1)),
        np.tile(np.eye(6), (B, 1, 1)),
        np.zeros((B, 6)),
        np.zeros((B, 6)),
        np.zeros((B, 4)),
        0.0,
        0.0025,
        0.001,
        0.05,
        1e-9,
    )
