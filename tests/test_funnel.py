"""The funnel of eqs. (5)-(15): each equation against hand-computed values and derivatives."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autopilot.control.funnel import (
    Funnel,
    FunnelSpec,
    branch_bounds,
    inverse,
    inverse_slope,
    performance,
    transform,
)

LAM = np.full(6, 0.125)


def paper_S(eps: float, delta: float, positive: bool) -> float:
    """Eq. (7) as printed."""
    if positive:
        return (math.exp(eps) - delta * math.exp(-eps)) / (math.exp(eps) + math.exp(-eps))
    return (delta * math.exp(eps) - math.exp(-eps)) / (math.exp(eps) + math.exp(-eps))


def paper_S_inv(z: float, delta: float, positive: bool) -> float:
    """Eq. (10) as printed."""
    if positive:
        return 0.5 * math.log((z + delta) / (1.0 - z))
    return 0.5 * math.log((1.0 + z) / (delta - z))


def test_performance_function_eq5_hand_values() -> None:
    rho0, rho_inf, k = np.array([0.1]), np.array([0.0035]), np.array([0.15])
    rho, rho_d, rho_dd = performance(np.array([0.0]), rho0, rho_inf, k)
    assert rho[0] == pytest.approx(0.1) and rho_d[0] == pytest.approx(-0.15 * 0.0965)
    assert rho_dd[0] == pytest.approx(0.0225 * 0.0965)
    # half-way down after ln 2 / k seconds
    rho, _, _ = performance(np.array([math.log(2.0) / 0.15]), rho0, rho_inf, k)
    assert rho[0] == pytest.approx(0.5 * (0.1 + 0.0035))
    rho, _, _ = performance(np.array([400.0]), rho0, rho_inf, k)
    assert rho[0] == pytest.approx(0.0035, rel=1e-12)


def test_performance_derivatives_match_finite_differences() -> None:
    rho0, rho_inf, k = np.array([0.3, 0.05]), np.array([0.0035, 0.01]), np.array([0.15, 0.4])
    t, h = np.array([2.0, 2.0]), 1e-4
    _, rho_d, rho_dd = performance(t, rho0, rho_inf, k)
    plus, minus = performance(t + h, rho0, rho_inf, k), performance(t - h, rho0, rho_inf, k)
    np.testing.assert_allclose((plus[0] - minus[0]) / (2 * h), rho_d, rtol=1e-7)
    np.testing.assert_allclose((plus[1] - minus[1]) / (2 * h), rho_dd, rtol=1e-7)


def test_transform_matches_eq7_and_hand_value() -> None:
    # by hand: (e^0.5 − 0.1 e^−0.5)/(e^0.5 + e^−0.5) = (1.6487213 − 0.0606531)/2.2552519 = 0.7041644
    a, b = branch_bounds(np.array([0.1]), np.array([1.0]))
    assert transform(np.array([0.5]), a, b)[0] == pytest.approx(0.7041644, abs=1e-7)
    for delta in (0.05, 0.1, 1.0):
        for positive in (True, False):
            a, b = branch_bounds(np.array([delta]), np.array([1.0 if positive else -1.0]))
            for eps in (-3.0, -0.4, 0.0, 0.7, 2.5):
                assert transform(np.array([eps]), a, b)[0] == pytest.approx(
                    paper_S(eps, delta, positive), abs=1e-14
                )


def test_inverse_matches_eq10_and_hand_values() -> None:
    # z = 0.5, δ = 0.1: ½ ln(0.6/0.5) = 0.0911608; the negative branch mirrors it
    a, b = branch_bounds(np.array([0.1, 0.1]), np.array([1.0, -1.0]))
    np.testing.assert_allclose(inverse(np.array([0.5, -0.5]), a, b), [0.0911608, -0.0911608], atol=1e-7)
    # ε = 0 sits at z = (1 − δ)/2 (design.md: the error settles near 0.45 ρ∞)
    assert inverse(np.array([0.45]), a[:1], b[:1])[0] == pytest.approx(0.0, abs=1e-15)
    for z in (-0.09, 0.0, 0.3, 0.99):
        assert inverse(np.array([z]), a[:1], b[:1])[0] == pytest.approx(paper_S_inv(z, 0.1, True), abs=1e-14)
        assert inverse(np.array([-z]), a[1:], b[1:])[0] == pytest.approx(
            paper_S_inv(-z, 0.1, False), abs=1e-14
        )


@settings(max_examples=200, deadline=None)
@given(
    eps=st.floats(-8.0, 8.0),
    delta=st.floats(0.01, 1.0),
    positive=st.booleans(),
)
def test_inverse_undoes_transform(eps: float, delta: float, positive: bool) -> None:
    a, b = branch_bounds(np.array([delta]), np.array([0.5 if positive else -0.5]))
    z = transform(np.array([eps]), a, b)
    assert a[0] < z[0] < b[0]
    assert inverse(z, a, b)[0] == pytest.approx(eps, abs=1e-9 * math.exp(2 * abs(eps)))


@settings(max_examples=200, deadline=None)
@given(frac=st.floats(1e-3, 1.0 - 1e-3), delta=st.floats(0.01, 1.0), positive=st.booleans())
def test_slope_is_positive_and_is_the_derivative(frac: float, delta: float, positive: bool) -> None:
    a, b = branch_bounds(np.array([delta]), np.array([1.0 if positive else -1.0]))
    z = a + frac * (b - a)
    slope = inverse_slope(z, a, b)[0]
    assert slope > 0.0  # r_i > 0 (eq. 11)
    h = 1e-5 * min(frac, 1.0 - frac) * (b[0] - a[0])
    fd = (inverse(z + h, a, b)[0] - inverse(z - h, a, b)[0]) / (2 * h)
    assert fd == pytest.approx(slope, rel=1e-5)


def test_slope_at_the_settling_point_gives_r_of_design_md() -> None:
    """r = 2/((1 + δ) ρ∞) = 519 /m at ε = 0 with the paper's ρ∞ (design.md: r ≈ 500)."""
    a, b = branch_bounds(np.array([0.1]), np.array([1.0]))
    assert inverse_slope(np.array([0.45]), a, b)[0] / 0.0035 == pytest.approx(2.0 / (1.1 * 0.0035))
    assert pytest.approx(519.48, abs=0.01) == 2.0 / (1.1 * 0.0035)


