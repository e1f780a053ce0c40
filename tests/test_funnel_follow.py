"""The navigation-following funnel (issue 16 item 4, `Pipeline._follow_navigation`, `Funnel.retarget`):
once declared, each DOF's ρ∞ follows n_σ × the newest σ of the navigation, never below the
declaration, with ρ continuous and no re-arm; PPA_RHO_FOLLOW = 0 keeps the declaration."""

from __future__ import annotations

import numpy as np
import pytest

from autopilot.control import Funnel, FunnelSpec
from autopilot.events import EventCode
from autopilot.params_store import ParamStore
from obfn_protocol import params as P
from obfn_protocol.funnel import performance
from tests.test_funnel_events import codes, run, vehicle


def test_retarget_keeps_rho_continuous_moves_its_floor_and_counts_nothing() -> None:
    spec = FunnelSpec(rho_inf=0.06, delta=1.0, rho0_min=0.18)
    f = Funnel(spec)
    f.reset(0.0, np.full(6, 0.01))
    t = 4.0
    before = performance(t - 0.0, f.rho0, np.asarray(spec.rho_inf), np.asarray(spec.k))[0]
    target = np.array([0.15, 0.15, 0.06, 0.06, 0.06, 0.03])  # up in x, y; the rest at or below ρ(t)
    f.retarget(t, target)
    assert f.rho_inf == pytest.approx(target) and f.spec.rho_inf == pytest.approx([0.06] * 6)
    assert f.rho0 == pytest.approx(before)  # ρ(t) unchanged: re-based on itself
    late = performance(200.0, f.rho0, f.rho_inf, np.asarray(spec.k))[0]
    assert late == pytest.approx(target, rel=1e-9)  # eq. (5) from ρ(t) to the new floor
    assert f.events_total == 0 and not f.outside(t, np.full(6, 0.01)).any()
    f.reset(10.0, np.zeros(6))
    assert f.rho_inf == pytest.approx([0.06] * 6)  # an engagement is on the spec's ρ∞


def _declared(sigma: float = 0.02):
    app, est, _tel = vehicle(sigma=sigma)
    run(app, est, 0.0, 0.2)
    assert app.arm(force=True) == []
    run(app, est, 0.2, 6.0)  # settled: declared on 3 σ = 0.06
    assert not app.pipeline.funnel_provisional
    assert app.controller.funnel.spec.rho_inf == pytest.approx([3 * sigma] * 6)
    return app, est


FOLLOWS = frozenset({EventCode.FUNNEL_FOLLOWS})


def _upper(app) -> np.ndarray:
    return np.asarray(app.snapshot().funnel_upper, dtype=float)


def test_the_funnel_follows_a_growing_sigma_and_comes_back_no_lower_than_declared() -> None:
    app, est = _declared()
    est.cov = np.eye(12) * 0.05**2  # dead reckoning: the σ has grown 2.5-fold
    u0 = _upper(app)
    run(app, est, 6.0, 6.3)
    f = app.controller.funnel
    assert f.rho_inf == pytest.approx([0.15] * 6) and f.spec.rho_inf == pytest.approx([0.06] * 6)
    assert app.snapshot().funnel_rho_inf == pytest.approx([0.15] * 6)
    (ev,) = codes(app, FOLLOWS)
    assert ev.data[0] == pytest.approx((0.15,) * 6)
    assert np.all(np.abs(_upper(app) - u0) < 0.01 * u0)  # ρ continuous: 0.3 s of growth at k
    run(app, est, 6.3, 40.0)
    assert _upper(app) == pytest.approx([0.15] * 6, rel=0.02)  # grown to the new floor
    est.cov = np.eye(12) * 0.01**2  # fixes back, better than at the declaration
    run(app, est, 40.0, 90.0)
    assert f.rho_inf == pytest.approx([0.06] * 6)  # back to the declaration, not to 3 x 0.01
    assert _upper(app) == pytest.approx([0.06] * 6, rel=0.02)
    assert app.snapshot().funnel_rearms.sum() == 0 and f.events_total == 0  # never a re-arm


def test_ppa_rho_follow_0_keeps_the_declared_funnel() -> None:
    app, est = _declared()
    store = ParamStore()
    assert store.get(P.PPA_RHO_FOLLOW) == 1 and not store.set("PPA_RHO_FOLLOW", 2).ok
    assert store.set("PPA_RHO_FOLLOW", 0).ok
    app.params = store
    est.cov = np.eye(12) * 0.05**2
    run(app, est, 6.0, 10.0)
    assert app.controller.funnel.rho_inf == pytest.approx([0.06] * 6)
    assert codes(app, FOLLOWS) == []


def test_a_sigma_within_ten_percent_moves_nothing() -> None:
    app, est = _declared()
    est.cov = np.eye(12) * 0.021**2  # 3σ = 0.063: 5 % off the ρ∞ flown
    run(app, est, 6.0, 10.0)
    assert app.controller.funnel.rho_inf == pytest.approx([0.06] * 6) and codes(app, FOLLOWS) == []
