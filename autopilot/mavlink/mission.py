"""Mission items, their validation table, and the mission file (QGC WPL 110 text).

Items are kept as MISSION_ITEM_INT carries them, so a download returns exactly what was uploaded:
command, frame, the four float params, x and y as int32, z as float. In MAV_FRAME_LOCAL_NED x and
y are metres × 1e4 (north, east) and z is metres down (design guide, wire conventions).

Validation is a table: for each supported command, the frames it may use and a range for each of
its seven parameters. NaN is refused except where the MAVLink spec gives it a meaning (the yaw of
a waypoint or loiter: "keep the current heading"); unused parameters may be anything finite or NaN.
A refused item gets the specific MAV_MISSION_RESULT (INVALID_PARAMn, UNSUPPORTED_FRAME, ...).

The file is QGC WPL 110 (MAVProxy's and QGroundControl's "waypoints" format): one tab-separated
line per item (seq, current, frame, command, p1..p4, x, y, z, autocontinue), x and y written in
metres for local frames. Every number is written with Python's shortest round-trip repr and x, y
are exact through /1e4 and back, so the file reloads to identical items.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

MAX_MISSION_ITEMS = 2000
MAX_DEPTH_M = 11000.0  # Challenger Deep; below that a z is a typo
MAX_SPEED_M_S = 5.0
WPL_HEADER = "QGC WPL 110"
LOCAL_XY_SCALE = 1e4  # MAV_FRAME_LOCAL_NED: x, y in metres × 1e4 in MISSION_ITEM_INT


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


def invalid_param(index: int) -> int:
    """MAV_MISSION_INVALID_PARAM1 .. _PARAM7 for param 1..7 (5 = x, 6 = y, 7 = z)."""
    return mavlink.MAV_MISSION_INVALID_PARAM1 + index - 1


@dataclass(frozen=True)
class MissionItem:
    """One stored item, as MISSION_ITEM_INT fields (seq is its index in the mission tuple)."""

    command: int
    frame: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    autocontinue: bool = True

    @property
    def params(self) -> tuple[float, float, float, float, float, float, float]:
        return (self.param1, self.param2, self.param3, self.param4, float(self.x), float(self.y), self.z)

    def same_as(self, other: MissionItem) -> bool:
        """Equality that treats NaN as equal to NaN (a yaw of NaN round-trips as NaN)."""
        return (self.command, self.frame, self.x, self.y, self.autocontinue) == (
            other.command,
            other.frame,
            other.x,
            other.y,
            other.autocontinue,
        ) and all(
            a == b or (math.isnan(a) and math.isnan(b))
            for a, b in zip(
                (self.param1, self.param2, self.param3, self.param4, self.z),
                (other.param1, other.param2, other.param3, other.param4, other.z),
            )
        )

    def north_east_down_m(self) -> tuple[float, float, float]:
        """Position of a MAV_FRAME_LOCAL_NED item in metres."""
        return self.x / LOCAL_XY_SCALE, self.y / LOCAL_XY_SCALE, self.z


@dataclass(frozen=True)
class Range:
    lo: float = -math.inf
    hi: float = math.inf
    nan_ok: bool = False

    def accepts(self, value: float) -> bool:
        if math.isnan(value):
            return self.nan_ok
        return self.lo <= value <= self.hi and math.isfinite(value)


UNUSED = Range(nan_ok=True)
YAW_DEG = Range(-360.0, 360.0, nan_ok=True)  # NaN: keep the current heading (MAVLink spec)
DEPTH = Range(-1.0, MAX_DEPTH_M)  # z metres down; a little above the surface allowed
XY = Range(-(2**31), 2**31 - 1)  # int32: ±214 km in a local frame
RADIUS = Range(-1000.0, 1000.0)  # sign = turn direction (negative counter-clockwise)


@dataclass(frozen=True)
class CommandRule:
    frames: frozenset[int]
    params: tuple[Range, Range, Range, Range, Range, Range, Range]


_POSITION = frozenset({mavlink.MAV_FRAME_LOCAL_NED})
_NO_POSITION = frozenset({mavlink.MAV_FRAME_MISSION, mavlink.MAV_FRAME_LOCAL_NED})

# Per command: allowed frames and param1..4, x, y, z ranges (MAVLink MAV_CMD definitions).
COMMAND_RULES: dict[int, CommandRule] = {
    # hold time s, acceptance radius m, pass radius m, yaw deg
    mavlink.MAV_CMD_NAV_WAYPOINT: CommandRule(
        _POSITION, (Range(0.0, 3600.0), Range(0.0, 1000.0), Range(-1000.0, 1000.0), YAW_DEG, XY, XY, DEPTH)
    ),
    # -, -, radius m, yaw deg
    mavlink.MAV_CMD_NAV_LOITER_UNLIM: CommandRule(
        _POSITION, (UNUSED, UNUSED, RADIUS, YAW_DEG, XY, XY, DEPTH)
    ),
    # turns, heading required 0/1, radius m, xtrack; centre x, y; z = depth at the end (a helix)
    mavlink.MAV_CMD_NAV_LOITER_TURNS: CommandRule(
        _POSITION, (Range(0.0, 10000.0), Range(0.0, 1.0), RADIUS, UNUSED, XY, XY, DEPTH)
    ),
    # time s, heading required 0/1, radius m, xtrack
    mavlink.MAV_CMD_NAV_LOITER_TIME: CommandRule(
        _POSITION, (Range(0.0, 86400.0), Range(0.0, 1.0), RADIUS, UNUSED, XY, XY, DEPTH)
    ),
    # speed type (0 air, 1 ground, 2 climb, 3 descent), speed m/s (-1 no change, -2 default), throttle %
    mavlink.MAV_CMD_DO_CHANGE_SPEED: CommandRule(
        _NO_POSITION,
        (
            Range(0.0, 3.0),
            Range(-2.0, MAX_SPEED_M_S),
            Range(-2.0, 100.0, nan_ok=True),
            UNUSED,
            UNUSED,
            UNUSED,
            UNUSED,
        ),
    ),
}


def validate(item: MissionItem) -> int:
    """MAV_MISSION_ACCEPTED, or the specific MAV_MISSION_RESULT that refuses the item."""
    rule = COMMAND_RULES.get(item.command)
    if rule is None:
        return mavlink.MAV_MISSION_UNSUPPORTED
    if item.frame not in rule.frames:
        return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    for index, (value, allowed) in enumerate(zip(item.params, rule.params), start=1):
        if not allowed.accepts(value):
            return invalid_param(index)
    if item.command == mavlink.MAV_CMD_DO_CHANGE_SPEED and item.param1 != math.floor(item.param1):
        return invalid_param(1)
    return mavlink.MAV_MISSION_ACCEPTED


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


def _xy_scale(frame: int) -> float:
    """MISSION_ITEM_INT's x/y scale: metres x 1e4 in local frames, degrees x 1e7 in global ones,
    and unscaled params 5/6 in MAV_FRAME_MISSION (the mission protocol's "not a coordinate frame")."""
    if frame == mavlink.MAV_FRAME_LOCAL_NED:
        return LOCAL_XY_SCALE
    return 1.0 if frame == mavlink.MAV_FRAME_MISSION else 1e7


def to_wpl(items: tuple[MissionItem, ...]) -> str:
    lines = [WPL_HEADER]
    for seq, it in enumerate(items):
        s = _xy_scale(it.frame)
        fields = (
            seq,
            0,
            it.frame,
            it.command,
            it.param1,
            it.param2,
            it.param3,
            it.param4,
            it.x / s,
            it.y / s,
            it.z,
            int(it.autocontinue),
        )
        lines.append("\t".join(repr(f) if isinstance(f, float) else str(f) for f in fields))
    return "\n".join(lines) + "\n"


def from_wpl(text: str, source: str = "<mission>") -> tuple[MissionItem, ...]:
    """Parse and validate a whole WPL 110 file; ValueError naming the line if any part is bad.
    Blank lines and '#' comment lines (MAVProxy writes one) are skipped."""
    numbered = [
        (n, ln)
        for n, ln in enumerate(text.splitlines(), start=1)
        if ln.strip() and not ln.lstrip().startswith("#")
    ]
    lines = [ln for _, ln in numbered]
    if not lines or lines[0].strip() != WPL_HEADER:
        raise ValueError(f"{source}: not a mission file (first line must be {WPL_HEADER!r})")
    if len(lines) - 1 > MAX_MISSION_ITEMS:
        raise ValueError(
            f"{source}: {len(lines) - 1} items, more than the {MAX_MISSION_ITEMS} this vehicle stores"
        )
    items = [MissionItem(0, 0)] * (len(lines) - 1)
    for k, (n, line) in enumerate(numbered[1:]):
        cols = line.split()
        if len(cols) != 12:
            raise ValueError(f"{source} line {n}: expected 12 columns, got {len(cols)}")
        try:
            seq, frame, command, autocontinue = int(cols[0]), int(cols[2]), int(cols[3]), int(cols[11])
            p = [float(c) for c in cols[4:11]]
        except ValueError:
            raise ValueError(f"{source} line {n}: a column is not a number") from None
        if seq != k:
            raise ValueError(f"{source} line {n}: sequence {seq}, expected {k}")
        s = _xy_scale(frame)
        if not (math.isfinite(p[4] * s) and math.isfinite(p[5] * s)):  # 1e308 m × 1e4 overflows round()
            raise ValueError(f"{source} line {n}: x and y must be finite")
        f32 = [float(np.float32(v)) for v in (p[0], p[1], p[2], p[3], p[6])]  # what the wire carries
        item = MissionItem(
            command, frame, *f32[:4], round(p[4] * s), round(p[5] * s), f32[4], bool(autocontinue)
        )
        result = validate(item)
        if result != mavlink.MAV_MISSION_ACCEPTED:
            raise ValueError(
                f"{source} line {n}: item refused ({mavlink.enums['MAV_MISSION_RESULT'][result].name})"
            )
        items[seq] = item
    return tuple(items)
