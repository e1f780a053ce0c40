"""Mission items → reference (autopilot/guidance/mission.py): the paper's spiral exactly, C2 joints,
derivatives that are the derivatives, a hold at the end, clear errors; and the funnel re-armed at
each new leg by the app."""

from __future__ import annotations

import math
from itertools import pairwise

import numpy as np
import pytest

from autopilot.app import AutopilotConfig, EstimatorKind, FaultAllocation
from autopilot.guidance.helix import paper_spiral
from autopilot.guidance.mission import (
    QUINTIC_PEAK,
    GuidanceConfig,
    HelixLeg,
    HoldLeg,
    MissionGuidance,
    PlannedLeg,
    Quintic,
    State6,
    build_plan,
    paper_spiral_items,
    surface_plan,
)
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import MissionItem
from obfn_protocol.modes import FlightMode
from sil_plant.world.plant import PlantConfig
from sil_plant.world.sensors import SensorMode, SensorSuiteConfig
from testkit.loopback import Loopback

LOCAL = mavlink.MAV_FRAME_LOCAL_NED


def waypoint(
    north: float, east: float, down: float, yaw_deg: float = math.nan, hold: float = 0.0
) -> MissionItem:
    return MissionItem(
        mavlink.MAV_CMD_NAV_WAYPOINT,
        LOCAL,
        hold,
        0.0,
        0.0,
        yaw_deg,
        round(north * 1e4),
        round(east * 1e4),
        down,
    )


def speed(kind: int, value: float) -> MissionItem:
    return MissionItem(mavlink.MAV_CMD_DO_CHANGE_SPEED, LOCAL, float(kind), value, -1.0)


def loiter(north: float, east: float, radius: float, turns: float, end_depth: float) -> MissionItem:
    return MissionItem(
        mavlink.MAV_CMD_NAV_LOITER_TURNS,
        LOCAL,
        turns,
        0.0,
        radius,
        0.0,
        round(north * 1e4),
        round(east * 1e4),
        end_depth,
    )


MIXED = (
    waypoint(3.0, 4.0, 2.0, yaw_deg=90.0),
    speed(1, 0.4),
    waypoint(3.0, -1.0, 5.0, hold=2.0),
    speed(3, 0.3),
    loiter(0.0, 0.0, 2.0, 0.5, 9.0),
    waypoint(-2.0, -2.0, 6.0),
)
START = State6.at_rest(np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.3]))


def _sample(legs, t: np.ndarray):
    g = MissionGuidance(legs)
    refs = [g.update(float(ti))[0] for ti in t]
    return (
        np.array([r.eta_d for r in refs]),
        np.array([r.eta_d_dot for r in refs]),
        np.array([r.eta_d_ddot for r in refs]),
    )


def test_the_paper_spiral_as_mission_items_is_the_paper_spiral() -> None:
    """x = 2 sin 0.1t, y = 2 cos 0.1t + 2, z = 0.5144t from the first tick, the vehicle starting
    within the first waypoint's 5 cm and already on its glide (the paper's case, and the campaign's
    initial state: the reference starts at full speed)."""
    helix = paper_spiral()
    start = State6.moving(np.array([0.02, 3.98, 0.02, 0.01, -0.01, 0.01]), helix.reference(0.0).eta_d_dot)
    legs = build_plan(paper_spiral_items(2.0), 0.0, start)
    g = MissionGuidance(legs)
    braking = legs[-2]  # the end: a stop onto the last point, not past it (test below)
    assert isinstance(braking.leg, Quintic) and braking.seq == 3
    assert braking.t_start == pytest.approx(2 * 2 * math.pi / 0.1 - 0.5 * braking.leg.duration)
    for t in np.linspace(0.0, braking.t_start - 1e-6, 997):
        ref, progress = g.update(float(t))
        exact = helix.reference(float(t))
        assert progress.seq == 3 and not progress.complete
        assert np.allclose(ref.eta_d, exact.eta_d, atol=1e-12)
        assert np.allclose(ref.eta_d_dot, exact.eta_d_dot, atol=1e-12)
        assert np.allclose(ref.eta_d_ddot, exact.eta_d_ddot, atol=1e-12)
    x = 2 * math.sin(0.1 * 40.0), 2 * math.cos(0.1 * 40.0) + 2, 0.5144 * 40.0
    assert MissionGuidance(legs).update(40.0)[0].eta_d[:3] == pytest.approx(x, abs=1e-12)


