"""Fuzz targets: the real components, fed one input at a time, every invariant checked after each.

A broken invariant raises `Violation`; any other exception out of a component is a crash (the
tests let it propagate, the benchmark counts it). The clock is explicit everywhere.

`MavlinkTarget` — a `MavlinkServer` over the stand-in vehicle with an udpout ground-station link
and an udpin link. Inputs go to the server's per-datagram handler (`MavlinkServer._receive`, what
`poll` calls for each datagram a link read) so that a long run is not limited by sockets; the
tests also send them through real UDP. The server is polled every 2.5 ms of simulated time (a
400 Hz loop). Invariants:
- every message that reaches a handler and changes something changes only what it may: a PARAM_SET
  of a known name, REAL32, in range, sets that one value; a mission is replaced only by a completed
  upload, CLEAR_ALL or COUNT 0, and every stored item passes `mission.validate`; the vehicle is
  armed, moded, started, motor-tested or fault-injected only by the command that does it, with
  valid arguments (a motor test's command finite in [-1, 1], a fault's severity in [0, 1]);
- a message addressed to another system or component, or claiming the vehicle's own id, changes
  nothing; the signing key never changes (no link is trusted);
- with a key set: only genuine frames (signed with the key, never seen before) reach a handler;
- `poll` changes nothing but the GCS failsafe (and only once a GCS was heard);
- the ground station hears exactly one HEARTBEAT in every simulated second.

`SensorLinkTarget` — the autopilot's `SensorLinkReceiver` decoder, one datagram at a time, and the
navigation filter fed what it produced: records of the right types; an estimate that is not
finite is never reported healthy (absurd but finite readings can make the EKF diverge: counted).

`CanTarget` — `SimulatedEscs` (over the plant's `BankEscBackend`, checked) and the autopilot's
`ThrusterCommander` on one virtual bus, the commander sending a new command every 2.5 ms:
- what reaches the ESC backend is finite, in [-1, 1], for thrusters 0..7 in order, and each
  8-vector is one that was sent (or zero: the 200 ms timeout); fault writes are in range;
- the commander's health weights lie in [0, 1] and its per-ESC state is always readable.

`check_param_text`, `check_mission_text` — the file loaders: refused whole with a ValueError that
names the file and line, and the store unchanged; or every value loaded valid.
"""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from autopilot.estimation import ImuSample, Measurement, NavFilter, PerfectState
from autopilot.estimation.measurements import (
    DepthSample,
    DvlSample,
    HeadingSample,
    MagSample,
    PressureSample,
    UsblFix,
)
from autopilot.mavlink.codec import SIGNATURE_LEN, V2_HEADER
from autopilot.mavlink.commands import CommandArgs
from autopilot.mavlink.links import LinkSpec
from autopilot.mavlink.server import MavlinkConfig, MavlinkServer
from autopilot.mavlink.vehicle_api import N_THRUSTERS, FailureType
from autopilot.params_store import ParamStore
from autopilot.sensor_link import SensorLinkConfig, SensorLinkReceiver
from autopilot.vehicle.params import ThrusterSpec
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import MAX_MISSION_ITEMS, MissionItem, from_wpl, to_wpl, validate
from obfn_protocol.mission_messages import item_from_message
from obfn_protocol.modes import FlightMode
from obfn_protocol.params import ParamFileError
from sil_plant.io.escs import BankEscBackend
from sil_plant.world.thrusters import ThrusterBank
from testkit.mavlink_harness import StandInVehicle
from thruster_bus.commander import ThrusterCommander
from thruster_bus.esc_node import ESC_PARAMS, SimulatedEscs
from thruster_bus.health import ThrusterHealth
from thruster_bus.messages import COMMAND_SCALE

from .inputs import KEY, SENSOR_IDS, CanInputs, MavlinkInputs

M = mavlink
ACCEPTED = M.MAV_MISSION_ACCEPTED
MISSION_WRITES = (M.MAVLINK_MSG_ID_MISSION_ITEM_INT, M.MAVLINK_MSG_ID_MISSION_ITEM)
COMMANDS = (M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT)
LOOP_DT_S = 1.0 / 400.0
ESC_RANGES = {p.name: (p.min, p.max) for p in ESC_PARAMS}


class Violation(AssertionError):
    """An invariant broken by an input (the message says which and why)."""


