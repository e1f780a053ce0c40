"""MAVLink fuzzing at every link: nothing escapes, only valid authorised messages change anything,
the heartbeat keeps its rate (`targets.MavlinkTarget` has the invariants)."""

from __future__ import annotations

import random
import socket

from hypothesis import given, settings
from hypothesis import strategies as st

from autopilot.mavlink.codec import Refusal
from testkit.mavlink_harness import Bench, mavlink
from testkit.robustness.inputs import random_message
from testkit.robustness.targets import MavlinkTarget, Violation, count_heartbeats, drain

from .fuzzing import SEEDS, ci_settings

CI = ci_settings(150)
INPUTS_PER_EXAMPLE = 40


@CI
@given(SEEDS)
def test_fuzzed_datagrams_change_only_what_valid_messages_may(rng):
    target = MavlinkTarget()
    try:
        target.run(rng, INPUTS_PER_EXAMPLE)
    finally:
        target.close()


@CI
@given(SEEDS)
def test_with_a_key_only_genuine_fresh_frames_reach_a_handler(rng):
    target = MavlinkTarget(signed=True)
    try:
        target.run(rng, INPUTS_PER_EXAMPLE)
    finally:
        target.close()


@settings(CI, max_examples=40)
@given(SEEDS)
def test_without_the_key_nothing_is_accepted_at_all(rng):
    target = MavlinkTarget(signed=True, genuine_share=0.0)
    try:
        before = target.state()
        target.run(rng, INPUTS_PER_EXAMPLE)
        assert target.server.stats.received == 0
        assert target.state() == before
    finally:
        target.close()


@settings(CI, max_examples=40)
@given(SEEDS, st.sampled_from(sorted(mavlink.mavlink_map)), st.integers(2, 255), st.integers(2, 255))
def test_messages_for_another_vehicle_change_nothing(rng, msg_id, system, component):
    target = MavlinkTarget()
    try:
        msg = random_message(rng, msg_id)
        for field, value in (("target_system", system), ("target_component", component)):
            if field in msg.fieldnames:
                setattr(msg, field, value)
        before = target.state()
        target.feed(target.inputs._encode(rng, msg))
        target.step()
        if "target_system" in msg.fieldnames:
            assert target.state() == before
    finally:
        target.close()


def test_heartbeat_keeps_its_rate_while_fuzzed():
    """Twenty simulated seconds at 400 Hz, a fuzzed input every tick, on both links: the ground
    station hears exactly one HEARTBEAT per second."""
    target = MavlinkTarget()
    try:
        target.run(random.Random(9), 8000)
        assert target.heartbeat_windows == [1] * 20
        assert target.dispatched > 2000 and target.changes > 50  # the fuzz reached the handlers
    finally:
        target.close()


@settings(CI, max_examples=25)
@given(st.lists(st.binary(min_size=0, max_size=400), min_size=1, max_size=20), SEEDS)
def test_datagrams_through_real_udp(junk, rng):
    """Random and fuzzed datagrams sent to the udpin link's socket; the server reads them in its
    poll (at most max_datagrams per link per poll) and stays within its invariants."""
    target = MavlinkTarget()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        address = target.server.link_address(1)
        link = target.server.links[1]
        datagrams = junk + [d for _ in range(10) for d in target.inputs.datagrams(rng)]
        for d in datagrams:
            sender.sendto(d, address)
        for _ in range(200):
            if link.received >= len(datagrams):
                break
            target.step()
        assert link.received == len(datagrams)
    finally:
        sender.close()
        target.close()


def test_poll_reads_a_bounded_number_of_datagrams_per_link():
    """A burst of junk waiting on the socket is read max_datagrams per poll, the rest next time."""
    target = MavlinkTarget()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        address = target.server.link_address(1)
        n = 150  # well within the socket's receive buffer: none dropped by the kernel
        for k in range(n):
            sender.sendto(bytes([0xFD, k & 0xFF]) * 20, address)
        link = target.server.links[1]
        budget = target.server.config.max_datagrams
        counts = []
        for _ in range(2 * n // budget):
            before = link.received
            target.step()
            counts.append(link.received - before)
        assert counts[: -(-n // budget)] == [budget] * (n // budget) + [n % budget]
        assert sum(counts) == n
        assert (
            target.server.stats.refusals(Refusal.MALFORMED) + target.server.stats.refusals(Refusal.TRUNCATED)
            > 0
        )
    finally:
        sender.close()
        target.close()


def test_the_oracle_catches_a_change_no_message_may_make():
    """The invariant checks can fail: a handler that sets a parameter behind the protocol's back
    is caught."""
    target = MavlinkTarget()
    try:
        target.server._handlers[mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST] = lambda m, p, t: (
            target.server.params.set("SYS_FAILURE_EN", 1)
        )
        enc = mavlink.MAVLink(None, 255, 190)
        try:
            target.feed(enc.param_request_list_encode(1, 1).pack(enc))
        except Violation as exc:
            assert "changed parameters" in str(exc)
        else:
            raise AssertionError("the oracle missed an unauthorised parameter change")
        assert count_heartbeats(drain(target.gcs)) == 1  # the first poll's heartbeat
    finally:
        target.close()


def test_an_interval_message_interval_cannot_carry_is_denied():
    """Found by the fuzzer: SET_MESSAGE_INTERVAL accepted 1e12 µs, and the GET_MESSAGE_INTERVAL
    after it raised struct.error out of poll() (MESSAGE_INTERVAL.interval_us is an int32)."""
    b = Bench.loopback()
    try:
        g = b.gcs[0]
        attitude = mavlink.MAVLINK_MSG_ID_ATTITUDE
        for interval, result in (
            (1e12, mavlink.MAV_RESULT_DENIED),
            (3e9, mavlink.MAV_RESULT_DENIED),
            (2e9, mavlink.MAV_RESULT_ACCEPTED),
        ):
            g.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, interval)
            assert b.expect(g, mavlink.MAVLINK_MSG_ID_COMMAND_ACK).result == result
        g.command_long(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, attitude)
        assert b.expect(g, mavlink.MAVLINK_MSG_ID_MESSAGE_INTERVAL).interval_us == 2_000_000_000
    finally:
        b.close()


def test_signed_fuzz_reaches_the_handlers_and_refuses_every_kind_of_forgery():
    """The signed run is not vacuous: genuine frames are handled, and unsigned, badly signed and
    replayed ones all occurred and were refused."""
    target = MavlinkTarget(signed=True)
    try:
        target.run(random.Random(5), 3000)
        stats = target.server.stats
        assert target.dispatched > 300 and target.changes > 5
        for kind in (Refusal.UNSIGNED, Refusal.BAD_SIGNATURE, Refusal.REPLAY):
            assert stats.refusals(kind) > 20, kind
    finally:
        target.close()
