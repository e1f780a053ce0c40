"""The OBFN's equations of motion, written once (paper eq. 1 in Fossen's body-frame form).

    η̇ = J(η) ν                                               (Fossen 2011, eq. 2.40)
    M ν̇ + C_RB(ν) ν + C_A(ν_r) ν_r + D(ν_r) ν_r + g(η) = τ     (paper eq. 1; Fossen 2011, §7.5)
    ν_r = ν − ν_c,  ν_c = [R(Θ)ᵀ v_c; 0]                        (irrotational current)

The plant integrates this with the true (perturbed) parameters; the autopilot evaluates the same
functions with the nominal ones. M_A ν̇_c (the current's acceleration) is neglected, as in eq. (1).

Euler angles are ZYX (roll φ, pitch θ, yaw ψ). T(Θ) has 1/cos θ; at pitch ±90° it is singular.
Guard: cos θ is kept at least COS_THETA_MIN in magnitude (about 0.06° from the singularity), so
every quantity stays finite; the vehicle is not expected to fly there.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from autopilot.vehicle.frame import allocation_matrix
from autopilot.vehicle.params import VehicleParams
from autopilot.vehicle.terms import (  # the float functions of eq. (1), written once
    _body_velocity_from,
    _coriolis_terms,
    _earth_acceleration,
    _euler_rate_entries,
    _inverse_euler_rate_entries,
    _restoring_terms,
    _rotation_entries,
    _safe_cos,
)

_NO_CURRENT = np.zeros(3)  # writable: the kernels are compiled for writable arrays only
_ZERO6 = np.zeros(6)
_ZERO6.flags.writeable = False


def skew(a: np.ndarray) -> np.ndarray:
    """S(a) with S(a) b = a × b (Fossen 2011, §2.1)."""
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def rotation(phi: float, theta: float, psi: float) -> np.ndarray:
    """R_b^n(Θ), body to NED (Fossen 2011, eq. 2.18)."""
    e = _rotation_entries(
        math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta), math.cos(psi), math.sin(psi)
    )
    return np.array(e).reshape(3, 3)


def euler_rate_matrix(phi: float, theta: float) -> np.ndarray:
    """T_Θ(Θ), body rates to Euler-angle rates (Fossen 2011, eq. 2.29), guarded at θ = ±90°."""
    cphi, sphi = math.cos(phi), math.sin(phi)
    t01, t02, t21, t22, _ = _euler_rate_entries(cphi, sphi, math.sin(theta), _safe_cos(theta))
    return np.array([[1.0, t01, t02], [0.0, cphi, -sphi], [0.0, t21, t22]])


def kinematics(eta: np.ndarray) -> np.ndarray:
    """J(η) = diag(R, T) (Fossen 2011, eq. 2.40)."""
    J = np.zeros((6, 6))
    J[:3, :3] = rotation(eta[3], eta[4], eta[5])
    J[3:, 3:] = euler_rate_matrix(eta[3], eta[4])
    return J


def kinematics_rate(eta: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """J̇(η, ν): Ṙ = R S(ω) and Ṫ = ∂T/∂φ φ̇ + ∂T/∂θ θ̇ (differentiating eq. 2.29)."""
    phi, theta, psi = eta[3], eta[4], eta[5]
    R = rotation(phi, theta, psi)
    T = euler_rate_matrix(phi, theta)
    omega = nu[3:]
    phid, thd, _ = T @ omega
    cphi, sphi = math.cos(phi), math.sin(phi)
    cth = _safe_cos(theta)
    sth = math.sin(theta)
    tth, sec = sth / cth, 1.0 / cth
    sec2 = sec * sec
    dT_dphi = np.array([[0.0, cphi * tth, -sphi * tth], [0.0, -sphi, -cphi], [0.0, cphi * sec, -sphi * sec]])
    dT_dth = np.array(
        [[0.0, sphi * sec2, cphi * sec2], [0.0, 0.0, 0.0], [0.0, sphi * sec * tth, cphi * sec * tth]]
    )
    Jd = np.zeros((6, 6))
    Jd[:3, :3] = R @ skew(omega)
    Jd[3:, 3:] = dT_dphi * phid + dT_dth * thd
    return Jd


def rigid_body_mass(params: VehicleParams) -> np.ndarray:
    """M_RB about the body origin with the CG at r_g (Fossen 2011, eq. 3.44)."""
    rb = params.rigid_body
    m = rb.mass_kg
    S = skew(np.asarray(rb.r_g_m))
    M = np.zeros((6, 6))
    M[:3, :3] = m * np.eye(3)
    M[:3, 3:] = -m * S
    M[3:, :3] = m * S
    # I_o = I_g − m S²(r_g) (parallel-axis theorem, Fossen 2011, §3.3)
    M[3:, 3:] = np.diag(rb.inertia_kg_m2) - m * S @ S
    return M


def added_mass(params: VehicleParams) -> np.ndarray:
    """M_A = diag(added mass), Table 1 (diagonal, as the paper gives it)."""
    return np.diag(params.hydrodynamics.added_mass)


def coriolis_matrix(M: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """C(ν) from a 6x6 inertia matrix, skew-symmetric parametrisation (Fossen 2011, eq. 3.46)."""
    Ms = 0.5 * (M + M.T)
    a = Ms[:3, :3] @ nu[:3] + Ms[:3, 3:] @ nu[3:]
    b = Ms[3:, :3] @ nu[:3] + Ms[3:, 3:] @ nu[3:]
    C = np.zeros((6, 6))
    C[:3, 3:] = -skew(a)
    C[3:, :3] = -skew(a)
    C[3:, 3:] = -skew(b)
    return C


def coriolis_force(M: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """C(ν) ν of eq. 3.46 without forming C: with [a; b] = M ν, C ν = [ν₂ × a; ν₁ × a + ν₂ × b]."""
    return np.array(_coriolis_terms((M @ nu).tolist(), np.asarray(nu, dtype=float).tolist()))


def _restoring_coefficients(params: VehicleParams) -> tuple[float, float, float, float]:
    """(W − B, x_gW − x_bB, y_gW − y_bB, z_gW − z_bB), the constants of eq. 4.6."""
    rb = params.rigid_body
    W, B = rb.weight_N, rb.buoyancy_N
    (xg, yg, zg), (xb, yb, zb) = rb.r_g_m, rb.r_b_m
    return W - B, xg * W - xb * B, yg * W - yb * B, zg * W - zb * B


def restoring(params: VehicleParams, eta: np.ndarray) -> np.ndarray:
    """g(η) for a submerged body from W, B, r_g and r_b (Fossen 2011, eq. 4.6)."""
    phi, theta = float(eta[3]), float(eta[4])
    return np.array(
        _restoring_terms(
            _restoring_coefficients(params), math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
        )
    )


class VehicleModel:
    """Eq. (1) evaluated for one parameter set (truth in the plant, nominal in the autopilot).

    `state_derivative` and `rk4_step` (the plant's and the filter's hot path) run the compiled
    `kernels` (numba: the same float functions as below, compiled once and cached);
    `body_acceleration` works on Python floats for the 3-vector algebra and uses numpy only for the
    two 6x6 products (momenta and M⁻¹).
    """

    def __init__(self, params: VehicleParams) -> None:
        self.params = params
        self.M_RB = rigid_body_mass(params)
        self.M_A = added_mass(params)
        self.M = self.M_RB + self.M_A
        self.M_inv = np.linalg.inv(self.M)
        self.B0 = allocation_matrix(params.frame)  # 6 x 8, thrust [N] -> τ
        hd = params.hydrodynamics
        self._d_lin = np.asarray(hd.linear_damping, dtype=float)
        self._d_quad = np.asarray(hd.quadratic_damping, dtype=float)
        self._d_pairs = tuple(zip(hd.linear_damping, hd.quadratic_damping))
        self._g_coeffs = _restoring_coefficients(params)
        # [M_RB ν; M_A ν_r] in one product: the momenta that C_RB(ν)ν and C_A(ν_r)ν_r need.
        self._momentum = np.zeros((12, 12))
        self._momentum[:6, :6] = self.M_RB
        self._momentum[6:, 6:] = self.M_A
        self._kernel_params = tuple(  # what the compiled kernels read (kernels.py)
            np.ascontiguousarray(a, dtype=float)
            for a in (self._momentum, self.M_inv, self._d_lin, self._d_quad, np.asarray(self._g_coeffs))
        )
        self._rk4_work = np.empty((5, 12))
        self._force_M = np.ascontiguousarray(self.M, dtype=float)  # earth_frame_force's M
        self._force_work = np.zeros((4, 12))
        self._force_scratch = np.zeros(6)  # kernels.SCRATCH
        self._force_kernels: Any = None  # autopilot.vehicle.kernels once loaded

    def damping_force(self, nu_r: np.ndarray) -> np.ndarray:
        """D(ν_r) ν_r with D = D_L + D_NL|ν_r| (diagonal, Table 1; Fossen 2011, §6.4)."""
        return (self._d_lin + self._d_quad * np.abs(nu_r)) * nu_r

    def _acceleration(
        self,
        cphi: float,
        sphi: float,
        cth: float,
        sth: float,
        nu: tuple[float, ...],
        nu_r: tuple[float, ...],
        tau: np.ndarray,
    ) -> np.ndarray:
        """ν̇ = M⁻¹(τ − C_RB(ν)ν − C_A(ν_r)ν_r − D(ν_r)ν_r − g(η)) (paper eq. 1)."""
        pm = (self._momentum @ np.array(nu + nu_r)).tolist()
        crb = _coriolis_terms(pm[:6], nu)
        ca = _coriolis_terms(pm[6:], nu_r)
        g = _restoring_terms(self._g_coeffs, cphi, sphi, cth, sth)
        lost = [
            c1 + c2 + (dl + dq * abs(vr)) * vr + gi  # D(ν_r)ν_r as in damping_force
            for c1, c2, (dl, dq), vr, gi in zip(crb, ca, self._d_pairs, nu_r, g)
        ]
        return self.M_inv @ (tau - np.array(lost))

    def body_acceleration(
        self, eta: np.ndarray, nu: np.ndarray, tau: np.ndarray, nu_c: np.ndarray | None = None
    ) -> np.ndarray:
        """ν̇ from eq. (1): M⁻¹(τ − C_RB(ν)ν − C_A(ν_r)ν_r − D(ν_r)ν_r − g(η))."""
        phi, theta = float(eta[3]), float(eta[4])
        nu_t = tuple(np.asarray(nu, dtype=float).tolist())
        nu_r = nu_t if nu_c is None else tuple((np.asarray(nu, dtype=float) - nu_c).tolist())
        return self._acceleration(
            math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta), nu_t, nu_r, tau
        )

    def state_derivative(
        self, x: np.ndarray, tau: np.ndarray, current_ned: np.ndarray | None = None
    ) -> np.ndarray:
        """ẋ for x = [η; ν] with an earth-fixed current velocity (m/s, NED) or none.

        η̇ = J(η)ν (eq. 2.40), ν_c = [Rᵀ v_c; 0], ν̇ from eq. (1) (`kernels.state_derivative`)."""
        from autopilot.vehicle import kernels  # numba, loaded by the first process that integrates

        out = np.empty(12)
        kernels.state_derivative(
            kernels.as_kernel_array(x),
            kernels.as_kernel_array(tau),
            _NO_CURRENT if current_ned is None else kernels.as_kernel_array(current_ned),
            self._kernel_params,
            out,
        )
        return out

    def rk4_step(self, x: np.ndarray, tau: np.ndarray, current_ned: np.ndarray | None, h: float) -> None:
        """x ← one RK4 step of ẋ = f(x, τ) over h [s], τ and the current (None: none) held
        (`kernels.rk4_step`)."""
        from autopilot.vehicle import kernels

        c = _NO_CURRENT if current_ned is None else current_ned
        kernels.rk4_step(x, tau, c, h, self._kernel_params, self._rk4_work)

    def earth_frame_force(
        self, eta: np.ndarray, eta_dot: np.ndarray, a: np.ndarray, with_A: bool = True
    ) -> np.ndarray:
        """τ = M_η (a − A) for a desired η̈ = a (with_A False: M_η a), `earth_frame_terms`' A and
        M_η applied without forming them (`kernels.earth_frame_force`, compiled from the same
        `terms`); equal to M_η @ (a − A) to rounding (tests/test_model.py)."""
        kernels = self._force_kernels
        if kernels is None:  # numba, loaded by the first controller step
            from autopilot.vehicle import kernels

            self._force_kernels = kernels
        k = kernels.as_kernel_array
        out = np.empty(6)
        kernels.earth_frame_force(
            k(eta),
            k(eta_dot),
            k(a),
            self._kernel_params,
            self._force_M,
            with_A,
            self._force_work,
            self._force_scratch,
            out,
        )
        return out

    def earth_frame_terms(self, eta: np.ndarray, eta_dot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A of eq. (14) and M_η = M J⁻¹, for the nominal model with no current.

        With ν = J⁻¹η̇, η̈ = J ν̇ + J̇ ν (the paper's M_η = M J⁻¹, C_RBη = [C_RB − M J⁻¹J̇]J⁻¹), so
        η̈ = A + M_η⁻¹ τ with A = J M⁻¹(−C(ν)ν − D(ν)ν − g(η)) + J̇ν (C = C_RB + C_A, linear in M).
        The paper's H = M_η⁻¹ B0 (6 x 8) has no inverse; a control law that asks η̈ = a instead
        asks for the body force τ = M_η (a − A), and the allocator turns τ into thruster commands
        (B0's weighted right pseudo-inverse, `autopilot.allocation`).

        Evaluated with floats by `terms` (the one source, which the batched fleet compiles):
        ν = J⁻¹η̇ in closed form (`_body_velocity_from`; T⁻¹ from `_inverse_euler_rate_entries`,
        the exact inverse of eq. 2.29 at the same guarded cθ) and A = J ν̇ + J̇ν
        (`_earth_acceleration`, J̇ν written out from `kinematics_rate`); tests check both against
        the matrix forms.
        """
        phi, theta, psi = float(eta[3]), float(eta[4]), float(eta[5])
        cphi, sphi = math.cos(phi), math.sin(phi)
        cth, sth = math.cos(theta), math.sin(theta)
        rot = _rotation_entries(cphi, sphi, cth, sth, math.cos(psi), math.sin(psi))
        t = _euler_rate_entries(cphi, sphi, sth, _safe_cos(theta))
        xd, yd, zd, phid, thd, psid = np.asarray(eta_dot, dtype=float).tolist()
        t_inv = _inverse_euler_rate_entries(cphi, sphi, sth, t[4])
        nu = _body_velocity_from(rot, cphi, sphi, t_inv, (xd, yd, zd, phid, thd, psid))
        # M⁻¹(−C(ν)ν − D(ν)ν − g(η)): C_RB(ν)ν + C_A(ν)ν = C(ν)ν since C is linear in M
        a0, a1, a2, a3, a4, a5 = self._acceleration(cphi, sphi, cth, sth, nu, nu, _ZERO6).tolist()
        A = np.array(_earth_acceleration(rot, cphi, sphi, sth, t, nu, (a0, a1, a2, a3, a4, a5)))
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
        m02, m12, m22 = t_inv
        J_inv = np.zeros((6, 6))  # diag(Rᵀ, T⁻¹), the matrix `_body_velocity_from` applies
        J_inv[:3, :3] = ((r00, r10, r20), (r01, r11, r21), (r02, r12, r22))
        J_inv[3:, 3:] = ((1.0, 0.0, m02), (0.0, cphi, m12), (0.0, -sphi, m22))
        return A, self.M @ J_inv
