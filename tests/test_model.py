"""The equations of motion (paper eq. 1, Fossen's form) against physics they must obey."""

from dataclasses import replace

import numpy as np
import pytest

from autopilot.vehicle.model import (
    VehicleModel,
    coriolis_force,
    coriolis_matrix,
    kinematics,
    kinematics_rate,
    restoring,
    rotation,
)
from autopilot.vehicle.params import DEFAULT_VEHICLE, Hydrodynamics, VehicleParams
from sil_plant.world.current import CurrentConfig
from sil_plant.world.model_error import perturbed_params
from sil_plant.world.plant import Plant, PlantConfig

NO_CURRENT = CurrentConfig(enabled=False)
HD = DEFAULT_VEHICLE.hydrodynamics


def _balanced(params: VehicleParams = DEFAULT_VEHICLE, *, cg_below_cb: bool = False) -> VehicleParams:
    """W = B, and CG = CB unless cg_below_cb (then the default 5 cm below)."""
    rb = replace(params.rigid_body, buoyancy_ratio=1.0)
    if not cg_below_cb:
        rb = replace(rb, r_g_m=rb.r_b_m)
    return replace(params, rigid_body=rb)


@pytest.mark.parametrize("params", [DEFAULT_VEHICLE, perturbed_params(DEFAULT_VEHICLE, 0.2, seed=3)])
def test_inertia_matrix_is_symmetric_positive_definite(params):
    m = VehicleModel(params)
    assert np.array_equal(m.M, m.M.T)
    assert np.linalg.eigvalsh(m.M).min() > 0.0
    assert np.allclose(m.M @ m.M_inv, np.eye(6), atol=1e-12)


def test_coriolis_does_no_work_and_both_forms_agree():
    m = VehicleModel(DEFAULT_VEHICLE)
    rng = np.random.default_rng(1)
    for _ in range(200):
        nu = rng.normal(scale=[1, 1, 1, 0.5, 0.5, 0.5])
        for M in (m.M_RB, m.M_A):
            C = coriolis_matrix(M, nu)
            scale = np.linalg.norm(M) * nu @ nu
            assert abs(nu @ C @ nu) <= 1e-12 * scale  # νᵀC(ν)ν = 0
            assert np.allclose(C, -C.T)
            assert np.allclose(coriolis_force(M, nu), C @ nu, rtol=1e-12, atol=1e-12)


def test_state_derivative_matches_the_matrix_form_of_eq_1():
    """The fast scalar path equals J(η)ν and M⁻¹(τ − C_RB ν − C_A ν_r − D ν_r − g) built from matrices."""
    m = VehicleModel(perturbed_params(DEFAULT_VEHICLE, 0.2, seed=5))
    rng = np.random.default_rng(2)
    for _ in range(100):
        x = rng.normal(scale=0.5, size=12)
        tau, vc = rng.normal(scale=30, size=6), rng.normal(scale=0.5, size=3)
        eta, nu = x[:6], x[6:]
        J = kinematics(eta)
        nu_r = nu - np.r_[J[:3, :3].T @ vc, 0, 0, 0]
        hd = m.params.hydrodynamics
        D = np.diag(np.asarray(hd.linear_damping) + np.asarray(hd.quadratic_damping) * np.abs(nu_r))
        rhs = tau - coriolis_matrix(m.M_RB, nu) @ nu - coriolis_matrix(m.M_A, nu_r) @ nu_r - D @ nu_r
        rhs -= restoring(m.params, eta)
        expected = np.r_[J @ nu, np.linalg.solve(m.M, rhs)]
        assert np.allclose(m.state_derivative(x, tau, vc), expected, rtol=1e-10, atol=1e-10)
        assert np.allclose(m.damping_force(nu_r), D @ nu_r)


def test_kinematics_rate_is_the_time_derivative_of_J():
    rng = np.random.default_rng(4)
    for _ in range(50):
        eta, nu = rng.normal(scale=0.6, size=6), rng.normal(scale=0.5, size=6)
        eta_dot, dt = kinematics(eta) @ nu, 1e-6
        numeric = (kinematics(eta + dt * eta_dot) - kinematics(eta - dt * eta_dot)) / (2 * dt)
        assert np.allclose(kinematics_rate(eta, nu), numeric, atol=1e-7)


