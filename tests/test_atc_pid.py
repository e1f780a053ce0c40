"""ATC (eqs. 35-37) and the ArduSub-style PID: the laws by hand, the PID's integrator in closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_ppatc import NOMINAL, closed_loop

from autopilot.control import ATC, PAPER_LOOP, PID, PIDGains, Reference, VehicleState
from autopilot.control.rbf import robust_term
from autopilot.guidance import Helix, paper_spiral

LAM, K2 = 0.125, 0.6


def sample() -> tuple[VehicleState, Reference]:
    ref = paper_spiral().reference(7.0)
    e0 = np.array([0.04, -0.02, 0.03, 0.01, -0.015, 0.02])
    ed0 = np.array([-0.01, 0.02, 0.005, 0.0, 0.01, -0.02])
    return VehicleState(7.0, ref.eta_d + e0, ref.eta_d_dot + ed0), ref


def eta_ddot_under(tau: np.ndarray, state: VehicleState) -> np.ndarray:
    """η̈ = A + M_η⁻¹ τ on the nominal model (eq. 14 with D = 0)."""
    A, M_eta = NOMINAL.earth_frame_terms(state.eta, state.eta_dot)
    return A + np.linalg.solve(M_eta, tau)


def test_atc_first_sample_gives_s_e_dot_equal_minus_k2_s_e() -> None:
    state, ref = sample()
    atc = ATC(NOMINAL, loop=PAPER_LOOP)
    atc.reset(state, ref)
    out = atc.update(state, ref, 0.0025)
    e_dot = state.eta_dot - ref.eta_d_dot
    s_e = LAM * out.e + e_dot
    np.testing.assert_allclose(out.s, s_e)
    s_e_dot = LAM * e_dot + eta_ddot_under(out.tau, state) - ref.eta_d_ddot
    np.testing.assert_allclose(s_e_dot, -K2 * s_e, rtol=1e-9, atol=1e-12)
    # eq. (37), one exact step from μ̂ = 0: (1 − e^(−τγT))/γ ‖s_e‖
    assert atc.mu_hat == pytest.approx((1 - math.exp(-0.5 * 0.01 * 0.0025)) / 0.01 * np.linalg.norm(s_e))


def test_atc_subtracts_the_rbf_estimate_and_the_robust_term() -> None:
    state, ref = sample()
    atc = ATC(NOMINAL, loop=PAPER_LOOP)
    atc.reset(state, ref)
    atc.mu_hat = 0.8
    atc.rbf.weights[:] = np.linspace(-0.2, 0.3, 42).reshape(7, 6)
    e_dot = state.eta_dot - ref.eta_d_dot
    out = atc.update(state, ref, 0.0025)
    x = np.concatenate([out.e, e_dot])
    d_hat = np.linspace(-0.2, 0.3, 42).reshape(7, 6).T @ atc.rbf.basis(x)
    assert np.max(np.abs(d_hat)) > 0.01
    s_e = out.s
    expected = -K2 * s_e - d_hat - robust_term(s_e, float(np.linalg.norm(s_e)), 0.8, 0.01)
    s_e_dot = LAM * e_dot + eta_ddot_under(out.tau, state) - ref.eta_d_ddot
    np.testing.assert_allclose(s_e_dot, expected, rtol=1e-9, atol=1e-12)
    assert out.mu_hat == 0.8


def test_atc_refuses_bad_input_and_use_before_reset() -> None:
    state, ref = sample()
    atc = ATC(NOMINAL, loop=PAPER_LOOP)
    with pytest.raises(RuntimeError):
        atc.update(state, ref, 0.0025)
    atc.reset(state, ref)
    ref.eta_d_ddot[0] = np.nan
    with pytest.raises(ValueError, match="eta_d_ddot"):
        atc.update(state, ref, 0.0025)
    assert atc.mu_hat == 0.0 and not np.any(atc.rbf.weights)


def test_pid_one_step_by_hand() -> None:
    state, ref = sample()
    pid = PID(NOMINAL, loop=PAPER_LOOP)
    pid.reset(state, ref)
    dt = 0.01
    out = pid.update(state, ref, dt)
    kp_pos = np.array([1.0, 1.0, 1.0, 3.0, 3.0, 3.0])
    kp_vel = np.array([4.0, 4.0, 4.0, 8.0, 8.0, 8.0])
    ki_vel = np.array([2.0, 2.0, 2.0, 4.0, 4.0, 4.0])
    vel_err = ref.eta_d_dot + kp_pos * (ref.eta_d - state.eta) - state.eta_dot
    a = ref.eta_d_ddot + kp_vel * vel_err + ki_vel * vel_err * dt
    _, M_eta = NOMINAL.earth_frame_terms(state.eta, state.eta_dot)
    np.testing.assert_allclose(out.tau, M_eta @ a, rtol=1e-12)
    assert out.rho is None and out.s is None and out.funnel_events == 0


def test_pid_integrator_is_clamped_and_unwinds_at_once() -> None:
    state, ref = sample()
    far = VehicleState(state.t, state.eta + np.array([5.0, -5.0, 5.0, 1.0, -1.0, 1.0]), state.eta_dot)
    pid = PID(NOMINAL, loop=PAPER_LOOP)
    pid.reset(far, ref)
    for _ in range(500):
        pid.update(far, ref, 0.01)
    i_max = np.array([0.5, 0.5, 0.5, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(np.abs(pid.integrator), i_max)
    sign = np.sign(pid.integrator)
    opposite = VehicleState(state.t, state.eta - np.array([5.0, -5.0, 5.0, 1.0, -1.0, 1.0]), state.eta_dot)
    pid.update(opposite, ref, 0.01)
    assert np.all(np.abs(pid.integrator) < i_max) and np.all(np.sign(pid.integrator) == sign)


def test_pid_integrator_takes_the_steady_load_of_a_current() -> None:
    """Station keeping in a 0.2 m/s current: drag the PID has no model of, removed by I."""
    hold = Helix(centre_north_m=0.0, centre_east_m=0.0, radius_m=0.0, rate_rad_s=0.0, start_depth_m=20.0)
    current = np.array([0.2, -0.1, 0.0])
    run = closed_loop(
        PID(NOMINAL, loop=PAPER_LOOP), 100.0, 40.0, reference=hold, current_ned=current, e0=(0.0,) * 6
    )
    assert not run.failed
    late = run.t > 35.0
    assert np.max(np.abs(run.e[late])) < 1e-3
    no_i = closed_loop(
        PID(NOMINAL, PIDGains(ki_vel=0.0), PAPER_LOOP),
        100.0,
        40.0,
        reference=hold,
        current_ned=current,
        e0=(0.0,) * 6,
    )
    assert np.max(np.abs(no_i.e[late, :2])) > 5e-3  # without I, drag/(M K_p,vel K_p,pos) ≈ 1 cm remains


def test_pid_gains_refuse_bad_values() -> None:
    with pytest.raises(ValueError):
        PIDGains(kp_vel=0.0)
    with pytest.raises(ValueError):
        PIDGains(ki_vel=-1.0)
    with pytest.raises(ValueError):
        PIDGains(i_max=(0.5,) * 4)


def test_bandwidth_matched_pid_has_ppatcs_closed_loop_polynomial() -> None:
    """PIDGains.bandwidth_matched: r = 2/((1 + δ) ρ∞) at the settling point; K_p,vel = λ + K2 r and
    (K_p,pos, K_i) so that s³ + K_p,vel s² + (K_p,vel K_p,pos + K_i) s + K_i K_p,pos is PPATC's
    s³ + (λ + K2 r) s² + (K2 r λ + τ_w H r) s + τ_w H r λ, H = Σ h_j(0)² of the RBF network."""
    from autopilot.control import FunnelSpec
    from autopilot.control.rbf import AdaptiveGains

    funnel, adaptive = FunnelSpec(), AdaptiveGains()
    g = PIDGains.bandwidth_matched(funnel, adaptive)
    r = 2.0 / (1.1 * 0.0035)
    assert r == pytest.approx(519.48, abs=0.01)
    c = adaptive.rbf.centres()
    H = float(np.sum(np.exp(-2.0 * np.sum(c * c, axis=1) / (2.0 * 0.09**2))))
    assert pytest.approx(1.049, abs=1e-3) == H
    kv, kp, ki = np.array(g.kp_vel), np.array(g.kp_pos), np.array(g.ki_vel)
    np.testing.assert_allclose(kv, LAM + K2 * r)
    np.testing.assert_allclose(kv * kp + ki, K2 * r * LAM + 0.5 * H * r, rtol=1e-9)
    np.testing.assert_allclose(ki * kp, 0.5 * H * r * LAM, rtol=1e-9)
    assert kv[0] == pytest.approx(311.81, abs=0.01) and kp[0] == pytest.approx(0.125, abs=1e-4)
    assert ki[0] == pytest.approx(272.5, abs=0.1)
    poles = np.sort(np.roots([1.0, kv[0], kv[0] * kp[0] + ki[0], ki[0] * kp[0]]).real)
    np.testing.assert_allclose(poles, [-310.81, -0.877, -0.125], atol=5e-3)
    # the stock gains stay the default; the low-gain case halves the match; rule (i) caps K2 r at κ f
    assert PIDGains().kp_vel[0] == 4.0
    half = PIDGains.bandwidth_matched(funnel, adaptive.scaled(0.5))
    assert half.kp_vel[0] == pytest.approx(0.0625 + 0.3 * r)
    capped = PIDGains.bandwidth_matched(funnel, adaptive, loop_rate_hz=100.0)
    assert capped.kp_vel[0] == pytest.approx(LAM + 100.0)
