"""MAVLink 2 framing with pymavlink's codec, one datagram at a time, and signature checks.

`mavutil` keeps one parser across datagrams, so a truncated or corrupt frame eats the start of the
next datagram. Here each UDP datagram is scanned on its own (`scan(..., final=True)`): a frame is
located by its start marker and length, decoded (CRC, signature) by pymavlink's `MAVLink.decode`,
and a bad one costs only itself: the scan resumes at the next byte. TCP streams use the same scan
and keep the incomplete tail. Work per datagram is capped (`MAX_DECODE_ATTEMPTS`).

`Codec` is pymavlink's `MAVLink` with one change: its signature check verifies the HMAC before it
touches the replay state. pymavlink's own check stores a frame's timestamp before verifying the
signature, so one forged frame with a far-future timestamp would make every genuine frame of that
stream look like a replay.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

from obfn_protocol.dialect import obfn as mavlink

V2_MARKER = mavlink.PROTOCOL_MARKER_V2
V1_MARKER = mavlink.PROTOCOL_MARKER_V1
V2_HEADER = mavlink.HEADER_LEN_V2  # 10
V1_HEADER = mavlink.HEADER_LEN_V1  # 6
SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN  # 13
MAX_DECODE_ATTEMPTS = 32  # per datagram or per stream chunk (a GCS datagram holds a few frames)
NEW_STREAM_MAX_AGE = 6_000_000  # 60 s in 10 µs units: the spec's window for a new stream


class Refusal(IntEnum):
    """Why an incoming frame was dropped (counted per kind)."""

    MALFORMED = 0  # bad marker, length, CRC or payload
    TRUNCATED = 1  # a datagram ended inside a frame
    UNSIGNED = 2  # no signature while a key is set
    BAD_SIGNATURE = 3
    REPLAY = 4  # timestamp not newer than the stream's last, or a new stream over 60 s old
    OVER_BUDGET = 5  # beyond MAX_DECODE_ATTEMPTS in one datagram
    UNKNOWN_ID = 6  # not in the common dialect: its CRC cannot be checked, so it is not trusted


class Codec(mavlink.MAVLink):
    """One link's encoder and decoder; all links share one `MAVLinkSigning` (key, timestamps)."""

    def __init__(
        self, system_id: int, component_id: int, signing: mavlink.MAVLinkSigning, trusted: bool
    ) -> None:
        super().__init__(None, system_id, component_id)
        self.signing = signing
        self.trusted = trusted
        self.refusal: Refusal | None = None

    def encode(self, msg: mavlink.MAVLink_message) -> bytes:
        data = msg.pack(self)
        self.seq = (self.seq + 1) & 0xFF
        return data

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        """Signature first, then the per-stream timestamp (MAVLink 2 signing spec)."""
        sig = self.signing
        digest = hashlib.sha256(sig.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if digest != bytes(msgbuf[-6:]):
            self.refusal = Refusal.BAD_SIGNATURE
            return False
        timestamp = int.from_bytes(msgbuf[-12:-6], "little")
        stream = (msgbuf[-13], srcSystem, srcComponent)
        last = sig.stream_timestamps.get(stream)
        if (last is not None and timestamp <= last) or (
            last is None and timestamp + NEW_STREAM_MAX_AGE < sig.timestamp
        ):
            self.refusal = Refusal.REPLAY
            return False
        sig.stream_timestamps[stream] = timestamp
        sig.timestamp = max(sig.timestamp, timestamp)
        return True


@dataclass
class ScanResult:
    messages: list[mavlink.MAVLink_message]
    consumed: int


def _next_marker(buf: bytes, start: int) -> int:
    a = buf.find(b"\xfd", start)
    b = buf.find(b"\xfe", start)
    if a < 0:
        return len(buf) if b < 0 else b
    return a if b < 0 else min(a, b)


def _frame_length(buf: bytes, i: int) -> int:
    """Length of the frame starting at i, 0 if the header is not complete, -1 if it is invalid."""
    n = len(buf) - i
    if buf[i] == V2_MARKER:
        if n < 3:
            return 0
        flags = buf[i + 2]
        if flags & ~mavlink.MAVLINK_IFLAG_SIGNED:
            return -1
        return V2_HEADER + buf[i + 1] + 2 + (SIGNATURE_LEN if flags & mavlink.MAVLINK_IFLAG_SIGNED else 0)
    if n < 2:
        return 0
    return V1_HEADER + buf[i + 1] + 2


def scan(codec: Codec, buf: bytes, final: bool, refused: Callable[[Refusal], None]) -> ScanResult:
    """Decode the frames in `buf`. With `final` (a datagram) nothing is left over; otherwise the
    incomplete tail is left unconsumed for the next chunk of a stream."""
    out: list[mavlink.MAVLink_message] = []
    i, n, attempts = 0, len(buf), 0
    key_set = codec.signing.secret_key is not None
    while i < n:
        if buf[i] != V2_MARKER and buf[i] != V1_MARKER:
            i = _next_marker(buf, i + 1)
            refused(Refusal.MALFORMED)
            continue
        length = _frame_length(buf, i)
        if length < 0:
            refused(Refusal.MALFORMED)
            i += 1
            continue
        if length == 0 or i + length > n:
            if not final:
                break
            refused(Refusal.TRUNCATED)
            i += 1
            continue
        attempts += 1
        if attempts > MAX_DECODE_ATTEMPTS:
            refused(Refusal.OVER_BUDGET)
            return ScanResult(out, n)
        frame = bytearray(buf[i : i + length])
        signed = frame[0] == V2_MARKER and bool(frame[2] & mavlink.MAVLINK_IFLAG_SIGNED)
        codec.refusal = None
        rejected = codec.signing.reject_count
        try:
            msg = codec.decode(frame)
        except mavlink.MAVError:
            if codec.refusal is None and key_set and not signed and codec.signing.reject_count > rejected:
                codec.refusal = Refusal.UNSIGNED
            if codec.refusal is None:  # CRC or payload: the length may be wrong, resync byte by byte
                refused(Refusal.MALFORMED)
                i += 1
            else:  # a sound frame refused by signing: skip it whole
                refused(codec.refusal)
                i += length
            continue
        if isinstance(msg, mavlink.MAVLink_unknown):
            # pymavlink returns unknown ids without a CRC check: taking its length on trust could
            # swallow the valid frames behind a junk marker, so resync instead
            refused(Refusal.UNKNOWN_ID)
            i += 1
            continue
        out.append(msg)
        i += length
    return ScanResult(out, i)
