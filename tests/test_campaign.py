"""The paper's campaign, in process (issue 3): what the paper claims, checked on our plant.

Every run is the full 60 s case: the paper's spiral, Gauss–Markov current, 20 % model error,
the fault on T-1, T200 thrust limits through the allocator, 400 Hz loop, perfect sensors.
"""

from __future__ import annotations

import numpy as np
import pytest

from autopilot.control import ControllerKind, FunnelSpec
from ground_tools.metrics import tracking_metrics
from sil_plant.experiments.campaign import PaperCase, RunSpec, run, run_many
from sil_plant.experiments.paper_cli import zoh_rate_estimate

RHO_INF = 0.0035
DELTA = FunnelSpec().delta[0]
SPECS = [RunSpec(case, kind) for case in PaperCase for kind in (ControllerKind.PPATC, ControllerKind.ATC)]
SPECS.append(RunSpec(PaperCase.ABRUPT, ControllerKind.PPATC_PAPER))


@pytest.fixture(scope="module")
def campaign():
    records = run_many(SPECS, workers=2)
    return {(s.case, s.controller): (r, tracking_metrics(r)) for s, r in zip(SPECS, records)}


@pytest.mark.parametrize("case", list(PaperCase))
def test_ppatc_holds_the_prescribed_funnel_in_every_case(campaign, case):
    run_, m = campaign[(case, ControllerKind.PPATC)]
    assert m.funnel_violations == 0, f"first violation at {m.first_violation_s} s"
    assert max(m.max_abs_error_after_convergence) < RHO_INF
    # no overshoot beyond what eq. (6) allows: δ·ρ, and ρ ≥ ρ∞
    assert max(m.overshoot) <= DELTA * RHO_INF
    assert all(t is not None for t in m.time_to_band)
    assert np.all(np.isfinite(run_.commands)) and np.abs(run_.commands).max() <= 1.0


@pytest.mark.parametrize("case", list(PaperCase))
def test_atc_with_the_same_gains_misses_the_precision_or_overshoots(campaign, case):
    _, m = campaign[(case, ControllerKind.ATC)]
    missed = max(m.max_abs_error_after_convergence) > RHO_INF
    overshot = max(m.overshoot) > DELTA * RHO_INF
    assert missed or overshot
    # and by a wide margin, as Figures 4-9 show: tens of millimetres, not a near miss
    assert max(m.max_abs_error_after_convergence) > 3 * RHO_INF


def test_halving_the_gains_degrades_atc_but_not_ppatc(campaign):
    atc_full = campaign[(PaperCase.ABRUPT, ControllerKind.ATC)][1]
    atc_half = campaign[(PaperCase.LOW_GAIN, ControllerKind.ATC)][1]
    ppatc_half = campaign[(PaperCase.LOW_GAIN, ControllerKind.PPATC)][1]
    assert max(atc_half.max_abs_error_after_convergence) > max(atc_full.max_abs_error_after_convergence)
    assert ppatc_half.funnel_violations == 0 and max(ppatc_half.max_abs_error_after_convergence) < RHO_INF


def test_the_literal_robust_term_loses_the_funnel_after_its_bound_runs_away(campaign):
    """PPATC-paper (eq. 20 with law 22 under zero-order hold): μ̂ grows far past any physical
    bound (the safe form projects it to ≤ 1 m/s²), and the funnel is lost well after the initial
    transient: the failure is the adaptive law's, not the engagement's."""
    paper_run, paper = campaign[(PaperCase.ABRUPT, ControllerKind.PPATC_PAPER)]
    safe_run, _ = campaign[(PaperCase.ABRUPT, ControllerKind.PPATC)]
    assert safe_run.mu_hat.max() <= 1.0 + 1e-12
    assert paper_run.mu_hat.max() > 10.0
    assert paper.funnel_violations > 0
    assert paper.first_violation_s is not None and paper.first_violation_s > 10.0
    i = int(np.searchsorted(paper_run.t, paper.first_violation_s))
    assert paper_run.mu_hat[i] > 5.0  # the bound had already run away when the funnel broke


def test_same_seed_same_run_and_another_seed_differs():
    short = dict(case=PaperCase.ABRUPT, controller=ControllerKind.PPATC, duration_s=3.0)
    a, b = run(RunSpec(**short)), run(RunSpec(**short))
    c = run(RunSpec(**short, seed=2))
    np.testing.assert_array_equal(a.eta, b.eta)
    assert np.abs(a.eta - c.eta).max() > 1e-6


def test_zero_order_hold_rate_estimate_matches_design_note():
    # r at z = 0.45, δ = 0.1: ∂S⁻¹/∂z = 0.55/(0.55·0.55) = 1.818; r = 1.818/0.0035 = 519.5 s⁻¹;
    # f > r·K2/2 = 519.5·0.6/2 = 155.8 Hz (design.md: "150 Hz failed, 200 Hz held").
    assert zoh_rate_estimate(FunnelSpec(), 0.6) == pytest.approx(155.8, abs=0.1)
