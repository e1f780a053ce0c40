"""Opening the thruster bus from configuration (design guide, "CAN bus selection").

* ``socketcan`` on ``vcan0`` where the kernel has CAN (``ip link add dev vcan0 type vcan`` and
  ``ip link set up vcan0``);
* otherwise python-can's ``udp_multicast`` on IPv4 group 239.74.163.2 with ``hop_limit=0`` (no
  frame leaves this host) and ``fd=False``, one UDP port per SIL run so that two runs on one host
  never hear each other. Every member of the group hears every datagram, its own included. The
  socket is bound to the group and joined on loopback only (`_loopback_only`): no datagram from
  another host is taken for a frame;
* ``virtual`` for in-process tests.

Precedence: explicit arguments (command-line flags), then python-can's own configuration
(``can.rc``, the ``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_CONFIG`` environment variables, then
``~/.canrc``), then the default above. ``CAN_CONFIG`` is JSON, e.g. ``{"port": 43201}``.
"""

from __future__ import annotations

import argparse
import fcntl
import ipaddress
import os
import random
import socket
import struct
import time
import zlib
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import can
import can.util
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

MULTICAST_GROUP = "239.74.163.2"
VCAN_CHANNEL = "vcan0"
VIRTUAL_CHANNEL = "obfn-thrusters"
DEFAULT_UDP_PORT = 43113  # python-can's udp_multicast default, so stock tools hear a default run
RUN_PORT_RANGE = (43200, 48999)  # where port_for_run() puts a SIL run
FREE_PORT_LOW = 20000  # free_udp_port() looks in [FREE_PORT_LOW, the ephemeral range's start)
FREE_PORT_TRIES = 64
FREE_PORTS_ENV = "OBFN_FREE_PORTS"  # "LOW-HIGH": free_udp_port() draws from [LOW, HIGH) only
DEFAULT_RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024  # ~1 s of a saturated bus; capped by net.core.rmem_max


class BusKind(Enum):
    SOCKETCAN = "socketcan"
    UDP_MULTICAST = "udp_multicast"
    VIRTUAL = "virtual"

    @property
    def default_channel(self) -> str:
        return {
            BusKind.SOCKETCAN: VCAN_CHANNEL,
            BusKind.UDP_MULTICAST: MULTICAST_GROUP,
            BusKind.VIRTUAL: VIRTUAL_CHANNEL,
        }[self]

    @property
    def hears_own_frames(self) -> bool:
        """True where a node receives the frames it sent (multicast loops them back)."""
        return self is BusKind.UDP_MULTICAST


@dataclass(frozen=True)
class BusConfig:
    kind: BusKind
    channel: str
    port: int = DEFAULT_UDP_PORT  # udp_multicast only
    receive_buffer_bytes: int = DEFAULT_RECEIVE_BUFFER_BYTES

    def __post_init__(self) -> None:
        if not self.channel:
            raise ValueError("bus channel must not be empty")
        if self.kind is BusKind.UDP_MULTICAST:
            try:
                group = ipaddress.ip_address(self.channel)
            except ValueError as exc:
                raise ValueError(
                    f"udp_multicast channel must be a multicast address, got {self.channel!r}"
                ) from exc
            if not group.is_multicast:
                raise ValueError(f"udp_multicast channel must be a multicast address, got {self.channel!r}")
            if not 1 <= self.port <= 65535:
                raise ValueError(f"udp_multicast port must be in 1..65535, got {self.port}")
        if self.receive_buffer_bytes < 0:
            raise ValueError("receive_buffer_bytes must be >= 0 (0 keeps the system default)")

    @classmethod
    def resolve(
        cls, interface: str | None = None, channel: str | None = None, port: int | None = None
    ) -> BusConfig:
        """Explicit arguments, then python-can's configuration, then the default (see module doc)."""
        given: dict[str, Any] = {}
        if interface is not None:
            given["interface"] = interface
        elif _configured_interface() is None:
            given["interface"] = default_kind().value
        if channel is not None:
            given["channel"] = channel
        if port is not None:
            given["port"] = port
        try:
            merged = can.util.load_config(config=given)
        except can.CanInterfaceNotImplementedError as exc:
            raise ValueError(str(exc)) from exc
        try:
            kind = BusKind(merged["interface"])
        except ValueError as exc:
            supported = ", ".join(k.value for k in BusKind)
            raise ValueError(
                f"thruster bus interface {merged['interface']!r} not supported ({supported})"
            ) from exc
        if kind is BusKind.UDP_MULTICAST:
            if merged.get("hop_limit", 0) != 0:
                raise ValueError("udp_multicast hop_limit must be 0: thruster frames never leave this host")
            if merged.get("fd", False):
                raise ValueError("the thruster bus is classic CAN: fd must be false")
        return cls(
            kind=kind,
            channel=str(merged.get("channel") or kind.default_channel),
            port=int(merged.get("port") or DEFAULT_UDP_PORT),
            receive_buffer_bytes=int(merged.get("receive_buffer_bytes", DEFAULT_RECEIVE_BUFFER_BYTES)),
        )

    def with_port(self, port: int) -> BusConfig:
        return BusConfig(self.kind, self.channel, port, self.receive_buffer_bytes)