def udp_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def drain(sock: socket.socket) -> list[bytes]:
    out: list[bytes] = []
    while True:
        try:
            out.append(sock.recv(65535))
        except (BlockingIOError, InterruptedError):
            return out


def count_heartbeats(datagrams: Sequence[bytes], system: int = 1) -> int:
    """HEARTBEATs from `system` in the vehicle's datagrams, found by walking its MAVLink 2 frame
    headers (what the vehicle sends is well formed; parsing every frame would cost more than the
    fuzzing it checks)."""
    n = 0
    for d in datagrams:
        i, end = 0, len(d)
        while i + V2_HEADER <= end and d[i] == M.PROTOCOL_MARKER_V2:
            n += d[i + 5] == system and d[i + 7] == d[i + 8] == d[i + 9] == M.MAVLINK_MSG_ID_HEARTBEAT
            i += V2_HEADER + d[i + 1] + 2 + (SIGNATURE_LEN if d[i + 2] & M.MAVLINK_IFLAG_SIGNED else 0)
    return n


# --- MAVLink --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VehicleState:
    """What an input may change, compared before and after each message."""

    param_version: int  # ParamStore.version: moves on every change (the values are compared then)
    mission: tuple[MissionItem, ...]
    armed: bool
    mode: FlightMode
    mission_seq: int
    calls: tuple[tuple[str, int], ...]
    motor_tests: int
    missions_committed: int
    failsafe_events: int
    key: bytes | None

    def differences(self, other: VehicleState) -> list[str]:
        return [f for f in self.__dataclass_fields__ if getattr(self, f) != getattr(other, f)]


def _command_name(command: int) -> str:
    e = M.enums["MAV_CMD"]
    return e[command].name if command in e else str(command)


