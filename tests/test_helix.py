"""The helix reference: the paper's spiral exactly, and exact derivatives."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.guidance import HeadingPolicy, Helix, paper_spiral


@pytest.mark.parametrize("t", [0.0, 1.7, 10.0, 31.4159, 100.0, 612.5])
def test_paper_spiral_is_the_papers_trajectory(t: float) -> None:
    ref = paper_spiral().reference(t)
    # x_d = 2 sin 0.1t, y_d = 2 cos 0.1t + 2, z_d = 0.5144 t (NED, depth grows), φ = θ = ψ = 0
    expected = [2 * math.sin(0.1 * t), 2 * math.cos(0.1 * t) + 2, 0.5144 * t, 0.0, 0.0, 0.0]
    np.testing.assert_allclose(ref.eta_d, expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        ref.eta_d_dot, [0.2 * math.cos(0.1 * t), -0.2 * math.sin(0.1 * t), 0.5144, 0, 0, 0], atol=1e-14
    )
    np.testing.assert_allclose(
        ref.eta_d_ddot, [-0.02 * math.sin(0.1 * t), -0.02 * math.cos(0.1 * t), 0, 0, 0, 0], atol=1e-15
    )


@pytest.mark.parametrize("heading", list(HeadingPolicy))
def test_derivatives_match_finite_differences(heading: HeadingPolicy) -> None:
    helix = Helix(
        centre_north_m=3.0,
        centre_east_m=-1.5,
        radius_m=4.0,
        rate_rad_s=0.23,
        phase_rad=1.1,
        start_depth_m=5.0,
        descent_rate_m_s=-0.3,
        start_time_s=2.0,
        heading=heading,
        heading_rad=0.4,
    )
    h = 1e-5
    for t in (2.5, 7.0, 40.0):
        ref = helix.reference(t)
        plus, minus = helix.reference(t + h), helix.reference(t - h)
        np.testing.assert_allclose((plus.eta_d - minus.eta_d) / (2 * h), ref.eta_d_dot, atol=1e-8)
        np.testing.assert_allclose((plus.eta_d_dot - minus.eta_d_dot) / (2 * h), ref.eta_d_ddot, atol=1e-8)


def test_heading_policies_point_where_they_say() -> None:
    common = dict(centre_north_m=1.0, centre_east_m=2.0, radius_m=3.0, phase_rad=0.3)
    for rate in (0.2, -0.2):
        tangent = Helix(rate_rad_s=rate, heading=HeadingPolicy.TANGENT, **common).reference(4.0)
        along = math.atan2(tangent.eta_d_dot[1], tangent.eta_d_dot[0])
        assert math.remainder(tangent.eta_d[5] - along, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
        centre = Helix(rate_rad_s=rate, heading=HeadingPolicy.CENTRE, **common).reference(4.0)
        to_axis = math.atan2(2.0 - centre.eta_d[1], 1.0 - centre.eta_d[0])
        assert math.remainder(centre.eta_d[5] - to_axis, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
    fixed = Helix(rate_rad_s=0.2, heading=HeadingPolicy.FIXED, heading_rad=-1.0, **common).reference(4.0)
    assert fixed.eta_d[5] == -1.0 and fixed.eta_d_dot[5] == 0.0


def test_yaw_is_continuous_over_many_turns() -> None:
    helix = Helix(
        centre_north_m=0, centre_east_m=0, radius_m=2, rate_rad_s=0.5, heading=HeadingPolicy.TANGENT
    )
    psi = np.array([helix.reference(t).eta_d[5] for t in np.arange(0.0, 60.0, 0.1)])
    assert np.max(np.abs(np.diff(psi))) < 0.06  # 0.05 rad per 0.1 s, no 2π jumps


def test_holds_the_start_before_and_the_end_after() -> None:
    helix = Helix(
        centre_north_m=0,
        centre_east_m=0,
        radius_m=1,
        rate_rad_s=0.1,
        descent_rate_m_s=0.5,
        start_time_s=10.0,
        duration_s=20.0,
    )
    before = helix.reference(3.0)
    np.testing.assert_allclose(before.eta_d, helix.reference(10.0).eta_d)
    assert not np.any(before.eta_d_dot) and not np.any(before.eta_d_ddot)
    after = helix.reference(55.0)
    np.testing.assert_allclose(after.eta_d, [math.cos(2.0), math.sin(2.0), 10.0, 0, 0, 0], atol=1e-12)
    assert not np.any(after.eta_d_dot) and not np.any(after.eta_d_ddot)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"radius_m": -1.0},
        {"rate_rad_s": 0.0, "heading": HeadingPolicy.TANGENT},
        {"descent_rate_m_s": math.nan},
        {"duration_s": -1.0},
        {"heading": "tangent"},
    ],
)
def test_bad_helix_is_refused(kwargs: dict) -> None:
    base = dict(centre_north_m=0.0, centre_east_m=0.0, radius_m=1.0, rate_rad_s=0.1)
    with pytest.raises(ValueError):
        Helix(**{**base, **kwargs})
    with pytest.raises(ValueError):
        paper_spiral().reference(math.inf)