def _configured_interface() -> str | None:
    """The interface python-can's own configuration names, if any (rc, environment, file)."""
    for source in (can.rc, can.util.load_environment_config(), can.util.load_file_config()):
        value = source.get("interface") or source.get("bustype")
        if value:
            return str(value)
    return None


def vcan_available(channel: str = VCAN_CHANNEL) -> bool:
    return (Path("/sys/class/net") / channel).exists()


def default_kind() -> BusKind:
    return BusKind.SOCKETCAN if vcan_available() else BusKind.UDP_MULTICAST


def _ephemeral_ports() -> tuple[int, int]:
    """The range the kernel picks a port from for a socket bound to port 0 (Linux's default if unreadable)."""
    try:
        low, high = map(int, Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
        return low, high
    except (OSError, ValueError):
        return 32768, 60999


def _free_port_range() -> tuple[int, int]:
    """[low, high) for free_udp_port: FREE_PORT_LOW up to the kernel's ephemeral range, or the
    slice that OBFN_FREE_PORTS="LOW-HIGH" names (the test suite gives each parallel worker its own,
    inherited by the processes it starts, so that two runs never draw the same port)."""
    low, high = FREE_PORT_LOW, min(_ephemeral_ports()[0], 65536)
    named = os.environ.get(FREE_PORTS_ENV, "")
    if named:
        try:
            a, b = (int(x) for x in named.split("-"))
        except ValueError:
            raise ValueError(f"{FREE_PORTS_ENV}={named!r}: expected LOW-HIGH") from None
        low, high = max(a, 1024), min(b, high)
    return low, high


def free_udp_port() -> int:
    """A UDP port nobody on this host has bound now, for one SIL run: below the kernel's ephemeral
    range, so that no socket bound to port 0 meanwhile (a ground station, the other process's
    links) can be handed it before the run binds it. The kernel's own pick if none is found."""
    low, high = _free_port_range()
    rng = random.SystemRandom()
    for _ in range(FREE_PORT_TRIES if high > low else 0):
        port = rng.randrange(low, high)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def port_for_run(run_id: str) -> int:
    """A stable port for a named run, in RUN_PORT_RANGE (two runs with different ids rarely share)."""
    if not run_id:
        raise ValueError("run_id must not be empty")
    low, high = RUN_PORT_RANGE
    return low + zlib.crc32(run_id.encode()) % (high - low + 1)


class LeanUdpMulticastBus(UdpMulticastBus):
    """python-can's udp_multicast bus (its socket, wire format and checks) with a shorter receive
    and without its own frames:

    * a datagram already waiting is read at once (non-blocking `recvmsg`, no select() and none of
      `BusABC.recv`'s filter and logging layers); only when none is waiting does it wait, through
      python-can's own `recv`. A datagram is unpacked as python-can does (`unpack_message`:
      msgpack, `can.Message(check=True)`, the kernel's SO_TIMESTAMPNS as its timestamp), and one
      that does not unpack raises `can.CanOperationError` as there. With filters set, python-can's
      path entire.
    * frames are sent (`pack_message`, as python-can) from a socket of their own, bound to an
      ephemeral loopback port, so that the datagrams multicast loops back to this bus are known by
      their source address and dropped before they are unpacked (counted `own_datagrams`):
      python-can's `receive_own_messages=False`, which its udp_multicast cannot do. Every other
      listener, stock python-can tools too, hears them as before.
    """

    def __init__(self, channel: str, port: int, hop_limit: int = 0, fd: bool = False) -> None:
        super().__init__(channel=channel, port=port, hop_limit=hop_limit, fd=fd)
        self.own_datagrams = 0
        self._destination = (channel, port)
        loopback = socket.inet_aton("127.0.0.1")
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("@I", hop_limit))
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, loopback)
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            tx.bind(("127.0.0.1", 0))
        except OSError as exc:
            tx.close()
            super().shutdown()
            raise can.CanInitializationError(f"could not open the sending socket: {exc}") from exc
        self._tx = tx
        self._tx_address = tx.getsockname()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_fd:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        try:
            self._tx.sendto(pack_message(msg), self._destination)
        except OSError as exc:
            raise can.CanOperationError(f"failed to send via socket: {exc}") from exc

    def recv(self, timeout: float | None = None) -> can.Message | None:
        mc = self._multicast
        if self._filters or not mc.timestamp_nanosecond:
            return super().recv(timeout)  # an own frame from here: the reassembler drops it by node id
        while True:
            try:
                data, ancillary, _flags, addr = mc._socket.recvmsg(
                    mc.max_buffer, mc.received_ancillary_buffer_size, socket.MSG_DONTWAIT
                )
            except (BlockingIOError, InterruptedError):
                if timeout is not None and timeout <= 0:
                    return None
                return super().recv(timeout)  # an own frame from here: the reassembler drops it by node id
            except OSError as exc:
                raise can.CanOperationError(f"failed to read from the IP/UDP socket: {exc}") from exc
            if addr == self._tx_address:
                self.own_datagrams += 1
                continue
            break
        timestamp = time.time()
        if len(ancillary) == 1 and ancillary[0][1] == _SO_TIMESTAMPNS:
            seconds, nanoseconds = struct.unpack(mc.received_timestamp_struct, ancillary[0][2])
            timestamp = seconds + nanoseconds * 1.0e-9
        try:
            msg = unpack_message(data, replace={"timestamp": timestamp}, check=True)
        except Exception as exc:
            raise can.CanOperationError("could not unpack received message") from exc
        if msg.is_fd:  # the bus is classic CAN: python-can skips it too
            return None if timeout is not None and timeout <= 0 else self.recv(timeout)
        return msg

    def shutdown(self) -> None:
        self._tx.close()
        super().shutdown()