class MavlinkTarget:
    """A MavlinkServer checked after every message (see the module docstring)."""

    def __init__(
        self,
        signed: bool = False,
        genuine_share: float = 0.25,
        param_file: Path | None = None,
        mission_file: Path | None = None,
    ) -> None:
        self.vehicle = StandInVehicle()
        self.gcs = udp_socket()  # the ground station the vehicle streams to: heartbeats counted here
        self.gcs.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)  # fuzzed stream rates reach 100 Hz
        self._heartbeats = 0
        self.sink = (
            udp_socket()
        )  # answers to the fuzzer's datagrams (never read; the kernel drops the overflow)
        self.sink_address = self.sink.getsockname()
        links = (
            LinkSpec.parse(f"udpout:127.0.0.1:{self.gcs.getsockname()[1]}"),
            LinkSpec.parse("udpin:127.0.0.1:0"),
        )
        self.server = MavlinkServer(
            self.vehicle, MavlinkConfig(links=links, param_file=param_file, mission_file=mission_file)
        )
        self.signed = signed
        if signed:
            self.server.signing.set_key(KEY)
        handled = tuple(sorted(self.server._handlers))  # what the server dispatches (its handler table)
        streams = tuple(sorted(self.server.encoder.streams))
        self.inputs = MavlinkInputs(handled, streams, signed=signed, genuine_share=genuine_share)
        self.store = self.server.params
        self.defaults = self.params()
        self._params = self.defaults  # the values at the last state judged
        self.now = 100.0
        self.inputs_fed = 0
        self.dispatched = 0
        self.changes = 0  # messages that changed the vehicle's state (valid and authorised)
        self.heartbeat_windows: list[int] = []
        self._accepted: set[bytes] = set()
        self._confirm = True
        self._dispatch = self.server._dispatch
        self.server._dispatch = self._checked  # every dispatched message goes through the oracle
        self.vehicle.time_s = self.now
        self.server.poll(self.now)  # the streams start here: HEARTBEAT at now + k s
        self._window_end = self.now + 0.5
        self._expected = self.state()

    # --- driving ---------------------------------------------------------------------------------
    def feed(self, data: bytes, link: int = 1) -> None:
        """One datagram, as link `link` would hand it to the server (no socket involved)."""
        self.inputs_fed += 1
        self.server._receive(
            self.server.links[link], self.server.codecs[link], self.sink_address, data, self.now
        )

    def step(self, dt: float = LOOP_DT_S) -> None:
        """One loop tick: advance the clock and poll; confirm pending fault injections (alternately
        as applied and as failed, as an ESC would answer)."""
        self.now += dt
        self.vehicle.time_s = self.now
        if self.vehicle.injections:
            self.vehicle.confirm_injections(self._confirm)
            self._confirm = not self._confirm
        self.server.poll(self.now)
        self._judge_idle(self.state())
        self._heartbeats += count_heartbeats(drain(self.gcs))  # a ground station reads as it comes
        if self.now >= self._window_end:
            self._window_end += 1.0
            n, self._heartbeats = self._heartbeats, 0
            self.heartbeat_windows.append(n)
            if n != 1:
                raise Violation(
                    f"{n} HEARTBEATs in the simulated second before t = {self.now:.3f} s (expected 1)"
                )

    def run(self, rng, inputs: int) -> None:
        """`inputs` fuzz inputs, a poll after each, on both links."""
        for k in range(inputs):
            for data in self.inputs.datagrams(rng):
                self.feed(data, link=k & 1)
            self.step()

    def close(self) -> None:
        self.server.close()
        self.gcs.close()
        self.sink.close()

    # --- the oracle ------------------------------------------------------------------------------
    def state(self) -> VehicleState:
        v = self.vehicle
        return VehicleState(
            self.store.version,
            self.server.mission,
            v.armed,
            v.mode,
            v.mission_seq,
            tuple(sorted(v.calls.items())),
            len(v.motor_tests),
            len(v.missions),
            len(v.failsafe_events),
            self.server.signing.state.secret_key,
        )

    def params(self) -> tuple[float, ...]:
        return tuple(self.store.raw(i) for i in range(len(self.store)))

    def _judge_idle(self, now_state: VehicleState) -> None:
        """Between messages only the GCS failsafe may act, and only after a GCS was heard."""
        diff = self._expected.differences(now_state)
        if diff and (diff != ["failsafe_events"] or not self.server.failsafe.seen):
            raise Violation(f"state changed with no message: {diff}")
        self._expected = now_state

    def _checked(self, msg: mavlink.MAVLink_message, endpoint, now: float) -> None:
        before = self.state()
        self._judge_idle(before)
        if self.signed and msg.get_msgId() != M.MAVLINK_MSG_ID_RADIO_STATUS:  # RADIO_STATUS passes unsigned
            buf = bytes(msg.get_msgbuf())
            if buf not in self.inputs.genuine:
                raise Violation(f"{msg.get_type()} not signed with the key reached a handler: {buf.hex()}")
            if buf in self._accepted:
                raise Violation(f"replayed {msg.get_type()} reached a handler: {buf.hex()}")
            self._accepted.add(buf)
            if len(self.inputs.accepted) < 256:
                self.inputs.accepted.append(buf)
            else:
                self.inputs.accepted[self.dispatched % 256] = buf
        self.dispatched += 1
        self._dispatch(msg, endpoint, now)
        after = self.state()
        self._expected = after
        if after != before:
            self.changes += 1
            try:
                self._judge(msg, before, after)
            except Violation as exc:
                raise Violation(f"{exc} [{msg}]") from None

    def _judge(self, msg: mavlink.MAVLink_message, b: VehicleState, a: VehicleState) -> None:
        s = self.server
        mid = msg.get_msgId()
        diff = b.differences(a)
        elsewhere = getattr(msg, "target_system", 0) not in (0, s.system_id) or getattr(
            msg, "target_component", 0
        ) not in (0, s.component_id)
        if elsewhere or (msg.get_srcSystem(), msg.get_srcComponent()) == (s.system_id, s.component_id):
            raise Violation(f"a message for someone else (or from our own id) changed {diff}")
        if a.key != b.key:
            raise Violation("the signing key changed over an untrusted link")
        if a.failsafe_events != b.failsafe_events:
            raise Violation("a message fired the GCS failsafe")
        if a.param_version != b.param_version:
            params = self.params()
            if params != self._params:
                self._judge_params(msg, b, self._params, params)
            self._params = params
        if a.mission is not b.mission or a.missions_committed != b.missions_committed:
            self._judge_mission(msg, a)
        called = {k for k, n in a.calls if dict(b.calls).get(k, 0) != n}
        if called or a.motor_tests != b.motor_tests:
            self._judge_command(msg, b, a, called)
        elif (a.armed, a.mode) != (b.armed, b.mode):
            raise Violation(f"armed/mode changed without a vehicle call: {diff}")
        if a.mission_seq != b.mission_seq:
            allowed = mid == M.MAVLINK_MSG_ID_MISSION_SET_CURRENT or (
                mid in COMMANDS and msg.command in (M.MAV_CMD_DO_SET_MISSION_CURRENT, M.MAV_CMD_MISSION_START)
            )
            if not allowed or not 0 <= a.mission_seq < len(a.mission):
                raise Violation(f"mission item {a.mission_seq} made current (mission of {len(a.mission)})")

    def _judge_params(
        self, msg: mavlink.MAVLink_message, b: VehicleState, old: tuple[float, ...], new: tuple[float, ...]
    ) -> None:
        changed = [i for i, (x, y) in enumerate(zip(old, new)) if x != y]
        if msg.get_msgId() == M.MAVLINK_MSG_ID_PARAM_SET:
            i = self.store.index_of(msg.param_id)
            d = self.store.registry[i] if i >= 0 else None
            if (
                d is not None
                and changed == [i]
                and msg.param_type == M.MAV_PARAM_TYPE_REAL32
                and self.store.check(d, msg.param_value) == ""
                and math.isfinite(new[i])
            ):
                return
            raise Violation(
                f"PARAM_SET {msg.param_id!r}={msg.param_value!r} type {msg.param_type} changed {changed}"
            )
        if msg.get_msgId() in COMMANDS and msg.command == M.MAV_CMD_PREFLIGHT_STORAGE and not b.armed:
            p = CommandArgs.from_message(msg).params
            if p[0] == 2.0 and new == self.defaults:
                return
        raise Violation(f"{msg.get_type()} changed parameters {changed}")

    def _judge_mission(self, msg: mavlink.MAVLink_message, a: VehicleState) -> None:
        items = a.mission
        if len(items) > MAX_MISSION_ITEMS:
            raise Violation(f"{len(items)} items stored")
        bad = [k for k, it in enumerate(items) if validate(it) != ACCEPTED]
        if bad:
            raise Violation(f"invalid items {bad} stored: {[items[k] for k in bad]}")
        if not self.vehicle.missions or self.vehicle.missions[-1] is not items:
            raise Violation("the vehicle was not told of the new mission")
        mid = msg.get_msgId()
        if mid in MISSION_WRITES:
            item = item_from_message(msg)
            if not (msg.seq < len(items) and items[msg.seq].same_as(item)):
                raise Violation(f"the last item received is not the one stored at {msg.seq}")
            return
        cleared = (
            mid == M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL and msg.mission_type in (0, M.MAV_MISSION_TYPE_ALL)
        ) or (mid == M.MAVLINK_MSG_ID_MISSION_COUNT and msg.count == 0 and msg.mission_type == 0)
        if not (cleared and items == ()):
            raise Violation(f"{msg.get_type()} replaced the mission")

    def _judge_command(
        self, msg: mavlink.MAVLink_message, b: VehicleState, a: VehicleState, called: set[str]
    ) -> None:
        if msg.get_msgId() not in COMMANDS:
            raise Violation(f"{msg.get_type()} made vehicle calls {called}")
        args = CommandArgs.from_message(msg)
        p, cmd, name = args.params, args.command, _command_name(args.command)
        v = self.vehicle
        rules = {
            "arm": cmd == M.MAV_CMD_COMPONENT_ARM_DISARM and p[0] == 1.0,
            "disarm": cmd == M.MAV_CMD_COMPONENT_ARM_DISARM and p[0] == 0.0,
            "set_mode": cmd == M.MAV_CMD_DO_SET_MODE
            and math.isfinite(p[0])
            and int(p[0]) & 1 == 1
            and p[1] in tuple(float(m) for m in FlightMode)
            and a.mode == FlightMode(int(p[1])),
            "start_mission": cmd == M.MAV_CMD_MISSION_START
            and len(a.mission) > 0
            and 0 <= p[0] < len(a.mission),
            "inject_failure": cmd == M.MAV_CMD_INJECT_FAILURE and self._injection_ok(b),
        }
        for call in called:
            if not rules.get(call, False):
                raise Violation(f"{name} {p} made the call {call!r}")
        if a.motor_tests != b.motor_tests:
            t = v.motor_tests[-1]
            ok = (
                cmd == M.MAV_CMD_DO_MOTOR_TEST
                and not b.armed
                and a.motor_tests == b.motor_tests + 1
                and 1 <= t.thruster <= N_THRUSTERS
                and 1 <= t.count <= N_THRUSTERS - t.thruster + 1
                and math.isfinite(t.command)
                and -1.0 <= t.command <= 1.0
                and 0.0 < t.duration_s <= 30.0
            )
            if not ok:
                raise Violation(f"{name} {p} made the motor test {t}")
        if a.armed != b.armed and not called & {"arm", "disarm"}:
            raise Violation(f"{name} changed armed without arm/disarm")

    def _injection_ok(self, b: VehicleState) -> bool:
        idx = self.store.index_of("SYS_FAILURE_EN")
        if self._params[idx] != 1.0 or not self.vehicle.injections:
            return False
        request, _ = self.vehicle.injections[-1]
        return (
            0 < len(request.thrusters) <= N_THRUSTERS
            and all(1 <= k <= N_THRUSTERS for k in request.thrusters)
            and isinstance(request.kind, FailureType)
            and 0.0 <= request.severity <= 1.0
            and math.isfinite(request.time_constant_s)
            and request.time_constant_s > 0.0
        )


