"""Mission items, the table of what this vehicle accepts, and the mission files (WPL, .plan).

Both the vehicle (it stores, flies and loads missions) and the ground tools (they build, upload,
download, save and check them) use this module, so a file means the same on both sides.

Items are kept as MISSION_ITEM_INT carries them, so a download returns exactly what was uploaded:
command, frame, the four float params (float32 on the wire), x and y as int32, z as float32. In
local frames x and y are metres × 1e4 (north, east; MAV_FRAME_LOCAL_NED), in global ones degrees
× 1e7, and in MAV_FRAME_MISSION plain parameters carried unscaled (MAVLink spec); z is metres down
(design guide, wire conventions).

Validation is a table: for each supported command, the frames it may use and a range for each of
its seven parameters. NaN is refused except where the MAVLink spec gives it a meaning (the yaw of
a waypoint or loiter: "keep the current heading"); unused parameters may be anything finite or NaN.
A refused item gets the specific MAV_MISSION_RESULT (INVALID_PARAMn, UNSUPPORTED_FRAME, ...).

**Files.** QGC WPL 110 (`.waypoints`, MAVProxy's `wp save` and QGroundControl's text export):
"QGC WPL 110" then one tab-separated line per item: seq, current, frame, command, param1..4, x, y,
z, autocontinue; blank and '#' lines are skipped (MAVProxy writes a comment). QGroundControl
`.plan`: JSON, {"fileType": "Plan", "mission": {"items": [SimpleItem, ...], ...}, ...}, each
SimpleItem {"autoContinue", "command", "doJumpId", "frame", "params": [7 numbers, null for NaN],
"type": "SimpleItem"}. In both, x and y of a local frame are metres (the float MISSION_ITEM's
convention), of a global frame degrees. Numbers are written as the shortest text that reads back to
the same float32 (x, y exactly through the scale and back), so a file reloads to identical items.
`parse_wpl` / `parse_plan` read the syntax (`MissionFileError`, a ValueError naming the line or
item and the field); `check_items` applies the table and the vehicle's item limit, naming the line
and the field; `read_mission_text` does both, as the vehicle does when it loads a file and the
ground station does before it talks to a vehicle.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from obfn_protocol.dialect import obfn as mavlink

MAX_MISSION_ITEMS = 2000
MAX_DEPTH_M = 11000.0  # Challenger Deep; below that a z is a typo
MAX_SPEED_M_S = 5.0
WPL_HEADER = "QGC WPL 110"
LOCAL_XY_SCALE = 1e4  # local frames: x, y in metres × 1e4 in MISSION_ITEM_INT
GLOBAL_XY_SCALE = 1e7  # global frames: degrees × 1e7
LOCAL_FRAMES = frozenset(
    {
        mavlink.MAV_FRAME_LOCAL_NED,
        mavlink.MAV_FRAME_LOCAL_ENU,
        mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
        mavlink.MAV_FRAME_BODY_NED,
        mavlink.MAV_FRAME_BODY_OFFSET_NED,
        mavlink.MAV_FRAME_BODY_FRD,
        mavlink.MAV_FRAME_LOCAL_FRD,
        mavlink.MAV_FRAME_LOCAL_FLU,
    }
)
FIELD_NAMES = ("param1", "param2", "param3", "param4", "x", "y", "z")  # MAV_MISSION_INVALID_PARAM1..7


class MissionFileError(ValueError):
    """A mission file that cannot be used; the message names the file, the line or item, the field."""


def f32(value: float) -> float:
    """What a float32 field carries for `value`."""
    return float(np.float32(value))


def xy_scale(frame: int) -> float:
    """MISSION_ITEM_INT x/y per file or float unit: metres × 1e4 (local), degrees × 1e7 (global),
    1 in MAV_FRAME_MISSION (the mission protocol's "not a coordinate frame")."""
    if frame in LOCAL_FRAMES:
        return LOCAL_XY_SCALE
    return 1.0 if frame == mavlink.MAV_FRAME_MISSION else GLOBAL_XY_SCALE


def scaled_xy(value: float, frame: int) -> int:
    """A file's (or float MISSION_ITEM's) x or y as MISSION_ITEM_INT's int32; ValueError if it does
    not fit."""
    scaled = value * xy_scale(frame)
    if not (math.isfinite(scaled) and -(2**31) <= round(scaled) < 2**31):
        raise ValueError(f"coordinate {value} does not fit MISSION_ITEM_INT in frame {frame}")
    return round(scaled)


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


def invalid_param(index: int) -> int:
    """MAV_MISSION_INVALID_PARAM1 .. _PARAM7 for param 1..7 (5 = x, 6 = y, 7 = z)."""
    return mavlink.MAV_MISSION_INVALID_PARAM1 + index - 1


def refusal_text(item: MissionItem, result: int) -> str:
    """What `validate`'s result means for `item`, naming the field and its value."""
    name = mavlink.enums["MAV_MISSION_RESULT"][result].name
    invalid = result - mavlink.MAV_MISSION_INVALID_PARAM1
    if 0 <= invalid < len(FIELD_NAMES):
        s = xy_scale(item.frame) if invalid in (4, 5) else 1.0
        value = item.params[invalid] / s
        rule = COMMAND_RULES[item.command].params[invalid]
        allowed = f"[{rule.lo / s:g}, {rule.hi / s:g}]" + (" or NaN" if rule.nan_ok else "")
        if item.command == mavlink.MAV_CMD_DO_CHANGE_SPEED and invalid == 0 and rule.accepts(value):
            allowed = "an integer speed type 0..3"
        return f"{FIELD_NAMES[invalid]} = {value:g} not allowed (must be {allowed}) ({name})"
    if result == mavlink.MAV_MISSION_UNSUPPORTED:
        return f"command {item.command} is not supported ({name})"
    if result == mavlink.MAV_MISSION_UNSUPPORTED_FRAME:
        return f"frame {item.frame} is not supported for command {item.command} ({name})"
    return name


def check_items(
    entries: Sequence[tuple[str, MissionItem]], source: str = "<mission>"
) -> tuple[MissionItem, ...]:
    """The items of (where, item) pairs, all accepted by the table and within the vehicle's limit;
    MissionFileError naming the first refused item's place and field."""
    if len(entries) > MAX_MISSION_ITEMS:
        raise MissionFileError(
            f"{source}: {len(entries)} items, more than the {MAX_MISSION_ITEMS} this vehicle stores"
        )
    for where, item in entries:
        result = validate(item)
        if result != mavlink.MAV_MISSION_ACCEPTED:
            raise MissionFileError(f"{where}: item refused: {refusal_text(item, result)}")
    return tuple(item for _, item in entries)


# --- QGC WPL 110 ---------------------------------------------------------------------------------
def _text32(v: float) -> str:
    """Shortest text that reads back to the same float32 ('nan' for NaN)."""
    return "nan" if math.isnan(v) else np.format_float_positional(np.float32(v), unique=True, trim="-")


def _item_from_floats(
    where: str, frame: int, command: int, p: Sequence[float], autocontinue: bool
) -> MissionItem:
    s = xy_scale(frame)
    if not (math.isfinite(p[4] * s) and math.isfinite(p[5] * s)):  # NaN, or 1e308 m × 1e4 overflows
        raise MissionFileError(f"{where}: x and y must be finite, got x = {p[4]!r}, y = {p[5]!r}")
    try:
        x, y = scaled_xy(p[4], frame), scaled_xy(p[5], frame)
    except ValueError as exc:
        raise MissionFileError(f"{where}: {exc}") from None
    return MissionItem(command, frame, *(f32(v) for v in p[:4]), x, y, f32(p[6]), autocontinue)


def to_wpl(items: Sequence[MissionItem]) -> str:
    """QGC WPL 110 text."""
    lines = [WPL_HEADER]
    for seq, it in enumerate(items):
        s = xy_scale(it.frame)
        cols = [
            str(seq),
            "0",
            str(it.frame),
            str(it.command),
            *(_text32(p) for p in (it.param1, it.param2, it.param3, it.param4)),
            repr(it.x / s),
            repr(it.y / s),
            _text32(it.z),
            str(int(it.autocontinue)),
        ]
        lines.append("\t".join(cols))
    return "\n".join(lines) + "\n"


def parse_wpl(text: str, source: str = "<waypoints>") -> list[tuple[str, MissionItem]]:
    """(where, item) for each item line of a QGC WPL 110 file ("SOURCE line N"); MissionFileError
    naming the line for bad syntax. The header is the first line that is not blank or a comment."""
    numbered = [
        (n, ln)
        for n, ln in enumerate(text.splitlines(), start=1)
        if ln.strip() and not ln.lstrip().startswith("#")
    ]
    if not numbered or numbered[0][1].strip() != WPL_HEADER:
        raise MissionFileError(f"{source}: not a mission file (the first line must be {WPL_HEADER!r})")
    out: list[tuple[str, MissionItem]] = []
    for n, line in numbered[1:]:
        where = f"{source} line {n}"
        cols = line.split()
        if len(cols) != 12:
            raise MissionFileError(f"{where}: expected 12 columns (tab-separated), got {len(cols)}")
        try:
            seq, frame, command, autocontinue = int(cols[0]), int(cols[2]), int(cols[3]), int(cols[11])
            p = [float(c) for c in cols[4:11]]
        except ValueError:
            raise MissionFileError(f"{where}: a column is not a number") from None
        if seq != len(out):
            raise MissionFileError(f"{where}: item number {seq}, expected {len(out)}")
        out.append((where, _item_from_floats(where, frame, command, p, bool(autocontinue))))
    return out


# --- QGroundControl .plan ------------------------------------------------------------------------
def _json_number(v: float) -> float | None:
    return None if math.isnan(v) else float(np.format_float_positional(np.float32(v), unique=True, trim="-"))


def to_plan(items: Sequence[MissionItem], home: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> str:
    """QGroundControl .plan JSON (plan version 1, mission version 2), SimpleItems only."""
    out = []
    for seq, it in enumerate(items):
        s = xy_scale(it.frame)
        params = [_json_number(p) for p in (it.param1, it.param2, it.param3, it.param4)]
        params += [it.x / s, it.y / s, _json_number(it.z)]
        out.append(
            {
                "autoContinue": it.autocontinue,
                "command": it.command,
                "doJumpId": seq + 1,
                "frame": it.frame,
                "params": params,
                "type": "SimpleItem",
            }
        )
    plan = {
        "fileType": "Plan",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "groundStation": "obfn-gcs",
        "mission": {
            "cruiseSpeed": 0.5,
            "firmwareType": mavlink.MAV_AUTOPILOT_GENERIC,
            "globalPlanAltitudeMode": 1,
            "hoverSpeed": 0.5,
            "items": out,
            "plannedHomePosition": list(home),
            "vehicleType": mavlink.MAV_TYPE_SUBMARINE,
            "version": 2,
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }
    return json.dumps(plan, indent=4) + "\n"


def parse_plan(text: str, source: str = "<plan>") -> list[tuple[str, MissionItem]]:
    """(where, item) for each item of a QGroundControl .plan ("SOURCE mission item K");
    MissionFileError for bad syntax or anything but SimpleItems."""
    try:
        plan = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MissionFileError(f"{source}: not JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(plan, dict) or plan.get("fileType") != "Plan":
        raise MissionFileError(f'{source}: not a QGroundControl plan (fileType must be "Plan")')
    mission = plan.get("mission")
    if not isinstance(mission, dict) or not isinstance(mission.get("items"), list):
        raise MissionFileError(f"{source}: no mission.items list")
    out: list[tuple[str, MissionItem]] = []
    for k, entry in enumerate(mission["items"]):
        where = f"{source} mission item {k + 1}"
        if not isinstance(entry, dict):
            raise MissionFileError(f"{where}: not an object")
        if entry.get("type") != "SimpleItem":
            raise MissionFileError(
                f"{where}: type {entry.get('type')!r}; only SimpleItem is supported "
                "(a survey or other complex item must be converted to plain items first)"
            )
        params = entry.get("params")
        if not isinstance(params, list) or len(params) != 7:
            raise MissionFileError(f"{where}: params must be a list of 7 numbers")
        try:
            p = [math.nan if v is None else float(v) for v in params]
            frame, command = int(entry["frame"]), int(entry["command"])
        except (KeyError, TypeError, ValueError):
            raise MissionFileError(f"{where}: frame, command and params must be numbers") from None
        out.append(
            (where, _item_from_floats(where, frame, command, p, bool(entry.get("autoContinue", True))))
        )
    return out


def parse_mission_text(text: str, source: str = "<mission>") -> list[tuple[str, MissionItem]]:
    """A .plan (JSON) or QGC WPL 110 text, told apart by content."""
    return parse_plan(text, source) if text.lstrip().startswith("{") else parse_wpl(text, source)


def read_mission_text(text: str, source: str = "<mission>") -> tuple[MissionItem, ...]:
    """Parse and check a whole mission file (syntax, the table, the item limit): what the vehicle
    would accept, or MissionFileError naming the line and field."""
    return check_items(parse_mission_text(text, source), source)


def from_wpl(text: str, source: str = "<mission>") -> tuple[MissionItem, ...]:
    """Parse and check a whole WPL 110 file; MissionFileError naming the line if any part is bad."""
    return check_items(parse_wpl(text, source), source)
