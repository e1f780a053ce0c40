"""The mode manager (autopilot/mode_manager.py) on a fake vehicle: every row of its transition table,
the guards before it, and the typed events it emits. No sockets, no processes, no pipeline."""

from __future__ import annotations

import pytest

from autopilot.events import EventCode, Severity
from autopilot.guidance.mission import MissionProgress
from autopilot.mavlink.vehicle_api import (
    Failsafe,
    FailsafeEvent,
    FunnelFailsafeAction,
    GcsFailsafeAction,
    MissionState,
)
from autopilot.mode_manager import (
    PREARM_REPORT_S,
    TRANSITIONS,
    Action,
    ModeManager,
    Trigger,
)
from obfn_protocol.modes import FlightMode

HOLD, AUTO, SURFACE = FlightMode.HOLD, FlightMode.AUTO, FlightMode.SURFACE
MISSION = ("item 0", "item 1", "item 2")


class FakeVehicle:
    """Records what the mode manager asks of it."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.auto_refusal: list[str] = []
        self.prearm: list[str] = []
        self.funnel: list[str] = []

    def plan_auto(self, first: int) -> list[str]:
        self.calls.append(("auto", first))
        return list(self.auto_refusal)

    def plan_surface(self) -> None:
        self.calls.append(("surface",))

    def plan_hold(self, here: bool) -> None:
        self.calls.append(("hold", here))

    def engage(self) -> None:
        self.calls.append(("engage",))

    def started(self) -> None:
        self.calls.append(("started",))

    def stopped(self) -> None:
        self.calls.append(("stopped",))

    def prearm_failures(self) -> list[str]:
        return list(self.prearm)

    def funnel_failures(self) -> list[str]:
        return list(self.funnel)


def manager(
    armed: bool = False, mode: FlightMode = HOLD, mission: tuple = MISSION
) -> tuple[ModeManager, FakeVehicle]:
    v = FakeVehicle()
    m = ModeManager(v)
    m.mission_changed(mission)
    m.armed, m.mode = armed, mode
    m.take_events()
    return m, v


def expected_calls(actions: tuple[Action, ...], first: int) -> list[tuple]:
    out: list[tuple] = []
    for a in actions:
        if a is Action.START:
            out.append(("started",))
        elif a is Action.STOP:
            out.append(("stopped",))
        elif a is Action.ENTER_AUTO:
            out += [("auto", first), ("engage",)]
        elif a is Action.ENTER_HOLD:
            out += [("hold", False), ("engage",)]
        elif a is Action.ENTER_SURFACE:
            out += [("surface",), ("engage",)]
        elif a is Action.HOLD_HERE:
            out.append(("hold", True))
    return out


@pytest.mark.parametrize(
    "key", list(TRANSITIONS), ids=lambda k: f"{'armed' if k[0] else 'disarmed'}-{k[1].name}-{k[2].value}"
)
def test_every_transition_reaches_its_state_with_its_actions(key) -> None:
    armed, mode, trigger = key
    new_armed, new_mode, actions = TRANSITIONS[key]
    m, v = manager(armed, mode)
    assert m.fire(trigger, first=1) == []
    assert (m.armed, m.mode) == (new_armed, new_mode)
    assert v.calls == expected_calls(actions, 1)


@pytest.mark.parametrize("armed", [False, True])
@pytest.mark.parametrize("mode", [HOLD, AUTO, SURFACE])
@pytest.mark.parametrize("trigger", list(Trigger))
def test_a_trigger_without_a_row_changes_nothing(armed, mode, trigger) -> None:
    if (armed, mode, trigger) in TRANSITIONS:
        return
    m, v = manager(armed, mode)
    assert m.fire(trigger) == []
    assert (m.armed, m.mode) == (armed, mode) and v.calls == []


def test_the_table_never_disarms_on_a_failsafe_and_every_armed_failsafe_ends_safe() -> None:
    for (armed, _mode, trigger), (new_armed, new_mode, _) in TRANSITIONS.items():
        if trigger in (Trigger.FAILSAFE, Trigger.FUNNEL_LOST_SURFACE, Trigger.GCS_SURFACE):
            assert armed and new_armed and new_mode is SURFACE
        if trigger in (Trigger.FUNNEL_LOST_HOLD, Trigger.GCS_HOLD):
            assert new_armed and new_mode is HOLD


def test_arming_is_refused_with_every_prearm_failure_unless_forced() -> None:
    m, v = manager()
    v.prearm = ["Estimator: not converged", "ESC 3 (node 12): offline"]
    assert m.arm() == v.prearm and not m.armed and m.take_events() == []
    assert m.arm(force=True) == [] and m.armed and m.mode is HOLD
    (ev,) = m.take_events()
    assert ev.code is EventCode.ARMED and ev.data == (HOLD,)
    assert m.arm() == []  # armed already: nothing


def test_arming_in_auto_on_a_mission_that_cannot_be_flown_arms_in_hold() -> None:
    m, v = manager(mode=AUTO)
    v.auto_refusal = ["AUTO: mission cannot be flown: item 0: ..."]
    assert m.arm(force=True) == []
    assert m.armed and m.mode is HOLD and m.mission_state is MissionState.NOT_STARTED
    (ev,) = m.take_events()
    assert ev.code is EventCode.ARMED_IN_HOLD
    assert v.calls == [("started",), ("auto", 0), ("hold", False), ("engage",)]


def test_arming_in_auto_starts_the_mission_from_its_first_item() -> None:
    m, v = manager(mode=AUTO)
    m.mission_seq = 2
    assert m.arm(force=True) == [] and m.mode is AUTO
    assert m.mission_state is MissionState.ACTIVE and m.mission_seq == 0
    assert ("auto", 0) in v.calls


def test_auto_needs_a_mission_armed_or_not() -> None:
    m, v = manager(mission=())
    assert m.set_mode(AUTO) == ["AUTO: no mission loaded"] and m.mode is HOLD
    m.armed = True
    assert m.set_mode(AUTO) == ["AUTO: no mission loaded"] and m.mode is HOLD and v.calls == []
    assert m.start_mission() == ["MISSION_START: no mission loaded"]


def test_a_refused_auto_leaves_the_mode_as_it_was() -> None:
    m, v = manager(armed=True, mode=SURFACE)
    v.auto_refusal = ["AUTO: mission cannot be flown: x"]
    assert m.set_mode(AUTO) == v.auto_refusal and m.mode is SURFACE


def test_a_funnel_the_navigation_cannot_fly_refuses_auto_but_never_hold_or_surface() -> None:
    m, v = manager(armed=True)
    v.funnel = ["PPA_RHO_INF 0.0035 m tighter than 3 sigma"]
    assert m.set_mode(AUTO) == v.funnel and m.start_mission() == v.funnel and m.mode is HOLD
    assert m.set_mode(SURFACE) == [] and m.mode is SURFACE
    assert m.set_mode(HOLD) == [] and m.mode is HOLD


def test_mission_start_checks_its_item_and_arming() -> None:
    m, v = manager()
    assert m.start_mission(5) == ["MISSION_START: first item 5 outside 0..2"]
    assert m.start_mission(1) == ["MISSION_START: arm first"]
    m.armed = True
    assert m.start_mission(1) == [] and m.mode is AUTO and m.mission_seq == 1
    assert v.calls[0] == ("auto", 1)


def test_mission_current_moves_the_item_and_re_enters_auto_only_in_flight() -> None:
    m, v = manager()
    assert m.set_mission_current(7) == ["item 7 outside the mission"]
    assert m.set_mission_current(2) == [] and m.mission_seq == 2 and v.calls == []
    m.armed, m.mode = True, AUTO
    assert m.set_mission_current(1) == [] and v.calls[0] == ("auto", 1)


def test_a_mode_change_while_armed_in_auto_keeps_the_mission_item() -> None:
    m, v = manager(armed=True)
    m.mission_seq = 2
    assert m.set_mode(AUTO) == [] and v.calls[0] == ("auto", 2)
    assert m.set_mode(HOLD) == [] and m.mission_state is MissionState.PAUSED
    v.calls.clear()
    assert m.set_mode(HOLD) == [] and v.calls == []  # the same mode: nothing


def test_a_mission_replaced_in_flight_holds_and_says_so() -> None:
    m, _v = manager(armed=True, mode=AUTO)
    m.mission_changed(("new",))
    assert m.mode is HOLD and m.mission == ("new",) and m.mission_state is MissionState.NOT_STARTED
    assert [e.code for e in m.take_events()] == [EventCode.MISSION_REPLACED]
    m.mission_changed(())
    assert m.mission_state is MissionState.NO_MISSION and m.take_events() == []


def test_progress_follows_the_plan_in_auto_only_and_completes_once() -> None:
    m, _v = manager(armed=True)
    assert m.start_mission() == []
    assert m.progress(MissionProgress(1, 1, True, 0, False)) == 0 and m.mission_seq == 1
    assert m.progress(MissionProgress(3, -1, True, 2, True)) == 2
    assert m.mission_state is MissionState.COMPLETE and m.mission_seq == 1
    assert [e.code for e in m.take_events()] == [EventCode.MISSION_COMPLETE]
    assert m.progress(MissionProgress(3, -1, False, None, True)) is None and m.take_events() == []
    m.set_mode(SURFACE)
    assert m.progress(MissionProgress(0, -1, True, 1, False)) is None  # SURFACE's plan is no mission


def test_disarming_clears_the_failsafes() -> None:
    m, _v = manager(armed=True)
    m.raise_failsafe(Failsafe.SENSORS, True, "Sensor imu: stale (0.30 s)")
    assert m.mode is SURFACE and m.failsafe & Failsafe.SENSORS
    assert m.disarm() == [] and not m.armed and m.failsafe == Failsafe.NONE
    assert [e.code for e in m.take_events()][-1] is EventCode.DISARMED
    assert m.disarm() == [] and m.take_events() == []


@pytest.mark.parametrize("kind", [Failsafe.SENSORS, Failsafe.ESTIMATOR])
def test_a_sensor_or_estimator_failsafe_surfaces_once_and_clears_when_the_cause_goes(kind) -> None:
    m, v = manager(armed=True, mode=AUTO)
    m.raise_failsafe(kind, True, "cause")
    m.raise_failsafe(kind, True, "cause")
    assert m.mode is SURFACE and v.calls == [("surface",), ("engage",)]
    (ev,) = m.take_events()
    assert ev.code is EventCode.FAILSAFE_RAISED and ev.severity is Severity.CRITICAL and ev.data == (kind,)
    m.raise_failsafe(kind, False, "")
    (ev,) = m.take_events()
    assert ev.code is EventCode.FAILSAFE_CLEARED and not m.failsafe & kind
    assert m.mode is SURFACE  # cleared, not undone


@pytest.mark.parametrize(
    ("action", "mode", "calls"),
    [
        (FunnelFailsafeAction.HOLD, HOLD, [("hold", False), ("engage",), ("hold", True)]),
        (FunnelFailsafeAction.SURFACE, SURFACE, [("surface",), ("engage",)]),
    ],
)
def test_fs_funnel_acts_once_until_the_operator_clears_it(action, mode, calls) -> None:
    m, v = manager(armed=True, mode=AUTO)
    m.funnel_lost(action, "sway")
    assert m.mode is mode and m.failsafe & Failsafe.FUNNEL and v.calls == calls
    (ev,) = m.take_events()
    assert ev.code is EventCode.FUNNEL_LOST and ev.severity is Severity.CRITICAL and ev.data == (action,)
    m.funnel_lost(action, "heave")
    assert m.take_events() == [] and v.calls == calls  # once
    assert m.set_mode(HOLD) == [] and not m.failsafe & Failsafe.FUNNEL
    assert EventCode.FAILSAFE_CLEARED in [e.code for e in m.take_events()]


def test_fs_funnel_warn_does_nothing_and_hold_while_surfacing_keeps_surfacing() -> None:
    m, v = manager(armed=True)
    m.funnel_lost(FunnelFailsafeAction.WARN, "surge")
    assert not m.failsafe and v.calls == [] and m.take_events() == []
    m, v = manager(armed=True, mode=SURFACE)
    m.funnel_lost(FunnelFailsafeAction.HOLD, "surge")
    assert m.mode is SURFACE and m.failsafe & Failsafe.FUNNEL and v.calls == []


def test_a_mission_start_clears_a_funnel_failsafe() -> None:
    m, _v = manager(armed=True)
    m.funnel_lost(FunnelFailsafeAction.SURFACE, "surge")
    assert m.start_mission() == [] and m.mode is AUTO and not m.failsafe & Failsafe.FUNNEL


@pytest.mark.parametrize(
    ("action", "start", "end"),
    [
        (GcsFailsafeAction.HOLD, AUTO, HOLD),
        (GcsFailsafeAction.HOLD, SURFACE, SURFACE),
        (GcsFailsafeAction.SURFACE, HOLD, SURFACE),
        (GcsFailsafeAction.SURFACE, AUTO, SURFACE),
    ],
)
def test_a_gcs_failsafe_holds_or_surfaces_when_armed(action, start, end) -> None:
    m, _v = manager(armed=True, mode=start)
    m.on_failsafe(FailsafeEvent(Failsafe.GCS, action, True, "heartbeat lost"))
    assert m.mode is end and m.failsafe & Failsafe.GCS
    m.on_failsafe(FailsafeEvent(Failsafe.GCS, action, False, ""))
    assert not m.failsafe & Failsafe.GCS and m.mode is end


def test_a_gcs_failsafe_while_disarmed_only_sets_its_bit() -> None:
    m, v = manager(mode=AUTO)
    m.on_failsafe(FailsafeEvent(Failsafe.GCS, GcsFailsafeAction.SURFACE, True, "heartbeat lost"))
    assert m.failsafe & Failsafe.GCS and m.mode is AUTO and not m.armed and v.calls == []


def test_autostart_arms_once_ready_and_reports_what_stops_it_every_period() -> None:
    m, v = manager()
    m.autostart = AUTO
    v.prearm = ["Estimator: not initialised", "Sensor usbl: never received"]
    m.now = 0.0
    m.autostart_tick()
    assert not m.armed and m.mode is AUTO and m.take_events() == []  # not at once
    m.now = PREARM_REPORT_S - 0.1
    m.autostart_tick()
    assert m.take_events() == []
    m.now = PREARM_REPORT_S
    m.autostart_tick()
    evs = m.take_events()
    assert [e.code for e in evs] == [EventCode.PREARM_FAILED] * 2
    assert [e.data for e in evs] == [(r,) for r in v.prearm] and evs[0].severity is Severity.CRITICAL
    v.prearm = []
    m.now += 1.0
    m.autostart_tick()
    assert m.armed and m.mode is AUTO and m.autostart is None
    assert [e.code for e in m.take_events()] == [EventCode.ARMED]
