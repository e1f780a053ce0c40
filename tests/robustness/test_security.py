"""No one gets in: with a signing key, unsigned, badly signed and replayed arm, mode, parameter set,
mission write and fault injection are all refused (state unchanged), while the same requests
signed with the key work; no socket listens beyond loopback unless the user asks."""

from __future__ import annotations

import fcntl
import os
import socket
import struct
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import can
import pytest
from can.interfaces.udp_multicast.utils import pack_message

from autopilot.mavlink.codec import Refusal
from autopilot.mavlink.links import LinkSpec
from autopilot.mavlink.server import MavlinkConfig, MavlinkServer
from autopilot.sensor_link import SensorLinkConfig, SensorLinkReceiver
from obfn_protocol import params as P
from obfn_protocol.mission import MissionItem
from obfn_protocol.mission_messages import item_int_message
from obfn_protocol.modes import FlightMode
from testkit.lockstep_sil import private_link_args
from testkit.mavlink_harness import Bench, Gcs, StandInVehicle, mavlink
from testkit.robustness.inputs import KEY, WRONG_KEY
from thruster_bus.bus import MULTICAST_GROUP, BusConfig, BusKind, free_udp_port, open_bus
from thruster_bus.commander import ThrusterCommander

ROOT = Path(__file__).resolve().parents[2]
ARM, SET_MODE = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE
INJECT = mavlink.MAV_CMD_INJECT_FAILURE
ITEMS = (
    MissionItem(
        mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_FRAME_LOCAL_NED, 0.0, 0.5, 0.0, 0.0, 10_000, 0, 5.0
    ),
    MissionItem(
        mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_FRAME_LOCAL_NED, 0.0, 0.5, 0.0, 0.0, 0, 10_000, 6.0
    ),
)


def _mission_frames(g: Gcs) -> None:
    """A whole upload sent blind (an attacker does not wait for the vehicle's requests)."""
    g.mav.mission_count_send(1, 1, len(ITEMS), 0)
    for seq, it in enumerate(ITEMS):
        g.mav.send(item_int_message(it, 1, 1, seq))


@dataclass(frozen=True)
class Request:
    """A request an attacker wants, how to send it, what it changes, and how the owner undoes it."""

    name: str
    attack: Callable[[Gcs], None]
    frames: int
    effect: Callable[[Bench], object]
    genuine: Callable[[Bench, Gcs], None]
    undo: Callable[[Bench, Gcs], None] | None


REQUESTS = [
    Request(
        "arm",
        lambda g: g.command_long(ARM, 1),
        1,
        lambda b: b.vehicle.armed,
        lambda b, g: g.command_long(ARM, 1),
        lambda b, g: g.command_long(ARM, 0),
    ),
    Request(
        "mode",
        lambda g: g.command_long(SET_MODE, 1, FlightMode.AUTO),
        1,
        lambda b: b.vehicle.mode,
        lambda b, g: g.command_long(SET_MODE, 1, FlightMode.AUTO),
        lambda b, g: g.command_long(SET_MODE, 1, FlightMode.HOLD),
    ),
    Request(
        "parameter set",
        lambda g: g.mav.param_set_send(1, 1, b"FS_GCS_ENABLE", 3.0, mavlink.MAV_PARAM_TYPE_REAL32),
        1,
        lambda b: b.server.params.get(P.FS_GCS_ENABLE),
        lambda b, g: g.mav.param_set_send(1, 1, b"FS_GCS_ENABLE", 3.0, mavlink.MAV_PARAM_TYPE_REAL32),
        lambda b, g: g.mav.param_set_send(1, 1, b"FS_GCS_ENABLE", 0.0, mavlink.MAV_PARAM_TYPE_REAL32),
    ),
    Request(
        "mission write",
        _mission_frames,
        1 + len(ITEMS),
        lambda b: b.server.mission,
        lambda b, g: b.upload(g, ITEMS),
        lambda b, g: g.mav.mission_clear_all_send(1, 1, 0),
    ),
    Request(
        "fault injection",
        lambda g: g.command_long(INJECT, mavlink.FAILURE_UNIT_SYSTEM_MOTOR, 1, 3),
        1,
        lambda b: b.vehicle.calls.get("inject_failure", 0),
        lambda b, g: g.command_long(INJECT, mavlink.FAILURE_UNIT_SYSTEM_MOTOR, 1, 3),
        None,
    ),
]


