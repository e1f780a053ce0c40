"""Heartbeat, telemetry streams, rates, links and datagram parsing, seen by a pymavlink GCS."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autopilot.mavlink.codec import Codec, scan
from autopilot.mavlink.links import LinkSpec
from autopilot.mavlink.server import CAPABILITIES
from autopilot.mavlink.telemetry import GeoOrigin, Schedule
from autopilot.vehicle.model import euler_rate_matrix
from obfn_protocol.modes import FlightMode
from testkit.mavlink_harness import Bench, Gcs, mavlink

ACK = mavlink.MAVLINK_MSG_ID_COMMAND_ACK


@pytest.fixture
def bench():
    b = Bench.loopback(origin=GeoOrigin(45.0, -125.0, 0.0))
    yield b
    b.close()


def by_type(messages) -> dict[int, list]:
    out: dict[int, list] = {}
    for m in messages:
        out.setdefault(m.get_msgId(), []).append(m)
    return out


def test_heartbeat_fields_and_rate(bench):
    g = bench.gcs[0]
    got = by_type(bench.collect(g, 10.0))
    beats = got[mavlink.MAVLINK_MSG_ID_HEARTBEAT]
    assert 9 <= len(beats) <= 11  # 1 Hz
    hb = beats[-1]
    assert hb.get_msgbuf()[0] == mavlink.PROTOCOL_MARKER_V2
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, mavlink.MAV_COMP_ID_AUTOPILOT1)
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_GENERIC)
    assert hb.base_mode == mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED  # disarmed
    assert hb.custom_mode == FlightMode.HOLD and hb.system_status == mavlink.MAV_STATE_STANDBY


def test_default_streams_carry_the_snapshot(bench):
    g = bench.gcs[0]
    snap = bench.vehicle.snapshot()
    got = by_type(bench.collect(g, 1.0))
    rates = {k: len(v) for k, v in got.items()}
    assert (
        9 <= rates[mavlink.MAVLINK_MSG_ID_ATTITUDE] <= 11
        and 4 <= rates[mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] <= 6
    )
    lp = got[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED][-1]
    assert [lp.x, lp.y, lp.z, lp.vx, lp.vy, lp.vz] == pytest.approx(
        [*snap.eta[:3], *snap.eta_dot[:3]], rel=1e-6
    )
    att = got[mavlink.MAVLINK_MSG_ID_ATTITUDE][-1]
    # body rates ω must give back the Euler rates through the model's T_Θ (Fossen 2011, eq. 2.29)
    omega = [att.rollspeed, att.pitchspeed, att.yawspeed]
    assert euler_rate_matrix(snap.eta[3], snap.eta[4]) @ omega == pytest.approx(
        snap.eta_dot[3:], rel=1e-5, abs=1e-7
    )
    assert [att.roll, att.pitch, att.yaw] == pytest.approx(snap.eta[3:], rel=1e-6)
    gp = got[mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT][-1]
    # 1 m north is about 1/111 km of latitude at 45°: within 1 % of a sphere's figure
    assert (gp.lat / 1e7 - 45.0) == pytest.approx(snap.eta[0] / 111_132.0, rel=0.01)
    assert (gp.lon / 1e7 + 125.0) == pytest.approx(
        snap.eta[1] / (111_320.0 * math.cos(math.radians(45))), rel=0.01
    )
    assert (
        gp.relative_alt == -3000
        and gp.alt == -3000
        and gp.vz == 51
        and gp.hdg == round(math.degrees(0.5) * 100)
    )
    servo = got[mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW][-1]
    pwm = [getattr(servo, f"servo{i}_raw") for i in range(1, 9)]
    assert (
        pwm == [round(1500 + 400 * c) for c in np.linspace(-1, 1, 8)]
        and min(pwm) == 1100
        and max(pwm) == 1900
    )
    funnel = got[mavlink.MAVLINK_MSG_ID_FUNNEL][-1]
    assert funnel.get_type() == "FUNNEL" and [*funnel.error, *funnel.lower, *funnel.upper] == pytest.approx(
        [*snap.error, *snap.funnel_lower, *snap.funnel_upper], rel=1e-6
    )
    assert funnel.rho_inf == pytest.approx(snap.funnel_rho_inf.tolist(), rel=1e-6)
    assert funnel.rearms == [int(n) for n in snap.funnel_rearms]
    assert mavlink.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY not in got  # the funnel rides on its own message
    status = got[mavlink.MAVLINK_MSG_ID_ESC_STATUS]
    assert {m.index for m in status} == {0, 4}
    assert [m for m in status if m.index == 4][-1].rpm == [4000, 5000, 6000, 7000]
    info = got[mavlink.MAVLINK_MSG_ID_ESC_INFO][-1]
    assert (info.count, info.info, info.temperature[0]) == (8, 0b1111, 3000)
    assert info.connection_type == mavlink.ESC_CONNECTION_TYPE_CAN == 4  # MAVLink's ESC_CONNECTION_TYPE
    loop = {m.name: m.value for m in got[mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT]}
    assert loop["LOOP_HZ"] == 400.0 and loop["LOOP_P99"] == pytest.approx(300.0)
    sys = got[mavlink.MAVLINK_MSG_ID_SYS_STATUS][-1]
    assert (
        sys.load == 120 and sys.voltage_battery == 0xFFFF and sys.battery_remaining == -1
    )  # 300 µs of 2.5 ms


def test_long_statustext_is_chunked(bench):
    g = bench.gcs[0]
    text = "Thruster 3 WRONG failed: " + "x" * 95  # 120 characters
    bench.server.announce(mavlink.MAV_SEVERITY_WARNING, text)
    chunks = [bench.expect(g, mavlink.MAVLINK_MSG_ID_STATUSTEXT) for _ in range(3)]
    assert (
        [c.chunk_seq for c in chunks] == [0, 1, 2] and len({c.id for c in chunks}) == 1 and chunks[0].id != 0
    )
    assert "".join(c.text for c in chunks) == text and chunks[0].severity == mavlink.MAV_SEVERITY_WARNING


def crc_extra(msgname: str, wire_fields) -> int:
    """MAVLink's CRC extra from the name and the wire-ordered (type, name, array length) fields."""
    crc = mavlink.x25crc((msgname + " ").encode())
    for ftype, fname, array_length in wire_fields:
        crc.accumulate((ftype + " ").encode())
        crc.accumulate((fname + " ").encode())
        if array_length:
            crc.accumulate(bytes([array_length]))
    return (crc.crc & 0xFF) ^ (crc.crc >> 8)


