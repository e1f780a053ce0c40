"""The mode manager: arming, flight modes, mission progress, pre-arm checks and failsafes, as an
explicit transition table, emitting typed events (`autopilot.events`).

The state is (armed, mode). A trigger (`Trigger`: an operator's command, a failsafe, the mission)
looks up `TRANSITIONS[(armed, mode, trigger)]` → (armed', mode', actions); a missing key means the
trigger does nothing in that state. Guards that refuse a command with a reason (pre-arm checks, a
funnel the navigation cannot fly, no mission) are checked before the lookup; an action that cannot
be done (AUTO on a mission that cannot be flown) leaves the state as it was, except on arming,
which then arms in HOLD. The actions are carried out through a `Vehicle` port (the autopilot's
plans and pipeline; a fake in tests/test_mode_manager.py): no sockets, no clock, no MAVLink.

Failsafes: a stale essential sensor or an unhealthy estimator raises Failsafe.SENSORS or
Failsafe.ESTIMATOR and surfaces (once; cleared when the cause goes). FS_FUNNEL: 0 warn (no
trigger), 1 HOLD at the pose the vehicle is at, 2 SURFACE; once, cleared on disarm or on the
operator's next mode change or mission start. A GCS failsafe (heartbeat loss) holds (from AUTO) or
surfaces as its parameter says.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import Enum
from typing import Protocol

from autopilot.events import Event, EventCode, Severity, event
from autopilot.guidance.mission import MissionProgress
from autopilot.mavlink.vehicle_api import (
    Failsafe,
    FailsafeEvent,
    FunnelFailsafeAction,
    GcsFailsafeAction,
    MissionState,
)
from obfn_protocol.modes import FlightMode

PREARM_REPORT_S = 30.0  # --arm waiting: why, every this long (ArduPilot's PreArm display period)
# --arm waiting: the pre-arm checks run this often, not every tick (they build the estimator's health
# snapshot and their messages, ~0.3 ms; ArduPilot runs its arming checks at 1 Hz)
AUTOSTART_CHECK_PERIOD_S = 0.1

HOLD, AUTO, SURFACE = FlightMode.HOLD, FlightMode.AUTO, FlightMode.SURFACE
MODES = (HOLD, AUTO, SURFACE)


class Trigger(Enum):
    ARM = "arm"
    DISARM = "disarm"
    SET_HOLD = "set_hold"
    SET_AUTO = "set_auto"
    SET_SURFACE = "set_surface"
    MISSION_START = "mission_start"  # MAV_CMD_MISSION_START (from a given item)
    MISSION_CURRENT = "mission_current"  # MISSION_SET_CURRENT
    MISSION_REPLACED = "mission_replaced"  # a new mission uploaded
    FAILSAFE = "failsafe"  # SENSORS or ESTIMATOR raised: surface
    FUNNEL_LOST_HOLD = "funnel_lost_hold"  # FS_FUNNEL = 1
    FUNNEL_LOST_SURFACE = "funnel_lost_surface"  # FS_FUNNEL = 2
    GCS_HOLD = "gcs_hold"  # a GCS failsafe with the HOLD action
    GCS_SURFACE = "gcs_surface"


class Action(Enum):
    START = "start"  # arming: the pipeline's counters cleared, the motor test stopped
    STOP = "stop"  # disarming: the controller stopped, failsafes cleared
    ENTER_HOLD = "enter_hold"  # station keeping where the plan is (or the vehicle)
    ENTER_AUTO = "enter_auto"  # the mission from the item asked for
    ENTER_SURFACE = "enter_surface"  # stop, rise to z = 0, level, hold
    HOLD_HERE = "hold_here"  # after ENTER_HOLD: at the estimated pose, not the reference lost


_SET = {HOLD: Trigger.SET_HOLD, AUTO: Trigger.SET_AUTO, SURFACE: Trigger.SET_SURFACE}
_ENTER = {HOLD: Action.ENTER_HOLD, AUTO: Action.ENTER_AUTO, SURFACE: Action.ENTER_SURFACE}

Key = tuple[bool, FlightMode, Trigger]
Transition = tuple[bool, FlightMode, tuple[Action, ...]]

# (armed, mode, trigger) → (armed', mode', actions). Written out, one row per transition.
TRANSITIONS: dict[Key, Transition] = {
    # arming: into the mode selected while disarmed
    (False, HOLD, Trigger.ARM): (True, HOLD, (Action.START, Action.ENTER_HOLD)),
    (False, AUTO, Trigger.ARM): (True, AUTO, (Action.START, Action.ENTER_AUTO)),
    (False, SURFACE, Trigger.ARM): (True, SURFACE, (Action.START, Action.ENTER_SURFACE)),
    (True, HOLD, Trigger.DISARM): (False, HOLD, (Action.STOP,)),
    (True, AUTO, Trigger.DISARM): (False, AUTO, (Action.STOP,)),
    (True, SURFACE, Trigger.DISARM): (False, SURFACE, (Action.STOP,)),
    # disarmed: a mode is only selected
    (False, HOLD, Trigger.SET_HOLD): (False, HOLD, ()),
    (False, HOLD, Trigger.SET_AUTO): (False, AUTO, ()),
    (False, HOLD, Trigger.SET_SURFACE): (False, SURFACE, ()),
    (False, AUTO, Trigger.SET_HOLD): (False, HOLD, ()),
    (False, AUTO, Trigger.SET_AUTO): (False, AUTO, ()),
    (False, AUTO, Trigger.SET_SURFACE): (False, SURFACE, ()),
    (False, SURFACE, Trigger.SET_HOLD): (False, HOLD, ()),
    (False, SURFACE, Trigger.SET_AUTO): (False, AUTO, ()),
    (False, SURFACE, Trigger.SET_SURFACE): (False, SURFACE, ()),
    # armed: a mode change enters the new mode (the same mode: nothing)
    (True, HOLD, Trigger.SET_AUTO): (True, AUTO, (Action.ENTER_AUTO,)),
    (True, HOLD, Trigger.SET_SURFACE): (True, SURFACE, (Action.ENTER_SURFACE,)),
    (True, AUTO, Trigger.SET_HOLD): (True, HOLD, (Action.ENTER_HOLD,)),
    (True, AUTO, Trigger.SET_SURFACE): (True, SURFACE, (Action.ENTER_SURFACE,)),
    (True, SURFACE, Trigger.SET_HOLD): (True, HOLD, (Action.ENTER_HOLD,)),
    (True, SURFACE, Trigger.SET_AUTO): (True, AUTO, (Action.ENTER_AUTO,)),
    # the mission: started (or restarted at an item) from any mode; a new current item in AUTO
    (True, HOLD, Trigger.MISSION_START): (True, AUTO, (Action.ENTER_AUTO,)),
    (True, AUTO, Trigger.MISSION_START): (True, AUTO, (Action.ENTER_AUTO,)),
    (True, SURFACE, Trigger.MISSION_START): (True, AUTO, (Action.ENTER_AUTO,)),
    (True, AUTO, Trigger.MISSION_CURRENT): (True, AUTO, (Action.ENTER_AUTO,)),
    (True, AUTO, Trigger.MISSION_REPLACED): (True, HOLD, (Action.ENTER_HOLD,)),
    # failsafes: surface (already surfacing: stay), hold where the vehicle is
    (True, HOLD, Trigger.FAILSAFE): (True, SURFACE, (Action.ENTER_SURFACE,)),
    (True, AUTO, Trigger.FAILSAFE): (True, SURFACE, (Action.ENTER_SURFACE,)),
    (True, HOLD, Trigger.FUNNEL_LOST_HOLD): (True, HOLD, (Action.ENTER_HOLD, Action.HOLD_HERE)),
    (True, AUTO, Trigger.FUNNEL_LOST_HOLD): (True, HOLD, (Action.ENTER_HOLD, Action.HOLD_HERE)),
    (True, HOLD, Trigger.FUNNEL_LOST_SURFACE): (True, SURFACE, (Action.ENTER_SURFACE,)),
    (True, AUTO, Trigger.FUNNEL_LOST_SURFACE): (True, SURFACE, (Action.ENTER_SURFACE,)),
    (True, AUTO, Trigger.GCS_HOLD): (True, HOLD, (Action.ENTER_HOLD,)),
    (True, HOLD, Trigger.GCS_SURFACE): (True, SURFACE, (Action.ENTER_SURFACE,)),
    (True, AUTO, Trigger.GCS_SURFACE): (True, SURFACE, (Action.ENTER_SURFACE,)),
}


class Vehicle(Protocol):
    """What the mode manager's actions act on (the autopilot; a fake in tests)."""

    def plan_auto(self, first: int) -> list[str]: ...  # [] or why the mission cannot be flown from `first`
    def plan_surface(self) -> None: ...
    def plan_hold(self, here: bool) -> None: ...  # here: at the estimated pose (else where the plan is)
    def engage(self) -> None: ...  # reset the controller at the next armed tick
    def started(self) -> None: ...  # armed: counters cleared, motor test stopped
    def stopped(self) -> None: ...  # disarmed: the controller stopped
    def prearm_failures(self) -> list[str]: ...
    def funnel_failures(self) -> list[str]: ...


