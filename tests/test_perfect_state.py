"""The perfect-state pass-through moves a late exact state on to the tick's instant (real time)."""

from __future__ import annotations

import numpy as np
import pytest

from autopilot.estimation import PerfectState, PerfectStateEstimator
from autopilot.estimation.estimate import MAX_AGE_S

ETA = np.array([1.0, 2.0, 3.0, 0.01, -0.02, 0.5])
ETA_DOT = np.array([0.3, -0.2, 0.5144, 0.001, 0.0, 0.05])


def _fed(t_state: float, t_tick: float) -> PerfectStateEstimator:
    est = PerfectStateEstimator()
    est.feed(PerfectState(t_state, ETA.copy(), ETA_DOT.copy()))
    est.predict(t_tick, np.zeros(6))
    return est


def test_a_state_one_tick_old_is_moved_on_to_the_tick() -> None:
    e = _fed(10.0, 10.0025).estimate()
    assert e.t == pytest.approx(10.0025)
    assert np.allclose(e.eta, ETA + 0.0025 * ETA_DOT, rtol=0, atol=1e-15)
    assert e.eta[2] - ETA[2] == pytest.approx(1.286e-3, rel=1e-3)  # the heave error it would have been
    assert np.array_equal(e.eta_dot, ETA_DOT)


def test_a_state_of_the_ticks_own_instant_is_passed_bit_for_bit() -> None:
    """Lockstep: the state's stamp (ns on the wire) is the tick's, to rounding."""
    for t_tick in (10.0, 10.0 + 4e-10):
        e = _fed(10.0, t_tick).estimate()
        assert np.array_equal(e.eta, ETA) and e.t == 10.0


def test_a_stale_state_is_not_extrapolated() -> None:
    """Older than MAX_AGE_S: the state as it is; the stale-sensor failsafe acts on it, not a guess."""
    e = _fed(10.0, 10.0 + 2 * MAX_AGE_S).estimate()
    assert np.array_equal(e.eta, ETA) and e.t == 10.0