def open_bus(config: BusConfig) -> can.BusABC:
    """Open the bus described by `config` (classic CAN, own frames not echoed where optional)."""
    if config.kind is BusKind.UDP_MULTICAST:
        bus = LeanUdpMulticastBus(channel=config.channel, port=config.port, hop_limit=0, fd=False)
        _loopback_only(bus.fileno(), config.channel, config.port)
    elif config.kind is BusKind.SOCKETCAN:
        bus = can.Bus(interface="socketcan", channel=config.channel, fd=False, receive_own_messages=False)
    else:
        bus = can.Bus(interface="virtual", channel=config.channel, receive_own_messages=False)
    if config.receive_buffer_bytes and config.kind is not BusKind.VIRTUAL:
        _set_receive_buffer(bus.fileno(), config.receive_buffer_bytes)
    return bus


_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux; python-can asks for it when it can


def _loopback_only(fd: int, group: str, port: int) -> None:
    """Make the udp_multicast socket hear this host only.

    python-can binds it to ("", port) and joins the group on the default interface, so a datagram
    from another host (unicast to any of this host's addresses, or multicast on its LAN) would be
    read as a CAN frame. Here a socket bound to (group, port), which takes no unicast, joined on
    the loopback interface and sending through it (TTL 0), replaces it on the same descriptor
    (dup2), so python-can's bus object goes on using it. Stock python-can tools on this host still
    hear the run, and are heard (IP_MULTICAST_ALL stays at its default); while one runs, though,
    it has joined the group on the default interface, and group traffic from that network reaches
    this socket too.
    """
    with socket.socket(fileno=os.dup(fd)) as old:
        timestamps = old.getsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS)
        flags = fcntl.fcntl(fd, fcntl.F_GETFL)
    loopback = socket.inet_aton("127.0.0.1")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.setsockopt(
            socket.SOL_SOCKET, _SO_TIMESTAMPNS, timestamps
        )  # python-can expects what it asked for
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("@I", 0))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, loopback)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        sock.bind((group, port))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group) + loopback)
        fcntl.fcntl(sock.fileno(), fcntl.F_SETFL, flags)
        os.dup2(sock.fileno(), fd)


def _set_receive_buffer(fd: int, size: int) -> None:
    """Enlarge the kernel receive buffer (through a duplicate descriptor of the bus's socket)."""
    with socket.socket(fileno=os.dup(fd)) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)


def describe_bus(config: BusConfig) -> str:
    """'udp_multicast 239.74.163.2:43210', 'socketcan vcan0', ..."""
    port = f":{config.port}" if config.kind is BusKind.UDP_MULTICAST else ""
    return f"{config.kind.value} {config.channel}{port}"


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The thruster-bus flags every program shares (`BusConfig.resolve` reads them)."""
    group = parser.add_argument_group(
        "thruster bus (default: python-can config, else socketcan vcan0 "
        "if present, else udp_multicast 239.74.163.2)"
    )
    group.add_argument("--can-interface", choices=[k.value for k in BusKind], default=None)
    group.add_argument("--can-channel", default=None, help="vcan0, a multicast group, or a virtual channel")
    group.add_argument("--can-port", type=int, default=None, help="udp_multicast port (one per SIL run)")


def config_from_args(args: argparse.Namespace) -> BusConfig:
    return BusConfig.resolve(args.can_interface, args.can_channel, args.can_port)