# --- sensor link ----------------------------------------------------------------------------------
MEASUREMENTS = (ImuSample, MagSample, PressureSample, DvlSample, UsblFix, PerfectState)  # the link's (raw)


class SensorLinkTarget:
    """The autopilot's sensor-link decoder and (with `estimate`) the navigation filter behind it."""

    def __init__(self, estimate: bool = False) -> None:
        self.receiver = SensorLinkReceiver(SensorLinkConfig(port=0))
        self.inputs = MavlinkInputs(SENSOR_IDS)
        self.filter: NavFilter | None = None
        if estimate:
            self.filter = NavFilter()
            self.filter.initialize(0.0, np.zeros(6))
        self.records = 0
        self.outcomes: dict[str, int] = {}
        self.diverged = 0  # estimates that went non-finite (each reported unhealthy)
        self.now = 0.0

    def feed(self, data: bytes) -> None:
        """One datagram through the decoder (`SensorLinkReceiver._datagram`, what `poll` calls for
        each datagram); with a filter, its records on into it, re-timed to the filter's clock."""
        self.now += LOOP_DT_S
        self.receiver._datagram(data, self.now)
        records = self.receiver.take()
        for r in records:
            if not isinstance(r, MEASUREMENTS):
                raise Violation(f"the decoder produced a {type(r).__name__}")
        self.records += len(records)
        if self.filter is not None:
            self._estimate(records)

    def _estimate(self, records: list[Measurement]) -> None:
        f = self.filter
        assert f is not None
        f.predict(self.now, np.zeros(6))
        for r in f.preprocess(records):  # the raw compass and pressure readings: heading and depth
            outcome = f.feed(_at(r, self.now))
            self.outcomes[outcome.name] = self.outcomes.get(outcome.name, 0) + 1
        est = f.estimate()
        if not (
            np.isfinite(est.eta).all()
            and np.isfinite(est.eta_dot).all()
            and np.isfinite(est.covariance).all()
        ):
            if est.healthy:
                raise Violation(f"a non-finite estimate reported healthy after {records}: {est}")
            self.diverged += 1  # the filter's defined reaction: unhealthy (the autopilot surfaces)
            f.initialize(self.now, np.zeros(6))  # what a re-alignment would do

    def close(self) -> None:
        self.receiver.close()


