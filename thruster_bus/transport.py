"""DroneCAN v0 transfers over a python-can bus: framing out, reassembly in, bad input counted.

Outgoing transfers are framed by `dronecan.transport.Transfer.to_frames` (tail byte with start,
end, toggle and transfer id; the multi-frame CRC seeded with the data type signature). Incoming
frames are read with dronecan's own CAN-ID layout (`Transfer.message_id`) and tail-byte accessors
(`Frame`), and reassembled here rather than by `dronecan.transport.TransferManager`: that class
takes no clock (tests need one), reports no errors, and in dronecan 1.0.27 its
`remove_inactive_transfers` deletes from the dict it iterates (a RuntimeError as soon as a transfer
goes stale). The receive rules follow libcanard: a frame of a transfer in progress must carry its
transfer id and the alternating toggle, otherwise it is dropped and the transfer goes on (so a
duplicated frame does no harm); a new start abandons an unfinished transfer; a transfer silent for
`TRANSFER_TIMEOUT_S` is abandoned. Every complete multi-frame transfer passes its CRC (CRC-16-CCITT,
`binascii.crc_hqx`, the same function as `dronecan.dsdl.common.crc16_from_bytes`) before anyone
sees it.

Frame-level error kinds count frames; transfer-level kinds (unknown type, truncated, CRC,
malformed) count transfers. Nothing malformed raises out of `poll`.
"""

from __future__ import annotations

import binascii
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import Enum

import can
import dronecan
from dronecan.dsdl import CompoundType
from dronecan.transport import Frame, Transfer

from thruster_bus.codec import PayloadError
from thruster_bus.messages import DataTypeSpec
from thruster_bus.nodes import TRANSFER_TIMEOUT_S

MAX_TRANSFER_BYTES = 1024  # longer than any DSDL type this bus meets: a runaway transfer is dropped
_SESSION_MASK = 0x00FFFFFF  # the CAN ID without its priority: one session per (type, source, dest)
_EXPIRE_EVERY_S = 0.1

# Every data type dronecan knows, by (is_service, data type id).
KNOWN_TYPES: dict[tuple[bool, int], DataTypeSpec] = {
    (kind == CompoundType.KIND_SERVICE, dtid): DataTypeSpec.of(t.full_name)
    for (dtid, kind), t in dronecan.DATATYPES.items()
}


def transfer_frames(
    spec: DataTypeSpec,
    payload: bytes,
    tid: int,
    source: int,
    dest: int | None = None,
    request: bool = False,
    priority: int = 16,
) -> list[can.Message]:
    """A DroneCAN transfer as python-can messages (dronecan's framing: tail bytes, toggles, the
    multi-frame CRC), the frames `CanTransport` sends; dest None: a broadcast message.

    The frames of a payload sent again are kept (`_FRAMES_MEMO`, from the second time a payload
    is sent in a row: a disarmed or holding vehicle sends the same RawCommand with each of the 32
    transfer ids over and over), and `to_frames` (its CRC computed bit by bit in Python) is most of
    a send. A payload that changes every time costs one comparison more."""
    payload = bytes(payload)
    repeated = payload == _last_payload[0]
    _last_payload[0] = payload
    key = (spec.full_name, payload, tid, source, dest, request, priority) if repeated else None
    kept = _FRAMES_MEMO.get(key) if repeated else None
    if kept is not None:
        return [
            can.Message(arbitration_id=message_id, data=data, is_extended_id=True, check=False)
            for message_id, data in kept
        ]
    t = Transfer(
        transfer_id=tid,
        source_node_id=source,
        dest_node_id=dest,
        transfer_priority=priority,
        request_not_response=request,
        service_not_message=spec.is_service,
    )
    t.payload, t.data_type_id, t.data_type_crc = payload, spec.dtid, spec.base_crc
    frames = [
        can.Message(arbitration_id=f.message_id, data=f.bytes, is_extended_id=True, check=False)
        for f in t.to_frames()
    ]
    if key is not None:  # sent again: keep its frames (copies: a receiver may change its own)
        if len(_FRAMES_MEMO) >= FRAMES_MEMO_SIZE:
            _FRAMES_MEMO.clear()
        _FRAMES_MEMO[key] = tuple((m.arbitration_id, bytes(m.data)) for m in frames)
    return frames