@pytest.mark.parametrize("items", [MIXED, paper_spiral_items(0.25)], ids=["mixed", "paper"])
def test_every_joint_is_c2_and_the_derivatives_are_the_derivatives(items) -> None:
    legs = build_plan(
        items, 10.0, START if items is MIXED else State6.at_rest(np.array([0.0, 3.0, 0.0, 0, 0, 0]))
    )
    assert isinstance(legs[-1].leg, HoldLeg)
    for a, b in pairwise(legs):
        assert a.t_end == pytest.approx(b.t_start)
        t = b.t_start
        if b.t_end == b.t_start:
            continue  # a waypoint reached at once
        before, after = a.leg.reference(t), b.leg.reference(t)
        assert np.allclose(before.eta_d, after.eta_d, atol=1e-9)
        assert np.allclose(before.eta_d_dot, after.eta_d_dot, atol=1e-9)
        assert np.allclose(before.eta_d_ddot, after.eta_d_ddot, atol=1e-9)
    h = 1e-3
    t = np.arange(10.0, legs[-1].t_start + 5.0, h)
    eta, eta_dot, eta_ddot = _sample(legs, t)
    assert np.allclose(np.gradient(eta, h, axis=0)[1:-1], eta_dot[1:-1], atol=2e-4)
    assert np.allclose(
        np.gradient(eta_dot, h, axis=0)[1:-1], eta_ddot[1:-1], atol=1e-2
    )  # O(h·jerk) at joints
    assert np.all(np.abs(np.diff(eta_ddot, axis=0)) < 5e-3)  # no step in η̈ anywhere (C2)


def test_transits_keep_to_the_speed_and_the_end_holds_at_rest() -> None:
    legs = build_plan(MIXED, 0.0, START)
    t = np.arange(0.0, legs[-1].t_start + 10.0, 0.01)
    eta, eta_dot, _ = _sample(legs, t)
    first = legs[0]
    moving = (t >= first.t_start) & (t < first.t_end)
    assert (
        np.hypot(eta_dot[moving, 0], eta_dot[moving, 1]).max() <= GuidanceConfig().horizontal_speed_m_s + 1e-9
    )
    assert eta[np.searchsorted(t, first.t_end)][:3] == pytest.approx((3.0, 4.0, 2.0), abs=1e-6)
    assert eta[np.searchsorted(t, first.t_end)][5] == pytest.approx(math.pi / 2, abs=1e-6)  # yaw 90°
    dwell = next(p for p in legs if p.seq == 2 and isinstance(p.leg, HoldLeg))
    assert dwell.t_end - dwell.t_start == pytest.approx(2.0)  # the hold time of item 2
    end = t >= legs[-1].t_start
    assert np.all(eta_dot[end] == 0.0) and np.ptp(eta[end], axis=0).max() == 0.0
    assert eta[-1][:3] == pytest.approx((-2.0, -2.0, 6.0), abs=1e-9) and eta[-1][3:5] == pytest.approx((0, 0))


def test_a_helix_ends_at_its_depth_or_after_its_turns() -> None:
    # Descent speed 0.3 m/s from 1 m to 9 m is 26.7 s; half a turn at 0.4 m/s on r = 2 is 15.7 s.
    legs = build_plan((speed(1, 0.4), speed(3, 0.3), loiter(0.0, 0.0, 2.0, 0.5, 9.0)), 0.0, START)
    helix = next(p for p in legs if isinstance(p.leg, HelixLeg))

    def own_time(p: PlannedLeg) -> float:
        """The helix's own time: the ramp flies ramp_s/2 of it; the final stop, cut T/2 early, T/2."""
        stop = legs[legs.index(p) + 1]
        return stop.t_end - p.t_start - 0.5 * p.leg.ramp_s - 0.5 * (stop.t_end - stop.t_start)

    assert own_time(helix) == pytest.approx(0.5 * 2 * math.pi * 2.0 / 0.4)
    assert helix.leg.helix.rate_rad_s == pytest.approx(0.2)  # positive radius: clockwise, ω > 0
    legs = build_plan((speed(1, 0.4), speed(3, 0.3), loiter(0.0, 0.0, -2.0, 5.0, 9.0)), 0.0, START)
    helix = next(p for p in legs if isinstance(p.leg, HelixLeg))
    assert own_time(helix) == pytest.approx(8.0 / 0.3)  # the depth first (from 1 m)
    assert legs[-1].leg.reference(math.inf).eta_d[2] == pytest.approx(9.0)  # at rest there
    assert helix.leg.helix.rate_rad_s == pytest.approx(-0.2)
    legs = build_plan(
        (loiter(0.0, 0.0, 2.0, 1.0, 5.0),), 0.0, START
    )  # no vertical speed: spread over the turn
    assert legs[-1].leg.reference(math.inf).eta_d[2] == pytest.approx(5.0)


