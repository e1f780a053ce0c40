"""Tracking metrics on synthetic runs whose answers are known by construction."""

import numpy as np
import pytest

from ground_tools.metrics import tracking_metrics
from ground_tools.run_record import RunRecorder

RHO_INF = np.full(6, 0.0035)


def _run(error_fn, n=1001, dt=0.01, t_conv=5.0):
    rec = RunRecorder("synthetic", n, RHO_INF, t_conv)
    for k in range(n):
        t = k * dt
        rho = 0.1 * np.exp(-t) + 0.0035
        e = error_fn(t)
        eta_d = np.zeros(6)
        rec.add(
            t,
            eta_d + e,
            eta_d,
            np.full(6, rho),
            np.full(6, -0.1 * rho),
            np.full(6, 10.0 * np.sin(t)),
            np.zeros(8),
            np.zeros(8),
        )
    return rec.finish()


def test_a_decaying_error_inside_the_funnel_has_no_violation_and_a_known_time_to_band():
    m = tracking_metrics(_run(lambda t: np.full(6, 0.05 * np.exp(-t))))
    assert m.funnel_violations == 0
    # 0.05 e^{-t} < 0.0035 from t = ln(0.05/0.0035) = 2.659 s; the sampled first time is 2.66 s
    assert m.time_to_band == pytest.approx((2.66,) * 6, abs=0.011)
    assert m.overshoot == (0.0,) * 6
    assert max(m.max_abs_error_after_convergence) == pytest.approx(0.05 * np.exp(-5.0), rel=1e-9)
    assert max(m.peak_force) == pytest.approx(10.0, rel=1e-3)


def test_an_error_that_crosses_zero_and_leaves_the_funnel_is_counted():
    def err(t):
        e = np.full(6, 0.05 * np.exp(-t))
        e[2] = 0.05 * np.exp(-t) - 0.02  # crosses zero, settles at -0.02: outside -0.1 rho
        return e

    m = tracking_metrics(_run(err))
    assert m.funnel_violations > 0
    assert m.first_violation_s is not None
    assert m.overshoot[2] == pytest.approx(0.02, rel=1e-3)
    assert m.time_to_band[2] is None
    assert m.time_to_band[0] is not None


def test_angle_errors_wrap():
    def err(t):
        e = np.zeros(6)
        e[5] = 2 * np.pi + 0.001  # a full turn is no error
        return e

    m = tracking_metrics(_run(err))
    assert m.max_abs_error_after_convergence[5] == pytest.approx(0.001, abs=1e-9)


def test_a_run_that_ends_before_convergence_is_refused():
    with pytest.raises(ValueError, match="before convergence"):
        tracking_metrics(_run(lambda t: np.zeros(6), n=10, t_conv=5.0))


def test_an_error_that_starts_at_zero_takes_its_side_from_where_it_goes():
    """A mission's first tick can hold the old reference (e = 0, or a float's −1e-7), then the
    reference steps to the mission's start 2 cm away: that 2 cm is the initial error, not an
    overshoot; a later excursion past zero is."""

    def err(t):
        e = np.zeros(6)
        if t > 0.0:
            e[2] = 0.02 * np.exp(-t) - (0.004 * np.exp(-((t - 3.0) ** 2)) if t > 1.0 else 0.0)
        else:
            e[2] = -1.6e-7
        return e

    m = tracking_metrics(_run(err))
    assert m.overshoot[2] == pytest.approx(
        0.004 - 0.02 * np.exp(-3.0), abs=2e-4
    )  # the dip past zero near 3 s
    assert m.overshoot[0] == 0.0  # never off zero at all
