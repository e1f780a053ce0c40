"""Mission items on the vehicle's side of the mission protocol: the MAV_MISSION_RESULT values it
answers with and the conversion of received MISSION_ITEM_INT / MISSION_ITEM messages to the stored
item. The item itself, the table of accepted items and the mission files are
`obfn_protocol.mission`'s, shared with the ground tools.
"""

from __future__ import annotations

import math
from enum import IntEnum

from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import LOCAL_XY_SCALE, MissionItem


class MissionResult(IntEnum):
    """MAV_MISSION_RESULT values this vehicle answers with."""

    ACCEPTED = mavlink.MAV_MISSION_ACCEPTED
    ERROR = mavlink.MAV_MISSION_ERROR
    UNSUPPORTED_FRAME = mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    UNSUPPORTED = mavlink.MAV_MISSION_UNSUPPORTED
    NO_SPACE = mavlink.MAV_MISSION_NO_SPACE
    INVALID = mavlink.MAV_MISSION_INVALID
    INVALID_PARAM1 = mavlink.MAV_MISSION_INVALID_PARAM1
    INVALID_SEQUENCE = mavlink.MAV_MISSION_INVALID_SEQUENCE
    DENIED = mavlink.MAV_MISSION_DENIED
    OPERATION_CANCELLED = mavlink.MAV_MISSION_OPERATION_CANCELLED


def from_item_int(msg: mavlink.MAVLink_mission_item_int_message) -> MissionItem:
    return MissionItem(
        msg.command,
        msg.frame,
        msg.param1,
        msg.param2,
        msg.param3,
        msg.param4,
        msg.x,
        msg.y,
        msg.z,
        bool(msg.autocontinue),
    )


def _xy_from_float(frame: int, value: float) -> int:
    """MISSION_ITEM (float) x/y to MISSION_ITEM_INT's int32: metres × 1e4 in local frames, deg × 1e7
    in global ones. A value that is not finite or does not fit gives 2**31, outside int32, which
    the table refuses (INVALID_PARAM5_X / 6_Y)."""
    scale = LOCAL_XY_SCALE if frame in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_MISSION) else 1e7
    scaled = value * scale
    if not math.isfinite(scaled) or not (-(2**31) <= round(scaled) < 2**31):
        return 2**31
    return round(scaled)


def from_item_float(msg: mavlink.MAVLink_mission_item_message) -> MissionItem:
    """The deprecated float MISSION_ITEM, converted to the integer form that is stored."""
    return MissionItem(
        msg.command,
        msg.frame,
        msg.param1,
        msg.param2,
        msg.param3,
        msg.param4,
        _xy_from_float(msg.frame, msg.x),
        _xy_from_float(msg.frame, msg.y),
        msg.z,
        bool(msg.autocontinue),
    )