FRAMES_MEMO_SIZE = 256  # transfers: the 32 transfer ids of a few repeated payloads
_FRAMES_MEMO: dict[tuple, tuple[tuple[int, bytes], ...]] = {}
_last_payload: list[bytes | None] = [None]


class RxError(Enum):
    GARBAGE_FRAME = "not a DroneCAN frame (11-bit id, remote/error/FD frame, no tail byte, bad datagram)"
    UNKNOWN_DATA_TYPE = "data type id outside the DSDL set"
    TRUNCATED_TRANSFER = "multi-frame transfer abandoned unfinished (new start or timeout)"
    BAD_CRC = "multi-frame transfer CRC mismatch"
    TOGGLE_ERROR = "toggle bit out of sequence"
    TRANSFER_ID_ERROR = "frame of no transfer in progress (missed start or wrong transfer id)"
    MALFORMED_PAYLOAD = "complete transfer that does not decode as its data type"


class ErrorCounters:
    """One counter per `RxError` kind (no allocation on increment)."""

    def __init__(self) -> None:
        self._counts: dict[RxError, int] = dict.fromkeys(RxError, 0)

    def reset(self) -> None:
        for k in self._counts:
            self._counts[k] = 0

    def add(self, kind: RxError) -> None:
        self._counts[kind] += 1

    def __getitem__(self, kind: RxError) -> int:
        return self._counts[kind]

    @property
    def total(self) -> int:
        return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        return {k.name: v for k, v in self._counts.items()}


@dataclass(frozen=True, slots=True)
class RxTransfer:
    spec: DataTypeSpec
    source: int
    dest: int | None  # None for a broadcast message
    is_request: bool
    transfer_id: int
    priority: int
    payload: bytes
    timestamp: float  # the receiver's clock when the last frame arrived


class _Session:
    __slots__ = ("active", "buf", "last", "tid", "toggle")

    def __init__(self) -> None:
        self.tid = 0
        self.toggle = False
        self.buf = bytearray()
        self.active = False
        self.last = 0.0


Accept = Callable[[DataTypeSpec, bool, int | None], bool]  # (spec, is_request, dest) -> wanted?


def accept_all(spec: DataTypeSpec, is_request: bool, dest: int | None) -> bool:
    return True