def _at(r: Measurement, t: float) -> Measurement:
    """The record with its time stamps moved to `t` (so that the filter fuses it, not drops it)."""
    if isinstance(r, UsblFix):
        return UsblFix(t, t, r.position, r.sigma)
    if isinstance(r, ImuSample):
        return ImuSample(t, r.gyro, r.accel)
    if isinstance(r, HeadingSample):
        return HeadingSample(t, r.yaw)
    if isinstance(r, DepthSample):
        return DepthSample(t, r.z)
    if isinstance(r, DvlSample):
        return DvlSample(t, r.velocity, r.valid)
    return r


# --- CAN ------------------------------------------------------------------------------------------
class CheckedBackend:
    """The plant's ESC backend (`BankEscBackend` over a `ThrusterBank`), asserting on every call."""

    def __init__(self) -> None:
        self.inner = BankEscBackend(ThrusterBank(ThrusterSpec(), N_THRUSTERS))
        self.calls: list[tuple[int, float]] = []
        self.faults = 0

    def set_command(self, index: int, value: float) -> None:
        if not (0 <= index < N_THRUSTERS and math.isfinite(value) and -1.0 <= value <= 1.0):
            raise Violation(f"ESC backend got command {value!r} for thruster {index}")
        self.calls.append((index, value))
        self.inner.set_command(index, value)

    def telemetry(self, index: int):
        return self.inner.telemetry(index)

    def set_fault(
        self, index: int, kind: int, loss: float, tau_s: float, period_s: float, duty: float
    ) -> None:
        for name, value in (
            ("FAULT_LOSS", loss),
            ("FAULT_TAU", tau_s),
            ("FAULT_PERIOD", period_s),
            ("FAULT_DUTY", duty),
            ("FAULT_TYPE", kind),
        ):
            lo, hi = ESC_RANGES[name]
            if not (math.isfinite(value) and lo <= value <= hi):
                raise Violation(f"ESC backend got fault {name} = {value!r}")
        self.faults += 1
        self.inner.set_fault(index, kind, loss, tau_s, period_s, duty)


