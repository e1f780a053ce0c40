"""PPATC (eqs. 16-22 and the two robust forms), checked by hand and in closed loop.

The closed loops here are the test's own: the exact equations of motion (VehicleModel) integrated
by RK4 over each sample with τ held (zero-order hold), thrust instantaneous and unlimited, perfect
sensors. The campaign with allocation, thruster limits and faults is the plant's (issue 3, later).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from autopilot.control import (
    ATC,
    PAPER_LOOP,
    PPATC,
    AdaptiveGains,
    Controller,
    ControllerKind,
    FunnelSpec,
    LoopSpec,
    PPATCGains,
    Reference,
    RobustForm,
    VehicleState,
    make_controller,
)
from autopilot.control.rbf import RbfNetwork, RbfSpec, adapt_bound, robust_term
from autopilot.guidance import Helix, paper_spiral
from autopilot.vehicle import DEFAULT_VEHICLE, VehicleModel, kinematics
from autopilot.vehicle.params import SCALE_LAYOUT

NOMINAL = VehicleModel(DEFAULT_VEHICLE)
RHO_INF = 0.0035


# ---------------------------------------------------------------------------------------------
# A small closed loop (test-local): RK4 over VehicleModel.state_derivative, τ held per sample.


@dataclass(frozen=True)
class Run:
    t: np.ndarray
    e: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    rho: np.ndarray
    mu_hat: np.ndarray
    tau: np.ndarray
    funnel_events: int
    failed: bool  # the controller refused (non-finite force) or the vehicle was lost

    def inside(self) -> bool:
        return bool(np.all((self.e > self.lower) & (self.e < self.upper)))


def closed_loop(
    controller: Controller,
    rate_hz: float,
    duration_s: float,
    *,
    truth: VehicleModel = NOMINAL,
    current_ned: np.ndarray | None = None,
    e0: tuple[float, ...] = (0.02, -0.015, 0.01, 0.02, -0.01, 0.015),
    reference: Helix | None = None,
    jump: tuple[float, np.ndarray] | None = None,
    velocity_bias: np.ndarray | None = None,
) -> Run:
    """Engage at t = 0 with pose error e0 and the reference velocity; optionally displace the
    vehicle by jump[1] (a 6-vector) at t = jump[0]; the controller sees η̇ + velocity_bias (an
    estimate's slow velocity error) if given."""
    b = np.zeros(6) if velocity_bias is None else np.asarray(velocity_bias, dtype=float)
    helix = reference if reference is not None else paper_spiral()
    dt = 1.0 / rate_hz
    n = round(duration_s * rate_hz)
    ref = helix.reference(0.0)
    eta = ref.eta_d + np.asarray(e0)
    x = np.concatenate([eta, np.linalg.solve(kinematics(eta), ref.eta_d_dot)])
    t_log = np.arange(n) * dt
    e, lower, upper, rho, tau_log = (np.full((n, 6), np.nan) for _ in range(5))
    mu = np.full(n, np.nan)
    controller.reset(VehicleState(0.0, x[:6].copy(), kinematics(x[:6]) @ x[6:]), ref)
    f = truth.state_derivative
    events, failed, k_jump = 0, False, -1 if jump is None else round(jump[0] * rate_hz)
    lost = 1e3  # m or rad of error: the vehicle is lost, stop before the floats overflow
    for k in range(n):
        if k == k_jump:
            x[:6] += jump[1]
        ref = helix.reference(t_log[k])
        try:
            seen = VehicleState(t_log[k], x[:6].copy(), kinematics(x[:6]) @ x[6:] + b)
            out = controller.update(seen, ref, dt)
        except ValueError:
            failed = True
            break
        e[k], tau_log[k], mu[k], events = out.e, out.tau, out.mu_hat, out.funnel_events
        if out.rho is not None:
            lower[k], upper[k], rho[k] = out.lower, out.upper, out.rho
        if not np.max(np.abs(out.e)) < lost:
            failed = True
            break
        tau = out.tau
        k1 = f(x, tau, current_ned)
        k2 = f(x + 0.5 * dt * k1, tau, current_ned)
        k3 = f(x + 0.5 * dt * k2, tau, current_ned)
        k4 = f(x + dt * k3, tau, current_ned)
        x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return Run(t_log, e, lower, upper, rho, mu, tau_log, events, failed)


def t_converged(rho0: float, spec: FunnelSpec = FunnelSpec()) -> float:
    """When ρ(t) has come within 10 % of ρ∞ (the campaign's definition, ground_tools.metrics)."""
    return math.log((rho0 - spec.rho_inf[0]) / (0.1 * spec.rho_inf[0])) / spec.k[0]


# ---------------------------------------------------------------------------------------------
# RBF network and adaptive laws (16)-(19), (21), (22)


def test_rbf_centres_are_symmetric_about_zero() -> None:
    spec = RbfSpec()
    c = spec.centres()
    assert c.shape == (7, 12)
    np.testing.assert_array_equal(c, -c[::-1])
    net = RbfNetwork(spec, (0.5,) * 6, 0.01)
    x = np.array([0.01, -0.02, 0.03, 0.0, 0.005, -0.01, 0.02, 0.01, -0.03, 0.0, 0.01, 0.02])
    np.testing.assert_allclose(net.basis(-x), net.basis(x)[::-1], rtol=1e-12)


def test_rbf_basis_hand_values() -> None:
    net = RbfNetwork(RbfSpec(), (0.5,) * 6, 0.01)
    h = net.basis(np.zeros(12))
    # node 3 at the origin is 1; node 4 at 0.05·1: exp(−12·0.0025/(2·0.0081)) = exp(−1.851852) = 0.156946
    assert h[3] == pytest.approx(1.0)
    assert h[4] == pytest.approx(0.156946, abs=1e-6) and h[2] == pytest.approx(h[4])
    for j in range(7):  # each node is 1 at its own centre
        assert net.basis(net.centres[j])[j] == pytest.approx(1.0)


def test_weight_law_is_integrated_exactly() -> None:
    """For held h and s, eq. (21) gives Ŵ(t) = (1 − e^(−τβt))/β h sᵀ whatever the step size."""
    h = np.array([0.1, 0.5, 1.0, 0.5, 0.1, 0.0, 0.0])
    s = np.array([0.2, -0.1, 0.05, 0.0, 0.3, -0.4])
    coarse, fine = (RbfNetwork(RbfSpec(), (0.5,) * 6, 0.01) for _ in range(2))
    for _ in range(10):
        coarse.adapt(h, s, 1.0)
    for _ in range(4000):
        fine.adapt(h, s, 0.0025)
    expected = (1.0 - math.exp(-0.5 * 0.01 * 10.0)) / 0.01 * np.outer(h, s)
    np.testing.assert_allclose(coarse.weights, expected, rtol=1e-12)
    np.testing.assert_allclose(fine.weights, expected, rtol=1e-9)
    assert coarse.estimate(h) == pytest.approx(expected.T @ h)  # D̂ = Ŵᵀh (eq. 19)


def test_bound_law_is_integrated_exactly_and_stays_non_negative() -> None:
    # μ̂(t) = μ0 e^(−τγt) + ‖s‖(1 − e^(−τγt))/γ for held ‖s‖ (eq. 22)
    mu = 0.3
    for _ in range(200):
        mu = adapt_bound(mu, 0.02, 0.5, 0.01, 0.05)
    decay = math.exp(-0.5 * 0.01 * 10.0)
    assert mu == pytest.approx(0.3 * decay + 0.02 * (1 - decay) / 0.01, rel=1e-12)
    assert adapt_bound(0.0, 0.0, 0.5, 0.01, 100.0) == 0.0
    assert adapt_bound(1e-9, 0.0, 0.5, 0.01, 1e6) >= 0.0


def test_robust_term_hand_value_and_relay_limit() -> None:
    s = np.array([0.3, 0.4, 0.0, 0.0, 0.0, 0.0])  # ‖s‖ = 0.5
    # μ̂ = 2, σ = 0.01: 4/(1 + 0.01) s = 3.960396 s
    np.testing.assert_allclose(robust_term(s, 0.5, 2.0, 0.01), 3.960396 * s, rtol=1e-6)
    big = 1e4 * s  # far outside the boundary layer: a relay of height μ̂ along s
    assert np.linalg.norm(robust_term(big, 5e3, 2.0, 0.01)) == pytest.approx(2.0, rel=1e-5)
    assert not np.any(robust_term(s, 0.5, 0.0, 0.01))


# ---------------------------------------------------------------------------------------------
# The control law (20) on the exact model


def engaged(
    form: RobustForm, e0: np.ndarray, gains: PPATCGains | None = None
) -> tuple[PPATC, VehicleState, Reference]:
    ref = paper_spiral().reference(3.0)
    state = VehicleState(3.0, ref.eta_d + e0, ref.eta_d_dot + np.array([0.01, -0.02, 0.0, 0.01, 0.0, -0.01]))
    ctrl = PPATC(NOMINAL, gains, form, PAPER_LOOP)
    ctrl.reset(state, ref)
    return ctrl, state, ref


def s_dot_under(
    ctrl: PPATC, state: VehicleState, ref: Reference, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply one update's τ to the exact model and return (ṡ = L + R η̈, s, r) at that instant."""
    out = ctrl.update(state, ref, dt)
    A, M_eta = NOMINAL.earth_frame_terms(state.eta, state.eta_dot)
    eta_ddot = A + np.linalg.solve(M_eta, out.tau)  # eq. (14) with D = 0
    e = out.e
    terms = ctrl.funnel.evaluate(state.t, e, state.eta_dot - ref.eta_d_dot, ref.eta_d_ddot, np.full(6, 0.125))
    return terms.r * (terms.r_inv_L + eta_ddot), terms.s, terms.r


@pytest.mark.parametrize("form", list(RobustForm))
def test_control_law_gives_s_dot_equal_minus_R_K2_s(form: RobustForm) -> None:
    """First sample (Ŵ = 0, μ̂ = 0): eq. (20) makes ṡ = −R K2 s exactly on the nominal model."""
    ctrl, state, ref = engaged(form, np.array([0.05, -0.03, 0.02, 0.01, -0.02, 0.0]))
    s_dot, s, r = s_dot_under(ctrl, state, ref, 1.0 / 400.0)
    assert np.all(np.abs(s) > 1e-3)
    np.testing.assert_allclose(s_dot, -r * 0.6 * s, rtol=1e-7)


def test_rule_i_caps_the_per_sample_gain_where_r_is_large() -> None:
    """At 200 Hz near the funnel's edge T r K2 > κ: ṡ T = −κ s there, ṡ = −r K2 s elsewhere."""
    gains = PPATCGains(funnel=FunnelSpec(rho0_min=0.01))
    ctrl, state, ref = engaged(RobustForm.ZOH_SAFE, np.full(6, 0.002), gains)  # z = 0.2, r ≈ 183
    # one DOF pushed to z = 0.97 of the same funnel: r = 0.55/(1.07·0.03·ρ) ≈ 1713 /m
    eta = state.eta.copy()
    eta[2] += 0.0097 - 0.002
    state = VehicleState(state.t, eta, state.eta_dot)
    dt = 0.005  # T r K2 = 0.69 at z = 0.2, 5.1 at z = 0.97
    s_dot, s, r = s_dot_under(ctrl, state, ref, dt)
    capped = dt * r * 0.6 > 1.0
    assert list(capped) == [False, False, True, False, False, False]
    np.testing.assert_allclose(s_dot[capped] * dt, -s[capped], rtol=1e-7)
    np.testing.assert_allclose(s_dot[~capped], -r[~capped] * 0.6 * s[~capped], rtol=1e-7)


def test_update_before_reset_and_bad_input_are_refused() -> None:
    ctrl = PPATC(NOMINAL, loop=PAPER_LOOP)
    ref = paper_spiral().reference(0.0)
    state = VehicleState(0.0, ref.eta_d.copy(), ref.eta_d_dot.copy())
    with pytest.raises(RuntimeError):
        ctrl.update(state, ref, 0.0025)
    ctrl.reset(state, ref)
    ctrl.update(state, ref, 0.0025)
    before = (ctrl.mu_hat, ctrl.rbf.weights.copy(), ctrl.funnel.rho0, ctrl.funnel.events_total)
    bad = VehicleState(0.0025, ref.eta_d.copy(), ref.eta_d_dot.copy())
    bad.eta[4] = np.inf  # arrays are mutable after validation: the controller re-checks
    with pytest.raises(ValueError, match=r"state.eta"):
        ctrl.update(bad, ref, 0.0025)
    with pytest.raises(ValueError, match="dt"):
        ctrl.update(state, ref, 0.0)
    with pytest.raises(ValueError):
        VehicleState(0.0, np.full(6, np.nan), np.zeros(6))
    assert ctrl.mu_hat == before[0] and ctrl.funnel.events_total == before[3]
    np.testing.assert_array_equal(ctrl.rbf.weights, before[1])
    np.testing.assert_array_equal(ctrl.funnel.rho0, before[2])


@pytest.mark.parametrize(
    "kwargs", [{"zoh_gain_limit": 2.0}, {"zoh_gain_limit": 0.0}, {"mu_max": -1.0}, {"mu_max": math.inf}]
)
def test_gains_refuse_bad_values(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        PPATCGains(**kwargs)
    with pytest.raises(ValueError):
        AdaptiveGains(k2=(0.6,) * 5)
    with pytest.raises(ValueError):
        AdaptiveGains(sigma=0.0)


def test_factory_picks_the_robust_form_and_checks_gains() -> None:
    assert make_controller(ControllerKind.PPATC, NOMINAL).form is RobustForm.ZOH_SAFE
    assert make_controller(ControllerKind.PPATC_PAPER, NOMINAL).form is RobustForm.PAPER
    atc = make_controller(ControllerKind.ATC, NOMINAL, PPATCGains(adaptive=AdaptiveGains().scaled(0.5)))
    assert isinstance(atc, ATC) and atc.gains.k2 == (0.3,) * 6 and atc.gains.lam == (0.0625,) * 6
    with pytest.raises(ValueError):
        make_controller(ControllerKind.PPATC, NOMINAL, AdaptiveGains())
    with pytest.raises(ValueError):
        make_controller("PPATC", NOMINAL)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# Closed loop on the paper's spiral, exact nominal model


def test_ppatc_holds_the_funnel_and_rho_inf_on_the_spiral_at_400_hz() -> None:
    run = closed_loop(PPATC(NOMINAL, loop=PAPER_LOOP), 400.0, 36.0)
    assert not run.failed and run.funnel_events == 0
    assert run.inside()  # −δρ < e < ρ (or −ρ < e < δρ): no overshoot beyond δρ, all run long
    late = run.t >= t_converged(0.05)  # ρ0 = ρ0_min = 0.05 for these small initial errors
    assert late.sum() > 400
    assert np.max(np.abs(run.e[late])) < RHO_INF
    # the error settles near ε = 0, i.e. z = (1 − δ)/2 (design.md), not at zero
    z_end = run.e[-1] / run.rho[-1]
    np.testing.assert_allclose(np.abs(z_end), 0.45, atol=0.05)


def settled_loop(rate_hz: float, rho_inf: float, limit_k2: bool) -> Run:
    """Engaged at the settling point of a funnel already at ≈ ρ∞, so r ≈ 2/((1 + δ) ρ∞) throughout."""
    spec = FunnelSpec(rho_inf=rho_inf, rho0_min=1.01 * rho_inf, z_engage=0.45)
    gains = PPATCGains(funnel=spec, limit_k2=limit_k2)
    return closed_loop(PPATC(NOMINAL, gains, loop=PAPER_LOOP), rate_hz, 10.0, e0=(0.45 * 1.1 * rho_inf,) * 6)


@pytest.mark.parametrize("rho_inf", [RHO_INF, 2 * RHO_INF])
def test_paper_gain_needs_f_above_r_k2_over_2_and_rule_i_removes_that_need(rho_inf: float) -> None:
    """design.md: the funnel's fast pole r K2 needs f > r K2/2 under ZOH, scaling with K2/ρ∞."""
    f_zoh = (2.0 / (1.1 * rho_inf)) * 0.6 / 2.0  # 156 Hz at ρ∞ = 3.5 mm, 78 Hz at 7 mm
    below = settled_loop(0.85 * f_zoh, rho_inf, limit_k2=False)
    assert below.failed or below.funnel_events > 0
    above = settled_loop(1.15 * f_zoh, rho_inf, limit_k2=False)
    assert not above.failed and above.funnel_events == 0 and above.inside()
    capped = settled_loop(0.85 * f_zoh, rho_inf, limit_k2=True)
    assert not capped.failed and capped.funnel_events == 0 and capped.inside()
    assert np.max(np.abs(capped.e)) < rho_inf


def test_a_sample_forced_outside_gives_finite_force_one_event_and_recovery() -> None:
    """The vehicle is displaced 0.3 m in sway at t = 3 s (far outside ρ ≈ 0.03 m)."""
    jump = np.array([0.0, 0.3, 0.0, 0.0, 0.0, 0.0])
    run = closed_loop(PPATC(NOMINAL, loop=PAPER_LOOP), 400.0, 12.0, jump=(3.0, jump))
    assert not run.failed
    assert np.all(np.isfinite(run.tau))
    assert run.funnel_events == 1
    after = run.t >= 3.0
    assert np.all((run.e[after] > run.lower[after]) & (run.e[after] < run.upper[after]))
    k = int(3.0 * 400)
    assert run.e[k, 1] > 0.25
    assert run.rho[k, 1] == pytest.approx(run.e[k, 1] / 0.5)  # re-armed: ρ0 = |e|/z_engage
    assert abs(run.e[-1, 1]) < 0.5 * run.e[k, 1]  # on its way back in the new funnel
    others = [0, 2, 3, 4, 5]
    assert np.all(run.rho[k, others] < run.rho[k - 1, others])  # their funnels were not re-armed


# ---------------------------------------------------------------------------------------------
# With 20 % model error and a current: PPATC against PPATC-paper and ATC


@pytest.fixture(scope="module")
def perturbed_runs() -> dict[ControllerKind, Run]:
    truth = VehicleModel(DEFAULT_VEHICLE.scaled(np.full(len(SCALE_LAYOUT), 1.2)))
    current = np.array([0.3, 0.0, 0.0])  # m/s north, as the paper's current (along +x)
    return {
        kind: closed_loop(
            make_controller(kind, NOMINAL, loop=PAPER_LOOP),
            400.0,
            40.0,
            truth=truth,
            current_ned=current,
            e0=(0.01,) * 6,
        )
        for kind in (ControllerKind.PPATC, ControllerKind.PPATC_PAPER, ControllerKind.ATC)
    }


def test_ppatc_holds_rho_inf_with_model_error_and_current(perturbed_runs: dict[ControllerKind, Run]) -> None:
    run = perturbed_runs[ControllerKind.PPATC]
    assert not run.failed and run.funnel_events == 0 and run.inside()
    late = run.t >= t_converged(0.05)
    assert np.max(np.abs(run.e[late])) < RHO_INF
    assert np.nanmax(run.mu_hat) < 0.5 * PPATCGains().mu_max  # held by rules (i)-(ii), not the projection


def test_atc_with_the_same_gains_misses_rho_inf(perturbed_runs: dict[ControllerKind, Run]) -> None:
    """The paper's comparison: ATC, same structure and gains, is outside 0.0035 in some DOF."""
    run = perturbed_runs[ControllerKind.ATC]
    late = run.t >= t_converged(0.05)
    assert not run.failed
    assert np.max(np.abs(run.e[late])) > 3 * RHO_INF


def test_paper_form_mu_hat_runs_away_under_zoh(perturbed_runs: dict[ControllerKind, Run]) -> None:
    """design.md's finding, pinned: the literal robust term chatters and μ̂ grows geometrically
    (here from ≈ 0.2 to beyond 10 μ_max within 40 s at 400 Hz) while the safe form's stays put."""
    paper = perturbed_runs[ControllerKind.PPATC_PAPER].mu_hat
    safe = perturbed_runs[ControllerKind.PPATC].mu_hat
    i = {t: int(t * 400) for t in (10.0, 30.0)}
    assert paper[i[10.0]] < 0.5
    assert paper[-1] > 10.0 * PPATCGains().mu_max
    assert paper[-1] / paper[i[30.0]] > 10.0  # geometric growth, not a drift
    assert paper[-1] > 100.0 * np.nanmax(safe)


def test_rule_viii_lambda_floor_keeps_a_velocity_estimate_bias_from_riding_the_funnel() -> None:
    """Rule (viii): the controller sees η̇ with a slow error b (here a constant 4 mm/s in heave,
    the default sensors' RMS); near ε = 0 the error settles at e ≈ −b/λ. At the paper's λ = 0.125
    s⁻¹ that is 32 mm, so only the barrier holds it back, at the edge of a 10 mm funnel; with the
    estimated-state floor λ ≥ 1 s⁻¹ it settles at −b/λ = −4 mm, as derived.

    20 s, judged over its last 5 s: the error's time constant is 1/λ, 1 s with the floor (15 of them
    before the window; its mean there -4.1 mm, -4.6 mm over 30-40 s of a 40 s run) and 8 s at the
    paper's λ, which reaches the barrier and is re-armed within the first 12 s (measured)."""
    b = np.array([0.0, 0.0, 0.004, 0.0, 0.0, 0.0])
    funnel = FunnelSpec(rho_inf=0.01, delta=1.0)
    gains = PPATCGains(funnel=funnel)
    runs = {
        lam_min: closed_loop(
            PPATC(NOMINAL, gains, loop=LoopSpec(actuator_lag_s=0.0, lambda_min=lam_min)),
            400.0,
            20.0,
            velocity_bias=b,
            e0=(0.005,) * 6,
        )
        for lam_min in (0.0, 1.0)
    }
    floor = runs[1.0]
    assert not floor.failed and floor.funnel_events == 0 and floor.inside()
    assert np.mean(floor.e[floor.t >= 15.0, 2]) == pytest.approx(-0.004, abs=0.001)
    paper = runs[0.0]  # the paper's λ: at the barrier, or past it (re-armed)
    assert paper.funnel_events > 0 or np.max(np.abs(paper.e[paper.t >= 15.0, 2])) > 0.7 * 0.01


def test_rule_viii_is_the_zoh_safe_forms_alone() -> None:
    loop = LoopSpec(lambda_min=1.0)
    assert np.all(PPATC(NOMINAL, loop=loop)._lam == 1.0)
    assert np.all(PPATC(NOMINAL, form=RobustForm.PAPER, loop=loop)._lam == AdaptiveGains().lam[0])
    assert np.all(PPATC(NOMINAL, loop=LoopSpec())._lam == AdaptiveGains().lam[0])
    with pytest.raises(ValueError, match="lambda_min"):
        LoopSpec(lambda_min=-1.0)
