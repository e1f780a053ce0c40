"""The yardstick: true error against a funnel declared before the run; re-arms count as violations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ground_tools.yardstick import DeclaredFunnel, judge

FUNNEL = DeclaredFunnel(rho0=0.05, k=0.15, rho_inf=0.0035, delta=0.1, engaged_at_s=1.0)


def _decaying(t: np.ndarray, scale: float) -> np.ndarray:
    """An error that starts positive and stays at `scale` of the funnel's upper bound."""
    return scale * FUNNEL.rho(t)


def test_an_error_inside_the_declared_funnel_holds_and_reports_the_interface_fields() -> None:
    t = np.linspace(0.0, 60.0, 6001)
    v = judge(t, _decaying(t, 0.45), FUNNEL)
    assert v.held and v.violations == 0 and v.rearms == 0 and v.samples == np.count_nonzero(t >= 1.0)
    doc = v.as_json()
    assert set(doc["declared_funnel"]) == {"rho0", "k", "rho_inf", "delta", "engaged_at_s"}
    assert doc["declared_funnel"]["engaged_at_s"] == 1.0 and len(doc["max_true_error_after_convergence"]) == 6
    assert max(doc["max_true_error_after_convergence"]) < 0.0035


def test_the_same_error_fails_a_funnel_declared_tighter_than_what_was_flown() -> None:
    t = np.linspace(0.0, 60.0, 6001)
    e = _decaying(t, 0.45)
    tight = DeclaredFunnel(FUNNEL.rho0, FUNNEL.k, 0.0035 * 0.4, FUNNEL.delta, FUNNEL.engaged_at_s)
    v = judge(t, e, tight)
    assert not v.held and v.outside > 0 and v.first_violation_s is not None


def test_every_rearm_after_engagement_is_a_violation_even_with_the_error_inside() -> None:
    t = np.linspace(0.0, 60.0, 6001)
    v = judge(t, _decaying(t, 0.45), FUNNEL, rearm_times=(0.5, 31.2, 40.0))
    assert v.outside == 0 and v.rearms == 2 and v.violations == 2 and not v.held
    assert v.first_violation_s == pytest.approx(31.2)


def test_the_branch_of_eq6_is_the_sign_of_the_error_at_engagement() -> None:
    t = np.linspace(1.0, 10.0, 901)
    e = -0.05 * FUNNEL.rho(t)  # starts negative: allowed down to −ρ, up to δρ
    assert judge(t, e, FUNNEL).held
    e_over = e.copy()
    e_over[500:, 0] = 0.2 * FUNNEL.rho(t[500:])[:, 0]  # overshoot past δρ on the other side
    assert judge(t, e_over, FUNNEL).outside == 401


def test_in_the_tie_band_a_dof_holds_on_either_branch_but_never_on_both() -> None:
    """A vehicle started from rest: e(t_e) in sway is -0.1 µm (noise, inside both branches even
    at ρ∞) and the error then runs to +0.5 ρ: on the noise's sign it would fail every sample; eq.
    (6) admits both branches and the + one holds. An error that then crosses to −0.5 ρ fails
    both. Outside the band (e(t_e) = −1 mm, |e| > δρ∞ = 0.35 mm) the − branch alone is judged."""
    t = np.linspace(1.0, 40.0, 3901)
    e = 0.5 * FUNNEL.rho(t)
    e[0, 1] = -1e-7
    v = judge(t, e, FUNNEL)
    assert v.held and v.tie_dofs == (1,) and v.branch == (1,) * 6
    assert v.as_json()["branch_tie_dofs"] == [1]
    crossing = e.copy()
    crossing[2000:, 1] *= -1.0  # from t = 21 s on the other side, 5x beyond its δρ
    v = judge(t, crossing, FUNNEL)
    assert v.outside == min(2000, t.size - 2000) and v.tie_dofs == (1,)
    e[0, 1] = -1e-3
    v = judge(t, e, FUNNEL)
    assert v.outside == t.size - 1 and v.tie_dofs == () and v.branch[1] == -1


def test_nan_is_outside_and_bad_declarations_are_refused() -> None:
    t = np.linspace(1.0, 2.0, 11)
    e = _decaying(t, 0.2)
    e[3, 2] = math.nan
    assert judge(t, e, FUNNEL).outside == 1
    with pytest.raises(ValueError, match="rho0"):
        DeclaredFunnel(rho0=0.001, k=0.15, rho_inf=0.0035, delta=0.1)
    with pytest.raises(ValueError, match="delta"):
        DeclaredFunnel(rho0=0.05, k=0.15, rho_inf=0.0035, delta=0.0)
    with pytest.raises(ValueError, match="six"):
        DeclaredFunnel(rho0=(0.05, 0.05), k=0.15, rho_inf=0.0035, delta=0.1)


def test_the_declared_funnel_round_trips_through_json() -> None:
    assert DeclaredFunnel.from_json(FUNNEL.as_json()) == FUNNEL
    assert FUNNEL.t_converged == pytest.approx(1.0 + math.log((0.05 - 0.0035) / 0.00035) / 0.15)
