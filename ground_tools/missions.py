"""Missions, ground side: the spiral builder, the mission protocol client, and mission files.

Items are `obfn_protocol.mission.MissionItem`, the wire record (MISSION_ITEM_INT fields: the
four params float32, x and y int32, z float32), so what is uploaded, downloaded and read from a
file compare field for field.

**Spiral → standard items** (how `autopilot/guidance/mission.py` flies them):
  NAV_WAYPOINT at the entry point (optional; acceptance radius in param2, yaw in param4),
  DO_CHANGE_SPEED param1 = 1 (ground speed) param2 = R·|ω|,
  DO_CHANGE_SPEED param1 = 3 (descent) param2 = the descent rate,
  NAV_LOITER_TURNS param1 = turns, param3 = ±R (MAVLink: positive clockwise seen from above),
  x, y = the centre (metres × 1e4, MAV_FRAME_LOCAL_NED), z = the end depth (metres down).
The vehicle turns at ω = speed / R, descends at the set rate and ends at the end depth; `turns`
is the number the descent takes, so both of its end conditions agree. The paper's spiral
x = 2 sin 0.1t, y = 2 cos 0.1t + 2, z = 0.5144t is centre (0, 2), R = 2, ω = 0.1 rad/s
counter-clockwise, entry at bearing 90° (the point (0, 4)), descent 0.5144 m/s: `paper_spiral()`.
Exact up to float32, which is what MISSION_ITEM_INT carries (0.2 m/s is 0.2 + 3e-9).

**Files** (`obfn_protocol.mission`'s codecs, the vehicle's own). QGC WPL 110 (`.waypoints`,
MAVProxy's `wp save` and QGroundControl's text export):
"QGC WPL 110" then one tab-separated line per item: seq, current, frame, command, param1..4,
x, y, z, autocontinue; '#' lines are comments (MAVProxy writes them). QGroundControl `.plan`:
JSON, {"fileType": "Plan", "mission": {"items": [SimpleItem, ...], ...}, ...}, each SimpleItem
{"autoContinue", "command", "doJumpId", "frame", "params": [7 numbers, null for NaN],
"type": "SimpleItem"}. In both, x and y of a local frame are metres (the float MISSION_ITEM's
convention), of a global frame degrees; MISSION_ITEM_INT scales them by 1e4 and 1e7 (MAVLink
spec); in MAV_FRAME_MISSION they are plain parameters, carried unscaled.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ground_tools.connection import (
    Connection,
    FileFormatError,
    Msg,
    Refused,
    WaitTimeout,
    enum_name,
)
from obfn_protocol import mission as mission_codec
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import MissionFileError, MissionItem, f32, scaled_xy, xy_scale
from obfn_protocol.mission_messages import item_float_message, item_from_int, item_int_message

MISSION = mavlink.MAV_MISSION_TYPE_MISSION
SPEED_GROUND, SPEED_DESCENT = 1, 3  # DO_CHANGE_SPEED param1
COUNT_TIMEOUT_S = 1.5  # no MISSION_REQUEST after MISSION_COUNT: send it again
ITEM_TIMEOUT_S = 2.0  # the vehicle re-requests every 250 ms, 5 times; past that it gave up
REQUEST_TIMEOUT_S = 0.5  # download: per request
TRIES = 4

Progress = Callable[[int, int], None]  # (done, total)


# --- the spiral -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class SpiralSpec:
    """A descending helix about a vertical axis (NED, metres, seconds)."""

    centre_north_m: float
    centre_east_m: float
    radius_m: float
    descent_m_s: float
    end_depth_m: float
    angular_rate_rad_s: float | None = None  # give this or speed_m_s
    speed_m_s: float | None = None  # along the circle, R·|ω|
    clockwise: bool = True  # seen from above
    start_depth_m: float = 0.0
    entry_bearing_deg: float | None = None  # a waypoint on the circle first (None: none)
    entry_acceptance_m: float = 0.05
    yaw_deg: float = math.nan  # heading at the entry (NaN: keep)

    def __post_init__(self) -> None:
        for name in (
            "centre_north_m",
            "centre_east_m",
            "radius_m",
            "descent_m_s",
            "end_depth_m",
            "start_depth_m",
            "entry_acceptance_m",
        ):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"spiral {name} must be finite, got {getattr(self, name)!r}")
        if (self.angular_rate_rad_s is None) == (self.speed_m_s is None):
            raise ValueError("give the spiral's angular rate or its speed, not both")
        rate = self.speed_m_s if self.angular_rate_rad_s is None else self.angular_rate_rad_s
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(
                f"the spiral's angular rate or speed must be positive (set the sense with clockwise), got {rate!r}"
            )
        if not self.radius_m > 0:
            raise ValueError(f"spiral radius must be positive, got {self.radius_m!r}")
        if not self.descent_m_s > 0:
            raise ValueError(f"descent rate must be positive, got {self.descent_m_s!r}")
        if not self.end_depth_m > self.start_depth_m:
            raise ValueError(
                f"end depth {self.end_depth_m} m must be below the start depth {self.start_depth_m} m"
            )
        if self.entry_bearing_deg is not None and not math.isfinite(self.entry_bearing_deg):
            raise ValueError("entry bearing must be finite")

    @property
    def speed(self) -> float:
        return self.speed_m_s if self.speed_m_s is not None else self.radius_m * self.angular_rate_rad_s  # type: ignore[operator]

    @property
    def omega(self) -> float:
        """|ω| in rad/s."""
        return self.speed / self.radius_m

    @property
    def duration_s(self) -> float:
        return (self.end_depth_m - self.start_depth_m) / self.descent_m_s

    @property
    def turns(self) -> float:
        return self.duration_s * self.omega / (2.0 * math.pi)


def paper_spiral(duration_s: float = 200.0) -> SpiralSpec:
    """x = 2 sin 0.1t, y = 2 cos 0.1t + 2, z = 0.5144t for t in [0, duration_s]."""
    return SpiralSpec(
        0.0,
        2.0,
        2.0,
        0.5144,
        0.5144 * duration_s,
        angular_rate_rad_s=0.1,
        clockwise=False,
        entry_bearing_deg=90.0,
        yaw_deg=0.0,
    )


def spiral_items(spec: SpiralSpec) -> tuple[MissionItem, ...]:
    frame = mavlink.MAV_FRAME_LOCAL_NED
    items: list[MissionItem] = []
    if spec.entry_bearing_deg is not None:
        b = math.radians(spec.entry_bearing_deg)
        north = spec.centre_north_m + spec.radius_m * math.cos(b)
        east = spec.centre_east_m + spec.radius_m * math.sin(b)
        items.append(
            MissionItem(
                mavlink.MAV_CMD_NAV_WAYPOINT,
                frame,
                0.0,
                f32(spec.entry_acceptance_m),
                0.0,
                f32(spec.yaw_deg),
                _scaled(north, frame),
                _scaled(east, frame),
                f32(spec.start_depth_m),
            )
        )
    radius = spec.radius_m if spec.clockwise else -spec.radius_m
    items += [
        MissionItem(mavlink.MAV_CMD_DO_CHANGE_SPEED, frame, SPEED_GROUND, f32(spec.speed), -1.0),
        MissionItem(mavlink.MAV_CMD_DO_CHANGE_SPEED, frame, SPEED_DESCENT, f32(spec.descent_m_s), -1.0),
        MissionItem(
            mavlink.MAV_CMD_NAV_LOITER_TURNS,
            frame,
            f32(spec.turns),
            0.0,
            f32(radius),
            0.0,
            _scaled(spec.centre_north_m, frame),
            _scaled(spec.centre_east_m, frame),
            f32(spec.end_depth_m),
        ),
    ]
    return tuple(items)


def _scaled(value: float, frame: int) -> int:
    try:
        return scaled_xy(value, frame)
    except ValueError:
        raise ValueError(
            f"coordinate {value} does not fit MISSION_ITEM_INT in frame {enum_name('MAV_FRAME', frame)}"
        ) from None


# --- showing items --------------------------------------------------------------------------------
def item_as_json(seq: int, it: MissionItem) -> dict:
    s = xy_scale(it.frame)
    return {
        "seq": seq,
        "command": enum_name("MAV_CMD", it.command),
        "frame": enum_name("MAV_FRAME", it.frame),
        "params": [_json_number(p) for p in (it.param1, it.param2, it.param3, it.param4)],
        "x": it.x / s,
        "y": it.y / s,
        "z": _json_number(it.z),
        "autocontinue": it.autocontinue,
    }


def describe_items(items: Sequence[MissionItem]) -> str:
    if not items:
        return "no mission items"
    rows = [
        f"{'seq':>4}  {'command':<28} {'frame':<20} {'param1':>10} {'param2':>10} {'param3':>10} "
        f"{'param4':>8} {'x':>11} {'y':>11} {'z':>10}"
    ]
    for seq, it in enumerate(items):
        s = xy_scale(it.frame)
        cmd = enum_name("MAV_CMD", it.command).removeprefix("MAV_CMD_")
        frame = enum_name("MAV_FRAME", it.frame).removeprefix("MAV_FRAME_")
        rows.append(
            f"{seq:>4}  {cmd:<28} {frame:<20} {it.param1:>10.6g} {it.param2:>10.6g} {it.param3:>10.6g} "
            f"{it.param4:>8.4g} {it.x / s:>11.4f} {it.y / s:>11.4f} {it.z:>10.4f}"
        )
    return "\n".join(rows)


def _json_number(v: float) -> float | None:
    return None if math.isnan(v) else float(np.format_float_positional(np.float32(v), unique=True, trim="-"))


# --- files (obfn_protocol.mission's codecs; errors as FileFormatError, the CLI's BAD_FILE) ----------
def _file_error(exc: MissionFileError) -> FileFormatError:
    return FileFormatError(str(exc))


def to_waypoints(items: Sequence[MissionItem]) -> str:
    """QGC WPL 110 text."""
    return mission_codec.to_wpl(items)


def from_waypoints(text: str, source: str = "<waypoints>") -> tuple[MissionItem, ...]:
    """Items of a QGC WPL 110 file; FileFormatError naming the line (syntax only, see `read_mission`)."""
    try:
        return tuple(item for _, item in mission_codec.parse_wpl(text, source))
    except MissionFileError as exc:
        raise _file_error(exc) from None


def to_plan(items: Sequence[MissionItem], home: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> str:
    """QGroundControl .plan JSON (plan version 1, mission version 2), SimpleItems only."""
    return mission_codec.to_plan(items, home)


def from_plan(text: str, source: str = "<plan>") -> tuple[MissionItem, ...]:
    """Items of a QGroundControl .plan; FileFormatError for anything but SimpleItems."""
    try:
        return tuple(item for _, item in mission_codec.parse_plan(text, source))
    except MissionFileError as exc:
        raise _file_error(exc) from None


def read_mission(path: Path) -> tuple[MissionItem, ...]:
    """A .waypoints (QGC WPL 110) or .plan file, told apart by content, checked as the vehicle
    checks an upload (its item table and limit): FileFormatError naming the line and the field,
    before any vehicle is asked."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise FileFormatError(f"{path}: cannot read: {exc}") from None
    try:
        return mission_codec.read_mission_text(text, str(path))
    except MissionFileError as exc:
        raise _file_error(exc) from None


