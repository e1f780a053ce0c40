"""Signing (unsigned, forged and replayed frames refused) and the GCS heartbeat failsafe."""

from __future__ import annotations

import os
import stat
import time

import pytest

from autopilot.mavlink.codec import Refusal
from autopilot.mavlink.links import LinkSpec
from autopilot.mavlink.vehicle_api import Failsafe, GcsFailsafeAction
from obfn_protocol import params as P
from obfn_protocol.events import EventCode, decode
from obfn_protocol.signing import signing_timestamp
from testkit.mavlink_harness import Bench, Gcs, mavlink

KEY = bytes(range(1, 33))
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
ACK = mavlink.MAVLINK_MSG_ID_COMMAND_ACK


@pytest.fixture
def signed(tmp_path):
    key_file = tmp_path / "signing.key"
    key_file.write_text(KEY.hex() + "\n")
    b = Bench.loopback(n_gcs=2, key_file=key_file)
    b.gcs[0].conn.setup_signing(KEY, sign_outgoing=True)  # g0 knows the key, g1 does not
    yield b
    b.close()


def refused(bench, kind: Refusal) -> int:
    return bench.server.stats.refusals(kind)


def test_signed_commands_work_and_the_vehicle_signs(signed):
    g = signed.gcs[0]
    hb = signed.expect(g, mavlink.MAVLINK_MSG_ID_HEARTBEAT, sim_dt=0.2)
    assert hb._signed
    g.command_long(ARM, 1)
    assert signed.expect(g, ACK).result == mavlink.MAV_RESULT_ACCEPTED
    assert signed.vehicle.armed


