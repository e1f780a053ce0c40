"""The mission item's messages, one codec for the vehicle, the ground station and the rigs
(obfn_protocol.mission_messages): MISSION_ITEM_INT and the float MISSION_ITEM round-trip the
stored item in local, global and mission frames; an x that does not fit int32 is refused."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import MissionItem, validate
from obfn_protocol.mission_messages import NOT_INT32, item_float_message, item_from_message, item_int_message

ITEMS = (
    MissionItem(
        mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_FRAME_LOCAL_NED, 0, 0.5, 0, math.nan, 12345, -67890, 3.5
    ),
    MissionItem(
        mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_FRAME_GLOBAL_INT, 0, 0.5, 0, 0.0, 473977418, 85455939, 10
    ),
    MissionItem(mavlink.MAV_CMD_DO_CHANGE_SPEED, mavlink.MAV_FRAME_MISSION, 1, 0.25, -1, 0, 0, 0, 0, False),
)


def _wire(msg):
    """The message packed and parsed again, as the other side reads it."""
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    return mav.decode(bytearray(msg.pack(mav)))


@pytest.mark.parametrize("item", ITEMS, ids=["local", "global", "mission"])
@pytest.mark.parametrize("build", [item_int_message, item_float_message], ids=["int", "float"])
def test_an_item_survives_its_message(item: MissionItem, build) -> None:
    m = _wire(build(item, 1, 1, 4))
    assert (m.target_system, m.target_component, m.seq) == (1, 1, 4)
    got = item_from_message(m)
    if build is item_float_message and item.frame == mavlink.MAV_FRAME_GLOBAL_INT:
        # degrees in a float32: 47.4° to its 24-bit mantissa, ~4e-6° (40 units of 1e-7°), why
        # MISSION_ITEM_INT exists; the rest of the item is exact
        assert abs(got.x - item.x) <= 40 and abs(got.y - item.y) <= 10
        got = replace(got, x=item.x, y=item.y)
    assert got.same_as(item)


def test_a_float_x_that_does_not_fit_int32_is_refused() -> None:
    item = MissionItem(mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_FRAME_LOCAL_NED, x=0, y=0, z=1.0)
    m = _wire(item_float_message(item, 1, 1, 0))
    m.x = 1e9  # 1e13 after the local scale
    got = item_from_message(m)
    assert got.x == NOT_INT32 and validate(got) == mavlink.MAV_MISSION_INVALID_PARAM5_X