class Reassembler:
    """Frames in, complete and checked transfers out; errors counted per kind."""

    def __init__(self, local_node_ids: Iterable[int] = (), accept: Accept = accept_all) -> None:
        self.local_node_ids = frozenset(local_node_ids)
        self.accept = accept
        self.errors = ErrorCounters()
        self.own_frames = 0  # frames from a local node heard back (udp_multicast), dropped
        self._sessions: dict[int, _Session] = {}
        self._id = Transfer()  # reused: dronecan's CAN-ID parser (message_id setter)
        self._frame = Frame(0, b"")  # reused: dronecan's tail-byte accessors

    def feed(self, msg: can.Message, now: float) -> RxTransfer | None:
        data = msg.data
        if (
            not msg.is_extended_id
            or msg.is_remote_frame
            or msg.is_error_frame
            or msg.is_fd
            or not data
            or len(data) > 8
        ):
            self.errors.add(RxError.GARBAGE_FRAME)
            return None
        p = self._id
        p.message_id = msg.arbitration_id
        source = p.source_node_id
        if source in self.local_node_ids:
            self.own_frames += 1
            return None
        f = self._frame
        f.bytes = data
        sot, eot, toggle, tid = f.start_of_transfer, f.end_of_transfer, f.toggle, f.transfer_key[1]
        service = p.service_not_message
        dest = p.dest_node_id if service else None
        request = service and p.request_not_response
        if (service and (source == 0 or dest == 0)) or (source == 0 and not (sot and eot)):
            self.errors.add(RxError.GARBAGE_FRAME)  # services and multi-frame transfers are never anonymous
            return None
        if source == 0:
            return None  # an anonymous message (dynamic node id allocation): this bus has fixed ids
        spec = KNOWN_TYPES.get((service, p.data_type_id))
        if spec is None:
            if sot:
                self.errors.add(RxError.UNKNOWN_DATA_TYPE)
            return None
        if not self.accept(spec, request, dest):
            return None
        priority = p.transfer_priority
        if sot and eot:
            if toggle:
                self.errors.add(RxError.TOGGLE_ERROR)
                return None
            return RxTransfer(spec, source, dest, request, tid, priority, bytes(data[:-1]), now)
        key = msg.arbitration_id & _SESSION_MASK
        s = self._sessions.get(key)
        if sot:
            if toggle:
                self.errors.add(RxError.TOGGLE_ERROR)
                return None
            if s is None:
                s = self._sessions[key] = _Session()
            elif s.active:
                self.errors.add(RxError.TRUNCATED_TRANSFER)
            s.tid, s.toggle, s.active, s.last = tid, True, True, now
            s.buf[:] = data[:-1]
            return None
        if s is None or not s.active or tid != s.tid:
            self.errors.add(RxError.TRANSFER_ID_ERROR)
            return None
        if toggle != s.toggle:
            self.errors.add(RxError.TOGGLE_ERROR)
            return None
        s.buf += data[:-1]
        s.toggle = not s.toggle
        s.last = now
        if len(s.buf) > MAX_TRANSFER_BYTES:
            s.active = False
            self.errors.add(RxError.MALFORMED_PAYLOAD)
            return None
        if not eot:
            return None
        s.active = False
        buf = s.buf
        if len(buf) < 2:
            self.errors.add(RxError.MALFORMED_PAYLOAD)
            return None
        body = bytes(buf[2:])
        if binascii.crc_hqx(body, spec.base_crc) != buf[0] | (buf[1] << 8):
            self.errors.add(RxError.BAD_CRC)
            return None
        return RxTransfer(spec, source, dest, request, tid, priority, body, now)

    def expire(self, now: float, timeout: float = TRANSFER_TIMEOUT_S) -> None:
        """Abandon transfers silent for `timeout` (each counted TRUNCATED_TRANSFER)."""
        for s in self._sessions.values():  # the dict is not changed while iterating
            if s.active and now - s.last > timeout:
                s.active = False
                self.errors.add(RxError.TRUNCATED_TRANSFER)


Handler = Callable[[RxTransfer], None]


