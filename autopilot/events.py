"""The vehicle program's typed events: what the pipeline and the mode manager report, as data.

Each event is an `Event` record with an `EventCode`, the time, a severity and the operator's text.
The app's thin adapters turn them into STATUSTEXT (MAVLink) and log lines; tests assert on the
codes. No MAVLink import here: `Severity` carries MAVLink's MAV_SEVERITY numbers (RFC 5424) so an
adapter passes it through unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum, IntEnum


class Severity(IntEnum):
    """MAV_SEVERITY's values (syslog's)."""

    CRITICAL = 2
    WARNING = 4
    INFO = 6


class EventCode(Enum):
    # the estimator (pipeline)
    ESTIMATOR_ALIGNED = "estimator_aligned"
    ALIGNMENT_FAILED = "alignment_failed"
    ESTIMATOR_FAILED = "estimator_failed"  # a fresh estimator was started
    # the controller and its funnel (pipeline)
    CONTROLLER_REFUSED = "controller_refused"  # a non-finite input: nothing commanded this tick
    FUNNEL_WIDENED = "funnel_widened"  # ρ∞ raised to n_σ σ of the navigation
    FUNNEL_DECLARED = "funnel_declared"  # engaged on the settled navigation
    FUNNEL_FOLLOWS = "funnel_follows"  # the declared funnel's ρ∞ follows the navigation's n_σ σ
    FUNNEL_EDGE_REARM = "funnel_edge_rearm"  # DOFs left the funnel, re-armed (data: the new counts)
    FUNNEL_LEG_REARM = "funnel_leg_rearm"  # DOFs outside the funnel at a new leg, re-armed
    FUNNEL_REARMS_HELD = "funnel_rearms_held"  # the summary of re-arms held back by the rate limit
    # modes and the mission (mode manager)
    ARMED = "armed"
    ARMED_IN_HOLD = "armed_in_hold"  # the requested mode could not be entered
    DISARMED = "disarmed"
    MODE_CHANGED = "mode_changed"
    MISSION_COMPLETE = "mission_complete"
    MISSION_REPLACED = "mission_replaced"  # in flight: holding
    ITEM_REACHED = "item_reached"
    PREARM_FAILED = "prearm_failed"  # autostart waiting: one per failed check
    # failsafes (mode manager)
    FAILSAFE_RAISED = "failsafe_raised"  # SENSORS, ESTIMATOR: surfacing
    FAILSAFE_CLEARED = "failsafe_cleared"
    FUNNEL_LOST = "funnel_lost"  # FS_FUNNEL 1 or 2 acted
    ESC_OFFLINE = "esc_offline"
    AIDING_LOST = "aiding_lost"  # DVL or USBL stale: dead reckoning
    AIDING_BACK = "aiding_back"


@dataclass(frozen=True)
class Event:
    code: EventCode
    t: float
    text: str
    severity: Severity = Severity.INFO
    data: tuple = field(default=())


NO_EVENTS: tuple[Event, ...] = ()


def event(
    code: EventCode, text: str, severity: Severity = Severity.INFO, t: float = math.nan, data=()
) -> Event:
    return Event(code, t, text, severity, tuple(data))
