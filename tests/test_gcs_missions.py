"""Ground tool, missions offline: the spiral builder against the vehicle's own guidance, and the
.waypoints / .plan files MAVProxy and QGroundControl write."""

from __future__ import annotations

import math
import os
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink's mavutil picks its dialect (mavwp uses it)

import numpy as np
import pytest
from pymavlink import mavwp

from autopilot.guidance.mission import (
    GuidanceConfig,
    HelixLeg,
    MissionGuidance,
    State6,
    build_plan,
    paper_spiral_items,
)
from ground_tools.connection import FileFormatError
from ground_tools.missions import (
    SpiralSpec,
    from_plan,
    from_waypoints,
    paper_spiral,
    read_mission,
    same_items,
    spiral_items,
    to_plan,
    to_waypoints,
    write_mission,
)
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import MissionItem, validate

DATA = Path(__file__).parent / "data"
LOCAL, MISSION = mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_MISSION
f32 = lambda v: float(np.float32(v))

# tests/data/*dive*: the same five items as each program writes them (x, y metres; MISSION_ITEM_INT ×1e4)
DIVE = (
    MissionItem(mavlink.MAV_CMD_NAV_WAYPOINT, LOCAL, 0.0, f32(0.05), 0.0, math.nan, 0, 40000, 0.0),
    MissionItem(mavlink.MAV_CMD_DO_CHANGE_SPEED, MISSION, 1.0, f32(0.2), -1.0, 0.0, 0, 0, 0.0),
    MissionItem(mavlink.MAV_CMD_DO_CHANGE_SPEED, MISSION, 3.0, f32(0.5144), -1.0, 0.0, 0, 0, 0.0),
    MissionItem(mavlink.MAV_CMD_NAV_LOITER_TURNS, LOCAL, 2.5, 0.0, -2.0, 0.0, 0, 20000, 30.0),
    MissionItem(mavlink.MAV_CMD_NAV_WAYPOINT, LOCAL, 5.0, f32(0.1), 0.0, 90.0, 15000, -22500, 30.0),
)


def moving(eta: list[float], eta_dot: list[float]) -> State6:
    """A start already gliding with the helix's velocity: the vehicle's guidance flies the helix
    exactly from such a start (from rest it first ramps up along the helix's own path)."""
    return State6(np.array(eta, dtype=float), np.array(eta_dot, dtype=float), np.zeros(6))


def fly(items: tuple[MissionItem, ...], times: np.ndarray) -> np.ndarray:
    """η_d at `times` as the vehicle's guidance flies `items`, starting on the paper's glide at
    its top: ẋ = 0.2 m/s (x = 2 sin 0.1t), descending at 0.5144 m/s."""
    legs = build_plan(items, 0.0, moving([0.0, 4.0, 0.0, 0.0, 0.0, 0.0], [0.2, 0.0, 0.5144, 0.0, 0.0, 0.0]))
    guidance = MissionGuidance(legs)
    return np.array([guidance.update(float(t))[0].eta_d for t in times])


def test_the_papers_spiral_is_flown_as_the_paper_writes_it() -> None:
    """x = 2 sin 0.1t, y = 2 cos 0.1t + 2, z = 0.5144t through standard items, to float32."""
    items = spiral_items(paper_spiral(120.0))
    assert all(validate(it) == mavlink.MAV_MISSION_ACCEPTED for it in items)
    braking_s = math.hypot(0.2, 0.5144) / GuidanceConfig().stop_accel_m_s2  # the stop onto the end point
    t = np.linspace(0.0, 120.0 - braking_s - 1e-6, 240)  # (tests/test_mission_guidance.py: not past it)
    eta_d = fly(items, t)
    expected = np.column_stack((2 * np.sin(0.1 * t), 2 * np.cos(0.1 * t) + 2, 0.5144 * t))
    assert np.abs(eta_d[:, :3] - expected).max() < 1e-5  # float32 speeds: 0.2 m/s is 0.2 + 3e-9
    assert np.abs(eta_d[:, 3:]).max() == 0.0  # level, heading north (yaw 0)


def test_the_builder_gives_the_vehicles_own_paper_spiral_items() -> None:
    turns = 3.0
    spec = paper_spiral(turns * 2 * math.pi / 0.1)
    ours = spiral_items(spec)
    theirs = tuple(
        MissionItem(
            it.command,
            it.frame,
            f32(it.param1),
            f32(it.param2),
            f32(it.param3),
            f32(it.param4),
            it.x,
            it.y,
            f32(it.z),
            it.autocontinue,
        )
        for it in paper_spiral_items(turns)
    )
    assert ours[0].param4 == theirs[0].param4 == 0.0
    assert same_items(ours, theirs)


def test_a_spiral_given_by_speed_turns_clockwise_and_ends_at_its_depth() -> None:
    spec = SpiralSpec(10.0, -5.0, 4.0, 0.25, 20.0, speed_m_s=0.4, start_depth_m=5.0, entry_bearing_deg=0.0)
    items = spiral_items(spec)
    loiter = items[-1]
    assert loiter.param3 == 4.0 and (loiter.x, loiter.y, loiter.z) == (100000, -50000, 20.0)
    assert loiter.param1 == pytest.approx(60.0 * 0.1 / (2 * math.pi), rel=1e-6)  # 60 s at ω = 0.1 rad/s
    # on the circle 4 m north of its centre, moving clockwise (east) at 0.4 m/s, descending 0.25 m/s
    legs = build_plan(items, 0.0, moving([14.0, -5.0, 5.0, 0.0, 0.0, 0.0], [0.0, 0.4, 0.25, 0.0, 0.0, 0.0]))
    g = MissionGuidance(legs)
    bearing = [math.atan2(e[1] + 5.0, e[0] - 10.0) for e in (g.update(t)[0].eta_d for t in (1.0, 2.0))]
    assert bearing[1] > bearing[0]  # clockwise from above: the bearing grows
    helix, stop = legs[-3], legs[-2]  # the helix, then the stop onto its end point (cut T/2 early)
    assert isinstance(helix.leg, HelixLeg) and stop.seq == helix.seq
    own = stop.t_end - helix.t_start - 0.5 * (stop.t_end - stop.t_start)
    assert own == pytest.approx(60.0, rel=1e-6)  # 15 m at 0.25 m/s
    assert legs[-1].leg.reference(math.inf).eta_d[2] == pytest.approx(20.0, abs=1e-5)  # at rest at its depth


