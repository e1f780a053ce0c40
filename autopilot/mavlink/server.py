"""The MAVLink vehicle side: links, dispatch, telemetry; one bounded `poll(now)` per loop tick.

    server = MavlinkServer(vehicle, MavlinkConfig(param_file=..., mission_file=...), ParamStore())
    every tick:  server.poll(time.monotonic())
    between ticks, when `fds()` are readable:  server.service(time.monotonic())
    on events:   server.announce(MAV_SEVERITY_INFO, "..."); server.item_reached(seq)

`poll` reads at most `max_datagrams` datagrams per link, answers them, sends what is due, and
returns; it never blocks (sockets are non-blocking, files are written by a background thread).
`service` is the receiving half alone (the same bound, the answers, no telemetry, no time-outs):
the loop calls it while it waits for its next deadline (`autopilot.loop.SocketWait`), so a mission
item is answered when it arrives rather than at the next tick. All time-outs run on the `now`
given to it, so a test drives the clock explicitly.
"""

from __future__ import annotations

import functools
import logging
import math
import select
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np

from autopilot.mavlink.codec import Codec, Refusal, scan
from autopilot.mavlink.command_handlers import VehicleCommands
from autopilot.mavlink.commands import CommandService, Outcome
from autopilot.mavlink.events import EventSender
from autopilot.mavlink.failsafe import GcsFailsafe
from autopilot.mavlink.links import DEFAULT_LINKS, Endpoint, Link, LinkSpec, Partner, UdpLink, open_link
from autopilot.mavlink.mission_protocol import MissionService
from autopilot.mavlink.params import ParamService
from autopilot.mavlink.signing import SigningManager
from autopilot.mavlink.storage import BackgroundWriter, WriteDone
from autopilot.mavlink.telemetry import Encoder, GeoOrigin, Schedule
from autopilot.mavlink.vehicle_api import Failsafe, GcsFailsafeAction, VehicleInterface, VehicleSnapshot
from autopilot.params_store import ParamStore
from obfn_protocol import events as wire_events
from obfn_protocol import mission as mission_file
from obfn_protocol import params as P
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import MissionItem
from obfn_protocol.params import ParamFileError

log = logging.getLogger(__name__)

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
)
STATUSTEXT_LEN = 50
STATUSTEXT_PER_POLL = 4
REFUSAL_LOG_INTERVAL_S = 5.0
DATAGRAM_BYTES = 1400  # below a 1500-byte Ethernet MTU with IP/UDP headers
EVERY_LINK = Endpoint(-1, 0)  # for the one-shot queue: send to every link


@dataclass(frozen=True)
class MavlinkConfig:
    links: tuple[LinkSpec, ...] = DEFAULT_LINKS
    param_file: Path | None = None  # MAVProxy format; loaded at start, saved on every change
    mission_file: Path | None = None  # QGC WPL 110; loaded at start, saved on every change
    key_file: Path | None = None  # signing key (hex, 0600)
    origin: GeoOrigin = GeoOrigin()
    max_datagrams: int = 32  # per link per poll

    def __post_init__(self) -> None:
        if self.max_datagrams < 1:
            raise ValueError("max_datagrams must be at least 1")


@dataclass
class MavlinkStats:
    received: int = 0  # messages accepted
    refused: np.ndarray = field(default_factory=lambda: np.zeros(len(Refusal), dtype=np.int64))  # by Refusal
    ignored: int = 0  # addressed to another system, or no handler

    def refusals(self, kind: Refusal) -> int:
        return int(self.refused[kind])


