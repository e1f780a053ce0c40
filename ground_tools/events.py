"""The ground side of MAVLink's events interface: the vehicle's typed events, none silently lost.

Every EVENT from the vehicle is decoded (`obfn_protocol.events`) and kept once, in sequence order.
A gap (an EVENT or a CURRENT_EVENT_SEQUENCE ahead of the last sequence held) is asked for again
with one REQUEST_EVENT; what the vehicle no longer keeps comes back as RESPONSE_EVENT_ERROR and is
counted as lost. CURRENT_EVENT_SEQUENCE's RESET flag (the vehicle started again) starts the count
anew. As QGroundControl does for PX4's events.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

from obfn_protocol import events as wire
from obfn_protocol.dialect import obfn as mavlink

EVENTS_KEEP = 256  # events held for the tools
MAX_GAP = 1 << 15  # a sequence further ahead than this is taken as one from before a wrap: old


class EventReceiver:
    """Feed it the vehicle's messages (`on_message`); `events` holds what arrived, once each, in
    the order it arrived (a re-sent one after the newer ones; its `sequence` says where it
    belongs). `request(first, last)` sends a REQUEST_EVENT (the connection's, to the vehicle)."""

    def __init__(self, request: Callable[[int, int], None]) -> None:
        self.events: deque[wire.WireEvent] = deque(maxlen=EVENTS_KEEP)
        self.lost = 0  # events the vehicle said it no longer has
        self.requested = 0  # REQUEST_EVENTs sent
        self._request = request
        self._latest: int | None = None  # the newest sequence heard or announced
        self._seen: deque[int] = deque(maxlen=EVENTS_KEEP)  # sequences held since the vehicle started

    def on_message(self, m: mavlink.MAVLink_message) -> None:
        msg_id = m.get_msgId()
        if msg_id == mavlink.MAVLINK_MSG_ID_EVENT:
            ev = wire.decode(m)
            if ev.sequence not in self._seen:  # a re-sent one may come twice
                self._seen.append(ev.sequence)
                self.events.append(ev)
                self._ahead_to(ev.sequence, wire.seq_add(ev.sequence, -1))
        elif msg_id == mavlink.MAVLINK_MSG_ID_CURRENT_EVENT_SEQUENCE:
            if m.flags & mavlink.MAV_EVENT_CURRENT_SEQUENCE_FLAGS_RESET:
                self._latest = int(m.sequence)  # started again: nothing before this is missing
                self._seen.clear()
            else:
                self._ahead_to(int(m.sequence), int(m.sequence))
        elif msg_id == mavlink.MAVLINK_MSG_ID_RESPONSE_EVENT_ERROR:
            gone = wire.seq_after(int(m.sequence), int(m.sequence_oldest_available))
            self.lost += gone if 0 < gone < MAX_GAP else 1

    def codes(self) -> list[wire.EventCode | None]:
        return [e.code for e in self.events]

    def _ahead_to(self, seq: int, last_missing: int) -> None:
        """The vehicle is at `seq`: what lies between the newest held and `last_missing` was lost
        on the way, asked for once."""
        if self._latest is None:
            self._latest = seq  # joined a running vehicle: its history is not asked for
            return
        step = wire.seq_after(self._latest, seq)
        if step == 0 or step >= MAX_GAP:
            return  # not newer: a re-sent or late one
        first = wire.seq_add(self._latest, 1)
        if wire.seq_after(first, last_missing) < step:  # a gap of at least one
            self.requested += 1
            self._request(first, last_missing)
        self._latest = seq
