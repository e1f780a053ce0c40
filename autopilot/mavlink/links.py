"""Non-blocking MAVLink transports: udpout, udpin, tcpin (serve) and tcp (connect).

URLs follow mavutil's spelling: `udpout:HOST:PORT` sends to a ground station (the defaults are
127.0.0.1:14550 for a GCS and 127.0.0.1:14540 for MAVSDK), `udpin:HOST:PORT` listens, `tcpin:`
serves TCP clients, `tcp:` connects out (and retries). A link knows its peers (the addresses that
spoke to it, plus a udpout's destination), so replies go back to the address a GCS spoke from and
telemetry goes to every peer. A UDP address becomes a peer only once a datagram from it held a
message the vehicle accepted (junk or an unsigned frame under a key makes no one a peer). Every
call returns at once: reads are bounded, a send that would block is dropped and counted.
"""

from __future__ import annotations

import errno
import ipaddress
import socket
from dataclasses import dataclass
from enum import Enum
from typing import NamedTuple

PEER_TIMEOUT_S = 30.0  # a udpin peer silent this long is forgotten
MAX_PEERS = 32  # per link (issue 9 asks for ten ground stations at once)
MAX_TCP_OUT_BYTES = 256 * 1024  # per TCP client; beyond this, messages are dropped
TCP_RETRY_S = 2.0
RECV_SIZE = 65535

Address = tuple[str, int] | int  # UDP (host, port), or a TCP connection number


class Endpoint(NamedTuple):
    """Where a message came from, and where its answer goes."""

    link: int
    address: Address


class Partner(NamedTuple):
    """A sender: its endpoint and MAVLink ids (replies are addressed to it)."""

    endpoint: Endpoint
    system: int
    component: int


class LinkKind(Enum):
    UDP_OUT = "udpout"
    UDP_IN = "udpin"
    TCP_IN = "tcpin"
    TCP_OUT = "tcp"


@dataclass(frozen=True)
class LinkSpec:
    kind: LinkKind
    host: str
    port: int
    trusted: bool = False  # SETUP_SIGNING accepted here (and unsigned SETUP_SIGNING once a key is set)

    @classmethod
    def parse(cls, url: str, trusted: bool = False) -> LinkSpec:
        """'udpout:127.0.0.1:14550' and the like; ValueError with the reason otherwise."""
        parts = url.strip().split(":")
        if len(parts) != 3:
            raise ValueError(
                f"MAVLink URL {url!r}: expected KIND:HOST:PORT with KIND one of {[k.value for k in LinkKind]}"
            )
        kind_text, host, port_text = parts
        try:
            kind = LinkKind(kind_text)
        except ValueError:
            raise ValueError(
                f"MAVLink URL {url!r}: unknown kind {kind_text!r}; use one of {[k.value for k in LinkKind]}"
            ) from None
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise ValueError(f"MAVLink URL {url!r}: host must be an IPv4 address, got {host!r}") from None
        if not port_text.isdigit() or not (0 <= int(port_text) <= 65535):
            raise ValueError(f"MAVLink URL {url!r}: port must be 0..65535")
        port = int(port_text)
        if port == 0 and kind in (LinkKind.UDP_OUT, LinkKind.TCP_OUT):
            raise ValueError(f"MAVLink URL {url!r}: a destination needs a port")
        return cls(kind, host, port, trusted)

    @property
    def url(self) -> str:
        return f"{self.kind.value}:{self.host}:{self.port}"


DEFAULT_LINKS = (
    LinkSpec(LinkKind.UDP_OUT, "127.0.0.1", 14550),
    LinkSpec(LinkKind.UDP_OUT, "127.0.0.1", 14540),
)