def test_engagement_sets_rho0_and_branch_from_the_error() -> None:
    f = Funnel(FunnelSpec())
    e0 = np.array([0.2, -0.2, 0.0, -1e-4, 0.01, -0.03])
    f.reset(5.0, e0)
    np.testing.assert_allclose(f.rho0, [0.4, 0.4, 0.05, 0.05, 0.05, 0.06])  # max(|e|/0.5, 0.05)
    a, b = f.bounds
    np.testing.assert_array_equal(a, [-0.1, -1.0, -0.1, -1.0, -0.1, -1.0])
    np.testing.assert_array_equal(b, [1.0, 0.1, 1.0, 0.1, 1.0, 0.1])
    terms = f.evaluate(5.0, e0, np.zeros(6), np.zeros(6), LAM)
    np.testing.assert_allclose(terms.rho, f.rho0)
    assert np.all(terms.lower < e0) and np.all(e0 < terms.upper)
    np.testing.assert_allclose(terms.lower[:2], [-0.04, -0.4])  # −δρ for e ≥ 0, −ρ for e < 0
    np.testing.assert_allclose(terms.upper[:2], [0.4, 0.04])


def test_r_eps_dot_and_s_by_hand_at_engagement() -> None:
    """e = 0.2, ė = 0.01 at t0: ρ = 0.4, ρ̇ = −0.15·0.3965 = −0.059475, z = 0.5 (δ = 0.1);
    v = ė − eρ̇/ρ = 0.0397375; ∂S⁻¹/∂z = 0.55/(0.6·0.5) = 1.833333, r = 4.583333 (eq. 11);
    ε̇ = r v = 0.1821302; ε = ½ ln(0.6/0.5) = 0.0911608; s = 0.125 ε + ε̇ = 0.1935253 (eq. 13)."""
    f = Funnel(FunnelSpec())
    e = np.full(6, 0.2)
    f.reset(2.0, e)
    terms = f.evaluate(2.0, e, np.full(6, 0.01), np.zeros(6), LAM)
    np.testing.assert_allclose(terms.r, 4.583333, rtol=1e-6)
    np.testing.assert_allclose(terms.eps_dot, 0.1821302, rtol=1e-6)
    np.testing.assert_allclose(terms.eps, 0.0911608, rtol=1e-6)
    np.testing.assert_allclose(terms.s, 0.1935253, rtol=1e-6)


