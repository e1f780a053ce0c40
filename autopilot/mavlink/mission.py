"""Mission items on the vehicle's side of the mission protocol: the MAV_MISSION_RESULT values it
answers with. The item itself, the table of accepted items, the mission files
(`obfn_protocol.mission`) and the item's messages (`obfn_protocol.mission_messages`) are shared
with the ground tools.
"""

from __future__ import annotations

from enum import IntEnum

from obfn_protocol.dialect import obfn as mavlink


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