class CanTarget:
    """ESC nodes and the commander on one virtual bus, fuzzed from a third node (see module doc)."""

    def __init__(
        self,
        channel: str,
        seed: int = 0,
        esc_bus: can.BusABC | None = None,
        autopilot_bus: can.BusABC | None = None,
    ) -> None:
        """`esc_bus`, `autopilot_bus`: the nodes' connections (default: the virtual `channel`)."""
        self.t = 0.0
        clock = self.clock
        self.tx = can.Bus(interface="virtual", channel=channel)
        self.backend = CheckedBackend()
        self.escs = SimulatedEscs(
            esc_bus or can.Bus(interface="virtual", channel=channel), self.backend, clock=clock
        )
        self.commander = ThrusterCommander(
            autopilot_bus or can.Bus(interface="virtual", channel=channel), clock=clock
        )
        self.inputs = CanInputs()
        self._rng = np.random.default_rng(seed)
        self.frames_fed = 0
        self.commands_delivered = 0
        self.timeouts_delivered = 0
        self.wrong_commands: list[tuple[float, ...]] = []  # delivered but never sent (CRC-16 escapes)
        self._zero = (0.0,) * N_THRUSTERS

    def clock(self) -> float:
        return self.t

    def feed(self, frames: Sequence[can.Message]) -> None:
        for f in frames:
            self.tx.send(f)
        self.frames_fed += len(frames)

    def step(self, dt: float = LOOP_DT_S) -> None:
        """One autopilot tick: a new command (random, in [-1, 1]); the ESCs and the commander
        poll; the backend's calls are checked."""
        self.t += dt
        u = self._rng.uniform(-1.0, 1.0, N_THRUSTERS)
        ints = np.rint(u * COMMAND_SCALE)
        self.inputs.sent_commands.add(tuple(max(-1.0, int(c) / COMMAND_SCALE) for c in ints))
        self.commander.send(u)
        self.escs.poll()
        self.commander.poll()
        while self.tx.recv(0.0) is not None:  # the fuzzer's node hears everyone: keep its queue empty
            pass
        self._check_backend()
        self._check_commander()

    def _check_backend(self) -> None:
        calls = self.backend.calls
        if len(calls) % N_THRUSTERS:
            raise Violation(f"ESC backend calls not in whole commands: {calls}")
        for k in range(0, len(calls), N_THRUSTERS):
            group = calls[k : k + N_THRUSTERS]
            if [i for i, _ in group] != list(range(N_THRUSTERS)):
                raise Violation(f"ESC backend calls out of order: {group}")
            vector = tuple(v for _, v in group)
            if vector == self._zero:
                self.timeouts_delivered += 1
            elif vector in self.inputs.sent_commands:
                self.commands_delivered += 1
            else:
                self.wrong_commands.append(vector)
        calls.clear()

    def _check_commander(self) -> None:
        w = self.commander.weights
        if not (np.isfinite(w).all() and (w >= 0.0).all() and (w <= 1.0).all()):
            raise Violation(f"health weights {w}")
        for k in range(N_THRUSTERS):
            st = self.commander.state(k)
            if not isinstance(st.health, ThrusterHealth) or not (
                math.isnan(st.delivered_ratio) or math.isfinite(st.delivered_ratio)
            ):
                raise Violation(f"ESC {k} state {st}")

    def close(self) -> None:
        self.tx.shutdown()
        self.escs.close()
        self.commander.close()


