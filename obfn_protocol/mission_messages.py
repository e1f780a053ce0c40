"""A stored `MissionItem` as the mission protocol's messages and back, for both sides: the vehicle's
server (autopilot/mavlink/mission_protocol.py), the ground station (ground_tools/missions.py) and
the test rigs. MISSION_ITEM_INT carries the item as stored; the deprecated float MISSION_ITEM
carries x and y divided by `xy_scale` of the frame (MAVLink spec, "Mission Protocol").
"""

from __future__ import annotations

import math

from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import MissionItem, xy_scale

MISSION = mavlink.MAV_MISSION_TYPE_MISSION
NOT_INT32 = 2**31  # what a float x/y that does not fit becomes: outside int32, refused by the table


def _item(
    msg: mavlink.MAVLink_mission_item_int_message | mavlink.MAVLink_mission_item_message, x: int, y: int
) -> MissionItem:
    """The stored item from either message's fields, with x and y as stored (degE7 or as given)."""
    return MissionItem(
        msg.command,
        msg.frame,
        msg.param1,
        msg.param2,
        msg.param3,
        msg.param4,
        x,
        y,
        msg.z,
        bool(msg.autocontinue),
    )


def item_from_int(msg: mavlink.MAVLink_mission_item_int_message) -> MissionItem:
    """MISSION_ITEM_INT → the stored item."""
    return _item(msg, msg.x, msg.y)


def _xy_from_float(frame: int, value: float) -> int:
    scaled = value * xy_scale(frame)
    if not math.isfinite(scaled) or not (-(2**31) <= round(scaled) < 2**31):
        return NOT_INT32
    return round(scaled)


def item_from_float(msg: mavlink.MAVLink_mission_item_message) -> MissionItem:
    """The deprecated float MISSION_ITEM → the stored (integer) item; an x or y that is not finite
    or does not fit becomes NOT_INT32, which validation refuses (INVALID_PARAM5_X / 6_Y)."""
    return _item(msg, _xy_from_float(msg.frame, msg.x), _xy_from_float(msg.frame, msg.y))


def item_from_message(msg: mavlink.MAVLink_message) -> MissionItem:
    """MISSION_ITEM_INT or MISSION_ITEM → the stored item."""
    if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT:
        return item_from_int(msg)
    return item_from_float(msg)


def _item_head(
    it: MissionItem, system: int, component: int, seq: int
) -> tuple[int, int, int, int, int, int, int, float, float, float, float]:
    """The fields MISSION_ITEM and MISSION_ITEM_INT share before x, y, z (current = 0), in their
    wire order: the two differ only in x, y (degE7 integers or degrees) and the type's name."""
    return (
        system,
        component,
        seq,
        it.frame,
        it.command,
        0,
        int(it.autocontinue),
        it.param1,
        it.param2,
        it.param3,
        it.param4,
    )


def item_int_message(
    it: MissionItem, system: int, component: int, seq: int, mission_type: int = MISSION
) -> mavlink.MAVLink_mission_item_int_message:
    """The stored item as MISSION_ITEM_INT number `seq` to (system, component)."""
    return mavlink.MAVLink_mission_item_int_message(
        *_item_head(it, system, component, seq), it.x, it.y, it.z, mission_type
    )


def item_float_message(
    it: MissionItem, system: int, component: int, seq: int
) -> mavlink.MAVLink_mission_item_message:
    """The stored item as the deprecated float MISSION_ITEM (for a partner asking with MISSION_REQUEST)."""
    s = xy_scale(it.frame)
    return mavlink.MAVLink_mission_item_message(
        *_item_head(it, system, component, seq), it.x / s, it.y / s, it.z, MISSION
    )
