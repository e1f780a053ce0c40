"""Mission protocol, vehicle side, against a pymavlink ground station over real UDP on loopback."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.mavlink.mission_protocol import MAX_RETRIES, RETRY_S
from obfn_protocol.mission import MissionItem, from_wpl, to_wpl
from obfn_protocol.mission_messages import item_int_message
from testkit.mavlink_harness import Bench, mavlink

LOCAL, MISSION_FRAME = mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_MISSION
ACK = mavlink.MAVLINK_MSG_ID_MISSION_ACK
REQUEST_INT = mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT


def f32(v: float) -> float:
    return float(np.float32(v))


def spiral() -> list[MissionItem]:
    """The paper's spiral as standard items: horizontal 0.2 m/s (2 m × 0.1 rad/s), descent 0.5144 m/s,
    centre (0, 2) m, radius 2 m, ending 100 m down."""
    return [
        MissionItem(mavlink.MAV_CMD_DO_CHANGE_SPEED, MISSION_FRAME, 1.0, f32(0.2), -1.0, 0.0),
        MissionItem(mavlink.MAV_CMD_DO_CHANGE_SPEED, MISSION_FRAME, 3.0, f32(0.5144), -1.0, 0.0),
        MissionItem(
            mavlink.MAV_CMD_NAV_LOITER_TURNS,
            LOCAL,
            f32(100 * 0.1 / (2 * math.pi) * 19.44),
            0.0,
            2.0,
            0.0,
            0,
            20000,
            100.0,
        ),
    ]


def waypoints(n: int, seed: int) -> list[MissionItem]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        yaw = math.nan if k % 7 == 0 else f32(rng.uniform(-180, 180))  # NaN = keep heading
        out.append(
            MissionItem(
                mavlink.MAV_CMD_NAV_WAYPOINT,
                LOCAL,
                f32(rng.uniform(0, 10)),
                f32(rng.uniform(0, 2)),
                0.0,
                yaw,
                int(rng.integers(-1_000_000, 1_000_000)),
                int(rng.integers(-1_000_000, 1_000_000)),
                f32(rng.uniform(0, 200)),
            )
        )
    return out


def same(a, b) -> bool:
    return len(a) == len(b) and all(x.same_as(y) for x, y in zip(a, b))


@pytest.fixture
def bench(tmp_path):
    b = Bench.loopback(n_gcs=2, mission_file=tmp_path / "mission.waypoints")
    yield b
    b.close()


def test_upload_200_items_through_20_percent_loss_then_download_is_identical(tmp_path):
    b = Bench.loopback(drop=0.2, seed=7, mission_file=tmp_path / "m.waypoints")
    try:
        g = b.gcs[0]
        items = spiral() + waypoints(197, seed=1)
        requests = []
        original = g.conn.recv_msg

        def counting_recv():
            m = original()
            if m is not None and m.get_msgId() == REQUEST_INT:
                requests.append(m.seq)
            return m

        g.conn.recv_msg = counting_recv
        ack = b.upload(g, items)
        assert ack.type == mavlink.MAV_MISSION_ACCEPTED
        assert g.dropped > 0.15 * g.sent  # the loss really happened
        assert len(requests) > len(items)  # and the vehicle's retransmissions carried it through
        assert same(b.server.mission, items)
        assert same(b.vehicle.missions[-1], items)
        g.conn.write = type(g.conn).write.__get__(g.conn)  # download without loss
        assert same(b.download(g), items)
    finally:
        b.close()


def test_request_is_resent_after_250_ms_up_to_5_times_then_error(bench):
    g = bench.gcs[0]
    old = bench.server.mission
    g.mav.mission_count_send(1, 1, 3, 0)
    first = bench.expect(g, REQUEST_INT)
    assert first.seq == 0
    t0 = bench.now
    for _ in range(MAX_RETRIES):
        bench.step(RETRY_S * 0.9)
        while (m := g.recv()) is not None:
            assert m.get_msgId() != REQUEST_INT, "resent before 250 ms"
        m = bench.expect(g, REQUEST_INT, sim_dt=0.01)
        assert m.seq == 0 and bench.now - t0 >= RETRY_S - 1e-9
        t0 = bench.now
    ack = bench.expect(g, ACK, sim_dt=0.01)
    assert ack.type == mavlink.MAV_MISSION_ERROR and bench.now - t0 >= RETRY_S - 1e-9
    assert bench.server.mission == old


@pytest.mark.parametrize(
    ("bad", "result"),
    [
        (
            MissionItem(mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_FRAME_GLOBAL_INT, 0, 0, 0, 0, 1, 1, 10.0),
            mavlink.MAV_MISSION_UNSUPPORTED_FRAME,
        ),
        (
            MissionItem(mavlink.MAV_CMD_NAV_TAKEOFF, LOCAL, 0, 0, 0, 0, 0, 0, 10.0),
            mavlink.MAV_MISSION_UNSUPPORTED,
        ),
        (
            MissionItem(mavlink.MAV_CMD_NAV_WAYPOINT, LOCAL, math.nan, 0, 0, 0, 0, 0, 10.0),
            mavlink.MAV_MISSION_INVALID_PARAM1,
        ),
        (
            MissionItem(mavlink.MAV_CMD_NAV_WAYPOINT, LOCAL, 0, 0, 0, 0, 0, 0, math.inf),
            mavlink.MAV_MISSION_INVALID_PARAM7,
        ),
        (
            MissionItem(mavlink.MAV_CMD_NAV_WAYPOINT, LOCAL, 0, 0, 0, 0, 0, 0, 20000.0),
            mavlink.MAV_MISSION_INVALID_PARAM7,
        ),
        (
            MissionItem(mavlink.MAV_CMD_NAV_LOITER_TURNS, LOCAL, -1.0, 0, 2.0, 0, 0, 0, 10.0),
            mavlink.MAV_MISSION_INVALID_PARAM1,
        ),
        (
            MissionItem(mavlink.MAV_CMD_DO_CHANGE_SPEED, MISSION_FRAME, 1.0, 50.0, -1, 0),
            mavlink.MAV_MISSION_INVALID_PARAM2,
        ),
    ],
)
def test_bad_item_gets_its_result_and_leaves_the_stored_mission(bench, bad, result):
    g = bench.gcs[0]
    good = spiral()
    assert bench.upload(g, good).type == mavlink.MAV_MISSION_ACCEPTED
    attempt = waypoints(5, seed=2)
    attempt[3] = bad
    assert bench.upload(g, attempt).type == result
    assert same(bench.server.mission, good)
    assert same(bench.download(g), good)


def test_float_mission_item_is_stored_as_int_and_nan_position_refused(bench):
    g = bench.gcs[0]
    g.mav.mission_count_send(1, 1, 2, 0)
    assert bench.expect(g, REQUEST_INT).seq == 0
    g.mav.mission_item_send(
        1, 1, 0, LOCAL, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, 12.5, -3.25, 40.0, 0
    )
    assert bench.expect(g, REQUEST_INT).seq == 1
    g.mav.mission_item_send(
        1, 1, 1, LOCAL, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, math.nan, 0, 40.0, 0
    )
    assert bench.expect(g, ACK).type == mavlink.MAV_MISSION_INVALID_PARAM5_X
    assert bench.server.mission == ()
    g.mav.mission_count_send(1, 1, 1, 0)
    assert bench.expect(g, REQUEST_INT).seq == 0
    g.mav.mission_item_send(
        1, 1, 0, LOCAL, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, 12.5, -3.25, 40.0, 0
    )
    assert bench.expect(g, ACK).type == mavlink.MAV_MISSION_ACCEPTED
    (item,) = bench.server.mission
    assert (item.x, item.y, item.north_east_down_m()) == (125_000, -32_500, (12.5, -3.25, 40.0))


def test_second_ground_station_uploading_at_the_same_time_is_denied(bench):
    g1, g2 = bench.gcs
    items = waypoints(4, seed=3)
    g1.mav.mission_count_send(1, 1, len(items), 0)
    assert bench.expect(g1, REQUEST_INT).seq == 0
    g2.mav.mission_count_send(1, 1, 2, 0)
    assert bench.expect(g2, ACK).type == mavlink.MAV_MISSION_DENIED
    assert bench.upload(g1, items).type == mavlink.MAV_MISSION_ACCEPTED  # the first carries on
    assert same(bench.server.mission, items)
    assert bench.upload(g2, spiral()).type == mavlink.MAV_MISSION_ACCEPTED  # and then the second may


@pytest.mark.parametrize("mission_type", [mavlink.MAV_MISSION_TYPE_FENCE, mavlink.MAV_MISSION_TYPE_RALLY])
def test_fence_and_rally_are_unsupported(bench, mission_type):
    g = bench.gcs[0]
    g.mav.mission_count_send(1, 1, 2, mission_type)
    ack = bench.expect(g, ACK)
    assert (ack.type, ack.mission_type) == (mavlink.MAV_MISSION_UNSUPPORTED, mission_type)
    g.mav.mission_request_list_send(1, 1, mission_type)
    assert bench.expect(g, ACK).type == mavlink.MAV_MISSION_UNSUPPORTED
    g.mav.mission_clear_all_send(1, 1, mission_type)
    assert bench.expect(g, ACK).type == mavlink.MAV_MISSION_UNSUPPORTED


def test_clear_partial_write_partial_read_and_set_current(bench):
    g = bench.gcs[0]
    items = waypoints(6, seed=4)
    assert bench.upload(g, items).type == mavlink.MAV_MISSION_ACCEPTED
    # partial write of items 2..3
    new = waypoints(2, seed=5)
    g.mav.mission_write_partial_list_send(1, 1, 2, 3, 0)
    for seq in (2, 3):
        r = bench.expect(g, REQUEST_INT)
        assert r.seq == seq
        it = new[seq - 2]
        g.mav.send(item_int_message(it, 1, 1, seq))
    assert bench.expect(g, ACK).type == mavlink.MAV_MISSION_ACCEPTED
    expected = items[:2] + new + items[4:]
    assert same(bench.server.mission, expected)
    # partial read of items 1..2
    g.mav.mission_request_partial_list_send(1, 1, 1, 2, 0)
    got = [bench.expect(g, mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT) for _ in range(2)]
    assert [m.seq for m in got] == [1, 2] and got[1].x == expected[2].x
    # set current
    g.mav.mission_set_current_send(1, 1, 4)
    assert bench.expect(g, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT, lambda m: m.seq == 4).total == 6
    assert bench.vehicle.mission_seq == 4
    # out of range partial write is refused
    g.mav.mission_write_partial_list_send(1, 1, 5, 9, 0)
    assert bench.expect(g, ACK).type == mavlink.MAV_MISSION_INVALID_SEQUENCE
    # clear
    g.mav.mission_clear_all_send(1, 1, 0)
    assert bench.expect(g, ACK).type == mavlink.MAV_MISSION_ACCEPTED
    assert bench.server.mission == ()


def test_item_reached_and_mission_current_state(bench):
    g = bench.gcs[0]
    assert bench.upload(g, spiral()).type == mavlink.MAV_MISSION_ACCEPTED
    bench.server.item_reached(1)
    assert bench.expect(g, mavlink.MAVLINK_MSG_ID_MISSION_ITEM_REACHED).seq == 1
    g.command_long(mavlink.MAV_CMD_MISSION_START, 0, 0)
    assert bench.expect(g, mavlink.MAVLINK_MSG_ID_COMMAND_ACK).result == mavlink.MAV_RESULT_ACCEPTED
    cur = bench.expect(g, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT, sim_dt=0.1)
    assert (cur.total, cur.mission_state, cur.mission_mode) == (3, mavlink.MISSION_STATE_ACTIVE, 1)


def test_mission_survives_a_restart(tmp_path):
    path = tmp_path / "mission.waypoints"
    items = spiral() + waypoints(10, seed=6)
    b = Bench.loopback(mission_file=path)
    try:
        assert b.upload(b.gcs[0], items).type == mavlink.MAV_MISSION_ACCEPTED
    finally:
        b.close()  # flushes the file
    assert path.read_text().startswith("QGC WPL 110")
    b = Bench.loopback(mission_file=path)
    try:
        assert same(b.server.mission, items)
        assert same(b.download(b.gcs[0]), items)
    finally:
        b.close()


def test_mission_file_round_trip_and_corrupt_file_refused(tmp_path):
    items = tuple(spiral() + waypoints(20, seed=8))
    assert same(from_wpl(to_wpl(items)), items)
    lines = to_wpl(items).splitlines()
    cols = lines[2].split("\t")
    cols[4] = "zz"  # param1 of item 1
    lines[2] = "\t".join(cols)
    with pytest.raises(ValueError, match="line 3: a column is not a number"):
        from_wpl("\n".join(lines))
    lines = to_wpl(items).splitlines()
    lines[5] = lines[5].replace("\t16\t", "\t22\t", 1)  # a waypoint turned into TAKEOFF
    with pytest.raises(ValueError, match="line 6: item refused"):
        from_wpl("\n".join(lines))
    path = tmp_path / "m.waypoints"
    path.write_text("QGC WPL 110\n0\t0\t1\t16\tnan\n")
    b = Bench.loopback(mission_file=path)
    try:
        assert b.server.mission == ()  # refused, empty mission, the file left for inspection
        text = b.expect(b.gcs[0], mavlink.MAVLINK_MSG_ID_STATUSTEXT).text
        assert "Mission file refused" in text
    finally:
        b.close()


def test_the_vehicle_reads_a_mission_file_mavproxy_wrote():
    """MAVProxy's `wp save` writes a '#' comment line; the vehicle's loader must take the file."""
    from pathlib import Path

    from ground_tools.missions import read_mission
    from obfn_protocol.mission import from_wpl

    path = Path(__file__).parent / "data" / "mavproxy_dive.waypoints"
    vehicle_items = from_wpl(path.read_text(), str(path))
    assert len(vehicle_items) == len(read_mission(path)) >= 3
