"""One MAVLink link to the vehicle: open by URL, find the vehicle's heartbeat, send, and wait on
messages with deadlines (never sleeping); STATUSTEXT kept for refusals; a tlog of both directions.

    conn = Connection.open("udpin:127.0.0.1:14550", tlog=Path("run.tlog"))
    vehicle = conn.wait_heartbeat(5.0)          # NoVehicle says what was heard instead
    conn.send(conn.mav.command_long_encode(...))
    ack = conn.wait(lambda m: m.get_type() == "COMMAND_ACK", 3.0, "COMMAND_ACK for ARM")

URLs are pymavlink's (`mavutil.mavlink_connection`): udpin:HOST:PORT listens (the vehicle sends
to it; the default, since the autopilot sends to 127.0.0.1:14550), udpout:HOST:PORT sends first,
tcp:HOST:PORT connects. MAVLink 2 with the OBFN dialect (common + ESC_INFO, ESC_STATUS, FUNNEL),
attached to the mavutil connection by `obfn_protocol.mavconn` (the module says why that way).

The tlog is pymavlink's format (what `mavlogdump.py` and MAVProxy read): each frame as received
or sent, after an 8-byte big-endian timestamp in µs since the Unix epoch, as `mavutil.recv_msg`
writes it. Incoming and outgoing frames both go in, so a log shows what was asked and answered.
A background thread hands the buffered frames to the OS every `tlog_flush_s` (default 1 s), so a
kill -9 loses at most the frames of the last interval; the file always ends on a whole frame.

Errors carry the exit code the command line returns (`ExitCode`); nothing here exits.
"""

from __future__ import annotations

import math
import select
import struct
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ground_tools.events import EventReceiver
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mavconn import mavutil_module, open_connection
from obfn_protocol.modes import FlightMode

DEFAULT_URL = "udpin:127.0.0.1:14550"
GCS_SYSTEM = 255
GCS_COMPONENT = mavlink.MAV_COMP_ID_MISSIONPLANNER
HEARTBEAT_PERIOD_S = 1.0
ANNOUNCE_PERIOD_S = 0.5  # udpout/tcp: ask for a heartbeat this often until one comes
STATUSTEXT_KEEP = 64
DEFAULT_TLOG_FLUSH_S = 1.0  # a kill -9 loses at most this much of the tlog
_TLOG_STAMP = struct.Struct(">Q")

Msg = mavlink.MAVLink_message
_EVENT_MESSAGES = frozenset(("EVENT", "CURRENT_EVENT_SEQUENCE", "RESPONSE_EVENT_ERROR"))


class ExitCode(IntEnum):
    """`obfn-gcs` exit status (documented in --help)."""

    OK = 0
    ERROR = 1  # an I/O or other unexpected failure
    USAGE = 2  # bad arguments or values (argparse's code)
    TIMEOUT = 3  # the vehicle did not answer in time
    REFUSED = 4  # the vehicle answered with a refusal (MAV_RESULT / MAV_MISSION_RESULT not ACCEPTED)
    NO_VEHICLE = 5  # no vehicle heartbeat on the link
    BAD_FILE = 6  # a mission, parameter, key or log file that cannot be read
    INTERRUPTED = 130  # Ctrl-C


class GcsError(Exception):
    """Base of the ground station's errors; `exit_code` is what the command line returns."""

    exit_code: ExitCode = ExitCode.ERROR


class WaitTimeout(GcsError):
    """Nothing matching arrived before the deadline; the message says what was waited for."""

    exit_code = ExitCode.TIMEOUT

    def __init__(self, what: str, seconds: float, detail: str = "") -> None:
        self.what, self.seconds = what, seconds
        super().__init__(
            f"timed out after {seconds:g} s waiting for {what}" + (f" ({detail})" if detail else "")
        )


class NoVehicle(WaitTimeout):
    exit_code = ExitCode.NO_VEHICLE