def smooth_error(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth e(t) with ė, ë that stays well inside a funnel engaged at t = 0 with ρ0 = 0.3."""
    w = np.array([0.7, 1.1, 0.5, 1.9, 0.9, 1.3])
    amp = np.array([0.02, -0.015, 0.03, 0.01, -0.02, 0.025])
    e = amp * np.cos(w * t) + 0.01
    return e, -amp * w * np.sin(w * t), -amp * w * w * np.cos(w * t)


def engaged_funnel() -> Funnel:
    f = Funnel(FunnelSpec(rho0_min=0.3, delta=(0.1, 0.2, 0.5, 1.0, 0.1, 0.3)))
    f.reset(0.0, np.full(6, 0.01))
    return f


def test_eps_dot_matches_finite_difference_of_eps() -> None:
    f = engaged_funnel()
    h = 1e-5
    for t in (0.3, 2.0, 4.5):
        e, ed, _ = smooth_error(t)
        terms = f.evaluate(t, e, ed, np.zeros(6), LAM)
        ep = f.evaluate(t + h, *smooth_error(t + h)[:2], np.zeros(6), LAM).eps
        em = f.evaluate(t - h, *smooth_error(t - h)[:2], np.zeros(6), LAM).eps
        np.testing.assert_allclose((ep - em) / (2 * h), terms.eps_dot, rtol=1e-6, atol=1e-9)
        assert np.all(terms.r > 0)
    assert f.events_total == 0


def s_dot_residual(extra_paper_term: bool) -> float:
    """max |ṡ_fd − (L + R η̈)| / max |ṡ| along a smooth error, with η̈ = ë + η̈_d.

    extra_paper_term adds r·2eρ̇²/ρ², which turns our −eρ̇²/ρ² into the printed +eρ̇²/ρ² of eq. (12).
    """
    f = engaged_funnel()
    h = 1e-5
    worst, scale = 0.0, 0.0
    eta_d_ddot = np.array([0.3, -0.2, 0.0, 0.05, -0.1, 0.02])
    for t in (0.2, 1.0, 3.0):
        e, ed, edd = smooth_error(t)
        terms = f.evaluate(t, e, ed, eta_d_ddot, LAM)
        rho, rho_d, _ = performance(np.full(6, t), f.rho0, np.full(6, 0.0035), np.full(6, 0.15))
        L = terms.r * terms.r_inv_L
        if extra_paper_term:
            L = L - terms.r * 2.0 * e * rho_d**2 / rho**2
        sp = f.evaluate(t + h, *smooth_error(t + h)[:2], eta_d_ddot, LAM).s
        sm = f.evaluate(t - h, *smooth_error(t - h)[:2], eta_d_ddot, LAM).s
        s_dot = (sp - sm) / (2 * h)
        worst = max(worst, float(np.max(np.abs(s_dot - (L + terms.r * (edd + eta_d_ddot))))))
        scale = max(scale, float(np.max(np.abs(s_dot))))
    return worst / scale


def test_L_of_eq15_matches_finite_difference_of_s() -> None:
    assert s_dot_residual(extra_paper_term=False) < 1e-7


def test_the_printed_rho_dot_squared_sign_does_not() -> None:
    """design.md's slip: with + e ρ̇²/ρ² (as printed) ṡ no longer equals L + R η̈."""
    assert s_dot_residual(extra_paper_term=True) > 1e-4


def test_a_sample_outside_the_funnel_is_counted_and_rearmed() -> None:
    f = Funnel(FunnelSpec())
    f.reset(0.0, np.full(6, 0.01))  # ρ0 = 0.05, z = 0.2
    e = np.full(6, 0.01)
    e[1] = 0.08  # above ρ(t) in sway
    e[4] = -0.02  # below −δρ in pitch (the e(0) ≥ 0 branch allows −0.005)
    terms = f.evaluate(1.0, e, np.zeros(6), np.zeros(6), LAM)
    assert f.events_total == 2 and list(f.events) == [0, 1, 0, 0, 1, 0]
    for name in ("eps", "eps_dot", "r", "s", "r_inv_L"):
        assert np.all(np.isfinite(getattr(terms, name)))
    assert np.all(terms.lower < e) and np.all(e < terms.upper)
    assert f.rho0[1] == pytest.approx(0.16) and f.rho0[4] == pytest.approx(0.05)  # max(|e|/0.5, ρ0_min)
    assert f.bounds[0][4] == -1.0  # pitch re-armed on the e < 0 branch
    # the next sample, a little later and back near the old error, is an ordinary one
    f.evaluate(1.01, e, np.zeros(6), np.zeros(6), LAM)
    assert f.events_total == 2


def test_nan_error_never_rearms() -> None:
    f = Funnel(FunnelSpec())
    f.reset(0.0, np.zeros(6))
    rho0 = f.rho0
    f.evaluate(1.0, np.full(6, np.nan), np.zeros(6), np.zeros(6), LAM)
    assert f.events_total == 0
    np.testing.assert_array_equal(f.rho0, rho0)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"rho_inf": 0.0},
        {"rho_inf": (0.1, 0.1, 0.1)},
        {"k": -0.15},
        {"delta": 0.0},
        {"delta": 1.5},
        {"rho0_min": 0.003},
        {"edge_margin": 0.2},
        {"z_engage": 1.0},
        {"rho_inf": float("nan")},
    ],
)
def test_spec_refuses_bad_values(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        FunnelSpec(**kwargs)


def test_outside_is_the_edge_test_of_evaluate_and_rearm_counts_what_it_re_engages() -> None:
    f = Funnel(FunnelSpec())
    f.reset(0.0, np.zeros(6))  # e(0) = 0: branch (−δ, 1), ρ0 = 0.05
    e = np.zeros(6)
    e[2] = 0.0499999  # at the upper edge (within the margin)
    e[4] = -0.2 * 0.05  # past −δρ
    assert f.outside(0.0, e).tolist() == [False, False, True, False, True, False]
    f.rearm(0.0, e, f.outside(0.0, e))
    assert f.events.tolist() == [0, 0, 1, 0, 1, 0] and f.events_total == 2
    assert not f.outside(0.0, e).any()  # re-engaged around the error, as evaluate does
