"""`obfn_protocol.datagram_reader`: plain MAVLink 2 datagrams read by the dialect's own tables give
exactly what pymavlink's parser gives; anything else is left to pymavlink (None)."""

from __future__ import annotations

import math

import pytest

from obfn_protocol.datagram_reader import DatagramReader
from obfn_protocol.dialect import obfn as mavlink

NAN = math.nan
TYPES = (
    mavlink.MAVLink_hil_sensor_message,
    mavlink.MAVLink_odometry_message,
    mavlink.MAVLink_vision_position_estimate_message,
    mavlink.MAVLink_timesync_message,
)


def _frame(sign: bool = False) -> tuple[bytes, list]:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_IMU)
    if sign:
        mav.signing.secret_key = bytes(range(32))
        mav.signing.sign_outgoing = True
    msgs = [
        mav.hil_sensor_encode(
            123456, 0.1, 0.2, -9.81, 0.01, 0.02, 0.03, 0.2, 0.1, 0.4, 1013.25, 0, 0, 0, 0x3F
        ),
        mav.odometry_encode(
            123456,
            1,
            12,
            NAN,
            NAN,
            NAN,
            [NAN] * 4,
            0.5,
            0.1,
            0.0,
            NAN,
            NAN,
            NAN,
            [NAN] * 21,
            [NAN] * 21,
            0,
            0,
            100,
        ),
        mav.vision_position_estimate_encode(123400, 1.0, 2.0, 3.0, NAN, NAN, NAN, [0.01] + [0.0] * 20),
        mav.timesync_encode(0, 123456000),  # tc1 = 0: MAVLink 2 trims the payload's trailing zeros
    ]
    return b"".join(m.pack(mav) for m in msgs), msgs


def _same(a, b) -> bool:
    return str(a) == str(b)  # NaN == NaN, lists element by element


def test_a_plain_datagram_reads_as_pymavlink_parses_it_field_for_field() -> None:
    data, _ = _frame()
    parser = mavlink.MAVLink(None)
    expected = parser.parse_buffer(data)
    got = DatagramReader(mavlink, TYPES).read(data)
    assert got is not None and len(got) == len(expected) == 4
    for (msgid, fields), m in zip(got, expected, strict=True):
        assert msgid == m.get_msgId()
        for name in m.get_fieldnames():
            assert _same(getattr(fields, name), getattr(m, name)), (m.get_type(), name)


def _flip(data: bytes, at: int) -> bytes:
    return data[:at] + bytes((data[at] ^ 0x01,)) + data[at + 1 :]


@pytest.mark.parametrize(
    "bad",
    [
        pytest.param(lambda d: _flip(d, 20), id="a payload bit flipped (checksum)"),
        pytest.param(lambda d: _flip(d, len(d) - 1), id="a checksum bit flipped"),
        pytest.param(lambda d: d[:-3], id="truncated"),
        pytest.param(lambda d: b"\x00garbage" + d, id="garbage before"),
        pytest.param(lambda d: d + b"\xfd\x01", id="a cut-off frame after"),
        pytest.param(lambda d: _frame(sign=True)[0], id="signed"),
    ],
)
def test_anything_but_a_plain_datagram_is_left_to_pymavlink(bad) -> None:
    data, _ = _frame()
    assert DatagramReader(mavlink, TYPES).read(bad(data)) is None


def test_a_message_of_another_type_is_left_to_pymavlink() -> None:
    data, _ = _frame()
    mav = mavlink.MAVLink(None)
    heartbeat = mav.heartbeat_encode(0, 0, 0, 0, 0).pack(mav)
    reader = DatagramReader(mavlink, TYPES)
    assert reader.read(data + heartbeat) is None
    assert reader.read(data) is not None