class Link:
    """Base: counters and the interface the server uses."""

    def __init__(self, index: int, spec: LinkSpec) -> None:
        self.index = index
        self.spec = spec
        self.sent = 0
        self.send_dropped = 0
        self.received = 0
        self.generation = 0  # changes whenever the set of `fds()` does (a TCP client came or went)

    @property
    def is_stream(self) -> bool:
        return False

    def receive(self, now: float, budget: int) -> list[tuple[Address, bytes]]:
        raise NotImplementedError

    def send(self, address: Address, data: bytes) -> None:
        raise NotImplementedError

    def broadcast(self, data: bytes) -> None:
        raise NotImplementedError

    def has_peers(self) -> bool:
        raise NotImplementedError

    def local_address(self) -> tuple[str, int]:
        raise NotImplementedError

    def heard(self, address: Address, now: float) -> None:
        """`address` sent a message the vehicle accepted: it is a peer (UDP; TCP peers are
        connections)."""

    def forget(self, address: Address) -> None:
        """A TCP connection closed; UDP peers age out by themselves."""

    def expire(self, now: float) -> None:
        """Drop peers that fell silent (UDP)."""

    def fds(self) -> list[int]:
        """Sockets with input to wait on (a new list whenever `generation` changed)."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class UdpLink(Link):
    def __init__(self, index: int, spec: LinkSpec) -> None:
        super().__init__(index, spec)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.fixed_peer: tuple[str, int] | None = None
        if spec.kind is LinkKind.UDP_IN:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((spec.host, spec.port))
        else:
            self.fixed_peer = (spec.host, spec.port)
            self.sock.bind(("127.0.0.1" if ipaddress.IPv4Address(spec.host).is_loopback else "0.0.0.0", 0))
        self.peers: dict[tuple[str, int], float] = {}

    def receive(self, now: float, budget: int) -> list[tuple[Address, bytes]]:
        out: list[tuple[Address, bytes]] = []
        for _ in range(budget):
            try:
                data, address = self.sock.recvfrom(RECV_SIZE)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable reported on the socket
                continue
            self.received += 1
            out.append((address, data))
        return out

    def heard(self, address: Address, now: float) -> None:
        """Junk makes no one a peer: a flood from many addresses cannot fill the table (nor be
        streamed telemetry); only a sender of an accepted (with a key: signed) message is one."""
        if address != self.fixed_peer and (address in self.peers or len(self.peers) < MAX_PEERS):
            self.peers[address] = now  # type: ignore[index]

    def expire(self, now: float) -> None:
        """Forget udpin peers silent for PEER_TIMEOUT_S."""
        for address in [a for a, t in self.peers.items() if now - t > PEER_TIMEOUT_S]:
            del self.peers[address]

    def fileno(self) -> int:
        return self.sock.fileno()

    def fds(self) -> list[int]:
        return [self.sock.fileno()]

    def send(self, address: Address, data: bytes) -> None:
        try:
            self.sock.sendto(data, address)  # type: ignore[arg-type]
            self.sent += 1
        except OSError:  # would block, or the network refused: drop, never wait
            self.send_dropped += 1

    def broadcast(self, data: bytes) -> None:
        if self.fixed_peer is not None:
            self.send(self.fixed_peer, data)
        for address in self.peers:
            self.send(address, data)

    def has_peers(self) -> bool:
        return self.fixed_peer is not None or bool(self.peers)

    def local_address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def close(self) -> None:
        self.sock.close()


class _TcpConnection:
    def __init__(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock = sock
        self.out = bytearray()

    def flush(self) -> bool:
        """Write what the kernel takes now; False if the connection is dead."""
        if not self.out:
            return True
        try:
            n = self.sock.send(self.out)
        except (BlockingIOError, InterruptedError):
            return True
        except OSError:
            return False
        del self.out[:n]
        return True


class TcpLink(Link):
    """tcpin: accept up to MAX_PEERS clients; tcp: one outgoing connection, retried."""

    def __init__(self, index: int, spec: LinkSpec) -> None:
        super().__init__(index, spec)
        self.conns: dict[int, _TcpConnection] = {}
        self._next_id = 1
        self._listener: socket.socket | None = None
        self._retry_at = 0.0
        self._connecting: socket.socket | None = None
        if spec.kind is LinkKind.TCP_IN:
            self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((spec.host, spec.port))
            self._listener.listen(8)
            self._listener.setblocking(False)

    @property
    def is_stream(self) -> bool:
        return True

    def _add(self, sock: socket.socket) -> None:
        self.conns[self._next_id] = _TcpConnection(sock)
        self._next_id += 1
        self.generation += 1

    def _drop(self, cid: int) -> None:
        conn = self.conns.pop(cid, None)
        if conn is not None:
            conn.sock.close()
            self.generation += 1

    def _connect(self, now: float) -> None:
        if self._connecting is None:
            if self.conns or now < self._retry_at:
                return
            self._retry_at = now + TCP_RETRY_S
            self._connecting = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._connecting.setblocking(False)
            rc = self._connecting.connect_ex((self.spec.host, self.spec.port))
            if rc not in (0, errno.EINPROGRESS):
                self._connecting.close()
                self._connecting = None
                return
        rc = self._connecting.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if rc == 0:
            try:
                self._connecting.getpeername()
            except OSError:
                return  # still connecting
            self._add(self._connecting)
            self._connecting = None
        elif rc not in (errno.EINPROGRESS, errno.EALREADY):
            self._connecting.close()
            self._connecting = None

    def receive(self, now: float, budget: int) -> list[tuple[Address, bytes]]:
        if self._listener is not None:
            while len(self.conns) < MAX_PEERS:
                try:
                    sock, _ = self._listener.accept()
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                self._add(sock)
        else:
            self._connect(now)
        out: list[tuple[Address, bytes]] = []
        dead: list[int] = []
        for cid, conn in self.conns.items():
            if not conn.flush():
                dead.append(cid)
                continue
            if len(out) >= budget:
                continue
            try:
                data = conn.sock.recv(RECV_SIZE)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                dead.append(cid)
                continue
            if not data:
                dead.append(cid)
                continue
            self.received += 1
            out.append((cid, data))
        for cid in dead:
            self._drop(cid)
        return out

    def send(self, address: Address, data: bytes) -> None:
        conn = self.conns.get(address)  # type: ignore[arg-type]
        if conn is None or len(conn.out) + len(data) > MAX_TCP_OUT_BYTES:
            self.send_dropped += 1
            return
        conn.out += data
        self.sent += 1
        conn.flush()

    def broadcast(self, data: bytes) -> None:
        for cid in self.conns:
            self.send(cid, data)

    def has_peers(self) -> bool:
        return bool(self.conns)

    def local_address(self) -> tuple[str, int]:
        if self._listener is not None:
            return self._listener.getsockname()
        return ("", 0)

    def fds(self) -> list[int]:
        out = [c.sock.fileno() for c in self.conns.values()]
        if self._listener is not None:
            out.append(self._listener.fileno())
        return out

    def forget(self, address: Address) -> None:
        self._drop(address)  # type: ignore[arg-type]

    def close(self) -> None:
        for conn in self.conns.values():
            conn.sock.close()
        self.conns.clear()
        self.generation += 1
        if self._listener is not None:
            self._listener.close()
        if self._connecting is not None:
            self._connecting.close()


def open_link(index: int, spec: LinkSpec) -> Link:
    if spec.kind in (LinkKind.UDP_IN, LinkKind.UDP_OUT):
        return UdpLink(index, spec)
    return TcpLink(index, spec)
