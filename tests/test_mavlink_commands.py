"""COMMAND_LONG / COMMAND_INT handling against a pymavlink ground station over UDP."""

from __future__ import annotations

import pytest

from autopilot.mavlink.command_handlers import INJECT_TIMEOUT_S
from autopilot.mavlink.vehicle_api import FailureType
from obfn_protocol import params as P
from obfn_protocol.mission import MissionItem
from obfn_protocol.modes import FlightMode
from testkit.mavlink_harness import Bench, StandInVehicle, mavlink

ACK = mavlink.MAVLINK_MSG_ID_COMMAND_ACK
STATUSTEXT = mavlink.MAVLINK_MSG_ID_STATUSTEXT
FLOAT_ARRAY = mavlink.MAVLINK_MSG_ID_FUNNEL


@pytest.fixture
def bench():
    b = Bench.loopback()
    yield b
    b.close()


def ack_for(bench, g, command, **kw):
    return bench.expect(g, ACK, lambda m: m.command == command, **kw)


def test_arm_refused_names_each_prearm_failure_then_arms():
    vehicle = StandInVehicle(prearm_failures=["ESC 3 offline", "estimator not converged"])
    b = Bench.loopback(vehicle=vehicle)
    try:
        g = b.gcs[0]
        texts = []
        g.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        ack = b.wait(g, lambda m: m.get_msgId() == ACK)
        assert ack.result == mavlink.MAV_RESULT_FAILED and not vehicle.armed
        while len(texts) < 2:
            texts.append(b.expect(g, STATUSTEXT).text)
        assert texts == ["PreArm: ESC 3 offline", "PreArm: estimator not converged"]
        g.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)  # forced
        assert ack_for(b, g, mavlink.MAV_CMD_COMPONENT_ARM_DISARM).result == mavlink.MAV_RESULT_ACCEPTED
        hb = b.expect(g, mavlink.MAVLINK_MSG_ID_HEARTBEAT, sim_dt=0.2)
        assert (
            hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mavlink.MAV_STATE_ACTIVE
        )
    finally:
        b.close()