def test_esc_messages_are_mavlinks_own_esc_info_and_esc_status():
    """The dialect's ESC_INFO (290) and ESC_STATUS (291) are MAVLink's: the ids, the wire sizes and
    the CRC extras (251, 10) of the MAVLink message set, recomputed from the generated field lists."""

    def wire(cls):
        types = dict(zip(cls.fieldnames, cls.fieldtypes))
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
        return [(types[n], n, lengths[n]) for n in cls.ordered_fieldnames]

    info, status = mavlink.MAVLink_esc_info_message, mavlink.MAVLink_esc_status_message
    assert (info.id, status.id) == (290, 291) and (info.crc_extra, status.crc_extra) == (251, 10)
    for cls in (info, status):
        assert crc_extra(cls.msgname, wire(cls)) == cls.crc_extra
        assert cls.unpacker.size == (46 if cls is info else 57)
    attitude = mavlink.MAVLink_attitude_message  # the same function reproduces pymavlink's own
    assert crc_extra("ATTITUDE", wire(attitude)) == attitude.crc_extra


def test_set_message_interval_request_message_and_capabilities(bench):
    g = bench.gcs[0]
    g.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 50_000)
    assert bench.expect(g, ACK).result == mavlink.MAV_RESULT_ACCEPTED
    assert 19 <= Counter(m.get_msgId() for m in bench.collect(g, 1.0))[mavlink.MAVLINK_MSG_ID_ATTITUDE] <= 21
    g.command_long(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE)
    assert bench.expect(g, mavlink.MAVLINK_MSG_ID_MESSAGE_INTERVAL).interval_us == 50_000
    g.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, -1)
    assert bench.expect(g, ACK).result == mavlink.MAV_RESULT_ACCEPTED
    assert mavlink.MAVLINK_MSG_ID_ATTITUDE not in {m.get_msgId() for m in bench.collect(g, 1.0)}
    for msg_id, interval in (
        (mavlink.MAVLINK_MSG_ID_HEARTBEAT, 100_000),
        (mavlink.MAVLINK_MSG_ID_ATTITUDE, 1000),
        (mavlink.MAVLINK_MSG_ID_HIL_SENSOR, 100_000),
    ):
        g.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval)
        assert bench.expect(g, ACK).result == mavlink.MAV_RESULT_DENIED
    g.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_ATTITUDE)  # even while off
    assert bench.expect(g, ACK).result == mavlink.MAV_RESULT_ACCEPTED
    assert bench.expect(g, mavlink.MAVLINK_MSG_ID_ATTITUDE).yaw == pytest.approx(0.5)
    g.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    caps = bench.expect(g, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION).capabilities
    assert caps == CAPABILITIES
    for bit in (
        mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
        mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
        mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST,
    ):
        assert caps & bit
    assert not caps & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    g.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HIL_SENSOR)
    assert bench.expect(g, ACK).result == mavlink.MAV_RESULT_DENIED


