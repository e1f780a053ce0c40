"""Support for the third-party client tests (MAVProxy, MAVSDK): the real `obfn-autopilot` process
and this test's own pymavlink station that reads back what the vehicle holds.

The autopilot runs in real time with perfect sensors and no plant (nothing flies: the pre-arm
checks fail, every MAVLink exchange is the vehicle's own), on private ports: `--no-default-links`
and one udpout link to the client under test plus one to the station, so a run never touches
14550/14540 or another test's CAN bus.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from obfn_protocol.mission import MissionItem
from obfn_protocol.mission_messages import item_from_int
from testkit.mavlink_harness import Gcs, mavlink
from thruster_bus.bus import free_udp_port

START_TIMEOUT_S = 60.0  # the programs import a lot; the host is shared
STEP_TIMEOUT_S = 30.0
VEHICLE = (1, 1)  # MAV_SYSID, MAV_COMPID defaults


@dataclass(frozen=True)
class RunningAutopilot:
    proc: subprocess.Popen
    station: Gcs  # this test's pymavlink link
    client_port: int  # where the vehicle's link to the client under test sends (the client listens)
    param_file: Path
    mission_file: Path

    def stop(self) -> str:
        """SIGTERM (a clean stop flushes the files it keeps); its console. AssertionError if it
        did not exit cleanly."""
        if self.proc.poll() is None:
            self.proc.terminate()
        out, _ = self.proc.communicate(timeout=30.0)
        assert self.proc.returncode == 0, out
        return out


@contextmanager
def real_autopilot(workdir: Path) -> Iterator[RunningAutopilot]:
    """obfn-autopilot with a link to a client's port and one to a station, until the station has
    heard its HEARTBEAT."""
    station = Gcs("udpin:127.0.0.1:0", system=254)
    client_port, can_port, sensor_port = free_udp_port(), free_udp_port(), free_udp_port()
    param_file, mission_file = workdir / "vehicle.parm", workdir / "vehicle.waypoints"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "autopilot.cli",
            "--realtime",
            "--sensors",
            "perfect",
            "--no-default-links",
            "--mavlink",
            f"udpout:127.0.0.1:{client_port}",
            "--mavlink",
            f"udpout:127.0.0.1:{station.port}",
            "--can-interface",
            "udp_multicast",
            "--can-port",
            str(can_port),
            "--sensor-port",
            str(sensor_port),
            "--param-file",
            str(param_file),
            "--mission-file",
            str(mission_file),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert station.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=START_TIMEOUT_S) is not None
        yield RunningAutopilot(proc, station, client_port, param_file, mission_file)
    finally:
        if proc.returncode is None:  # not stopped by the test
            proc.terminate()
            proc.communicate(timeout=30.0)
        station.close()


def wait_param_value(station: Gcs, name: str) -> float:
    """The next PARAM_VALUE for `name` on this link (every value goes out as REAL32)."""
    m = station.conn.recv_match(
        type="PARAM_VALUE", condition=f"PARAM_VALUE.param_id=={name!r}", blocking=True, timeout=STEP_TIMEOUT_S
    )
    assert m is not None, f"no PARAM_VALUE for {name}"
    assert m.param_type == mavlink.MAV_PARAM_TYPE_REAL32
    return float(m.param_value)


def read_param(station: Gcs, name: str) -> float:
    """PARAM_REQUEST_READ by name → the value the vehicle holds."""
    station.mav.param_request_read_send(*VEHICLE, name.encode(), -1)
    return wait_param_value(station, name)


def download_mission(station: Gcs) -> list[MissionItem]:
    """MISSION_REQUEST_LIST, then MISSION_REQUEST_INT for each item, then MISSION_ACK."""
    station.mav.mission_request_list_send(*VEHICLE, mavlink.MAV_MISSION_TYPE_MISSION)
    count = station.conn.recv_match(type="MISSION_COUNT", blocking=True, timeout=STEP_TIMEOUT_S)
    assert count is not None, "no MISSION_COUNT"
    items = []
    for seq in range(count.count):
        station.mav.mission_request_int_send(*VEHICLE, seq, mavlink.MAV_MISSION_TYPE_MISSION)
        m = station.conn.recv_match(
            type="MISSION_ITEM_INT",
            condition=f"MISSION_ITEM_INT.seq=={seq}",
            blocking=True,
            timeout=STEP_TIMEOUT_S,
        )
        assert m is not None, f"no MISSION_ITEM_INT {seq}"
        items.append(item_from_int(m))
    station.mav.mission_ack_send(*VEHICLE, mavlink.MAV_MISSION_ACCEPTED, mavlink.MAV_MISSION_TYPE_MISSION)
    return items
