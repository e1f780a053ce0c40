"""The vehicle's typed events on the wire: MAVLink's events interface (EVENT, CURRENT_EVENT_SEQUENCE,
REQUEST_EVENT, RESPONSE_EVENT_ERROR; https://mavlink.io/en/services/events.html), seen by a
pymavlink ground station decoding with `obfn_protocol.events`."""

from __future__ import annotations

import pytest

from autopilot.mavlink.events import EVENTS_KEPT, EventSender
from autopilot.mavlink.vehicle_api import Failsafe
from obfn_protocol import events as wire
from obfn_protocol.events import EVENT_IDS, EventCode
from testkit.mavlink_harness import Bench, mavlink

EVENT = mavlink.MAVLINK_MSG_ID_EVENT
CURRENT = mavlink.MAVLINK_MSG_ID_CURRENT_EVENT_SEQUENCE
ERROR = mavlink.MAVLINK_MSG_ID_RESPONSE_EVENT_ERROR


@pytest.fixture
def bench():
    b = Bench.loopback()
    yield b
    b.close()


def test_each_event_is_one_numbered_event_message_with_its_code_level_and_arguments(bench):
    g = bench.gcs[0]
    bench.server.report_event(EventCode.ESC_OFFLINE, mavlink.MAV_SEVERITY_WARNING, (5,), 12.5)
    bench.server.report_event(
        EventCode.FAILSAFE_RAISED, mavlink.MAV_SEVERITY_CRITICAL, ("why", Failsafe.SENSORS), 13.0
    )
    got = [wire.decode(bench.expect(g, EVENT)) for _ in range(2)]
    assert [(e.code, e.event_id, e.sequence, e.severity, e.time_boot_ms) for e in got] == [
        (EventCode.ESC_OFFLINE, EVENT_IDS[EventCode.ESC_OFFLINE], 0, mavlink.MAV_SEVERITY_WARNING, 12500),
        (
            EventCode.FAILSAFE_RAISED,
            EVENT_IDS[EventCode.FAILSAFE_RAISED],
            1,
            mavlink.MAV_SEVERITY_CRITICAL,
            13000,
        ),
    ]
    assert got[0].arguments == (5,) + (0,) * 39 and got[1].arguments[:2] == (int(Failsafe.SENSORS), 0)


def test_current_event_sequence_comes_once_a_second_flagged_reset_until_the_first_event(bench):
    g = bench.gcs[0]
    before = [m for m in bench.collect(g, 3.0) if m.get_msgId() == CURRENT]
    assert 2 <= len(before) <= 4
    assert {(m.sequence, m.flags) for m in before} == {
        (0xFFFF, mavlink.MAV_EVENT_CURRENT_SEQUENCE_FLAGS_RESET)
    }
    for k in range(3):
        bench.server.report_event(EventCode.AIDING_LOST, mavlink.MAV_SEVERITY_INFO, (k % 2,), bench.now)
    after = [m for m in bench.collect(g, 2.0) if m.get_msgId() == CURRENT]
    assert after and {(m.sequence, m.flags) for m in after} == {(2, 0)}


def test_request_event_resends_kept_events_and_answers_gone_ones_with_an_error(bench):
    g = bench.gcs[0]
    n = EVENTS_KEPT + 5
    for k in range(n):  # one a tick
        bench.server.report_event(EventCode.ESC_OFFLINE, mavlink.MAV_SEVERITY_INFO, (k % 8 + 1,), bench.now)
        bench.step(0.0025)
    sent = {m.sequence: m for m in bench.collect(g, 0.1) if m.get_msgId() == EVENT}
    assert sorted(sent) == list(range(n))
    g.mav.request_event_send(
        1, 1, n - 3, n - 2
    )  # two kept: the same two EVENTs again (payloads), to the asker
    again = [bench.expect(g, EVENT) for _ in range(2)]
    assert [m.get_msgbuf()[10:-2] for m in again] == [
        sent[n - 3].get_msgbuf()[10:-2],
        sent[n - 2].get_msgbuf()[10:-2],
    ]
    g.mav.request_event_send(1, 1, 0, 2)  # dropped from the kept window: one error, the oldest kept named
    err = bench.expect(g, ERROR)
    assert (
        err.target_system,
        err.target_component,
        err.sequence,
        err.sequence_oldest_available,
        err.reason,
    ) == (
        g.system,
        g.component,
        0,
        n - EVENTS_KEPT,
        mavlink.MAV_EVENT_ERROR_REASON_UNAVAILABLE,
    )


def test_a_request_for_another_system_is_not_answered(bench):
    g = bench.gcs[0]
    bench.server.report_event(EventCode.DISARMED, mavlink.MAV_SEVERITY_INFO, (), bench.now)
    bench.expect(g, EVENT)
    g.mav.request_event_send(7, 1, 0, 0)
    got = bench.collect(g, 0.2)
    assert not [m for m in got if m.get_msgId() in (EVENT, ERROR)]


def test_a_request_across_the_wrap_and_a_request_of_every_sequence_stay_bounded():
    sender = EventSender()
    sender._next = 0xFFFE  # two events before the wrap, two after
    for _ in range(4):
        sender.emit(EVENT_IDS[EventCode.ARMED], mavlink.MAV_SEVERITY_INFO, wire.arguments(()), 0)
    across = sender.answer(mavlink.MAVLink_request_event_message(1, 1, 0xFFFF, 1), 255, 190)
    assert [m.sequence for m in across] == [0xFFFF, 0, 1]
    every = sender.answer(mavlink.MAVLink_request_event_message(1, 1, 0, 0xFFFF), 255, 190)
    assert [m.get_msgId() for m in every] == [EVENT] * 4 + [ERROR]
    assert [m.sequence for m in every] == [0, 1, 0xFFFE, 0xFFFF, 2]  # in the request's order; 2 not yet sent


def test_an_event_argument_that_does_not_fit_a_byte_is_refused_before_anything_is_sent():
    with pytest.raises(ValueError, match=r"0\.\.255"):
        wire.arguments((300,))
    assert (
        wire.arguments((True, 2.5, "text", 3)) == [3] + [0] * 39
    )  # bools, floats and text stay in STATUSTEXT
    assert wire.code_of(len(wire.CODES)) is None and wire.code_of(0) is wire.CODES[0]


def test_an_event_whose_data_does_not_fit_still_goes_out_without_arguments(bench):
    g = bench.gcs[0]
    bench.server.report_event(EventCode.ITEM_REACHED, mavlink.MAV_SEVERITY_INFO, (1000,), bench.now)
    got = wire.decode(bench.expect(g, EVENT))
    assert (got.code, got.arguments) == (EventCode.ITEM_REACHED, (0,) * 40)