class Refused(GcsError):
    """The vehicle refused: the result's MAVLink name and what the vehicle said (STATUSTEXT)."""

    exit_code = ExitCode.REFUSED

    def __init__(self, what: str, result_name: str, statustexts: tuple[str, ...] = ()) -> None:
        self.what, self.result_name, self.statustexts = what, result_name, statustexts
        said = "; vehicle says: " + " | ".join(statustexts) if statustexts else ""
        super().__init__(f"{what} refused: {result_name}{said}")


class FileFormatError(GcsError, ValueError):
    """A file that cannot be used; the message names the file and, where it can, the line."""

    exit_code = ExitCode.BAD_FILE


def json_safe(value: object) -> object:
    """NaN and ±inf → None, recursively (JSON has neither), numpy scalars → Python numbers."""
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, (list, tuple, np.ndarray)):
        return [json_safe(v) for v in value]
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    return value


def enum_name(enum: str, value: int) -> str:
    """The MAVLink name of `value` in `enum` (pymavlink's tables), or 'enum value' if unknown."""
    entry = mavlink.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else f"{enum} {value}"


@dataclass(frozen=True)
class VehicleInfo:
    """What the vehicle's heartbeat said."""

    system: int
    component: int
    mav_type: int
    autopilot: int
    armed: bool
    custom_mode: int
    system_status: int

    @property
    def mode_name(self) -> str:
        try:
            return FlightMode(self.custom_mode).name
        except ValueError:
            return f"custom mode {self.custom_mode}"

    def describe(self) -> str:
        return (
            f"system {self.system} component {self.component}: {enum_name('MAV_TYPE', self.mav_type)}, "
            f"{enum_name('MAV_AUTOPILOT', self.autopilot)}, {'armed' if self.armed else 'disarmed'}, "
            f"{self.mode_name}, {enum_name('MAV_STATE', self.system_status)}"
        )

    @classmethod
    def from_heartbeat(cls, m: Msg) -> VehicleInfo:
        return cls(
            m.get_srcSystem(),
            m.get_srcComponent(),
            m.type,
            m.autopilot,
            bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
            m.custom_mode,
            m.system_status,
        )


@dataclass(frozen=True)
class StatusText:
    received: float  # monotonic s
    severity: int
    text: str


class TlogWriter:
    """pymavlink's tlog: big-endian µs Unix timestamp, then the frame's bytes, per frame.

    Frames go into the file's buffer (`write` does no system call of its own until the buffer is
    full); a daemon thread flushes the buffer to the OS every `flush_interval_s`, off the
    per-frame path. What the OS has survives a kill -9 of this process (no fsync: that guards
    against power loss, not kills). The buffer takes whole frames (io.BufferedWriter empties itself
    before a frame that does not fit), so the file on disk always ends on a frame boundary.
    """

    def __init__(self, path: Path, flush_interval_s: float = DEFAULT_TLOG_FLUSH_S) -> None:
        if not (math.isfinite(flush_interval_s) and flush_interval_s > 0.0):
            raise ValueError(
                f"the tlog flush interval must be a positive number of seconds, got {flush_interval_s!r}"
            )
        self.path = Path(path)
        self.flush_interval_s = float(flush_interval_s)
        self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 (open until close(); the flusher owns it)
        self.frames = 0
        self.flush_error: OSError | None = None  # a failed background flush, raised by write and close
        self._stop = threading.Event()
        self._flusher = threading.Thread(
            target=self._flush_every_interval, name=f"tlog flush {self.path.name}", daemon=True
        )
        self._flusher.start()

    def _flush_every_interval(self) -> None:
        while not self._stop.wait(self.flush_interval_s):
            try:
                self._file.flush()  # io.BufferedWriter locks itself: safe against a concurrent write
            except OSError as exc:  # e.g. disk full: the writer says so at its next write
                self.flush_error = exc
                return

    def write(self, frame: bytes, unix_s: float | None = None) -> None:
        if self.flush_error is not None:
            raise self.flush_error
        usec = int((time.time() if unix_s is None else unix_s) * 1e6) & ~3  # as mavutil writes it
        self._file.write(_TLOG_STAMP.pack(usec) + frame)
        self.frames += 1

    def close(self) -> None:
        """Stop the flusher, then flush and close the file."""
        self._stop.set()
        self._flusher.join()
        self._file.close()
        if self.flush_error is not None:
            raise self.flush_error