@pytest.fixture
def signed(tmp_path):
    key_file = tmp_path / "signing.key"
    key_file.write_text(KEY.hex() + "\n")
    b = Bench.loopback(n_gcs=3, key_file=key_file)
    b.gcs[0].conn.setup_signing(KEY, sign_outgoing=True)  # the owner
    b.gcs[2].conn.setup_signing(WRONG_KEY, sign_outgoing=True)  # a forger; gcs[1] sends unsigned
    b.server.params.set("SYS_FAILURE_EN", 1)  # so that a fault injection could happen at all
    yield b
    b.close()


@pytest.mark.parametrize("request_", REQUESTS, ids=[r.name for r in REQUESTS])
def test_unsigned_forged_and_replayed_requests_are_refused(signed, request_):
    b, r = signed, request_
    owner, stranger, forger = b.gcs
    stats = b.server.stats
    before = r.effect(b)
    for g, kind in ((stranger, Refusal.UNSIGNED), (forger, Refusal.BAD_SIGNATURE)):
        n = stats.refusals(kind)
        r.attack(g)
        b.until(lambda kind=kind, n=n: stats.refusals(kind) == n + r.frames)
        for _ in range(50):  # half a second of polls (an upload would have asked for its items by now)
            b.step(0.01)
        assert r.effect(b) == before, f"{kind.name} {r.name} took effect"
    captured: list[bytes] = []
    write = owner.conn.write
    owner.conn.write = lambda buf: (captured.append(bytes(buf)), write(buf))[1]
    r.genuine(b, owner)  # signed with the key it works: the refusals above were not for another reason
    b.until(lambda: r.effect(b) != before)
    owner.conn.write = write
    if r.undo is not None:
        r.undo(b, owner)
        b.until(lambda: r.effect(b) == before)
    settled = r.effect(b)
    n = stats.refusals(Refusal.REPLAY)
    for frame in captured:
        stranger.conn.write(frame)  # the owner's own frames, replayed from elsewhere
    b.until(lambda: stats.refusals(Refusal.REPLAY) == n + len(captured))
    for _ in range(50):
        b.step(0.01)
    assert r.effect(b) == settled


def test_a_replayed_heartbeat_does_not_hold_off_the_gcs_failsafe(signed):
    b = signed
    owner, stranger, _ = b.gcs
    b.server.params.set("FS_GCS_ENABLE", 2)
    b.server.params.set("FS_GCS_TIMEOUT", 1.0)
    captured: list[bytes] = []
    write = owner.conn.write
    owner.conn.write = lambda buf: (captured.append(bytes(buf)), write(buf))[1]
    owner.heartbeat()
    b.until(lambda: b.server.failsafe.seen)
    for _ in range(15):  # 1.5 s of an attacker's unsigned and replayed heartbeats
        stranger.heartbeat()
        stranger.conn.write(captured[0])
        b.step(0.1)
    (event,) = b.vehicle.failsafe_events
    assert event.active and b.server.stats.refusals(Refusal.REPLAY) >= 14


# --- sockets -------------------------------------------------------------------------------------------
def _socket_inodes(pid: int | str = "self") -> set[int]:
    out = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            out.add(int(target[8:-1]))
    return out


def inet_sockets(inodes: set[int], pid: int | str = "self") -> list[tuple[str, str, int]]:
    """(protocol, local address, port) of the sockets with these inodes, from /proc/net."""
    rows = []
    for proto in ("udp", "tcp", "udp6", "tcp6"):
        for line in Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]:
            cols = line.split()
            if int(cols[9]) in inodes:
                ip_hex, port_hex = cols[1].split(":")
                ip = socket.inet_ntoa(struct.pack("<I", int(ip_hex, 16))) if len(ip_hex) == 8 else ip_hex
                rows.append((proto, ip, int(port_hex, 16)))
    return rows


LOCAL = {"127.0.0.1", MULTICAST_GROUP}
SIOCGIFADDR = 0x8915


def test_every_socket_the_vehicle_side_opens_in_process_is_on_loopback(tmp_path):
    before = _socket_inodes()
    port = free_udp_port()
    server = MavlinkServer(
        StandInVehicle(),
        MavlinkConfig(
            links=(
                *MavlinkConfig().links,
                LinkSpec.parse("udpin:127.0.0.1:0"),
                LinkSpec.parse("tcpin:127.0.0.1:0"),
            )
        ),
    )
    sensors = SensorLinkReceiver(SensorLinkConfig(port=0))
    commander = ThrusterCommander(open_bus(BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, port)))
    try:
        opened = inet_sockets(_socket_inodes() - before)
        # two udpout, udpin, tcpin, the sensor link, the thruster bus (its group socket and its sending one)
        assert len(opened) == 7
        assert {ip for _, ip, _ in opened} <= LOCAL, opened
        assert ("udp", MULTICAST_GROUP, port) in opened
    finally:
        server.close()
        sensors.close()
        commander.close()