def test_a_helix_entered_from_rest_speeds_up_along_itself() -> None:
    """From rest at the entry point the ramp keeps the reference on the circle, at the helix's
    depth law, and its speed rises smoothly to the helix's own."""
    legs = build_plan(
        (speed(1, 0.4), speed(3, 0.3), loiter(0.0, 0.0, 2.0, 1.0, 9.0)),
        0.0,
        State6.at_rest(np.array([2.0, 0.0, 1.0, 0.0, 0.0, 0.0])),
    )  # on the circle, at rest
    leg = legs[0].leg
    assert isinstance(leg, HelixLeg) and leg.ramp_s > 0
    t = np.linspace(0.0, leg.ramp_s + 5.0, 2001)
    refs = [leg.reference(float(ti)) for ti in t]
    xy = np.array([r.eta_d[:2] for r in refs])
    assert np.allclose(np.hypot(xy[:, 0], xy[:, 1]), 2.0, atol=1e-12)  # never off the path
    speed_now = np.array([np.linalg.norm(r.eta_d_dot[:3]) for r in refs])
    assert speed_now[0] == 0.0 and np.all(np.diff(speed_now[t <= leg.ramp_s]) >= 0.0)
    assert speed_now[-1] == pytest.approx(math.hypot(0.4, 0.3))
    accel = np.array([np.linalg.norm(r.eta_d_ddot[:3]) for r in refs])
    assert accel.max() <= GuidanceConfig().entry_accel_m_s2 + 0.4**2 / 2.0 + 1e-9  # ramp + centripetal


def test_progress_reports_each_item_once_and_the_end() -> None:
    legs = build_plan(MIXED, 0.0, START)
    g = MissionGuidance(legs)
    reached, new_legs = [], 0
    for t in np.arange(0.0, legs[-1].t_start + 1.0, 0.01):
        _, p = g.update(float(t))
        new_legs += p.new_leg
        if p.reached is not None:
            reached.append(p.reached)
    assert reached == [0, 2, 4, 5] and p.complete  # the NAV items, in order; DO_CHANGE_SPEED have no leg
    flown = [q for q in legs if q.t_end > q.t_start]  # a leg of no duration is passed in the same call
    assert new_legs == 1 + sum(a.seq != b.seq for a, b in pairwise(flown))  # a new item: a new leg


def test_quintic_meets_its_boundary_states_exactly() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        a = State6(rng.normal(size=6), rng.normal(size=6), rng.normal(size=6))
        b = State6(rng.normal(size=6), rng.normal(size=6), rng.normal(size=6))
        T = float(rng.uniform(0.5, 20.0))
        q = Quintic(5.0, T, a, b)
        for t, s in ((5.0, a), (5.0 + T, b)):
            r = q.reference(t)
            assert np.allclose(r.eta_d, s.eta, atol=1e-9) and np.allclose(r.eta_d_dot, s.eta_dot, atol=1e-9)
            assert np.allclose(r.eta_d_ddot, s.eta_ddot, atol=1e-8)
    rest = Quintic(0.0, 2.0, State6.at_rest(np.zeros(6)), State6.at_rest(np.ones(6)))
    peak = max(rest.reference(t).eta_d_dot[0] for t in np.linspace(0, 2, 401))
    assert peak == pytest.approx(QUINTIC_PEAK * 1.0 / 2.0, rel=1e-4)


def test_surface_plan_stops_rises_and_levels() -> None:
    start = State6(
        np.array([1.0, 2.0, 20.0, 0.1, -0.1, 0.5]), np.array([0.3, 0.0, 0.5, 0, 0, 0]), np.zeros(6)
    )
    g = surface_plan(100.0, start, ascent_m_s=0.25)
    end = g.legs[-1]
    ref = g.update(end.t_start + 1.0)[0]
    assert ref.eta_d[2] == 0.0 and ref.eta_d[3:5] == pytest.approx((0.0, 0.0)) and not ref.eta_d_dot.any()
    assert g.legs[0].leg.reference(100.0).eta_d_dot == pytest.approx(start.eta_dot)  # continuous from flight


def test_items_guidance_cannot_fly_are_refused_with_the_reason() -> None:
    with pytest.raises(ValueError, match="only MAV_FRAME_LOCAL_NED"):
        build_plan((MissionItem(mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_FRAME_GLOBAL_INT),), 0.0, START)
    with pytest.raises(ValueError, match="non-zero radius"):
        build_plan((loiter(0.0, 0.0, 0.0, 1.0, 5.0),), 0.0, START)
    with pytest.raises(ValueError, match="not one guidance flies"):
        build_plan((MissionItem(mavlink.MAV_CMD_NAV_LAND, LOCAL),), 0.0, START)
    with pytest.raises(ValueError, match="t_start"):
        build_plan(MIXED, math.nan, START)
    with pytest.raises(ValueError):
        GuidanceConfig(horizontal_speed_m_s=0.0)