class LossyBus(can.BusABC):
    """Wraps a bus: each frame sent through it (of those `only` selects) is lost with probability
    `drop` (every one while clock() < `silent_until`), repeated with `repeat`, or held back behind
    the next one with `reorder`. Receiving passes straight through."""

    def __init__(
        self,
        inner: can.BusABC,
        rng: np.random.Generator,
        drop: float = 0.0,
        repeat: float = 0.0,
        reorder: float = 0.0,
        only: Callable[[can.Message], bool] = lambda m: True,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.inner, self.rng, self.only, self.clock = inner, rng, only, clock
        self.drop, self.repeat, self.reorder = drop, repeat, reorder
        self.held: can.Message | None = None
        self.silent_until = -np.inf
        self.lost = self.repeated = self.reordered = 0
        super().__init__(channel=None)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self.only(msg):
            self.inner.send(msg, timeout)
            return
        if self.clock() < self.silent_until or self.rng.random() < self.drop:
            self.lost += 1
            return
        if self.held is None and self.rng.random() < self.reorder:
            self.held = msg  # goes out after the next one
            self.reordered += 1
            return
        self.inner.send(msg, timeout)
        if self.rng.random() < self.repeat:
            self.inner.send(msg, timeout)
            self.repeated += 1
        if self.held is not None:
            self.inner.send(self.held, timeout)
            self.held = None

    def _recv_internal(self, timeout: float | None):
        return self.inner._recv_internal(timeout)

    def fileno(self) -> int:
        return self.inner.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


class LossyRig(CanTarget):
    """CanTarget with the commander's frames through a LossyBus on their way to the ESCs, and the
    ESC nodes' frames through another on their way back."""

    def __init__(self, channel: str, to_escs: dict, to_autopilot: dict) -> None:
        rng = np.random.default_rng(17)
        self.down = LossyBus(can.Bus(interface="virtual", channel=channel), rng, clock=self.clock, **to_escs)
        self.up = LossyBus(
            can.Bus(interface="virtual", channel=channel), rng, clock=self.clock, **to_autopilot
        )
        super().__init__(channel, esc_bus=self.up, autopilot_bus=self.down)

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds * 400)):
            self.step()


# --- files ----------------------------------------------------------------------------------------
def check_param_text(text: str, source: str = "fuzz.parm") -> bool:
    """Load `text` into a store holding non-default values: refused whole (ParamFileError naming
    the file and line, store unchanged) or applied (every value valid). True if it was applied."""
    store = ParamStore()
    for d in store:
        if d.type is float:
            store.set(d.name, d.minimum + 0.25 * (d.maximum - d.minimum))
    before = tuple(store.raw(i) for i in range(len(store)))
    try:
        store.load_text(text, source)
    except ParamFileError as exc:
        if not str(exc).startswith(f"{source} line "):
            raise Violation(f"refusal does not name the line: {exc}") from None
        if tuple(store.raw(i) for i in range(len(store))) != before:
            raise Violation(f"a refused file changed the store: {exc}") from None
        return False
    for i, d in enumerate(store):
        reason = store.check(d, store.raw(i))
        if reason:
            raise Violation(f"an accepted file loaded an invalid value: {reason}")
    return True


def check_mission_text(text: str, source: str = "fuzz.waypoints") -> bool:
    """Parse a mission file: refused (ValueError naming the file) or every item valid and the
    file's own round trip exact. True if it was accepted."""
    try:
        items = from_wpl(text, source)
    except ValueError as exc:
        if not str(exc).startswith(source):
            raise Violation(f"refusal does not name the file: {exc}") from None
        return False
    if len(items) > MAX_MISSION_ITEMS or any(validate(it) != ACCEPTED for it in items):
        raise Violation(f"an accepted file holds invalid items: {items}")
    again = from_wpl(to_wpl(items), source)
    if len(again) != len(items) or not all(x.same_as(y) for x, y in zip(items, again)):
        raise Violation("an accepted mission does not survive its own round trip")
    return True