def test_malformed_datagram_does_not_cost_the_next_ones_frames(bench):
    g = bench.gcs[0]
    frame = g.mav.param_request_read_encode(1, 1, b"PPA_K2", -1).pack(g.mav)
    assert len(frame) > 20
    # control: a single pymavlink parser carried across datagrams (as mavutil does) loses it
    carried = mavlink.MAVLink(None)
    carried.robust_parsing = True
    carried.parse_buffer(frame[:15])
    assert not any(m.get_type() == "PARAM_REQUEST_READ" for m in carried.parse_buffer(frame) or [])
    bad_crc = bytearray(frame)
    bad_crc[-1] ^= 0xFF
    for junk in (frame[:15], b"\xfd\xff\x00" + bytes(40), bytes(bad_crc), b"\xfe\x09garbage"):
        g.conn.write(junk)
        g.conn.write(frame)
        assert bench.expect(g, mavlink.MAVLINK_MSG_ID_PARAM_VALUE).param_id == "PPA_K2"
    g.conn.write(b"noise" + bytes(bad_crc) + frame)  # inside one datagram too: resync after each bad frame
    assert bench.expect(g, mavlink.MAVLINK_MSG_ID_PARAM_VALUE).param_id == "PPA_K2"
    assert bench.server.stats.refused.sum() >= 5


@settings(max_examples=300, derandomize=True, deadline=None)
@given(junk=st.binary(max_size=60), tail=st.binary(max_size=40))  # <= 20 candidate frames: within the budget
def test_scan_finds_a_valid_frame_behind_any_junk(junk, tail):
    sender = mavlink.MAVLink(None, 255, 190)
    frame = sender.param_request_read_encode(1, 1, b"PPA_K2", -1).pack(sender)
    result = scan(Codec(1, 1, mavlink.MAVLinkSigning(), False), junk + frame + tail, True, lambda kind: None)
    assert any(
        m.get_msgId() == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ and m.param_id == "PPA_K2"
        for m in result.messages
    )


def test_replies_go_to_the_address_that_asked_and_telemetry_to_all():
    b = Bench.loopback(n_gcs=0, links=(LinkSpec.parse("udpin:127.0.0.1:0"),))
    port = b.server.link_address(0)[1]
    g1, g2 = Gcs(f"udpout:127.0.0.1:{port}", system=250), Gcs(f"udpout:127.0.0.1:{port}", system=251)
    b.gcs += [g1, g2]
    try:
        for g in (g1, g2):
            g.heartbeat()
        b.until(lambda: len(b.server.links[0].peers) == 2)
        g1.mav.param_request_read_send(1, 1, b"FI_TAU", -1)
        assert b.expect(g1, mavlink.MAVLINK_MSG_ID_PARAM_VALUE).param_id == "FI_TAU"
        got2 = by_type(b.collect(g2, 1.5))
        assert mavlink.MAVLINK_MSG_ID_PARAM_VALUE not in got2  # the answer went to g1 only
        assert mavlink.MAVLINK_MSG_ID_HEARTBEAT in got2  # telemetry goes to every peer
    finally:
        b.close()


def test_tcp_server_link():
    b = Bench.loopback(n_gcs=0, links=(LinkSpec.parse("tcpin:127.0.0.1:0"),))
    port = b.server.link_address(0)[1]
    g = Gcs(f"tcp:127.0.0.1:{port}")
    b.gcs.append(g)
    try:
        b.until(lambda: b.server.links[0].has_peers())
        assert b.expect(g, mavlink.MAVLINK_MSG_ID_HEARTBEAT, sim_dt=0.2).type == mavlink.MAV_TYPE_SUBMARINE
        g.mav.param_request_read_send(1, 1, b"LOOP_RATE_HZ", -1)
        assert b.expect(g, mavlink.MAVLINK_MSG_ID_PARAM_VALUE).param_value == 400.0
    finally:
        b.close()


@pytest.mark.parametrize(
    "url",
    [
        "udp:127.0.0.1:1",
        "udpin:localhost:14550",
        "udpout:127.0.0.1:0",
        "tcpin:127.0.0.1:99999",
        "udpout:1.2.3.4",
    ],
)
def test_bad_link_urls_are_refused(url):
    with pytest.raises(ValueError, match="MAVLink URL"):
        LinkSpec.parse(url)


@pytest.mark.parametrize("rate_hz", [400.0, 250.0, 100.0])
def test_every_stream_keeps_its_tick_grid_over_a_long_flight(rate_hz):
    """The streams fire every period on the tick clock k/rate (the lockstep's and the tick log's):
    due times summed in floats drift from k/rate by ulps, and a stream that missed its tick by one ulp
    would go out a tick late and stay there (a 10 Hz FUNNEL off its 0.1 s grid; test_gcs_sil)."""
    hz = {1: 1.0, 30: 10.0, 32: 5.0, 50500: 10.0, 36: 2.0}
    schedule = Schedule(hz, phase=0.5)
    fired: dict[int, list[int]] = {mid: [] for mid in hz}
    for k in range(int(600 * rate_hz)):  # ten minutes of ticks
        for mid in schedule.due_now(k / rate_hz):
            fired[mid].append(k)
    for mid, f in hz.items():
        gaps = np.diff(fired[mid])
        assert gaps.size >= 600 * f - 2 and (gaps == round(rate_hz / f)).all(), (mid, np.unique(gaps))
