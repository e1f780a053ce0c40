"""The MAVLink mission protocol, vehicle side (https://mavlink.io/en/services/mission.html).

Upload: MISSION_COUNT → the vehicle sends MISSION_REQUEST_INT for each seq in turn ↔ the GCS
answers MISSION_ITEM_INT → MISSION_ACK. A request unanswered for 250 ms is sent again, up to 5
times; then the upload ends with MISSION_ACK(MAV_MISSION_ERROR). Items are validated as they come
(`mission.validate`): the first bad one ends the upload with its specific result. The stored
mission changes only when the last item arrived and all were valid, atomically. While one ground
station uploads, another's MISSION_COUNT is answered MAV_MISSION_DENIED. If the final ACK is lost
and the GCS sends its last item again, the ACK is repeated.

Download: MISSION_REQUEST_LIST → MISSION_COUNT; MISSION_REQUEST_INT(seq) → MISSION_ITEM_INT (the
deprecated MISSION_REQUEST → MISSION_ITEM), answered from the stored mission at any time.
Partial lists: MISSION_WRITE_PARTIAL_LIST replaces items start..end of the stored mission;
MISSION_REQUEST_PARTIAL_LIST sends items start..end. MISSION_CLEAR_ALL clears. Only
MAV_MISSION_TYPE_MISSION is stored: FENCE and RALLY are MAV_MISSION_UNSUPPORTED.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from autopilot.mavlink.links import Endpoint, Partner
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import MAX_MISSION_ITEMS, MissionItem, validate
from obfn_protocol.mission_messages import item_float_message, item_from_message, item_int_message

RETRY_S = 0.25
MAX_RETRIES = 5
REACK_WINDOW_S = 3.0
ITEMS_PER_POLL = 8  # partial-list download pacing
MISSION = mavlink.MAV_MISSION_TYPE_MISSION
ACCEPTED = mavlink.MAV_MISSION_ACCEPTED


@dataclass
class _Upload:
    partner: Partner
    start: int  # first seq requested (0 for a full upload)
    end: int  # last seq requested, inclusive
    partial: bool
    items: list[MissionItem | None]
    next_seq: int
    sent_at: float
    tries: int


@dataclass
class _Done:
    partner: Partner
    last_seq: int
    result: int
    at: float


Send = Callable[[Endpoint, mavlink.MAVLink_message], None]


class MissionService:
    def __init__(
        self,
        items: tuple[MissionItem, ...],
        send: Send,
        commit: Callable[[tuple[MissionItem, ...]], None],
        announce: Callable[[int, str], None],
    ) -> None:
        self.items = items
        self._send = send
        self._commit = commit
        self._announce = announce
        self.upload: _Upload | None = None
        self._done: _Done | None = None
        self._partial_out: deque[tuple[Partner, int]] = deque()

    # --- helpers ---------------------------------------------------------------------------------
    def _ack(self, partner: Partner, result: int, mission_type: int = MISSION) -> None:
        self._send(
            partner.endpoint,
            mavlink.MAVLink_mission_ack_message(partner.system, partner.component, result, mission_type),
        )

    def _request(self, up: _Upload, now: float) -> None:
        p = up.partner
        self._send(
            p.endpoint,
            mavlink.MAVLink_mission_request_int_message(p.system, p.component, up.next_seq, MISSION),
        )
        up.sent_at = now

    def _type_supported(self, partner: Partner, mission_type: int) -> bool:
        if mission_type == MISSION:
            return True
        self._ack(partner, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)
        return False

    def _busy_for(self, partner: Partner, now: float) -> bool:
        """True (and DENIED sent) if another ground station is uploading."""
        up = self.upload
        if up is None or up.partner == partner:
            return False
        self._ack(partner, mavlink.MAV_MISSION_DENIED)
        return True

    def item_message(self, partner: Partner, seq: int) -> mavlink.MAVLink_mission_item_int_message:
        return item_int_message(self.items[seq], partner.system, partner.component, seq)

    # --- upload ----------------------------------------------------------------------------------
    def count(self, partner: Partner, msg: mavlink.MAVLink_mission_count_message, now: float) -> None:
        if not self._type_supported(partner, msg.mission_type) or self._busy_for(partner, now):
            return
        if msg.count > MAX_MISSION_ITEMS:
            self._ack(partner, mavlink.MAV_MISSION_NO_SPACE)
            return
        self.upload = None
        if msg.count == 0:
            self._finish(partner, (), -1, now)
            return
        self.upload = _Upload(partner, 0, msg.count - 1, False, [None] * msg.count, 0, now, 0)
        self._request(self.upload, now)

    def write_partial(
        self, partner: Partner, msg: mavlink.MAVLink_mission_write_partial_list_message, now: float
    ) -> None:
        if not self._type_supported(partner, msg.mission_type) or self._busy_for(partner, now):
            return
        start, end = msg.start_index, msg.end_index
        if not (0 <= start <= end < len(self.items)):
            self._ack(partner, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        up = _Upload(partner, start, end, True, [None] * (end - start + 1), start, now, 0)
        self.upload = up
        self._request(up, now)

    def item(self, partner: Partner, msg: mavlink.MAVLink_message, now: float) -> None:
        """MISSION_ITEM_INT, or the deprecated float MISSION_ITEM."""
        if msg.mission_type != MISSION:
            self._ack(partner, mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        up = self.upload
        if up is None or up.partner != partner:
            done = self._done
            if (
                done
                and done.partner == partner
                and msg.seq == done.last_seq
                and now - done.at < REACK_WINDOW_S
            ):
                self._ack(partner, done.result)  # our final ACK was lost; say it again
            return
        if msg.seq != up.next_seq:
            return  # a duplicate or an early item: the current request stands (and is retried)
        item = item_from_message(msg)
        result = validate(item)
        if result != ACCEPTED:
            self.upload = None
            self._done = _Done(partner, msg.seq, result, now)
            self._ack(partner, result)
            name = mavlink.enums["MAV_MISSION_RESULT"][result].name
            self._announce(
                mavlink.MAV_SEVERITY_WARNING, f"Mission item {msg.seq} refused: {name}; mission unchanged"
            )
            return
        up.items[msg.seq - up.start] = item
        if msg.seq < up.end:
            up.next_seq += 1
            up.tries = 0
            self._request(up, now)
            return
        self.upload = None
        received = tuple(i for i in up.items if i is not None)
        new = self.items[: up.start] + received + self.items[up.end + 1 :] if up.partial else received
        self._finish(partner, new, msg.seq, now)

    def _finish(self, partner: Partner, items: tuple[MissionItem, ...], last_seq: int, now: float) -> None:
        self.items = items
        self._commit(items)
        self._done = _Done(partner, last_seq, ACCEPTED, now)
        self._ack(partner, ACCEPTED)

    def ack(self, partner: Partner, msg: mavlink.MAVLink_mission_ack_message) -> None:
        """A GCS's MISSION_ACK: the end of a download, or a cancelled upload."""
        if self.upload is not None and self.upload.partner == partner:
            self.upload = None
            self._announce(mavlink.MAV_SEVERITY_INFO, "Mission upload cancelled by the ground station")

    # --- download --------------------------------------------------------------------------------
    def request_list(self, partner: Partner, msg: mavlink.MAVLink_mission_request_list_message) -> None:
        if self._type_supported(partner, msg.mission_type):
            self._send(
                partner.endpoint,
                mavlink.MAVLink_mission_count_message(
                    partner.system, partner.component, len(self.items), MISSION
                ),
            )

    def request_item(self, partner: Partner, msg: mavlink.MAVLink_message) -> None:
        """MISSION_REQUEST_INT → MISSION_ITEM_INT; deprecated MISSION_REQUEST → MISSION_ITEM."""
        if not self._type_supported(partner, msg.mission_type):
            return
        if not 0 <= msg.seq < len(self.items):
            self._ack(partner, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT:
            self._send(partner.endpoint, self.item_message(partner, msg.seq))
            return
        self._send(
            partner.endpoint,
            item_float_message(self.items[msg.seq], partner.system, partner.component, msg.seq),
        )

    def request_partial(
        self, partner: Partner, msg: mavlink.MAVLink_mission_request_partial_list_message
    ) -> None:
        if not self._type_supported(partner, msg.mission_type):
            return
        start, end = msg.start_index, msg.end_index
        if end < 0:
            end = len(self.items) - 1
        if not (0 <= start <= end < len(self.items)):
            self._ack(partner, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        self._partial_out.extend((partner, seq) for seq in range(start, end + 1))

    # --- clear -----------------------------------------------------------------------------------
    def clear_all(self, partner: Partner, msg: mavlink.MAVLink_mission_clear_all_message, now: float) -> None:
        if msg.mission_type not in (MISSION, mavlink.MAV_MISSION_TYPE_ALL):
            self._ack(partner, mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        if self._busy_for(partner, now):
            return
        self.upload = None
        self.items = ()
        self._commit(())
        self._ack(partner, ACCEPTED, msg.mission_type)

    # --- time ------------------------------------------------------------------------------------
    def poll(self, now: float) -> None:
        up = self.upload
        if up is not None and now - up.sent_at >= RETRY_S:
            if up.tries >= MAX_RETRIES:
                self.upload = None
                self._ack(up.partner, mavlink.MAV_MISSION_ERROR)
                self._announce(
                    mavlink.MAV_SEVERITY_WARNING,
                    f"Mission upload timed out waiting for item {up.next_seq}; mission unchanged",
                )
            else:
                up.tries += 1
                self._request(up, now)
        for _ in range(min(ITEMS_PER_POLL, len(self._partial_out))):
            partner, seq = self._partial_out.popleft()
            if seq < len(self.items):
                self._send(partner.endpoint, self.item_message(partner, seq))