def write_mission(path: Path, items: Sequence[MissionItem]) -> None:
    """`.plan` → QGroundControl JSON; anything else → QGC WPL 110."""
    text = to_plan(items) if Path(path).suffix == ".plan" else to_waypoints(items)
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise FileFormatError(f"{path}: cannot write: {exc.strerror or exc}") from None


# --- the mission protocol, ground side ------------------------------------------------------------
class MissionClient:
    def __init__(self, conn: Connection) -> None:
        self.conn = conn

    def _for_us(self, m: Msg, kind: str) -> bool:
        return (
            self.conn.is_vehicle_message(m, kind)
            and getattr(m, "target_system", 0) in (0, self.conn.mav.srcSystem)
            and getattr(m, "mission_type", MISSION) == MISSION
        )

    def _refused(self, what: str, result: int, mark: float) -> Refused:
        return Refused(what, enum_name("MAV_MISSION_RESULT", result), self.conn.settle_texts(mark))

    def upload(self, items: Sequence[MissionItem], progress: Progress | None = None) -> None:
        """MISSION_COUNT, then each item the vehicle asks for, until its MISSION_ACK."""
        system, component = self.conn.target
        n = len(items)
        mark = time.monotonic()
        count = mavlink.MAVLink_mission_count_message(system, component, n, MISSION)
        self.conn.send(count)
        sent = -1  # highest item sent
        tries = 1
        last_heard = time.monotonic()
        while True:
            timeout = COUNT_TIMEOUT_S if sent < 0 else ITEM_TIMEOUT_S
            m = self.conn.poll(last_heard + timeout - time.monotonic())
            if m is None:
                if time.monotonic() - last_heard < timeout:
                    continue
                if sent >= 0 or tries >= TRIES:
                    what = "MISSION_ACK" if sent == n - 1 else f"MISSION_REQUEST for item {sent + 1} of {n}"
                    raise WaitTimeout(what, timeout, f"upload of {n} items; {sent + 1} sent")
                tries += 1
                self.conn.send(count)
                last_heard = time.monotonic()
                continue
            kind = m.get_type()
            if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and self._for_us(m, kind):
                last_heard = time.monotonic()
                if not 0 <= m.seq < n:
                    continue
                self.conn.send(self._item_message(items[m.seq], m.seq, kind == "MISSION_REQUEST"))
                if m.seq > sent:
                    sent = m.seq
                    if progress is not None:
                        progress(sent + 1, n)
            elif kind == "MISSION_ACK" and self._for_us(m, kind):
                if m.type != mavlink.MAV_MISSION_ACCEPTED:
                    at = f" at item {sent}" if 0 <= sent < n else ""
                    raise self._refused(f"mission upload ({n} items){at}", m.type, mark)
                if n and sent < n - 1:  # an ACK before the last item was asked for: not ours
                    continue
                if progress is not None and n == 0:
                    progress(0, 0)
                return

    def _item_message(self, it: MissionItem, seq: int, as_float: bool) -> Msg:
        """MISSION_ITEM_INT, or the float MISSION_ITEM for a vehicle that asks with the deprecated
        MISSION_REQUEST."""
        system, component = self.conn.target
        return (item_float_message if as_float else item_int_message)(it, system, component, seq)

    def _request(self, message: Msg, match: Callable[[Msg], bool], what: str, mark: float) -> Msg:
        for _ in range(TRIES):
            self.conn.send(message)
            try:
                m = self.conn.wait(
                    lambda m: match(m) or self._for_us(m, "MISSION_ACK"), REQUEST_TIMEOUT_S, what
                )
            except WaitTimeout:
                continue
            if m.get_type() == "MISSION_ACK" and not match(m):
                raise self._refused(what.replace("MISSION_", "mission ", 1), m.type, mark)
            return m
        raise WaitTimeout(what, REQUEST_TIMEOUT_S * TRIES, f"asked {TRIES} times")

    def download(self, progress: Progress | None = None) -> tuple[MissionItem, ...]:
        """MISSION_REQUEST_LIST → MISSION_COUNT; MISSION_REQUEST_INT for each; MISSION_ACK."""
        system, component = self.conn.target
        mark = time.monotonic()
        count = self._request(
            mavlink.MAVLink_mission_request_list_message(system, component, MISSION),
            lambda m: self._for_us(m, "MISSION_COUNT"),
            "MISSION_COUNT",
            mark,
        ).count
        items: list[MissionItem] = []
        for seq in range(count):
            m = self._request(
                mavlink.MAVLink_mission_request_int_message(system, component, seq, MISSION),
                lambda m, s=seq: self._for_us(m, "MISSION_ITEM_INT") and m.seq == s,
                f"MISSION_ITEM_INT {seq} of {count}",
                mark,
            )
            items.append(item_from_int(m))
            if progress is not None:
                progress(seq + 1, count)
        self.conn.send(
            mavlink.MAVLink_mission_ack_message(system, component, mavlink.MAV_MISSION_ACCEPTED, MISSION)
        )
        return tuple(items)

    def clear(self) -> None:
        system, component = self.conn.target
        mark = time.monotonic()
        ack = self._request(
            mavlink.MAVLink_mission_clear_all_message(system, component, MISSION),
            lambda m: self._for_us(m, "MISSION_ACK"),
            "MISSION_ACK for MISSION_CLEAR_ALL",
            mark,
        )
        if ack.type != mavlink.MAV_MISSION_ACCEPTED:
            raise self._refused("mission clear", ack.type, mark)


def same_items(a: Sequence[MissionItem], b: Sequence[MissionItem]) -> bool:
    """Item for item, NaN equal to NaN (MissionItem.same_as)."""
    return len(a) == len(b) and all(x.same_as(y) for x, y in zip(a, b))
