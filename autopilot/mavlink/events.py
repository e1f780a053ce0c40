"""The vehicle's side of MAVLink's events interface (https://mavlink.io/en/services/events.html).

Each typed event the vehicle reports becomes one EVENT with the next sequence number (from 0 at
start, wrapping at 2^16), broadcast at the next poll; the last EVENTS_KEPT are kept to answer
REQUEST_EVENT. CURRENT_EVENT_SEQUENCE says the latest sequence once a second so that a receiver
sees what it missed; until the first event it carries 0xFFFF (the one before 0) and the RESET flag:
this vehicle's sequence has started again. Ids, log levels and arguments: `obfn_protocol.events`.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

from obfn_protocol import events as wire
from obfn_protocol.dialect import obfn as mavlink

EVENTS_KEPT = 64  # events kept to answer REQUEST_EVENT
SEQUENCE_PERIOD_S = 1.0  # CURRENT_EVENT_SEQUENCE


class EventSender:
    """EVENTs numbered and kept, CURRENT_EVENT_SEQUENCE when due, answers to REQUEST_EVENT."""

    def __init__(self) -> None:
        self._kept: deque[mavlink.MAVLink_event_message] = deque(maxlen=EVENTS_KEPT)
        self._pending: deque[mavlink.MAVLink_event_message] = deque(maxlen=EVENTS_KEPT)
        self._next = 0  # the next event's sequence
        self._next_current = 0.0

    @property
    def latest(self) -> int:
        """The last event's sequence (0xFFFF before the first)."""
        return wire.seq_add(self._next, -1)

    def emit(self, event_id: int, severity: int, arguments: Sequence[int], time_boot_ms: int) -> None:
        """A new event: numbered, kept and queued for the next poll's broadcast (broadcast, as the
        protocol asks: receivers track the sequence)."""
        msg = mavlink.MAVLink_event_message(
            0,
            0,
            event_id,
            max(0, min(int(time_boot_ms), 2**32 - 1)),
            self._next,
            wire.log_levels(severity),
            list(arguments),
        )
        self._next = wire.seq_add(self._next, 1)
        self._kept.append(msg)
        self._pending.append(msg)

    def due(self, now: float) -> list[mavlink.MAVLink_message]:
        """What to broadcast now: the events queued since the last call, then CURRENT_EVENT_SEQUENCE
        once a second."""
        out: list[mavlink.MAVLink_message] = list(self._pending)
        self._pending.clear()
        if now >= self._next_current:
            self._next_current = now + SEQUENCE_PERIOD_S
            flags = 0 if self._kept else mavlink.MAV_EVENT_CURRENT_SEQUENCE_FLAGS_RESET
            out.append(mavlink.MAVLink_current_event_sequence_message(self.latest, flags))
        return out

    def answer(self, request: mavlink.MAVLink_request_event_message, system: int, component: int):
        """REQUEST_EVENT's answer: the kept events with a sequence in first..last (across the wrap),
        in that order, and one RESPONSE_EVENT_ERROR (reason UNAVAILABLE, addressed to the requester
        system and component) for the first requested sequence not kept, with the oldest sequence
        still available. At most EVENTS_KEPT + 1 messages, whatever the range."""
        first, span = (
            int(request.first_sequence),
            wire.seq_after(request.first_sequence, request.last_sequence),
        )
        found = sorted(
            (m for m in self._kept if wire.seq_after(first, m.sequence) <= span),
            key=lambda m: wire.seq_after(first, m.sequence),
        )
        out: list[mavlink.MAVLink_message] = list(found)
        have = {m.sequence for m in found}
        missing = next((s for k in range(span + 1) if (s := wire.seq_add(first, k)) not in have), None)
        if missing is not None:
            oldest = self._kept[0].sequence if self._kept else self._next
            out.append(
                mavlink.MAVLink_response_event_error_message(
                    system, component, missing, oldest, mavlink.MAV_EVENT_ERROR_REASON_UNAVAILABLE
                )
            )
        return out
