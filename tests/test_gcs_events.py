"""The ground tools' side of the events interface: typed events received once each, a lost one asked
for again (REQUEST_EVENT) and recovered, what the vehicle no longer keeps counted as lost."""

from __future__ import annotations

from autopilot.mavlink.links import LinkSpec
from autopilot.mavlink.server import MavlinkConfig, MavlinkServer
from ground_tools.connection import Connection
from ground_tools.events import EventReceiver
from ground_tools.watch import WatchState
from obfn_protocol import events as wire
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.events import EVENT_IDS, EventCode
from testkit.mavlink_harness import StandInVehicle


def _event(seq: int, code: EventCode = EventCode.ESC_OFFLINE, args=(3,)) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_event_message(
        0, 0, EVENT_IDS[code], 1000, seq, wire.log_levels(mavlink.MAV_SEVERITY_INFO), wire.arguments(args)
    )


def test_a_gap_is_asked_for_once_duplicates_are_dropped_and_gone_events_are_counted():
    asked: list[tuple[int, int]] = []
    rx = EventReceiver(lambda a, b: asked.append((a, b)))
    rx.on_message(
        mavlink.MAVLink_current_event_sequence_message(0xFFFF, mavlink.MAV_EVENT_CURRENT_SEQUENCE_FLAGS_RESET)
    )
    for seq in (0, 1, 4):  # 2 and 3 lost on the way
        rx.on_message(_event(seq))
    assert asked == [(2, 3)]
    rx.on_message(_event(2))  # the re-sent one; then again (answered twice): kept once
    rx.on_message(_event(2))
    rx.on_message(mavlink.MAVLink_response_event_error_message(255, 190, 3, 4, 0))  # 3 is gone
    assert [e.sequence for e in rx.events] == [0, 1, 4, 2] and rx.lost == 1
    rx.on_message(mavlink.MAVLink_current_event_sequence_message(6, 0))  # 5 and 6 never heard
    rx.on_message(mavlink.MAVLink_current_event_sequence_message(6, 0))  # said again: not asked again
    assert asked == [(2, 3), (5, 6)] and rx.requested == 2
    rx.on_message(
        mavlink.MAVLink_current_event_sequence_message(0xFFFF, mavlink.MAV_EVENT_CURRENT_SEQUENCE_FLAGS_RESET)
    )
    rx.on_message(_event(0, EventCode.ARMED, (3,)))  # the vehicle started again: 0 is new, nothing missing
    assert rx.requested == 2 and rx.codes()[-1] is EventCode.ARMED


def test_joining_a_running_vehicle_asks_for_nothing_before_it_and_wraps_at_two_to_the_sixteen():
    asked: list[tuple[int, int]] = []
    rx = EventReceiver(lambda a, b: asked.append((a, b)))
    rx.on_message(mavlink.MAVLink_current_event_sequence_message(0xFFFE, 0))
    rx.on_message(_event(0xFFFF))
    rx.on_message(_event(1))  # 0 lost across the wrap
    assert asked == [(0, 0)]


def test_over_udp_an_event_lost_on_the_way_down_is_recovered_from_the_vehicle():
    conn = Connection.open("udpin:127.0.0.1:0")
    server = MavlinkServer(
        StandInVehicle(), MavlinkConfig(links=(LinkSpec.parse(f"udpout:127.0.0.1:{conn.local_port}"),))
    )
    recv, dropped = conn.conn.recv_msg, []

    def lossy():  # the first EVENT 1 never arrives
        m = recv()
        if m is not None and m.get_type() == "EVENT" and m.sequence == 1 and not dropped:
            dropped.append(m)
            return None
        return m

    conn.conn.recv_msg = lossy
    now = 0.0

    def pump(seconds: float) -> None:
        nonlocal now
        for _ in range(round(seconds / 0.01)):
            now += 0.01
            server.poll(now)
            while conn.poll(0.002) is not None:
                pass

    try:
        pump(0.3)  # the station hears the vehicle (and its RESET sequence)
        for k, code in enumerate((EventCode.ESC_OFFLINE, EventCode.FAILSAFE_RAISED, EventCode.DISARMED)):
            server.report_event(code, mavlink.MAV_SEVERITY_WARNING, (k + 1,), now)
            pump(0.05)
        pump(0.3)
        assert dropped, "the test's loss did not happen"
        assert sorted((e.sequence, e.code) for e in conn.events.events) == [
            (0, EventCode.ESC_OFFLINE),
            (1, EventCode.FAILSAFE_RAISED),
            (2, EventCode.DISARMED),
        ]
        assert conn.events.requested == 1 and conn.events.lost == 0
    finally:
        conn.close()
        server.close()


def test_watch_shows_the_last_events_by_name_and_arguments():
    state = WatchState()
    state.update(_event(7, EventCode.ESC_OFFLINE, (5,)))
    state.update(_event(8, EventCode.FAILSAFE_CLEARED, (2,)))
    assert "#7 esc_offline (5)" in state.render() and "#8 failsafe_cleared (2)" in state.render()
    assert state.as_json()["events"][0] == {
        "sequence": 7,
        "code": "esc_offline",
        "severity": mavlink.MAV_SEVERITY_INFO,
        "arguments": [5],
    }