class ModeManager:
    """armed, mode, failsafe, the mission and its progress; `events` collects what happened."""

    def __init__(self, vehicle: Vehicle) -> None:
        self.vehicle = vehicle
        self.now = 0.0
        self.armed = False
        self.mode = HOLD
        self.failsafe = Failsafe.NONE
        self.mission: tuple = ()
        self.mission_seq = 0
        self.mission_state = MissionState.NO_MISSION
        self.autostart: FlightMode | None = None  # arm in this mode once the pre-arm checks pass
        self._prearm_report_at = math.nan  # autostart: when to say next what stops it
        self._next_autostart_check = -math.inf
        self.events: list[Event] = []

    def take_events(self) -> list[Event]:
        out, self.events = self.events, []
        return out

    def _emit(self, code: EventCode, text: str, severity: Severity = Severity.INFO, data=()) -> None:
        self.events.append(event(code, text, severity, self.now, data))

    # ------------------------------------------------------------------------ the table
    def fire(self, trigger: Trigger, first: int = 0) -> list[str]:
        """Look the trigger up in TRANSITIONS and carry out its actions; [] or why it failed."""
        row = TRANSITIONS.get((self.armed, self.mode, trigger))
        if row is None:
            return []
        armed, mode, actions = row
        for action in actions:
            if action is Action.ENTER_AUTO:
                reasons = self._enter(AUTO, first)
                if reasons:
                    return reasons
            elif action is Action.ENTER_HOLD:
                self._enter(HOLD)
            elif action is Action.ENTER_SURFACE:
                self._enter(SURFACE)
            elif action is Action.HOLD_HERE:
                self.vehicle.plan_hold(here=True)
            elif action is Action.START:
                self.armed = True
                self.vehicle.started()
            elif action is Action.STOP:
                self.vehicle.stopped()
                self.failsafe = Failsafe.NONE
        self.armed, self.mode = armed, mode
        return []

    def _enter(self, mode: FlightMode, first: int = 0) -> list[str]:
        v = self.vehicle
        if mode is AUTO:
            if not self.mission:
                return ["AUTO: no mission loaded"]
            reasons = v.plan_auto(first)
            if reasons:
                return reasons
            self.mission_state = MissionState.ACTIVE
            self.mission_seq = first
        else:
            if mode is SURFACE:
                v.plan_surface()
            else:
                v.plan_hold(here=False)
            if self.mission_state is MissionState.ACTIVE:
                self.mission_state = MissionState.PAUSED
        self.mode = mode
        v.engage()
        return []

    # ------------------------------------------------------------------------ commands
    def arm(self, force: bool = False) -> Sequence[str]:
        if self.armed:
            return []
        failures = [] if force else self.vehicle.prearm_failures()
        if failures:
            return failures
        reasons = self.fire(Trigger.ARM, 0)
        if reasons:  # e.g. AUTO without a flyable mission: arm in HOLD instead
            self._enter(HOLD)
            self._emit(EventCode.ARMED_IN_HOLD, "Armed in HOLD: " + "; ".join(reasons))
        else:
            self._emit(EventCode.ARMED, f"Armed in {self.mode.name}", data=(self.mode,))
        return []

    def disarm(self, force: bool = False) -> Sequence[str]:
        if self.armed:
            self.fire(Trigger.DISARM)
            self._emit(EventCode.DISARMED, "Disarmed")
        return []

    def set_mode(self, mode: FlightMode) -> Sequence[str]:
        if not isinstance(mode, FlightMode) or mode not in _SET:
            return [f"unknown mode {mode!r}"]
        if not self.armed:
            if mode is AUTO and not self.mission:
                return ["AUTO: no mission loaded"]
            return self.fire(_SET[mode])
        refused = self.vehicle.funnel_failures() if mode is AUTO else []  # never refuse HOLD, SURFACE
        if refused:
            return refused
        self.clear_funnel_failsafe()
        return self.fire(_SET[mode], self.mission_seq)

    def start_mission(self, first: int = 0, last: int = -1) -> Sequence[str]:
        if not self.mission:
            return ["MISSION_START: no mission loaded"]
        if not 0 <= first < len(self.mission):
            return [f"MISSION_START: first item {first} outside 0..{len(self.mission) - 1}"]
        if not self.armed:
            return ["MISSION_START: arm first"]
        refused = self.vehicle.funnel_failures()
        if refused:
            return refused
        self.clear_funnel_failsafe()
        return self.fire(Trigger.MISSION_START, first)

    def set_mission_current(self, seq: int) -> Sequence[str]:
        if not 0 <= seq < len(self.mission):
            return [f"item {seq} outside the mission"]
        self.mission_seq = seq
        return self.fire(Trigger.MISSION_CURRENT, seq)

    def mission_changed(self, items: tuple) -> None:
        self.mission = tuple(items)
        self.mission_seq = 0
        self.mission_state = MissionState.NOT_STARTED if items else MissionState.NO_MISSION
        if self.armed and self.mode is AUTO:
            self._emit(EventCode.MISSION_REPLACED, "Mission replaced in flight: holding")
            self.fire(Trigger.MISSION_REPLACED)

    # ------------------------------------------------------------------------ the mission
    def progress(self, p: MissionProgress | None) -> int | None:
        """The plan's progress this tick (AUTO only); the item reached, if one was."""
        if p is None or self.mode is not AUTO:
            return None
        if p.seq >= 0:
            self.mission_seq = p.seq
        if p.complete and self.mission_state is MissionState.ACTIVE:
            self.mission_state = MissionState.COMPLETE
            self._emit(EventCode.MISSION_COMPLETE, "Mission complete: holding at the end")
        return p.reached

    def autostart_tick(self) -> None:
        """Arm in the requested mode as soon as nothing stops it (`obfn-autopilot --arm`)."""
        mode = self.autostart
        if mode is None or self.armed:
            return
        self.mode = mode
        if self.now < self._next_autostart_check:
            return
        self._next_autostart_check = self.now + AUTOSTART_CHECK_PERIOD_S
        failures = self.vehicle.prearm_failures()
        if not failures:
            self.autostart = None
            self.arm()
            return
        if math.isnan(self._prearm_report_at):
            self._prearm_report_at = self.now + PREARM_REPORT_S
        elif self.now >= self._prearm_report_at:  # still waiting: one "PreArm: ..." per failed check
            self._prearm_report_at = self.now + PREARM_REPORT_S
            for reason in failures:
                self._emit(EventCode.PREARM_FAILED, f"PreArm: {reason}", Severity.CRITICAL, (reason,))

    # ------------------------------------------------------------------------ failsafes
    def raise_failsafe(self, kind: Failsafe, active: bool, reason: str) -> None:
        """SENSORS, ESTIMATOR: raised once (surfacing), cleared when the cause goes."""
        if active and not self.failsafe & kind:
            self.failsafe |= kind
            self._emit(
                EventCode.FAILSAFE_RAISED, f"Failsafe: {reason}: surfacing", Severity.CRITICAL, (kind,)
            )
            self.fire(Trigger.FAILSAFE)
        elif not active and self.failsafe & kind:
            self.failsafe &= ~kind
            self._emit(
                EventCode.FAILSAFE_CLEARED,
                f"Failsafe cleared: {kind.name.lower()}",
                Severity.CRITICAL,
                (kind,),
            )

    def funnel_lost(self, action: FunnelFailsafeAction, dofs: str) -> None:
        """FS_FUNNEL: hold at the pose the vehicle is at, or surface; once, until cleared."""
        if action is FunnelFailsafeAction.WARN or self.failsafe & Failsafe.FUNNEL:
            return
        self.failsafe |= Failsafe.FUNNEL
        hold = action is FunnelFailsafeAction.HOLD
        self._emit(
            EventCode.FUNNEL_LOST,
            f"Failsafe: funnel lost ({dofs}) at t={self.now:.2f} s: "
            + ("holding position" if hold else "surfacing"),
            Severity.CRITICAL,
            (action,),
        )
        self.fire(Trigger.FUNNEL_LOST_HOLD if hold else Trigger.FUNNEL_LOST_SURFACE)

    def clear_funnel_failsafe(self) -> None:
        """The operator's mode change or mission start acknowledges a funnel failsafe."""
        if self.failsafe & Failsafe.FUNNEL:
            self.failsafe &= ~Failsafe.FUNNEL
            self._emit(
                EventCode.FAILSAFE_CLEARED, "Failsafe cleared: funnel", Severity.CRITICAL, (Failsafe.FUNNEL,)
            )

    def on_failsafe(self, ev: FailsafeEvent) -> None:
        """A failsafe the MAVLink side raises (GCS heartbeat loss)."""
        if not ev.active:
            self.failsafe &= ~ev.kind
            return
        self.failsafe |= ev.kind
        if ev.action is GcsFailsafeAction.HOLD:
            self.fire(Trigger.GCS_HOLD)
        elif ev.action is GcsFailsafeAction.SURFACE:
            self.fire(Trigger.GCS_SURFACE)
