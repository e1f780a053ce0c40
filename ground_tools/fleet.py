"""Many vehicles on one link (`obfn-gcs fleet status|upload|start|inject`).

Every vehicle of `obfn-sil up --count N` sends to the default ground-station port, so one udpin
link hears the fleet; pymavlink's UDP server answers every peer it has heard, and every command
carries its target system, so one link talks to each vehicle in turn. `Fleet` keeps each
vehicle's last HEARTBEAT and LOCAL_POSITION_NED and points the shared link's GroundStation at one
system at a time (`station(system)`): the mission, command and fault clients are the single
vehicle's, unchanged.

A fleet plan is a CSV with columns target_x, target_y, target_z (NED metres, z down; one row per
node, further columns ignored), the targets file of `obfn-sil fleet`: row k goes to the k-th
vehicle in system-id order, as the paper's spiral (radius 2 m, 0.1 rad/s, 0.5144 m/s down)
about the target's vertical, down to the target's depth.
"""

from __future__ import annotations

import csv
import time
from dataclasses import dataclass, replace
from pathlib import Path

from ground_tools.connection import DEFAULT_URL, Connection, FileFormatError, NoVehicle, VehicleInfo
from ground_tools.missions import SpiralSpec, paper_spiral, spiral_items
from ground_tools.station import GroundStation
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import MissionItem

TARGET_COLUMNS = ("target_x", "target_y", "target_z")
DISCOVERY_S = 2.5  # every vehicle's HEARTBEAT is 1 Hz: two and a half periods hear them all


@dataclass(frozen=True)
class Target:
    north_m: float
    east_m: float
    depth_m: float


def read_targets(path: Path) -> list[Target]:
    """The fleet plan's targets, one per row; FileFormatError naming the line for a bad one."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise FileFormatError(f"{path}: cannot read: {exc.strerror or exc}") from None
    reader = csv.DictReader(text.splitlines())
    missing = [c for c in TARGET_COLUMNS if c not in (reader.fieldnames or ())]
    if missing:
        raise FileFormatError(f"{path}: no column {', '.join(missing)} (needs {', '.join(TARGET_COLUMNS)})")
    out = []
    for line, row in enumerate(reader, start=2):
        try:
            t = Target(*(float(row[c]) for c in TARGET_COLUMNS))
        except (TypeError, ValueError):
            raise FileFormatError(f"{path}:{line}: {', '.join(TARGET_COLUMNS)} must be numbers") from None
        if not t.depth_m > 0:
            raise FileFormatError(
                f"{path}:{line}: target_z is a depth below the surface (> 0), got {t.depth_m}"
            )
        out.append(t)
    if not out:
        raise FileFormatError(f"{path}: no targets")
    return out


def spiral_to(target: Target, base: SpiralSpec | None = None) -> SpiralSpec:
    """The paper's spiral about the target's vertical, from the surface down to its depth."""
    spec = base or paper_spiral()
    return replace(
        spec, centre_north_m=target.north_m, centre_east_m=target.east_m, end_depth_m=target.depth_m
    )


def fleet_missions(targets: list[Target], systems: list[int]) -> dict[int, tuple[MissionItem, ...]]:
    if len(targets) < len(systems):
        raise ValueError(f"{len(targets)} targets for {len(systems)} vehicles: one row per vehicle")
    return {s: spiral_items(spiral_to(t)) for s, t in zip(systems, targets, strict=False)}


class Fleet:
    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self.beats: dict[int, object] = {}  # system → its last HEARTBEAT
        self.positions: dict[int, tuple[float, float, float]] = {}
        conn.hooks.append(self._heard)
        self.gs = GroundStation(conn)

    def _heard(self, m) -> None:
        kind = m.get_type()
        if (
            kind == "HEARTBEAT"
            and m.type != mavlink.MAV_TYPE_GCS
            and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID
        ):
            self.beats[m.get_srcSystem()] = m
        elif kind == "LOCAL_POSITION_NED":
            self.positions[m.get_srcSystem()] = (m.x, m.y, m.z)

    @classmethod
    def connect(cls, url: str = DEFAULT_URL, timeout_s: float = 5.0, count: int | None = None, **kw) -> Fleet:
        """Open the link and listen until `count` vehicles (else every vehicle within DISCOVERY_S
        of the first) have been heard; NoVehicle if none is."""
        conn = Connection.open(url, **kw)
        try:
            fleet = cls(conn)
            conn.wait_heartbeat(timeout_s)  # the first vehicle (NoVehicle says what was heard)
            conn.vehicle = None  # no vehicle singled out: hear them all
            deadline = time.monotonic() + (timeout_s if count is not None else DISCOVERY_S)
            while time.monotonic() < deadline and (count is None or len(fleet.beats) < count):
                conn.poll(deadline - time.monotonic())
            if count is not None and len(fleet.beats) < count:
                raise NoVehicle(f"{count} vehicles on {url}", timeout_s, f"heard systems {fleet.systems}")
            return fleet
        except BaseException:
            conn.close()
            raise

    @property
    def systems(self) -> list[int]:
        return sorted(self.beats)

    def pick(self, systems: list[int] | None) -> list[int]:
        if not systems:
            return self.systems
        unknown = sorted(set(systems) - set(self.beats))
        if unknown:
            raise NoVehicle(f"systems {unknown} on {self.conn.url}", 0.0, f"heard systems {self.systems}")
        return sorted(set(systems))

    def station(self, system: int) -> GroundStation:
        """The link's ground station pointed at `system` (its clients target it)."""
        info = VehicleInfo.from_heartbeat(self.beats[system])
        self.conn.vehicle = info
        self.conn.conn.target_system, self.conn.conn.target_component = info.system, info.component
        return self.gs

    def status(self, window_s: float = 1.2) -> list[dict]:
        deadline = time.monotonic() + window_s
        self.conn.vehicle = None
        while time.monotonic() < deadline:
            self.conn.poll(deadline - time.monotonic())
        rows = []
        for s in self.systems:
            v = VehicleInfo.from_heartbeat(self.beats[s])
            pos = self.positions.get(s)
            rows.append(
                {
                    "system": s,
                    "armed": v.armed,
                    "mode": v.mode_name,
                    "state": v.system_status,
                    "describe": v.describe(),
                    "position_ned_m": list(pos) if pos is not None else None,
                }
            )
        return rows

    def close(self) -> None:
        self.conn.close()