def test_a_wildcard_address_is_used_only_when_asked():
    server = MavlinkServer(StandInVehicle(), MavlinkConfig(links=(LinkSpec.parse("udpin:0.0.0.0:0"),)))
    try:
        assert server.link_address(0)[0] == "0.0.0.0"
    finally:
        server.close()


def test_the_thruster_bus_takes_no_datagram_from_outside_the_group():
    """Found here: python-can's udp_multicast binds ("", port), so a datagram sent from another host
    to any address of this one was taken for a CAN frame (a RawCommand, say). The bus is now bound
    to the group and joined on loopback; frames between our nodes and stock python-can still flow."""
    port = free_udp_port()
    ours, peer = (open_bus(BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, port)) for _ in range(2))
    stock = can.Bus(interface="udp_multicast", channel=MULTICAST_GROUP, port=port, hop_limit=0, fd=False)
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        frame = can.Message(arbitration_id=0x1E0100A, data=b"\x00\xc0", is_extended_id=True)
        addresses = host_addresses()
        for address in addresses:
            probe.sendto(pack_message(frame), (address, port))  # unicast, as a remote host would
        probe.sendto(pack_message(frame), (MULTICAST_GROUP, port))  # on the group: a local member
        got = ours.recv(2.0)
        assert got is not None and ours.recv(0.2) is None  # the group frame only, none of the unicasts
        peer.send(can.Message(arbitration_id=0x100, data=b"\x01", is_extended_id=True))
        assert ours.recv(2.0).arbitration_id == 0x100
        assert [stock.recv(2.0).arbitration_id for _ in range(len(addresses) + 2)][
            -1
        ] == 0x100  # stock hears us
        stock.send(can.Message(arbitration_id=0x200, data=b"\x02", is_extended_id=True))
        assert ours.recv(2.0).arbitration_id == 0x200  # and is heard
    finally:
        probe.close()
        for bus in (ours, peer, stock):
            bus.shutdown()


def host_addresses() -> set[str]:
    """Every IPv4 address of this host's interfaces (SIOCGIFADDR), loopback included."""
    out = {"127.0.0.1"}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _, name in socket.if_nameindex():
            try:
                reply = fcntl.ioctl(s.fileno(), SIOCGIFADDR, struct.pack("256s", name.encode()[:15]))
            except OSError:  # an interface without an IPv4 address
                continue
            out.add(socket.inet_ntoa(reply[20:24]))
    return out


def _start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, *args], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )


def test_the_autopilot_process_listens_on_loopback_only():
    """The real `obfn-autopilot` (real time, the default links plus an udpin one): once it sends its
    first heartbeat, every socket it holds is on 127.0.0.1 or the thruster bus group."""
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(60.0)
    common = [
        *private_link_args(),
        "--realtime",
        "--duration",
        "60",
    ]
    proc = _start(
        [
            "-m",
            "autopilot.cli",
            *common,
            "--mavlink",
            f"udpout:127.0.0.1:{gcs.getsockname()[1]}",
            "--mavlink",
            "udpin:127.0.0.1:0",
        ]
    )
    try:
        gcs.recv(4096)  # its first heartbeat: every socket is open by now
        opened = inet_sockets(_socket_inodes(proc.pid), proc.pid)
        assert len(opened) >= 5 and {ip for _, ip, _ in opened} <= LOCAL, opened
    finally:
        proc.kill()
        proc.communicate()
        gcs.close()


def test_the_plant_process_listens_on_loopback_only():
    sensor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sensor.bind(("127.0.0.1", 0))
    sensor.settimeout(60.0)
    proc = _start(
        [
            "-m",
            "sil_plant.cli",
            "--can-interface",
            "udp_multicast",
            "--can-port",
            str(free_udp_port()),
            "--sensor-port",
            str(sensor.getsockname()[1]),
            "--realtime",
            "--truth-port",
            "0",
            "--duration",
            "60",
        ]
    )
    try:
        sensor.recv(65535)  # its first sensor frame: its sockets are open and bound
        opened = inet_sockets(_socket_inodes(proc.pid), proc.pid)
        assert len(opened) >= 2 and {ip for _, ip, _ in opened} <= LOCAL, opened
    finally:
        proc.kill()
        proc.communicate()
        sensor.close()