@pytest.mark.parametrize(
    "kw, message",
    [
        (dict(angular_rate_rad_s=0.1, speed_m_s=0.2), "not both"),
        (dict(), "not both"),
        (dict(angular_rate_rad_s=-0.1), "positive"),
        (dict(angular_rate_rad_s=0.1, end_depth_m=-1.0), "below the start depth"),
        (dict(angular_rate_rad_s=math.nan), "positive"),
        (dict(angular_rate_rad_s=0.1, radius_m=0.0), "radius"),
    ],
)
def test_a_spiral_that_cannot_be_flown_is_refused_with_its_reason(kw: dict, message: str) -> None:
    args = dict(centre_north_m=0.0, centre_east_m=0.0, radius_m=2.0, descent_m_s=0.5, end_depth_m=10.0) | kw
    with pytest.raises(ValueError, match=message):
        SpiralSpec(**args)


@pytest.mark.parametrize("name", ["mavproxy_dive.waypoints", "qgc_dive.waypoints", "qgc_dive.plan"])
def test_files_from_mavproxy_and_qgroundcontrol_import_to_the_same_items(name: str) -> None:
    items = read_mission(DATA / name)
    assert same_items(items, DIVE), items


def test_the_mavproxy_file_is_what_mavproxy_itself_reads() -> None:
    loader = mavwp.MAVWPLoader()
    assert loader.load(str(DATA / "mavproxy_dive.waypoints")) == len(DIVE)
    for it, w in zip(DIVE, loader.wpoints):
        assert (w.command, w.frame, w.x, w.y) == (it.command, it.frame, it.x / 1e4, it.y / 1e4)


@pytest.mark.parametrize("suffix", [".waypoints", ".plan"])
def test_export_round_trips_and_mavproxy_reads_our_waypoints(tmp_path: Path, suffix: str) -> None:
    items = DIVE + spiral_items(paper_spiral(200.0))
    path = tmp_path / f"out{suffix}"
    write_mission(path, items)
    assert same_items(read_mission(path), items)
    if suffix == ".waypoints":
        loader = mavwp.MAVWPLoader()
        assert loader.load(str(path)) == len(items)
        resaved = tmp_path / "resaved.waypoints"
        loader.save(str(resaved))  # MAVProxy's writer (six decimals): DIVE's values survive it
        assert same_items(read_mission(resaved)[: len(DIVE)], DIVE)


def test_the_plan_we_write_has_qgroundcontrols_structure() -> None:
    import json

    plan = json.loads(to_plan(DIVE))
    assert plan["fileType"] == "Plan" and plan["version"] == 1 and plan["mission"]["version"] == 2
    first = plan["mission"]["items"][0]
    assert first["type"] == "SimpleItem" and first["doJumpId"] == 1 and first["params"][3] is None
    assert len(first["params"]) == 7 and first["params"][5] == 4.0


@pytest.mark.parametrize(
    "text, where",
    [
        ("QGC WPL 100\n", "QGC WPL 110"),
        ("QGC WPL 110\n0\t0\t1\t16\t0\t0\t0\t0\t0\t0\t0\n", "line 2: expected 12"),
        ("QGC WPL 110\n1\t0\t1\t16\t0\t0\t0\t0\t0\t0\t0\t1\n", "line 2: item number 1, expected 0"),
        ("QGC WPL 110\n0\t0\t1\t16\tx\t0\t0\t0\t0\t0\t0\t1\n", "line 2: a column is not a number"),
        ("QGC WPL 110\n0\t0\t1\t16\t0\t0\t0\t0\t1e12\t0\t0\t1\n", "line 2: coordinate"),
    ],
)
def test_a_bad_waypoints_file_names_its_line(text: str, where: str) -> None:
    with pytest.raises(FileFormatError, match=where):
        from_waypoints(text, "bad.waypoints")


@pytest.mark.parametrize(
    "text, where",
    [
        ("{", "not JSON"),
        ('{"fileType": "Mission"}', "fileType"),
        ('{"fileType": "Plan", "mission": {}}', "mission.items"),
        (
            '{"fileType": "Plan", "mission": {"items": [{"type": "ComplexItem"}]}}',
            "item 1: type 'ComplexItem'",
        ),
        ('{"fileType": "Plan", "mission": {"items": [{"type": "SimpleItem", "params": [1]}]}}', "7 numbers"),
    ],
)
def test_a_bad_plan_file_says_what_is_wrong(text: str, where: str) -> None:
    with pytest.raises(FileFormatError, match=where):
        from_plan(text, "bad.plan")


def test_waypoints_text_is_tab_separated_with_the_header() -> None:
    lines = to_waypoints(DIVE).splitlines()
    assert lines[0] == "QGC WPL 110" and all(len(ln.split("\t")) == 12 for ln in lines[1:])
    assert same_items(from_waypoints("\n".join(lines)), DIVE)