def test_retried_command_runs_once_and_gets_the_first_result(bench):
    g = bench.gcs[0]
    for confirmation in range(3):
        g.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=confirmation)
        assert ack_for(bench, g, mavlink.MAV_CMD_COMPONENT_ARM_DISARM).result == mavlink.MAV_RESULT_ACCEPTED
    assert bench.vehicle.calls["arm"] == 1
    bench.step(5.0)  # outside the retry window a confirmation > 0 is a new command
    g.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=1)
    ack_for(bench, g, mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
    g.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=0)  # a fresh send always runs
    ack_for(bench, g, mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
    assert bench.vehicle.calls["arm"] == 3


def test_set_mode_by_command_int_and_unknown_mode_denied(bench):
    g = bench.gcs[0]
    g.mav.command_int_send(1, 1, 0, mavlink.MAV_CMD_DO_SET_MODE, 0, 0, 1, FlightMode.SURFACE, 0, 0, 0, 0, 0)
    assert ack_for(bench, g, mavlink.MAV_CMD_DO_SET_MODE).result == mavlink.MAV_RESULT_ACCEPTED
    assert bench.vehicle.mode is FlightMode.SURFACE
    assert bench.expect(g, mavlink.MAVLINK_MSG_ID_HEARTBEAT, sim_dt=0.2).custom_mode == FlightMode.SURFACE
    g.command_long(mavlink.MAV_CMD_DO_SET_MODE, 1, 77)
    assert ack_for(bench, g, mavlink.MAV_CMD_DO_SET_MODE).result == mavlink.MAV_RESULT_DENIED
    g.command_long(mavlink.MAV_CMD_DO_SET_MODE, 0, FlightMode.AUTO)  # no custom-mode flag
    assert ack_for(bench, g, mavlink.MAV_CMD_DO_SET_MODE).result == mavlink.MAV_RESULT_DENIED
    assert bench.vehicle.mode is FlightMode.SURFACE


def test_unknown_command_is_unsupported(bench):
    g = bench.gcs[0]
    g.command_long(mavlink.MAV_CMD_NAV_TAKEOFF)
    assert ack_for(bench, g, mavlink.MAV_CMD_NAV_TAKEOFF).result == mavlink.MAV_RESULT_UNSUPPORTED


def test_mission_start_without_mission_fails(bench):
    g = bench.gcs[0]
    g.command_long(mavlink.MAV_CMD_MISSION_START)
    assert ack_for(bench, g, mavlink.MAV_CMD_MISSION_START).result == mavlink.MAV_RESULT_FAILED
    assert bench.vehicle.calls.get("start_mission", 0) == 0


def test_set_mission_current_by_command(bench):
    g = bench.gcs[0]
    g.command_long(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 0)
    assert (
        ack_for(bench, g, mavlink.MAV_CMD_DO_SET_MISSION_CURRENT).result == mavlink.MAV_RESULT_DENIED
    )  # no mission
    items = [MissionItem(mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_FRAME_LOCAL_NED, z=5.0)] * 3
    assert bench.upload(g, items).type == mavlink.MAV_MISSION_ACCEPTED
    g.command_long(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 2)
    assert ack_for(bench, g, mavlink.MAV_CMD_DO_SET_MISSION_CURRENT).result == mavlink.MAV_RESULT_ACCEPTED
    assert bench.expect(g, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT, lambda m: m.seq == 2).total == 3
    assert bench.vehicle.mission_seq == 2


def test_motor_test_only_disarmed(bench):
    g = bench.gcs[0]
    g.command_long(mavlink.MAV_CMD_DO_MOTOR_TEST, 3, mavlink.MOTOR_TEST_THROTTLE_PWM, 1700, 2.0, 1)
    assert ack_for(bench, g, mavlink.MAV_CMD_DO_MOTOR_TEST).result == mavlink.MAV_RESULT_ACCEPTED
    test = bench.vehicle.motor_tests[-1]
    assert (test.thruster, test.command, test.duration_s) == (3, 0.5, 2.0)
    g.command_long(mavlink.MAV_CMD_DO_MOTOR_TEST, 9, mavlink.MOTOR_TEST_THROTTLE_PERCENT, 10, 1.0)
    assert ack_for(bench, g, mavlink.MAV_CMD_DO_MOTOR_TEST).result == mavlink.MAV_RESULT_DENIED
    bench.vehicle.armed = True
    g.command_long(mavlink.MAV_CMD_DO_MOTOR_TEST, 3, mavlink.MOTOR_TEST_THROTTLE_PERCENT, 10, 1.0)
    assert ack_for(bench, g, mavlink.MAV_CMD_DO_MOTOR_TEST).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert len(bench.vehicle.motor_tests) == 1


def test_inject_failure_denied_unless_enabled(bench):
    g = bench.gcs[0]
    g.command_long(
        mavlink.MAV_CMD_INJECT_FAILURE, mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_WRONG, 1
    )
    assert ack_for(bench, g, mavlink.MAV_CMD_INJECT_FAILURE).result == mavlink.MAV_RESULT_DENIED
    assert "SYS_FAILURE_EN" in bench.expect(g, STATUSTEXT).text
    assert bench.vehicle.injections == []


@pytest.mark.parametrize(
    ("unit", "kind", "instance", "result"),
    [
        (mavlink.FAILURE_UNIT_SENSOR_GPS, mavlink.FAILURE_TYPE_OFF, 1, mavlink.MAV_RESULT_UNSUPPORTED),
        (mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_GARBAGE, 1, mavlink.MAV_RESULT_UNSUPPORTED),
        (mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_OFF, 9, mavlink.MAV_RESULT_DENIED),
    ],
)
def test_inject_failure_refusals(bench, unit, kind, instance, result):
    bench.server.params.set("SYS_FAILURE_EN", 1)
    g = bench.gcs[0]
    g.command_long(mavlink.MAV_CMD_INJECT_FAILURE, unit, kind, instance)
    assert ack_for(bench, g, mavlink.MAV_CMD_INJECT_FAILURE).result == result
    assert bench.vehicle.injections == []


def test_inject_failure_accepted_only_once_the_esc_confirmed(bench):
    server, g = bench.server, bench.gcs[0]
    server.params.set("SYS_FAILURE_EN", 1)
    server.params.set("FI_SEVERITY", 0.3)
    g.command_long(
        mavlink.MAV_CMD_INJECT_FAILURE, mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_SLOW, 1
    )
    assert ack_for(bench, g, mavlink.MAV_CMD_INJECT_FAILURE).result == mavlink.MAV_RESULT_IN_PROGRESS
    request, _ = bench.vehicle.injections[0]
    assert request.thrusters == (1,) and request.kind is FailureType.SLOW
    assert (
        request.severity == pytest.approx(0.3)
        and request.time_constant_s == server.params.get(P.FI_TAU) == 5.0
    )
    for _ in range(5):  # no final ACK while the ESC has not answered
        bench.step(0.1)
        while (m := g.recv()) is not None:
            assert m.get_msgId() != ACK
    bench.vehicle.confirm_injections(ok=True)
    assert ack_for(bench, g, mavlink.MAV_CMD_INJECT_FAILURE).result == mavlink.MAV_RESULT_ACCEPTED
    # instance 0 = all eight, default severity from parameters; unconfirmed → FAILED after the timeout
    g.command_long(
        mavlink.MAV_CMD_INJECT_FAILURE, mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_OFF, 0
    )
    assert ack_for(bench, g, mavlink.MAV_CMD_INJECT_FAILURE).result == mavlink.MAV_RESULT_IN_PROGRESS
    assert bench.vehicle.injections[0][0].thrusters == tuple(range(1, 9))
    t0 = bench.now
    final = ack_for(bench, g, mavlink.MAV_CMD_INJECT_FAILURE, sim_dt=0.1)
    assert final.result == mavlink.MAV_RESULT_FAILED and bench.now - t0 >= INJECT_TIMEOUT_S


def _funnel_before_final_ack(bench, g) -> list:
    """The FUNNEL samples that arrive before INJECT_FAILURE's final ACK, and that ACK."""
    seen: list = []
    ack = bench.wait(
        g,
        lambda m: m.get_msgId() == ACK and m.command == mavlink.MAV_CMD_INJECT_FAILURE,
        on_message=lambda m: seen.append(m) if m.get_msgId() == FLOAT_ARRAY else None,
    )
    return seen, ack


def test_an_accepted_fault_is_marked_by_a_funnel_sample_at_the_vehicles_time_just_before_the_ack(bench):
    """The tlog's onset (ground_tools.tlog: the last FUNNEL before the ACK) is the vehicle time the
    ESC confirmed at, not the stream's previous 10 Hz sample up to 0.1 s before it."""
    server, g = bench.server, bench.gcs[0]
    server.params.set("SYS_FAILURE_EN", 1)
    bench.step(0.05)  # a FUNNEL sample went out at 100.0 s; the next is due at 100.1 s
    g.command_long(
        mavlink.MAV_CMD_INJECT_FAILURE, mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_WRONG, 3
    )
    assert ack_for(bench, g, mavlink.MAV_CMD_INJECT_FAILURE).result == mavlink.MAV_RESULT_IN_PROGRESS
    bench.step(0.02)
    confirmed_at = bench.now  # 100.07 s: between two scheduled samples
    bench.vehicle.confirm_injections(ok=True)
    seen, ack = _funnel_before_final_ack(bench, g)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert seen and seen[-1].time_usec == round(confirmed_at * 1e6)
    # the clock holds at 100.07 s from here on, where no scheduled sample is due: a FAILED injection
    # is not marked, and neither is one on a link that turned FUNNEL off
    g.command_long(
        mavlink.MAV_CMD_INJECT_FAILURE, mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_OFF, 2
    )
    ack_for(bench, g, mavlink.MAV_CMD_INJECT_FAILURE)
    bench.vehicle.confirm_injections(ok=False)
    seen, ack = _funnel_before_final_ack(bench, g)
    assert ack.result == mavlink.MAV_RESULT_FAILED and seen == []
    g.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, FLOAT_ARRAY, -1)
    ack_for(bench, g, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL)
    g.command_long(
        mavlink.MAV_CMD_INJECT_FAILURE, mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_WRONG, 4
    )
    ack_for(bench, g, mavlink.MAV_CMD_INJECT_FAILURE)
    bench.vehicle.confirm_injections(ok=True)
    seen, ack = _funnel_before_final_ack(bench, g)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and seen == []


def test_retry_of_a_pending_command_is_told_in_progress_not_rerun(bench):
    bench.server.params.set("SYS_FAILURE_EN", 1)
    g = bench.gcs[0]
    args = (mavlink.MAV_CMD_INJECT_FAILURE, mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavlink.FAILURE_TYPE_WRONG, 2)
    g.command_long(*args, confirmation=0)
    assert ack_for(bench, g, args[0]).result == mavlink.MAV_RESULT_IN_PROGRESS
    g.command_long(*args, confirmation=1)
    assert ack_for(bench, g, args[0]).result == mavlink.MAV_RESULT_IN_PROGRESS
    assert bench.vehicle.calls["inject_failure"] == 1
    bench.vehicle.confirm_injections()
    assert ack_for(bench, g, args[0]).result == mavlink.MAV_RESULT_ACCEPTED
    g.command_long(*args, confirmation=2)
    assert ack_for(bench, g, args[0]).result == mavlink.MAV_RESULT_ACCEPTED
    assert bench.vehicle.calls["inject_failure"] == 1
