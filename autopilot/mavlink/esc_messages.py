"""ESC_INFO (290) and ESC_STATUS (291), which pymavlink 2.4.50's common dialect no longer carries.

They are defined here exactly as the MAVLink message set defines them (field names, types, order,
and the CRC extras 251 and 10 that MAVLink's generator derives from those fields; a test
recomputes the CRC extras from the field lists). Each message carries four ESCs; eight thrusters
take two of each, at index 0 and 4. `register()` adds them to pymavlink's decoder map for a
receiver in this process (a test's ground station); the vehicle itself only encodes them.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

from pymavlink.dialects.v20 import common as mavlink

MAVLINK_MSG_ID_ESC_INFO = 290
MAVLINK_MSG_ID_ESC_STATUS = 291
ESC_CONNECTION_TYPE_CAN = 2  # ESC_CONNECTION_TYPE
ESC_FAILURE_NONE = 0
ESC_FAILURE_GENERIC = 64  # ESC_FAILURE_FLAGS: generic error
INT16_MAX = 32767


class MAVLink_esc_info_message(mavlink.MAVLink_message):
    """ESC information for lower-rate streaming (1 Hz)."""

    id = MAVLINK_MSG_ID_ESC_INFO
    msgname = "ESC_INFO"
    fieldnames = [
        "index",
        "time_usec",
        "counter",
        "count",
        "connection_type",
        "info",
        "failure_flags",
        "error_count",
        "temperature",
    ]
    ordered_fieldnames = [
        "time_usec",
        "error_count",
        "counter",
        "failure_flags",
        "temperature",
        "index",
        "count",
        "connection_type",
        "info",
    ]
    fieldtypes = [
        "uint8_t",
        "uint64_t",
        "uint16_t",
        "uint8_t",
        "uint8_t",
        "uint8_t",
        "uint16_t",
        "uint32_t",
        "int16_t",
    ]
    fielddisplays_by_name: dict[str, str] = {"info": "bitmask", "failure_flags": "bitmask"}
    fieldenums_by_name: dict[str, str] = {}
    fieldunits_by_name: dict[str, str] = {"time_usec": "us", "temperature": "cdegC"}
    native_format = bytearray(b"<QIHHhBBBB")
    orders = [5, 0, 2, 6, 7, 8, 3, 1, 4]
    lengths = [1, 4, 1, 4, 4, 1, 1, 1, 1]
    array_lengths = [0, 4, 0, 4, 4, 0, 0, 0, 0]
    crc_extra = 251
    unpacker = struct.Struct("<Q4IH4H4hBBBB")
    instance_field = "index"
    instance_offset = 42

    def __init__(
        self,
        index: int,
        time_usec: int,
        counter: int,
        count: int,
        connection_type: int,
        info: int,
        failure_flags: Sequence[int],
        error_count: Sequence[int],
        temperature: Sequence[int],
    ) -> None:
        mavlink.MAVLink_message.__init__(self, self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self._instance_field = self.instance_field
        self._instance_offset = self.instance_offset
        self.index, self.time_usec, self.counter, self.count = index, time_usec, counter, count
        self.connection_type, self.info = connection_type, info
        self.failure_flags, self.error_count, self.temperature = failure_flags, error_count, temperature

    def pack(self, mav: mavlink.MAVLink, force_mavlink1: bool = False) -> bytes:
        payload = self.unpacker.pack(
            self.time_usec,
            *self.error_count,
            self.counter,
            *self.failure_flags,
            *self.temperature,
            self.index,
            self.count,
            self.connection_type,
            self.info,
        )
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


class MAVLink_esc_status_message(mavlink.MAVLink_message):
    """ESC status for higher-rate streaming."""

    id = MAVLINK_MSG_ID_ESC_STATUS
    msgname = "ESC_STATUS"
    fieldnames = ["index", "time_usec", "rpm", "voltage", "current"]
    ordered_fieldnames = ["time_usec", "rpm", "voltage", "current", "index"]
    fieldtypes = ["uint8_t", "uint64_t", "int32_t", "float", "float"]
    fielddisplays_by_name: dict[str, str] = {}
    fieldenums_by_name: dict[str, str] = {}
    fieldunits_by_name: dict[str, str] = {"time_usec": "us", "rpm": "rpm", "voltage": "V", "current": "A"}
    native_format = bytearray(b"<QiffB")
    orders = [4, 0, 1, 2, 3]
    lengths = [1, 4, 4, 4, 1]
    array_lengths = [0, 4, 4, 4, 0]
    crc_extra = 10
    unpacker = struct.Struct("<Q4i4f4fB")
    instance_field = "index"
    instance_offset = 56

    def __init__(
        self,
        index: int,
        time_usec: int,
        rpm: Sequence[int],
        voltage: Sequence[float],
        current: Sequence[float],
    ) -> None:
        mavlink.MAVLink_message.__init__(self, self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self._instance_field = self.instance_field
        self._instance_offset = self.instance_offset
        self.index, self.time_usec, self.rpm, self.voltage, self.current = (
            index,
            time_usec,
            rpm,
            voltage,
            current,
        )

    def pack(self, mav: mavlink.MAVLink, force_mavlink1: bool = False) -> bytes:
        payload = self.unpacker.pack(self.time_usec, *self.rpm, *self.voltage, *self.current, self.index)
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


def crc_extra(msgname: str, wire_fields: Sequence[tuple[str, str, int]]) -> int:
    """MAVLink's CRC extra from the name and the wire-ordered (type, name, array length) fields."""
    crc = mavlink.x25crc((msgname + " ").encode())
    for ftype, fname, array_length in wire_fields:
        crc.accumulate((ftype + " ").encode())
        crc.accumulate((fname + " ").encode())
        if array_length:
            crc.accumulate(bytes([array_length]))
    return (crc.crc & 0xFF) ^ (crc.crc >> 8)


def register() -> None:
    """Let pymavlink decoders in this process decode ESC_INFO and ESC_STATUS."""
    mavlink.mavlink_map.setdefault(MAVLINK_MSG_ID_ESC_INFO, MAVLink_esc_info_message)
    mavlink.mavlink_map.setdefault(MAVLINK_MSG_ID_ESC_STATUS, MAVLink_esc_status_message)