def test_earth_frame_terms_match_the_matrix_form_of_eq_14():
    """A = J M⁻¹(−C(ν)ν − D(ν)ν − g) + J̇ν and M_η = M J⁻¹ with ν = J⁻¹η̇, built from matrices."""
    m = VehicleModel(DEFAULT_VEHICLE)
    rng = np.random.default_rng(6)
    for theta in [*rng.normal(size=50), np.pi / 2, -np.pi / 2 + 1e-7]:
        eta, eta_dot = rng.normal(scale=0.5, size=6), rng.normal(scale=0.5, size=6)
        eta[4] = theta
        J = kinematics(eta)
        nu = np.linalg.solve(J, eta_dot)
        C = coriolis_matrix(m.M, nu)
        rhs = -C @ nu - m.damping_force(nu) - restoring(m.params, eta)
        A_ref = J @ np.linalg.solve(m.M, rhs) + kinematics_rate(eta, nu) @ nu
        A, M_eta = m.earth_frame_terms(eta, eta_dot)
        scale = 1.0 + np.abs(A_ref).max()
        assert np.allclose(A, A_ref, rtol=0, atol=1e-10 * scale)
        assert np.allclose(M_eta, m.M @ np.linalg.inv(J), rtol=1e-10, atol=1e-10 * np.abs(M_eta).max())
        # and the point of it: η̈ = A + M_η⁻¹τ equals J ν̇ + J̇ ν from the body-frame model
        tau = rng.normal(scale=20, size=6)
        nu_dot = m.body_acceleration(eta, nu, tau)
        eta_ddot = J @ nu_dot + kinematics_rate(eta, nu) @ nu
        assert np.allclose(A + np.linalg.solve(M_eta, tau), eta_ddot, rtol=1e-8, atol=1e-8 * scale)


def test_compiled_earth_frame_force_is_m_eta_times_a_minus_A():
    """The controllers' τ = M_η (a − A) (compiled, without forming M_η) against earth_frame_terms'
    matrices, at random states, at θ = ±90° (the guarded cθ) and on read-only inputs (a NavEstimate's)."""
    m = VehicleModel(DEFAULT_VEHICLE)
    rng = np.random.default_rng(11)
    for theta in [*rng.normal(size=40), np.pi / 2, -np.pi / 2 + 1e-7]:
        eta, eta_dot, a = rng.normal(scale=0.5, size=6), rng.normal(scale=0.5, size=6), rng.normal(size=6)
        eta[4] = theta
        eta.setflags(write=False)
        A, M_eta = m.earth_frame_terms(eta, eta_dot)
        for with_A, want in ((True, M_eta @ (a - A)), (False, M_eta @ a)):
            got = m.earth_frame_force(eta, eta_dot, a, with_A=with_A)
            assert np.allclose(got, want, rtol=0, atol=1e-12 * (1.0 + np.abs(want).max())), (theta, with_A)


def test_restoring_is_zero_when_balanced_and_rights_the_vehicle_when_cg_below_cb():
    eta = np.array([0, 0, 0, 0.3, -0.2, 1.0])
    assert np.allclose(restoring(_balanced(), eta), 0.0)
    g = restoring(_balanced(cg_below_cb=True), eta)
    assert g[3] > 0 and g[4] < 0  # g opposes the tilt: ν̇ ∝ −g pushes φ, θ back to 0


def test_allocation_matrix_has_rank_6():
    assert np.linalg.matrix_rank(VehicleModel(DEFAULT_VEHICLE).B0) == 6


def test_kinetic_energy_is_conserved_without_damping_restoring_and_thrust():
    """D = 0, no current, W = B and CG = CB, no thrust: only Coriolis acts, which does no work."""
    params = replace(
        _balanced(),
        hydrodynamics=Hydrodynamics(HD.added_mass, (0.0,) * 6, (0.0,) * 6),
    )
    nu0 = (0.5, -0.3, 0.2, 0.3, -0.2, 0.4)
    plant = Plant(PlantConfig(vehicle=params, model_error=0.0, current=NO_CURRENT, nu0=nu0))
    M = plant.model.M
    energy = [0.5 * plant.truth().nu @ M @ plant.truth().nu]
    for t in range(5, 61, 5):
        plant.advance_to(float(t))
        energy.append(0.5 * plant.truth().nu @ M @ plant.truth().nu)
    energy = np.array(energy)
    assert np.max(np.abs(energy / energy[0] - 1.0)) < 1e-10  # RK4 at 1 kHz: ~1e-14 here
    assert np.linalg.norm(plant.truth().nu - np.asarray(nu0)) > 0.1  # it did move and turn