class Connection:
    """A pymavlink connection with deadline waits, STATUSTEXT history, hooks and a tlog."""

    def __init__(
        self,
        conn: object,  # a pymavlink mavutil.mavfile
        url: str,
        tlog: Path | None = None,
        heartbeats: bool = False,
        tlog_flush_s: float = DEFAULT_TLOG_FLUSH_S,
    ) -> None:
        self.url = url
        self.conn = conn
        self.mav: mavlink.MAVLink = conn.mav
        self.tlog = TlogWriter(tlog, tlog_flush_s) if tlog is not None else None
        self.heartbeats = heartbeats  # send a GCS heartbeat every second while polling
        self.vehicle: VehicleInfo | None = None
        self.statustexts: deque[StatusText] = deque(maxlen=STATUSTEXT_KEEP)
        self.events = EventReceiver(self._request_events)  # the vehicle's typed events (EVENT)
        self.hooks: list[Callable[[Msg], None]] = []
        self.heard: Counter[tuple[int, int, str]] = Counter()  # (system, component, type) seen
        self._chunks: dict[tuple[int, int], list[str]] = {}
        self._next_heartbeat = 0.0
        self.received = 0

    @classmethod
    def open(
        cls,
        url: str = DEFAULT_URL,
        *,
        source_system: int = GCS_SYSTEM,
        source_component: int = GCS_COMPONENT,
        tlog: Path | None = None,
        heartbeats: bool = False,
        tlog_flush_s: float = DEFAULT_TLOG_FLUSH_S,
    ) -> Connection:
        """Open `url`; ValueError for a URL pymavlink cannot open (the message says why)."""
        if not 1 <= source_system <= 255:
            raise ValueError(f"source system must be 1..255, got {source_system}")
        if not (math.isfinite(tlog_flush_s) and tlog_flush_s > 0.0):
            raise ValueError(
                f"the tlog flush interval must be a positive number of seconds, got {tlog_flush_s!r}"
            )
        try:
            conn = open_connection(
                url,
                source_system=source_system,
                source_component=source_component,
                autoreconnect=True,
            )
        except (OSError, ValueError) as exc:
            raise ValueError(f"cannot open {url!r}: {exc}") from None
        try:
            return cls(conn, url, tlog, heartbeats, tlog_flush_s)
        except BaseException:
            conn.close()
            raise

    # --- identity --------------------------------------------------------------------------------
    @property
    def target(self) -> tuple[int, int]:
        """(system, component) of the vehicle, from its heartbeat."""
        if self.vehicle is None:
            raise RuntimeError("no vehicle yet: call wait_heartbeat first")
        return self.vehicle.system, self.vehicle.component

    @property
    def fd(self) -> int | None:
        return getattr(self.conn, "fd", None)

    @property
    def local_port(self) -> int:
        """The UDP port this end's socket is bound to (udpin's own, or udpout's ephemeral one: the
        port to hand a peer that answers to it)."""
        sock = getattr(self.conn, "port", None)  # pymavlink's udp mavfile keeps its socket there
        if sock is None:
            raise RuntimeError(f"{self.url!r} has no socket, so no local port")
        return int(sock.getsockname()[1])

    # --- sending ---------------------------------------------------------------------------------
    def send(self, msg: Msg) -> None:
        """Encode (signed if a key is set), send, and log the frame."""
        self.mav.send(msg)
        if self.tlog is not None:
            self.tlog.write(bytes(msg.get_msgbuf()))

    def send_heartbeat(self) -> None:
        self.send(
            mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
            )
        )

    # --- receiving -------------------------------------------------------------------------------
    def _take(self) -> Msg | None:
        """One already-arrived message, or None (non-blocking)."""
        while True:
            try:
                m = self.conn.recv_msg()
            except (OSError, mavlink.MAVError):
                return None
            if m is None:
                return None
            if m.get_type() == "BAD_DATA":
                continue
            self._arrived(m)
            return m

    def _arrived(self, m: Msg) -> None:
        self.received += 1
        if self.tlog is not None:
            self.tlog.write(bytes(m.get_msgbuf()))
        kind = m.get_type()
        self.heard[(m.get_srcSystem(), m.get_srcComponent(), kind)] += 1
        if kind == "STATUSTEXT" and self._from_vehicle(m):
            self._statustext(m)
        elif kind in _EVENT_MESSAGES and self._from_vehicle(m):
            self.events.on_message(m)
        elif kind == "HEARTBEAT" and self.vehicle is not None and self._from_vehicle(m):
            self.vehicle = VehicleInfo.from_heartbeat(m)
        for hook in self.hooks:
            hook(m)

    def _request_events(self, first: int, last: int) -> None:
        v = self.vehicle
        self.mav.request_event_send(v.system if v else 0, v.component if v else 0, first, last)

    def _from_vehicle(self, m: Msg) -> bool:
        return self.vehicle is None or m.get_srcSystem() == self.vehicle.system

    def _statustext(self, m: Msg) -> None:
        text = m.text.rstrip("\x00") if isinstance(m.text, str) else bytes(m.text).decode("ascii", "replace")
        chunk_id, seq = getattr(m, "id", 0), getattr(m, "chunk_seq", 0)
        if chunk_id == 0:
            self.statustexts.append(StatusText(time.monotonic(), m.severity, text))
            return
        key = (m.get_srcSystem(), chunk_id)  # a long text in 50-character chunks: join them
        parts = self._chunks.setdefault(key, [])
        if seq == 0:
            parts.clear()
        parts.append(text)
        if len(text) < 50:
            self.statustexts.append(StatusText(time.monotonic(), m.severity, "".join(parts)))
            del self._chunks[key]

    def poll(self, timeout: float) -> Msg | None:
        """The next message, waiting at most `timeout` seconds for one to arrive."""
        deadline = time.monotonic() + max(timeout, 0.0)
        while True:
            now = time.monotonic()
            if self.heartbeats and now >= self._next_heartbeat and self.vehicle is not None:
                self._next_heartbeat = now + HEARTBEAT_PERIOD_S
                self.send_heartbeat()
            m = self._take()
            if m is not None:
                return m
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return None
            if self.heartbeats:
                remaining = min(remaining, max(self._next_heartbeat - now, 0.0) + 1e-3)
            self._select(remaining)

    def _select(self, timeout: float) -> None:
        fd = self.fd
        if fd is None:  # a link without a file descriptor (not UDP/TCP/serial): pymavlink's own wait
            self.conn.select(timeout)
            return
        select.select([fd], [], [], timeout)

    def wait(
        self,
        match: Callable[[Msg], bool],
        timeout: float,
        what: str,
        on_message: Callable[[Msg], None] | None = None,
    ) -> Msg:
        """The first message satisfying `match` within `timeout` s; WaitTimeout naming `what`."""
        deadline = time.monotonic() + timeout
        while True:
            m = self.poll(deadline - time.monotonic())
            if m is None:
                if time.monotonic() >= deadline:
                    raise WaitTimeout(what, timeout)
                continue
            if match(m):
                return m
            if on_message is not None:
                on_message(m)

    def drain(self) -> int:
        """Take every message that has already arrived (hooks run); how many."""
        n = 0
        while self._take() is not None:
            n += 1
        return n

    def is_vehicle_message(self, m: Msg, kind: str) -> bool:
        return m.get_type() == kind and self.vehicle is not None and m.get_srcSystem() == self.vehicle.system

    # --- the vehicle -----------------------------------------------------------------------------
    def wait_heartbeat(self, timeout: float, system: int | None = None) -> VehicleInfo:
        """The first heartbeat of a vehicle (not a GCS, not ourselves), of `system` if given.
        NoVehicle says what was heard instead, so a wrong port or system id is obvious."""

        def is_vehicle(m: Msg) -> bool:
            return (
                m.get_type() == "HEARTBEAT"
                and m.type != mavlink.MAV_TYPE_GCS
                and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID
                and (system is None or m.get_srcSystem() == system)
            )

        deadline = time.monotonic() + timeout
        m: Msg | None = None
        try:
            while m is None:
                if self.must_speak_first:  # udpout / tcp: the vehicle learns of us only when we speak
                    self.send(
                        mavlink.MAVLink_command_long_message(
                            0,
                            0,
                            mavlink.MAV_CMD_REQUEST_MESSAGE,
                            0,
                            mavlink.MAVLINK_MSG_ID_HEARTBEAT,
                            0,
                            0,
                            0,
                            0,
                            0,
                            0,
                        )
                    )
                try:
                    m = self.wait(
                        is_vehicle,
                        min(ANNOUNCE_PERIOD_S, max(deadline - time.monotonic(), 0.0)),
                        f"a vehicle HEARTBEAT on {self.url}",
                    )
                except WaitTimeout:
                    if time.monotonic() >= deadline:
                        raise
        except WaitTimeout:
            raise NoVehicle(
                f"a vehicle HEARTBEAT on {self.url}" + (f" from system {system}" if system else ""),
                timeout,
                self.heard_summary(),
            ) from None
        self.vehicle = VehicleInfo.from_heartbeat(m)
        self.conn.target_system, self.conn.target_component = self.vehicle.system, self.vehicle.component
        return self.vehicle

    @property
    def must_speak_first(self) -> bool:
        """A link that sends first (udpout, tcp): the vehicle answers whoever spoke to it."""
        return not getattr(self.conn, "udp_server", True) or isinstance(self.conn, mavutil_module().mavtcp)

    def heard_summary(self) -> str:
        if not self.heard:
            return "nothing at all was received"
        kinds: dict[tuple[int, int], list[str]] = {}
        for (s, c, kind), n in sorted(self.heard.items()):
            kinds.setdefault((s, c), []).append(f"{n} {kind}")
        return "heard " + "; ".join(
            f"system {s} component {c}: {', '.join(v[:4])}" for (s, c), v in kinds.items()
        )

    def texts_since(self, mark: float) -> tuple[str, ...]:
        """STATUSTEXTs received since monotonic time `mark`."""
        return tuple(s.text for s in self.statustexts if s.received >= mark)

    def settle_texts(self, mark: float, window_s: float = 0.2) -> tuple[str, ...]:
        """STATUSTEXTs since `mark`, after reading for up to `window_s` more (the vehicle sends a
        refusal's reason at its next poll, which may come after the answer itself)."""
        deadline = time.monotonic() + window_s
        while not self.texts_since(mark):
            if self.poll(deadline - time.monotonic()) is None and time.monotonic() >= deadline:
                break
        self.drain()
        return self.texts_since(mark)

    # --- signing ---------------------------------------------------------------------------------
    def sign_with(self, key: bytes | None) -> None:
        """Sign everything sent with `key` and accept only frames signed with it (None: off)."""
        if key is None:
            self.conn.disable_signing()
            return
        self.conn.setup_signing(key, sign_outgoing=True)

    def close(self) -> None:
        self.conn.close()
        if self.tlog is not None:
            self.tlog.close()
