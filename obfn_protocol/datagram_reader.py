"""Well-formed MAVLink 2 datagrams of known messages read by the dialect's own tables, at a fifth
of `MAVLink.parse_buffer`'s cost (the sensor link's 3-4 messages a tick: 177 µs of the lockstep
autopilot's 840, BENCHMARKS.md 'Where the tick and the lockstep frame go').

Nothing is restated: each message's wire layout, field order, array lengths and CRC extra are its
generated class's (`unpacker`, `orders`, `lengths`, `crc_extra`, `fieldnames`), the header and
checksum layouts the dialect's parser's (`mav20_unpacker`, `mav_csum_unpacker`) and the checksum
pymavlink's `x25crc` (fastcrc's CRC-16/MCRF4XX where installed). What is skipped is the byte-wise
parse state machine and building a `MAVLink_message` per message: each message comes back as a
named tuple with the class's field names, read as the message object would be.

Only the plain case is read here: every message of the datagram a MAVLink 2 frame, unsigned, of
one of the types asked for, its length and checksum right and the frames back to back to the
datagram's end. Anything else (garbage, a signed frame, a truncated one, a message of another
type) returns None and the caller parses the datagram with pymavlink, whose handling of bad data it
keeps unchanged.
"""

from __future__ import annotations

import struct
from collections import namedtuple
from collections.abc import Iterable
from dataclasses import dataclass


@dataclass(frozen=True)
class _Layout:
    msgid: int
    make: type  # the named tuple of the message's fields
    unpacker: struct.Struct
    crc_extra: bytes  # the one byte the checksum ends with
    fields: tuple[tuple[int, int, bool], ...]  # per field in declaration order: (index, length, list?)


def _layout(cls) -> _Layout:
    """The generated class's own decode tables (pymavlink's `MAVLink.decode`, arrays included)."""
    lengths = cls.lengths
    starts = [sum(lengths[:k]) for k in range(len(lengths))]
    fields = []
    for order in cls.orders:
        n = lengths[order]
        fields.append((starts[order], n, n > 1))
    make = namedtuple(cls.msgname.title().replace("_", ""), cls.fieldnames)  # type: ignore[misc]
    return _Layout(cls.id, make, cls.unpacker, bytes((cls.crc_extra,)), tuple(fields))


class DatagramReader:
    """`read(data)`: the datagram's messages as (msgid, fields) pairs, or None (parse it with
    pymavlink). `dialect`: the generated module the messages are of."""

    def __init__(self, dialect, message_classes: Iterable[type]) -> None:
        self._layouts = {cls.id: _layout(cls) for cls in message_classes}
        parser = dialect.MAVLink(None)
        self._header: struct.Struct = parser.mav20_unpacker  # magic, len, incompat, compat, seq, ids, msgid
        self._checksum: struct.Struct = parser.mav_csum_unpacker
        self._magic = bytes((dialect.PROTOCOL_MARKER_V2,))
        self._crc = dialect.x25crc

    def read(self, data: bytes) -> list[tuple[int, tuple]] | None:
        out: list[tuple[int, tuple]] = []
        layouts, crc, header, checksum = self._layouts, self._crc, self._header, self._checksum
        end = len(data)
        at = 0
        while at < end:
            if end - at < header.size + checksum.size:
                return None
            magic, n, incompat, _compat, _seq, _sys, _comp, lo, hi = header.unpack_from(data, at)
            if magic != self._magic or incompat:  # MAVLink 1, or signed: pymavlink's path
                return None
            layout = layouts.get(lo | hi << 16)
            body_end = at + header.size + n
            if layout is None or body_end + checksum.size > end:
                return None
            if crc(data[at + 1 : body_end] + layout.crc_extra).crc != checksum.unpack_from(data, body_end)[0]:
                return None
            payload = data[at + header.size : body_end]
            size = layout.unpacker.size
            if n < size:  # MAVLink 2 trims trailing zeros
                payload = payload + bytes(size - n)
            t = layout.unpacker.unpack(payload[:size])
            values = [list(t[i : i + k]) if many else t[i] for i, k, many in layout.fields]
            out.append((layout.msgid, layout.make._make(values)))
            at = body_end + checksum.size
        return out
