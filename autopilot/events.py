"""The vehicle program's typed events: what the pipeline and the mode manager report, as data.

Each event is an `Event` record with an `EventCode` (the list both sides share,
`obfn_protocol.events`), the time, a severity and the operator's text. The app's thin adapters turn
them into EVENT and STATUSTEXT (MAVLink) and log lines; tests assert on the codes. No MAVLink
import here: `Severity` carries MAVLink's MAV_SEVERITY numbers (RFC 5424) so an adapter passes it
through unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

from obfn_protocol.events import EventCode


class Severity(IntEnum):
    """MAV_SEVERITY's values (syslog's)."""

    CRITICAL = 2
    WARNING = 4
    INFO = 6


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