def test_the_app_keeps_the_funnel_across_legs_that_join() -> None:
    """Flying two waypoints: the legs join continuously (C2), so a new leg re-engages only the DOFs
    whose error lies outside the funnel (issue 16) — none here: ρ(t) shrinks along the whole flight
    (eq. 5) and never grows, at a leg's start or anywhere."""
    plant = PlantConfig(
        seed=4,
        eta0=(0.0, 0.0, 1.0, 0.0, 0.0, 0.0),
        current=PlantConfig().current,
        sensors=SensorSuiteConfig(mode=SensorMode.PERFECT, pose_rate_hz=400.0),
    )
    app = AutopilotConfig(estimator=EstimatorKind.PERFECT, fault_allocation=FaultAllocation.PAPER)
    lb = Loopback(plant, app)
    try:
        lb.app.mission_changed((waypoint(0.5, 0.0, 1.0, yaw_deg=0.0), waypoint(0.5, 0.5, 1.0, yaw_deg=0.0)))
        lb.app.autostart = FlightMode.AUTO
        upper, legs = [], []
        for _ in range(int(12.0 * 400)):
            lb.step()
            snap = lb.app.snapshot()
            upper.append(snap.funnel_upper[0])
            g = lb.app.guidance
            legs.append(g.legs.index(g.current))
        upper, legs = np.array(upper), np.array(legs)
    finally:
        lb.close()
    starts = np.flatnonzero(np.diff(legs) != 0) + 1
    assert len(starts) == 2  # leg 0 → 1 (the second waypoint), then → 2 (the hold at the end)
    armed = np.flatnonzero(upper > 0)[0]
    assert np.all(np.diff(upper[armed:]) <= 0.0)  # never re-armed, new legs included
    assert np.all(upper[armed:] > 0)


@pytest.mark.parametrize("turns", [0.5, 1.0, 10.0])
def test_a_dive_comes_to_rest_at_its_end_depth_never_past_it(turns: float) -> None:
    """The OBFN dives to a seabed target: the reference stops at the last item's end point (its
    depth exactly, on the loiter circle about the item's centre) and never goes deeper; it
    decelerates within stop_accel; the item is reached only once at rest there."""
    items = paper_spiral_items(turns)
    end = np.array(items[-1].north_east_down_m())
    legs = build_plan(items, 0.0, State6.at_rest(np.array([0.0, 4.0, 0.0, 0.0, 0.0, 0.0])))
    g = MissionGuidance(legs)
    t = np.arange(0.0, legs[-1].t_start + 5.0, 0.005)
    refs = [g.update(float(tk)) for tk in t]
    z = np.array([r.eta_d[2] for r, _ in refs])
    assert z.max() <= end[2] + 1e-9
    rest = refs[-1][0]
    assert rest.eta_d[2] == pytest.approx(end[2], abs=1e-9) and not np.any(rest.eta_d_dot)
    assert np.linalg.norm(rest.eta_d[:2] - end[:2]) == pytest.approx(
        abs(items[-1].param3), abs=1e-9
    )  # on the circle
    braking = legs[-2]
    acc = np.array([np.linalg.norm(r.eta_d_ddot[:3]) for (r, _), tk in zip(refs, t) if tk >= braking.t_start])
    assert acc.max() <= 0.75 * GuidanceConfig().stop_accel_m_s2 + 0.2**2 / 2.0 + 1e-6  # + the circle's own
    reached = [(tk, p.reached) for (_, p), tk in zip(refs, t) if p.reached is not None]
    assert [r for _, r in reached] == [0, 3] and reached[-1][0] >= braking.t_end


def test_the_surface_failsafe_brakes_hard_before_it_rises() -> None:
    """SURFACE from a full-speed descent: at failsafe_stop_accel the vehicle sinks only v_z·|v|/a
    more (a smoothstep stop from steady speed), then rises to z = 0."""
    v = np.array([0.2, 0.0, 0.5144, 0.0, 0.0, 0.0])
    g = surface_plan(0.0, State6(np.array([0.0, 4.0, 30.0, 0.0, 0.0, 0.0]), v, np.zeros(6)), 0.25)
    z = np.array([g.update(float(tk))[0].eta_d[2] for tk in np.arange(0.0, 400.0, 0.01)])
    a = GuidanceConfig().failsafe_stop_accel_m_s2
    assert z.max() - 30.0 == pytest.approx(v[2] * np.linalg.norm(v[:3]) / a, rel=1e-6)
    assert z[-1] == pytest.approx(0.0, abs=1e-9)
