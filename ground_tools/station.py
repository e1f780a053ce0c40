"""`GroundStation`: the library API that `obfn-gcs`, the scenario runner and the tests drive.

    with GroundStation.connect("udpin:127.0.0.1:14550", timeout_s=5.0) as gs:
        gs.missions.upload(spiral_items(paper_spiral()))
        gs.commands.arm(); gs.commands.set_mode(FlightMode.AUTO); gs.commands.start_mission()
        gs.faults.inject(1, FaultType.ABRUPT, loss=0.5)

MAVLink only: everything goes through one `Connection`.
"""

from __future__ import annotations

import os
import secrets
import time
from dataclasses import dataclass
from pathlib import Path

from ground_tools.commands import CommandClient
from ground_tools.connection import (
    DEFAULT_TLOG_FLUSH_S,
    DEFAULT_URL,
    GCS_COMPONENT,
    GCS_SYSTEM,
    Connection,
    FileFormatError,
    VehicleInfo,
)
from ground_tools.faults import FaultClient
from ground_tools.missions import MissionClient
from ground_tools.params_client import ParamClient
from ground_tools.tlog import LOGGED_PARAMS
from ground_tools.watch import WatchState
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.signing import KEY_FILE_MODE, KEY_LEN, read_key_file, signing_timestamp

SIGNED_HEARTBEAT_TIMEOUT_S = 3.0


@dataclass(frozen=True)
class Status:
    vehicle: VehicleInfo
    text: str  # one screen of the vehicle's state (watch's frame)
    state: dict

    def as_json(self) -> dict:
        return {"vehicle": self.vehicle.describe(), **self.state}


class GroundStation:
    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self.commands = CommandClient(conn)
        self.params = ParamClient(conn)
        self.missions = MissionClient(conn)
        self.faults = FaultClient(self.commands, self.params)
        self.watch = WatchState()
        conn.hooks.append(self.watch.update)

    @classmethod
    def connect(
        cls,
        url: str = DEFAULT_URL,
        timeout_s: float = 5.0,
        *,
        system: int | None = None,
        tlog: Path | None = None,
        key: bytes | None = None,
        heartbeats: bool = False,
        source_system: int = GCS_SYSTEM,
        source_component: int = GCS_COMPONENT,
        tlog_flush_s: float = DEFAULT_TLOG_FLUSH_S,
    ) -> GroundStation:
        """Open the link and wait for the vehicle's heartbeat (NoVehicle says what was heard)."""
        conn = Connection.open(
            url,
            source_system=source_system,
            source_component=source_component,
            tlog=tlog,
            heartbeats=heartbeats,
            tlog_flush_s=tlog_flush_s,
        )
        try:
            if key is not None:
                conn.sign_with(key)
            conn.wait_heartbeat(timeout_s, system)
        except BaseException:
            conn.close()
            raise
        return cls(conn)

    @property
    def vehicle(self) -> VehicleInfo:
        assert self.conn.vehicle is not None
        return self.conn.vehicle

    def fetch_run_parameters(self) -> dict[str, float]:
        """The funnel's parameters (`tlog.LOGGED_PARAMS`), read so that a tlog being recorded has
        them: `report` and `plot` take ρ∞, k and δ from it."""
        return {name: self.params.get(name) for name in LOGGED_PARAMS}

    def status(self, window_s: float = 1.2) -> Status:
        """What the vehicle streams within `window_s` (every default stream is at least 1 Hz)."""
        deadline = time.monotonic() + window_s
        while time.monotonic() < deadline:
            self.conn.poll(deadline - time.monotonic())
        return Status(self.vehicle, self.watch.render(), self.watch.as_json())

    def setup_signing(self, key: bytes) -> None:
        """SETUP_SIGNING to the vehicle (it accepts it only on a link it trusts), then sign with the
        key and wait for a heartbeat that is signed with it: proof that both ends agree."""
        if len(key) != KEY_LEN:
            raise ValueError(f"a signing key is {KEY_LEN} bytes, got {len(key)}")
        system, component = self.conn.target
        stamp = signing_timestamp(time.time())
        self.conn.send(mavlink.MAVLink_setup_signing_message(system, component, list(key), stamp))
        self.conn.sign_with(key)
        self.conn.wait(
            lambda m: self.conn.is_vehicle_message(m, "HEARTBEAT") and m.get_signed(),
            SIGNED_HEARTBEAT_TIMEOUT_S,
            "a HEARTBEAT signed with the new key (the vehicle takes SETUP_SIGNING only on a trusted link)",
        )

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> GroundStation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def load_or_create_key(path: Path, create: bool) -> bytes:
    """The key of a key file (64 hex digits, the vehicle's format); with `create`, a new random key
    is written (mode 0600) when the file does not exist."""
    path = Path(path)
    if not path.exists():
        if not create:
            raise FileFormatError(f"{path}: no such key file (--generate writes a new one)")
        key = secrets.token_bytes(KEY_LEN)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, KEY_FILE_MODE)
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(key.hex() + "\n")
        return key
    try:
        return read_key_file(path)
    except (ValueError, OSError) as exc:
        raise FileFormatError(str(exc)) from None