class Transport:
    """Send and poll DroneCAN transfers on one bus for one or more local nodes.

    `poll` never blocks unless given a timeout (then it waits for the first frame only). Handlers
    run inside `poll`; one that raises `PayloadError` has its transfer counted MALFORMED_PAYLOAD.
    """

    def __init__(
        self, bus: can.BusABC, local_node_ids: Iterable[int], clock: Callable[[], float] = time.monotonic
    ):
        self.bus = bus
        self.clock = clock
        self._messages: dict[int, Handler] = {}
        self._requests: dict[int, Handler] = {}
        self._responses: dict[int, Handler] = {}
        self._catch_all: Handler | None = None
        self.reassembler = Reassembler(local_node_ids, self._wanted)
        self.tx_failures = 0
        self.frames_received = 0
        self._next_tid: dict[tuple[int, int, int], int] = {}
        self._next_expire = 0.0

    @property
    def errors(self) -> ErrorCounters:
        return self.reassembler.errors

    @property
    def local_node_ids(self) -> frozenset[int]:
        return self.reassembler.local_node_ids

    # --- receiving ------------------------------------------------------------------------
    def on_message(self, spec: DataTypeSpec, handler: Handler) -> None:
        self._messages[spec.dtid] = handler

    def on_request(self, spec: DataTypeSpec, handler: Handler) -> None:
        self._requests[spec.dtid] = handler

    def on_response(self, spec: DataTypeSpec, handler: Handler) -> None:
        self._responses[spec.dtid] = handler

    def on_any(self, handler: Handler) -> None:
        """Every transfer of a known type, addressed to anyone (a monitor)."""
        self._catch_all = handler

    def _wanted(self, spec: DataTypeSpec, is_request: bool, dest: int | None) -> bool:
        if self._catch_all is not None:
            return True
        if not spec.is_service:
            return spec.dtid in self._messages
        if dest not in self.reassembler.local_node_ids:
            return False
        return spec.dtid in (self._requests if is_request else self._responses)

    def poll(self, timeout: float = 0.0, max_frames: int = 512) -> int:
        """Handle up to `max_frames` waiting frames; returns how many were read."""
        n = 0
        wait = timeout
        bus, feed = self.bus, self.reassembler.feed
        while n < max_frames:
            try:
                msg = bus.recv(wait)
            except can.CanOperationError:  # udp_multicast: a datagram that is not a CAN frame
                self.errors.add(RxError.GARBAGE_FRAME)
                n += 1
                wait = 0.0
                continue
            if msg is None:
                break
            n += 1
            wait = 0.0
            rx = feed(msg, self.clock())
            if rx is not None:
                self._dispatch(rx)
        self.frames_received += n
        now = self.clock()
        if now >= self._next_expire:
            self.reassembler.expire(now)
            self._next_expire = now + _EXPIRE_EVERY_S
        return n

    def _dispatch(self, rx: RxTransfer) -> None:
        if self._catch_all is not None:
            handler: Handler | None = self._catch_all
        elif not rx.spec.is_service:
            handler = self._messages.get(rx.spec.dtid)
        else:
            handler = (self._requests if rx.is_request else self._responses).get(rx.spec.dtid)
        if handler is None:
            return
        try:
            handler(rx)
        except PayloadError:
            self.errors.add(RxError.MALFORMED_PAYLOAD)

    # --- sending --------------------------------------------------------------------------
    def broadcast(self, spec: DataTypeSpec, payload: bytes, source: int, priority: int) -> bool:
        return self._send(spec, payload, source, None, False, self._take_tid(source, spec.dtid, 0), priority)

    def request(
        self, spec: DataTypeSpec, payload: bytes, source: int, dest: int, priority: int
    ) -> int | None:
        """Send a service request; returns its transfer id (to match the response) or None."""
        tid = self._take_tid(source, 0x10000 | spec.dtid, dest)
        return tid if self._send(spec, payload, source, dest, True, tid, priority) else None

    def respond(
        self, spec: DataTypeSpec, payload: bytes, source: int, dest: int, transfer_id: int, priority: int
    ) -> bool:
        return self._send(spec, payload, source, dest, False, transfer_id, priority)

    def _take_tid(self, source: int, key: int, dest: int) -> int:
        k = (source, key, dest)
        tid = self._next_tid.get(k, 0)
        self._next_tid[k] = (tid + 1) & 0x1F
        return tid

    def _send(
        self,
        spec: DataTypeSpec,
        payload: bytes,
        source: int,
        dest: int | None,
        request: bool,
        tid: int,
        priority: int,
    ) -> bool:
        if not 1 <= source <= 127 or (dest is not None and not 1 <= dest <= 127):
            raise ValueError(f"node ids must be in 1..127 (source {source}, dest {dest})")
        try:
            for m in transfer_frames(spec, payload, tid, source, dest, request, priority):
                self.bus.send(m, timeout=0)
        except can.CanError:
            self.tx_failures += 1  # the rest of the transfer is not sent; receivers count it truncated
            return False
        return True

    def close(self) -> None:
        self.bus.shutdown()