def test_unsigned_messages_are_refused(signed):
    g = signed.gcs[1]
    before = refused(signed, Refusal.UNSIGNED)
    g.command_long(ARM, 1)
    g.mav.param_set_send(1, 1, b"SYS_FAILURE_EN", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
    g.mav.mission_count_send(1, 1, 3, 0)
    g.heartbeat()
    signed.until(lambda: refused(signed, Refusal.UNSIGNED) == before + 4)
    signed.collect(signed.gcs[0], 1.0)  # a second of polls; g1 could have been answered by now
    got = []
    while (m := g.recv()) is not None:
        got.append(m.get_msgId())
    assert mavlink.MAVLINK_MSG_ID_HEARTBEAT in got  # g1 hears the vehicle (signed frames, no key check)
    answers = {
        mavlink.MAVLINK_MSG_ID_COMMAND_ACK,
        mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
        mavlink.MAVLINK_MSG_ID_PARAM_VALUE,
    }
    assert not answers & set(got)
    assert not signed.vehicle.armed and signed.server.params.get(P.SYS_FAILURE_EN) == 0
    assert not signed.server.failsafe.seen  # an unsigned heartbeat does not count either


def test_replayed_and_forged_frames_are_refused(signed):
    g = signed.gcs[0]
    captured: list[bytes] = []
    write = g.conn.write
    g.conn.write = lambda buf: (captured.append(bytes(buf)), write(buf))[1]
    g.command_long(ARM, 1)
    assert signed.expect(g, ACK).result == mavlink.MAV_RESULT_ACCEPTED
    arm_frame = captured[-1]
    g.command_long(ARM, 0)
    assert signed.expect(g, ACK).result == mavlink.MAV_RESULT_ACCEPTED and not signed.vehicle.armed
    write(arm_frame)  # replay the signed arm command
    signed.until(lambda: refused(signed, Refusal.REPLAY) == 1)
    forged = bytearray(arm_frame)
    forged[-1] ^= 0x55
    write(bytes(forged))
    signed.until(lambda: refused(signed, Refusal.BAD_SIGNATURE) == 1)
    assert not signed.vehicle.armed and signed.vehicle.calls["arm"] == 1
    # a forger without the key, posing as g's stream with a timestamp a day ahead, is refused and
    # does not lock out the genuine stream (pymavlink's stock check would store its timestamp)
    forger = mavlink.MAVLink(None, g.system, g.component)
    forger.signing.secret_key, forger.signing.sign_outgoing = b"\x07" * 32, True
    forger.signing.link_id = g.mav.signing.link_id
    forger.signing.timestamp = signing_timestamp(time.time() + 86400)
    write(forger.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(forger))
    signed.until(lambda: refused(signed, Refusal.BAD_SIGNATURE) == 2)
    assert not signed.vehicle.armed
    g.command_long(ARM, 1)
    assert signed.expect(g, ACK).result == mavlink.MAV_RESULT_ACCEPTED


def test_setup_signing_only_on_a_trusted_link_and_key_kept_0600(tmp_path):
    key_file = tmp_path / "keys" / "signing.key"
    b = Bench.loopback(key_file=key_file, links=(LinkSpec.parse("udpin:127.0.0.1:0", trusted=True),))
    trusted = Gcs(f"udpout:127.0.0.1:{b.server.link_address(1)[1]}", system=250)
    b.gcs.append(trusted)
    try:
        untrusted = b.gcs[0]
        untrusted.mav.setup_signing_send(1, 1, list(KEY), 0)
        assert "untrusted" in b.expect(untrusted, mavlink.MAVLINK_MSG_ID_STATUSTEXT).text
        assert not b.server.signing.enabled
        trusted.mav.setup_signing_send(1, 1, list(KEY), 0)
        b.until(lambda: b.server.signing.enabled)
        assert b.server.writer.flush()
        assert key_file.read_text().strip() == KEY.hex()
        assert stat.S_IMODE(os.stat(key_file).st_mode) == 0o600
        untrusted.command_long(ARM, 1)  # now unsigned is refused
        b.until(lambda: b.server.stats.refusals(Refusal.UNSIGNED) >= 1)
        assert not b.vehicle.armed
    finally:
        b.close()
    b = Bench.loopback(key_file=key_file)  # the key survives a restart
    try:
        assert b.server.signing.enabled
    finally:
        b.close()


def test_corrupt_key_file_is_an_error(tmp_path):
    key_file = tmp_path / "signing.key"
    key_file.write_text("not a key\n")
    with pytest.raises(ValueError, match="not hexadecimal"):
        Bench.loopback(key_file=key_file)


def test_gcs_failsafe_only_after_a_heartbeat_fires_on_loss_and_clears():
    b = Bench.loopback()
    try:
        g, server, vehicle = b.gcs[0], b.server, b.vehicle
        server.params.set("FS_GCS_ENABLE", int(GcsFailsafeAction.SURFACE))
        server.params.set("FS_GCS_TIMEOUT", 2.0)
        b.collect(g, 10.0, dt=0.1)  # no ground station heard yet: nothing happens
        assert vehicle.failsafe_events == []
        g.heartbeat()
        b.until(lambda: server.failsafe.seen)
        heard = b.now
        b.collect(g, 1.9, dt=0.1)
        assert vehicle.failsafe_events == []
        got = b.collect(g, 0.3, dt=0.05)
        (event,) = vehicle.failsafe_events
        assert event.active and event.kind is Failsafe.GCS and event.action is GcsFailsafeAction.SURFACE
        assert b.now - heard > 2.0
        raised = [decode(m) for m in got if m.get_msgId() == mavlink.MAVLINK_MSG_ID_EVENT]
        assert [(e.code, e.arguments[0]) for e in raised] == [(EventCode.FAILSAFE_RAISED, Failsafe.GCS)]
        hb = b.expect(g, mavlink.MAVLINK_MSG_ID_HEARTBEAT, sim_dt=0.1)
        assert hb.system_status == mavlink.MAV_STATE_CRITICAL
        g.heartbeat()
        b.until(lambda: len(vehicle.failsafe_events) == 2)
        assert not vehicle.failsafe_events[1].active
        cleared = decode(b.expect(g, mavlink.MAVLINK_MSG_ID_EVENT))
        assert (cleared.code, cleared.arguments[0]) == (EventCode.FAILSAFE_CLEARED, Failsafe.GCS)
        hb = b.expect(g, mavlink.MAVLINK_MSG_ID_HEARTBEAT, sim_dt=0.1)
        assert hb.system_status == mavlink.MAV_STATE_STANDBY
    finally:
        b.close()
