"""The OBFN vehicle's typed events and how they travel: MAVLink's events interface.

`EventCode` is the list of what the vehicle program reports (`autopilot.events` builds its `Event`
records on it). On the wire each event is one EVENT message (id 410, `dialect/obfn.xml` as
MAVLink's common.xml defines it): `id` is the code's place in `EventCode` (the DataFlash log's EV
Id too), so a new code is appended, never inserted; `sequence` counts the vehicle's events from 0
at start; `log_levels` carries the MAV_SEVERITY in both nibbles (internal and external); the
arguments are small integers (a thruster number, a failsafe bit, a flight mode), one per byte of
the 40 of `arguments`. CURRENT_EVENT_SEQUENCE (411) says the latest sequence once a second,
REQUEST_EVENT (412) asks for some again, RESPONSE_EVENT_ERROR (413) says one is gone
(https://mavlink.io/en/services/events.html).

STATUSTEXT still carries each event's text for people; programs (the ground tools, the tests)
read the code.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from enum import Enum
from numbers import Integral

N_ARGUMENTS = 40  # bytes of EVENT.arguments
SEQUENCE_MODULUS = 1 << 16  # EVENT.sequence is a uint16 that wraps
AIDING_SENSORS = ("dvl", "usbl")  # AIDING_LOST / AIDING_BACK's argument: the place in this tuple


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
    FUNNEL_EDGE_REARM = "funnel_edge_rearm"  # DOFs left the funnel, re-armed (argument: the DOF bits)
    FUNNEL_LEG_REARM = "funnel_leg_rearm"  # DOFs outside the funnel at a new leg, re-armed (DOF bits)
    FUNNEL_REARMS_HELD = "funnel_rearms_held"  # the summary of re-arms held back by the rate limit
    # modes and the mission (mode manager)
    ARMED = "armed"  # argument: the flight mode
    ARMED_IN_HOLD = "armed_in_hold"  # the requested mode could not be entered
    DISARMED = "disarmed"
    MODE_CHANGED = "mode_changed"
    MISSION_COMPLETE = "mission_complete"
    MISSION_REPLACED = "mission_replaced"  # in flight: holding
    ITEM_REACHED = "item_reached"
    PREARM_FAILED = "prearm_failed"  # autostart waiting: one per failed check
    # failsafes (mode manager; GCS: the MAVLink server)
    FAILSAFE_RAISED = "failsafe_raised"  # argument: the Failsafe bit (SENSORS, ESTIMATOR, GCS)
    FAILSAFE_CLEARED = "failsafe_cleared"  # argument: the Failsafe bit
    FUNNEL_LOST = "funnel_lost"  # FS_FUNNEL 1 or 2 acted (argument: the action)
    ESC_OFFLINE = "esc_offline"  # argument: the thruster number, 1-8
    AIDING_LOST = "aiding_lost"  # DVL or USBL stale: dead reckoning (argument: the SensorKind's place)
    AIDING_BACK = "aiding_back"


CODES: tuple[EventCode, ...] = tuple(EventCode)
EVENT_IDS: dict[EventCode, int] = {code: k for k, code in enumerate(CODES)}  # EVENT.id, DataFlash EV Id


def seq_after(first: int, seq: int) -> int:
    """How many sequence numbers `seq` lies after `first`, across the wrap at 2^16."""
    return (seq - first) % SEQUENCE_MODULUS


def seq_add(seq: int, k: int) -> int:
    """The sequence number k after `seq` (k may be negative), across the wrap."""
    return (seq + k) % SEQUENCE_MODULUS


def code_of(event_id: int) -> EventCode | None:
    """The code with this EVENT.id, None for an id this table does not know (a newer vehicle)."""
    return CODES[event_id] if 0 <= event_id < len(CODES) else None


def arguments(data: Iterable[object]) -> list[int]:
    """EVENT.arguments for an event's data: its integers in order, one byte each (other items, such
    as a text or a float, travel in the STATUSTEXT only), zero-padded to 40. ValueError for an
    integer outside 0..255 or more than 40 of them."""
    values = [int(v) for v in data if isinstance(v, Integral) and not isinstance(v, bool)]
    if len(values) > N_ARGUMENTS or any(not 0 <= v <= 255 for v in values):
        raise ValueError(f"event arguments must be at most {N_ARGUMENTS} integers in 0..255, got {values}")
    return values + [0] * (N_ARGUMENTS - len(values))


def dof_bits(mask: Iterable[object]) -> int:
    """A re-arm event's argument: bit i set for DOF i (surge, sway, heave, roll, pitch, yaw)."""
    return sum(1 << i for i, m in enumerate(mask) if m)


def log_levels(severity: int) -> int:
    """EVENT.log_levels for a MAV_SEVERITY (0..7): the same level internal (high nibble) and external."""
    if not 0 <= severity <= 7:
        raise ValueError(f"severity must be a MAV_SEVERITY in 0..7, got {severity}")
    return (severity << 4) | severity


@dataclass(frozen=True)
class WireEvent:
    """An EVENT as a receiver reads it."""

    code: EventCode | None  # None: an id this table does not know
    event_id: int
    sequence: int
    severity: int  # the external level (MAV_SEVERITY)
    time_boot_ms: int
    arguments: tuple[int, ...]  # all 40 bytes


def decode(msg) -> WireEvent:
    """The WireEvent of an EVENT message (pymavlink's MAVLink_event_message)."""
    return WireEvent(
        code_of(int(msg.id)),
        int(msg.id),
        int(msg.sequence),
        int(msg.log_levels) & 0x0F,
        int(msg.event_time_boot_ms),
        tuple(int(b) for b in msg.arguments),
    )