@pytest.mark.parametrize("command, cg_below_cb", [(0.5, False), (-0.7, False), (0.12, True)])
def test_constant_surge_force_reaches_the_table_1_drag_balance(command, cg_below_cb):
    """Four horizontal thrusters at the same command give a pure surge force F (B0 of the frame);
    the speed then solves X_u u + X_u|u| u|u| = F (Table 1) within 1 %.

    With the CG below the CB, surge and pitch couple through M_RB and, above about 0.8 m/s, the
    Munk moment (Z_ẇ − X_u̇)u²θ outweighs BG·W θ (145 vs 49 N·m/rad at 1.4 m/s): the bare hull
    porpoises. So the fast cases put the CG at the CB, and the real CG is tested at 0.5 m/s."""
    plant = Plant(
        PlantConfig(
            vehicle=_balanced(cg_below_cb=cg_below_cb),
            model_error=0.0,
            current=NO_CURRENT,
            internal_rate_hz=200.0,
        )
    )
    plant.set_commands(np.r_[np.full(4, command), np.zeros(4)])
    plant.advance_to(30.0)
    truth = plant.truth()
    F = truth.tau[0]
    assert np.allclose(truth.tau[1:], 0.0, atol=1e-9) and abs(F) > 15.0
    xu, xuu = HD.linear_damping[0], HD.quadratic_damping[0]
    u_star = np.sign(F) * (-xu + np.sqrt(xu**2 + 4 * xuu * abs(F))) / (2 * xuu)
    assert abs(truth.nu[0] - u_star) < 0.01 * abs(u_star)


def _attitude_after(params: VehicleParams, seconds: float) -> np.ndarray:
    plant = Plant(
        PlantConfig(
            vehicle=params,
            model_error=0.0,
            current=NO_CURRENT,
            internal_rate_hz=200.0,
            eta0=(0, 0, 0, 0.3, -0.25, 0),
        )
    )
    plant.advance_to(seconds)
    return plant.truth().eta[3:5]


def test_roll_and_pitch_return_to_level_when_cg_below_cb():
    assert np.all(np.abs(_attitude_after(DEFAULT_VEHICLE, 30.0)) < 1e-3)


def test_roll_and_pitch_do_not_return_when_cg_above_cb():
    rb = replace(DEFAULT_VEHICLE.rigid_body, r_g_m=(0.0, 0.0, -0.05))
    assert np.max(np.abs(_attitude_after(replace(DEFAULT_VEHICLE, rigid_body=rb), 30.0))) > 0.3


@pytest.mark.parametrize("theta", [np.pi / 2, -np.pi / 2, np.pi / 2 - 1e-9, np.pi / 2 + 1e-9, 3 * np.pi / 2])
def test_nothing_becomes_infinite_or_nan_at_pitch_90_degrees(theta):
    m = VehicleModel(DEFAULT_VEHICLE)
    x = np.array([0, 0, 0, 0.2, theta, 0.1, 0.3, 0.1, 0.0, 0.2, 0.3, 0.4])
    assert np.all(np.isfinite(m.state_derivative(x, np.ones(6), np.array([0.3, 0, 0]))))
    assert np.all(np.isfinite(kinematics(x[:6])))
    A, M_eta = m.earth_frame_terms(x[:6], np.array([0.1, 0.2, 0.0, 0.1, 0.1, 0.1]))
    assert np.all(np.isfinite(A)) and np.all(np.isfinite(M_eta))


def test_plant_tumbling_through_pitch_90_degrees_stays_finite():
    plant = Plant(PlantConfig(model_error=0.0, eta0=(0, 0, 0, 0, 1.4, 0), nu0=(0, 0, 0, 0.05, 3.0, 0.05)))
    plant.advance_to(2.0)
    truth = plant.truth()
    assert np.all(np.isfinite(truth.eta)) and np.all(np.isfinite(truth.eta_dot))
    nose_ned = rotation(*truth.eta[3:6])[:, 0]
    assert nose_ned[0] < -0.5  # the nose went over the top: it now points aft and up


def test_current_enters_as_relative_velocity_in_the_body_frame():
    """At rest, yawed 90°, in a current along +x NED: the current is along −y body, so drag pushes
    the vehicle towards −y body (north); a vehicle moving with the current feels nothing."""
    m = VehicleModel(_balanced())
    vc = np.array([0.4, 0.0, 0.0])
    x = np.zeros(12)
    x[5] = np.pi / 2
    nu_dot = m.state_derivative(x, np.zeros(6), vc)[6:]
    assert nu_dot[1] < -0.05 and np.allclose(nu_dot[[0, 2, 3, 4, 5]], 0.0, atol=1e-12)
    x[7] = -0.4  # v = −0.4 body = +0.4 north: moving with the current
    assert np.allclose(m.state_derivative(x, np.zeros(6), vc)[6:], 0.0, atol=1e-12)