@functools.cache  # importlib.metadata reads the installed metadata (~0.5 ms): once, not per request
def _version_number() -> int:
    try:
        parts = [int(p) for p in metadata.version("obfn-autopilot").split(".")[:3]]
    except (metadata.PackageNotFoundError, ValueError):
        parts = [0, 0, 0]
    major, minor, patch = (parts + [0, 0, 0])[:3]
    return (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV


class MavlinkServer:
    def __init__(
        self,
        vehicle: VehicleInterface,
        config: MavlinkConfig = MavlinkConfig(),
        params: ParamStore | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.config = config
        self.params = params if params is not None else ParamStore()
        self.stats = MavlinkStats()
        self._statustext: deque[tuple[int, str]] = deque(maxlen=64)
        self._statustext_id = 0
        self.events = EventSender()
        self._once: deque[tuple[Endpoint, int]] = deque()
        self._later: deque[tuple[Endpoint, mavlink.MAVLink_message]] = deque()
        self._last_refusal_log = -1e9
        self._streams: dict[tuple[int, int], bytearray] = {}
        self.writer = BackgroundWriter()
        if config.param_file is not None and Path(config.param_file).exists():
            try:
                for w in self.params.load_file(config.param_file):
                    self.announce(mavlink.MAV_SEVERITY_WARNING, w)
            except (ParamFileError, OSError) as exc:
                log.error("parameter file refused, defaults kept: %s", exc)
                self.announce(mavlink.MAV_SEVERITY_ERROR, f"Parameter file refused, defaults kept: {exc}")
        self.system_id = self.params.get(P.MAV_SYSID)
        self.component_id = self.params.get(P.MAV_COMPID)
        try:
            self.signing = SigningManager(config.key_file, self.writer)
        except (ValueError, OSError):
            self.writer.close()
            raise
        self.links: list[Link] = []
        self.codecs: list[Codec] = []
        self.schedules: list[Schedule] = []
        self.encoder = Encoder(
            config.origin, lambda: len(self.missions.items), lambda: int(self.stats.refused.sum())
        )
        defaults = {mid: hz for mid, (hz, _) in self.encoder.streams.items()}
        try:
            for i, spec in enumerate(config.links):
                self.links.append(open_link(i, spec))
                self.codecs.append(Codec(self.system_id, self.component_id, self.signing.state, spec.trusted))
                self.schedules.append(Schedule(defaults))  # all links in step: one snapshot per tick
        except OSError:
            self.close()
            raise
        # one zero-timeout poll(2) tells which UDP sockets have data: no failed recvfrom per link per tick
        self._readable = select.poll()
        self._udp_fds = {link.fileno(): link for link in self.links if isinstance(link, UdpLink)}
        for fd in self._udp_fds:
            self._readable.register(fd, select.POLLIN)
        self._other_links = [link for link in self.links if not isinstance(link, UdpLink)]
        self._next_expiry = 0.0
        self.failsafe = GcsFailsafe()
        self.params_service = ParamService(
            self.params,
            self.send,
            self.broadcast,
            self.announce,
            lambda _r: self.save_params(),
            getattr(vehicle, "check_param", None),
        )
        self.missions = MissionService(self._load_mission(), self.send, self._commit_mission, self.announce)
        self.commands = CommandService(self._send_ack, self.announce, self._send_stream_now)
        self.commands.handlers.update(VehicleCommands(self).table)
        M = mavlink
        self._handlers: dict[int, Callable[[mavlink.MAVLink_message, Partner, float], None]] = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            M.MAVLINK_MSG_ID_COMMAND_LONG: self.commands.handle,
            M.MAVLINK_MSG_ID_COMMAND_INT: self.commands.handle,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: lambda m, p, t: self.params_service.request_list(p.endpoint),
            M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: lambda m, p, t: self.params_service.request_read(
                p.endpoint, m
            ),
            M.MAVLINK_MSG_ID_PARAM_SET: lambda m, p, t: self.params_service.set(m),
            M.MAVLINK_MSG_ID_MISSION_COUNT: lambda m, p, t: self.missions.count(p, m, t),
            M.MAVLINK_MSG_ID_MISSION_ITEM_INT: lambda m, p, t: self.missions.item(p, m, t),
            M.MAVLINK_MSG_ID_MISSION_ITEM: lambda m, p, t: self.missions.item(p, m, t),
            M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: lambda m, p, t: self.missions.request_list(p, m),
            M.MAVLINK_MSG_ID_MISSION_REQUEST_INT: lambda m, p, t: self.missions.request_item(p, m),
            M.MAVLINK_MSG_ID_MISSION_REQUEST: lambda m, p, t: self.missions.request_item(p, m),
            M.MAVLINK_MSG_ID_MISSION_REQUEST_PARTIAL_LIST: lambda m, p, t: self.missions.request_partial(
                p, m
            ),
            M.MAVLINK_MSG_ID_MISSION_WRITE_PARTIAL_LIST: lambda m, p, t: self.missions.write_partial(p, m, t),
            M.MAVLINK_MSG_ID_MISSION_ACK: lambda m, p, t: self.missions.ack(p, m),
            M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: lambda m, p, t: self.missions.clear_all(p, m, t),
            M.MAVLINK_MSG_ID_MISSION_SET_CURRENT: self._on_mission_set_current,
            M.MAVLINK_MSG_ID_SETUP_SIGNING: self._on_setup_signing,
            M.MAVLINK_MSG_ID_REQUEST_EVENT: self._on_request_event,
        }

    # --- public ----------------------------------------------------------------------------------
    @property
    def mission(self) -> tuple[MissionItem, ...]:
        """The stored mission."""
        return self.missions.items

    def link_address(self, index: int) -> tuple[str, int]:
        """The local (host, port) of link `index` (useful with port 0)."""
        return self.links[index].local_address()

    def announce(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT for every link (sent at the next poll; long text is chunked)."""
        log.log(logging.WARNING if severity <= mavlink.MAV_SEVERITY_WARNING else logging.INFO, "%s", text)
        self._statustext.append((severity, text))

    def report_event(self, code: wire_events.EventCode, severity: int, data: tuple, t_s: float) -> None:
        """A typed event as an EVENT for every link (sent at the next poll; `obfn_protocol.events`:
        the code's id, the severity, data's integers as arguments), t_s seconds since boot."""
        try:
            args = wire_events.arguments(data)
        except ValueError as exc:  # the event still goes out, its text in the STATUSTEXT beside it
            log.warning("%s: %s; sent without arguments", code.value, exc)
            args = wire_events.arguments(())
        self.events.emit(wire_events.EVENT_IDS[code], severity, args, int(t_s * 1000.0))

    def item_reached(self, seq: int) -> None:
        """The loop reached mission item `seq`: MISSION_ITEM_REACHED to every link."""
        self.broadcast(mavlink.MAVLink_mission_item_reached_message(seq))

    @property
    def busy(self) -> bool:
        """A transfer is under way (mission upload, parameter list): polling more often than
        once a tick finishes it sooner, since each step waits for the ground station's reply."""
        return self.missions.upload is not None or self.params_service.pending > 0

    def fds(self) -> list[int]:
        """The sockets a loop may wait on (select/poll) instead of sleeping until its next
        deadline, calling `service` when one is readable: a mission item is then answered when it
        arrives, not at the next tick. Ask again when `fds_generation` changed."""
        return [fd for link in self.links for fd in link.fds()]

    @property
    def fds_generation(self) -> int:
        """Changes whenever `fds()` would (a TCP client connected or left; UDP sockets are fixed)."""
        g = 0
        for link in self._other_links:
            g += link.generation
        return g

    def schedule(self, who: Partner) -> Schedule:
        return self.schedules[who.endpoint.link]

    def poll(self, now: float) -> int:
        """Bounded work: receive, answer, send what is due. Returns messages handled."""
        handled = self._read(now)
        if now >= self._next_expiry:
            self._next_expiry = now + 1.0
            for link in self.links:
                link.expire(now)
        self.commands.poll(now)
        self.missions.poll(now)
        self.params_service.poll()
        self._check_failsafe(now)
        self._flush_once()
        self._send_telemetry(now)
        self._flush_statustext()
        for msg in self.events.due(now):
            self.broadcast(msg)
        return handled

    def service(self, now: float) -> int:
        """Between ticks: receive (at most `max_datagrams` per link) and answer, nothing else
        (telemetry, retries and time-outs stay with `poll`). Returns messages handled."""
        handled = self._read(now)
        self._flush_once()
        return handled

    def close(self) -> None:
        """Flush pending files and close the sockets."""
        self.writer.close()
        for link in self.links:
            link.close()

    # --- receive ---------------------------------------------------------------------------------
    def _read(self, now: float) -> int:
        """What arrived, at most `max_datagrams` per link, parsed and dispatched."""
        if self.signing.enabled:
            self.signing.tick(time.time())
        handled = 0
        ready = [self._udp_fds[fd] for fd, _ in self._readable.poll(0)] if self._udp_fds else []
        for link in (*ready, *self._other_links) if self._other_links else ready:
            codec = self.codecs[link.index]
            for address, data in link.receive(now, self.config.max_datagrams):
                handled += self._receive(link, codec, address, data, now)
        return handled

    def _refused(self, kind: Refusal) -> None:
        self.stats.refused[kind] += 1

    def _receive(self, link: Link, codec: Codec, address, data: bytes, now: float) -> int:
        if link.is_stream:
            key = (link.index, address)
            buf = self._streams.setdefault(key, bytearray())
            buf += data
            result = scan(codec, bytes(buf), False, self._refused)
            del buf[: result.consumed]
            if len(buf) > 4096:  # no frame is that long: junk
                buf.clear()
                self._refused(Refusal.MALFORMED)
            if len(self._streams) > 4 * len(self.links) * 32:
                self._streams = {k: v for k, v in self._streams.items() if v}
        else:
            result = scan(codec, data, True, self._refused)
        endpoint = Endpoint(link.index, address)
        if result.messages:
            link.heard(address, now)
        for msg in result.messages:
            self._dispatch(msg, endpoint, now)
        if self.stats.refused.any() and now - self._last_refusal_log > REFUSAL_LOG_INTERVAL_S:
            self._last_refusal_log = now
            counts = {k.name: int(self.stats.refused[k]) for k in Refusal if self.stats.refused[k]}
            log.warning("MAVLink input refused so far: %s", counts)
        return len(result.messages)

    def _dispatch(self, msg: mavlink.MAVLink_message, endpoint: Endpoint, now: float) -> None:
        handler = self._handlers.get(msg.get_msgId())
        src_system = msg.get_srcSystem()
        if handler is None or (src_system == self.system_id and msg.get_srcComponent() == self.component_id):
            self.stats.ignored += 1
            return
        target_system = getattr(msg, "target_system", 0)
        target_component = getattr(msg, "target_component", 0)
        if target_system not in (0, self.system_id) or target_component not in (0, self.component_id):
            self.stats.ignored += 1
            return
        self.stats.received += 1
        handler(msg, Partner(endpoint, src_system, msg.get_srcComponent()), now)

    def _on_heartbeat(self, msg: mavlink.MAVLink_heartbeat_message, who: Partner, now: float) -> None:
        if msg.type == mavlink.MAV_TYPE_GCS:
            self.failsafe.heartbeat(now)

    def _on_request_event(self, msg: mavlink.MAVLink_request_event_message, who: Partner, now: float) -> None:
        for answer in self.events.answer(msg, who.system, who.component):
            self.send(who.endpoint, answer)

    def _on_setup_signing(self, msg: mavlink.MAVLink_setup_signing_message, who: Partner, now: float) -> None:
        if not self.codecs[who.endpoint.link].trusted:
            self.announce(
                mavlink.MAV_SEVERITY_WARNING,
                f"SETUP_SIGNING refused on untrusted link {self.links[who.endpoint.link].spec.url}",
            )
            return
        self.announce(
            mavlink.MAV_SEVERITY_NOTICE, self.signing.set_key(bytes(msg.secret_key), msg.initial_timestamp)
        )

    def _on_mission_set_current(
        self, msg: mavlink.MAVLink_mission_set_current_message, who: Partner, now: float
    ) -> None:
        outcome = self.set_mission_current(float(msg.seq))
        if outcome.result != mavlink.MAV_RESULT_ACCEPTED:
            self.announce(mavlink.MAV_SEVERITY_WARNING, outcome.reason)

    def set_mission_current(self, seq: float) -> Outcome:
        n = len(self.missions.items)
        if not (math.isfinite(seq) and seq == int(seq) and 0 <= seq < n):
            return Outcome.done(
                mavlink.MAV_RESULT_DENIED, f"Set current: item {seq:g} outside the mission (0..{n - 1})"
            )
        reasons = list(self.vehicle.set_mission_current(int(seq)))
        if reasons:
            return Outcome.done(
                mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "Set current refused: " + "; ".join(reasons)
            )
        self._once.append((EVERY_LINK, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT))  # link -1: every link
        return Outcome.done(mavlink.MAV_RESULT_ACCEPTED)

    def _check_failsafe(self, now: float) -> None:
        fs = self.failsafe
        if not fs.seen:
            return
        timeout_s = self.params.get(P.FS_GCS_TIMEOUT)
        if not fs.active and now - fs.last_heartbeat <= timeout_s:
            return  # heard within the timeout and not in failsafe: check() has nothing to say, whatever the action
        action = GcsFailsafeAction(self.params.get(P.FS_GCS_ENABLE))
        event = fs.check(now, action, timeout_s)
        if event is None:
            return
        self.encoder.gcs_failsafe = Failsafe.GCS if event.active else Failsafe.NONE
        severity = mavlink.MAV_SEVERITY_CRITICAL if event.active else mavlink.MAV_SEVERITY_NOTICE
        self.announce(severity, event.reason)
        code = (
            wire_events.EventCode.FAILSAFE_RAISED if event.active else wire_events.EventCode.FAILSAFE_CLEARED
        )
        self.report_event(code, severity, (Failsafe.GCS,), now)
        self.vehicle.on_failsafe(event)

    # --- send ------------------------------------------------------------------------------------
    def send(self, endpoint: Endpoint, msg: mavlink.MAVLink_message) -> None:
        self.links[endpoint.link].send(endpoint.address, self.codecs[endpoint.link].encode(msg))

    def broadcast(self, msg: mavlink.MAVLink_message) -> None:
        for link, codec in zip(self.links, self.codecs):
            if link.has_peers():
                link.broadcast(codec.encode(msg))

    def send_later(self, endpoint: Endpoint, msg: mavlink.MAVLink_message) -> None:
        """Send after this poll's ACKs (a command's answer follows its ACK)."""
        self._later.append((endpoint, msg))

    def _send_ack(self, who: Partner, command: int, result: int) -> None:
        self.send(
            who.endpoint,
            mavlink.MAVLink_command_ack_message(command, result, 0, 0, who.system, who.component),
        )

    def _send_stream_now(self, msg_id: int) -> None:
        """`msg_id`'s stream at once, from a fresh snapshot, on every link that streams it."""
        messages: tuple = ()
        for link, codec, schedule in zip(self.links, self.codecs, self.schedules):
            if link.has_peers() and schedule.has(msg_id) and schedule.interval_us(msg_id) > 0:
                messages = messages or self.encoder.streams[msg_id][1](self.vehicle.snapshot())
                for m in messages:
                    link.broadcast(codec.encode(m))

    def can_send_once(self, msg_id: int) -> bool:
        return msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION or msg_id in self.encoder.streams

    def send_once(self, endpoint: Endpoint, msg_id: int) -> None:
        self._once.append((endpoint, msg_id))

    def autopilot_version(self) -> mavlink.MAVLink_autopilot_version_message:
        return mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES, _version_number(), 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0, [0] * 18
        )

    def _flush_once(self) -> None:
        while self._later:
            self.send(*self._later.popleft())
        snap: VehicleSnapshot | None = None
        while self._once:
            endpoint, msg_id = self._once.popleft()
            if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                messages: tuple = (self.autopilot_version(),)
            else:
                snap = snap or self.vehicle.snapshot()
                messages = self.encoder.streams[msg_id][1](snap)
            for m in messages:
                if endpoint.link < 0:
                    self.broadcast(m)
                else:
                    self.send(endpoint, m)

    def _send_telemetry(self, now: float) -> None:
        """The due streams of each link, their frames joined into one datagram per link (every
        MAVLink client parses several frames in a datagram), at most DATAGRAM_BYTES each."""
        snap: VehicleSnapshot | None = None
        built: dict[int, tuple] = {}
        for link, codec, schedule in zip(self.links, self.codecs, self.schedules):
            if not link.has_peers():
                continue
            due = schedule.due_now(now)
            if not due:
                continue
            batch = bytearray()
            for msg_id in due:
                messages = built.get(msg_id)
                if messages is None:
                    snap = snap or self.vehicle.snapshot()
                    messages = built[msg_id] = self.encoder.streams[msg_id][1](snap)
                for m in messages:
                    frame = codec.encode(m)
                    if len(batch) + len(frame) > DATAGRAM_BYTES:
                        link.broadcast(bytes(batch))
                        batch.clear()
                    batch += frame
            link.broadcast(bytes(batch))

    def _flush_statustext(self) -> None:
        for _ in range(min(STATUSTEXT_PER_POLL, len(self._statustext))):
            severity, text = self._statustext.popleft()
            raw = text.encode("ascii", "replace")
            chunks = [raw[i : i + STATUSTEXT_LEN] for i in range(0, max(len(raw), 1), STATUSTEXT_LEN)]
            msg_id = 0
            if len(chunks) > 1:
                self._statustext_id = self._statustext_id % 0xFFFF + 1
                msg_id = self._statustext_id
            for k, chunk in enumerate(chunks):
                self.broadcast(mavlink.MAVLink_statustext_message(severity, chunk, msg_id, k))

    # --- persistence -----------------------------------------------------------------------------
    def save_params(self, done: WriteDone | None = None) -> None:
        if self.config.param_file is None:
            if done is not None:
                done(OSError("no parameter file configured"))
            return
        self.writer.submit(self.config.param_file, self.params.to_text().encode("ascii"), done=done)

    def _load_mission(self) -> tuple[MissionItem, ...]:
        path = self.config.mission_file
        if path is None or not Path(path).exists():
            return ()
        try:
            return mission_file.from_wpl(Path(path).read_text(encoding="ascii"), str(path))
        except (ValueError, OSError) as exc:
            log.error("mission file refused, starting with no mission: %s", exc)
            self.announce(mavlink.MAV_SEVERITY_ERROR, f"Mission file refused: {exc}")
            return ()

    def _commit_mission(self, items: tuple[MissionItem, ...]) -> None:
        if self.config.mission_file is not None:
            self.writer.submit(self.config.mission_file, mission_file.to_wpl(items).encode("ascii"))
        self.vehicle.mission_changed(items)
        self._once.append((EVERY_LINK, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT))
