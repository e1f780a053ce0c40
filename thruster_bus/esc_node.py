"""Simulated DroneCAN ESC nodes: the plant's side of the thruster bus.

Each ESC (esc_index k, node id 20 + k) takes ``RawCommand.cmd[k]`` to its backend as a command in
[-1, 1], drops to zero 200 ms after the last command (AP_Periph's ESC_CMD_TIMO), publishes
``esc.Status`` at 20 Hz from the backend's telemetry (the thrust actually delivered, faults
included) and ``NodeStatus`` at 1 Hz. Faults arrive through ``uavcan.protocol.param.GetSet`` on the
node's parameters: FAULT_LOSS, FAULT_TAU, FAULT_PERIOD and FAULT_DUTY are staged; writing
FAULT_TYPE (a MAVLink FAILURE_TYPE number, 0 clears) applies the fault with the staged values from
that instant. A rejected write (out of range, wrong type, a kind the backend refuses) leaves the
value as it was, and the response shows it, as the GetSet spec asks. Writing FAULT_OFFLINE = 1 kills
the node (a lost power or CAN connection): it answers that write, sets its thruster to zero and from
then on publishes nothing, applies no command and answers no request.

The eight nodes of one plant share one bus connection and `Transport`; each still has its own node
id, transfer ids, uptime and parameters, so on the wire they are eight nodes. A RawCommand whose
length is not the vehicle's thruster count is refused (counted MALFORMED_PAYLOAD). A RawCommand
is counted as it arrives (`commands_received`) and the nodes hear it at once, unless
`SimulatedEscs.intercept` is set: then it gets the command instead, and the nodes hear it when
that calls `hear(cmd, now)` (the plant's emulated command delay, `sil_plant.io.command_timing`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Protocol

import can

from thruster_bus.codec import PayloadError
from thruster_bus.messages import (
    COMMAND_SCALE,
    ESC_STATUS,
    KELVIN_OFFSET,
    NODE_STATUS,
    PARAM_GETSET,
    RAW_COMMAND,
    EscStatus,
    GetSetRequest,
    GetSetResponse,
    NodeHealth,
    NodeMode,
    NodeStatus,
    ParamScalar,
    decode_raw_command,
)
from thruster_bus.nodes import (
    ESC_COMMAND_TIMEOUT_S,
    ESC_NODE_ID_BASE,
    ESC_STATUS_RATE_HZ,
    N_ESCS,
    NODE_STATUS_PERIOD_S,
    PRIORITY_NODE_STATUS,
    PRIORITY_SERVICE,
    PRIORITY_STATUS,
)
from thruster_bus.transport import RxTransfer, Transport


class EscTelemetry(Protocol):
    @property
    def rpm(self) -> float: ...
    @property
    def current_A(self) -> float: ...
    @property
    def voltage_V(self) -> float: ...
    @property
    def temperature_C(self) -> float: ...
    @property
    def power_pct(self) -> float: ...


class EscBackend(Protocol):
    """What drives the thrusters behind the ESC nodes (the plant's thruster bank, or a test fake)."""

    def set_command(self, index: int, value: float) -> None:
        """Thruster `index` (0-based) to command `value` in [-1, 1]."""

    def telemetry(self, index: int) -> EscTelemetry:
        """Readings of thruster `index` now."""

    def set_fault(
        self, index: int, kind: int, loss: float, tau_s: float, period_s: float, duty: float
    ) -> None:
        """Fault `kind` (MAVLink FAILURE_TYPE number; 0 clears) from now on; ValueError if refused."""


@dataclass(frozen=True)
class ParamDef:
    name: str
    default: int | float
    min: int | float
    max: int | float

    @property
    def is_integer(self) -> bool:
        return isinstance(self.default, int)


# The paper's fault shape by default: 50 % loss, 5 s incipient time constant (eqs. 32, 33).
ESC_PARAMS: tuple[ParamDef, ...] = (
    ParamDef("FAULT_TYPE", 0, 0, 7),
    ParamDef("FAULT_LOSS", 0.5, 0.0, 1.0),
    ParamDef("FAULT_TAU", 5.0, 0.01, 1000.0),
    ParamDef("FAULT_PERIOD", 2.0, 0.01, 1000.0),
    ParamDef("FAULT_DUTY", 0.5, 0.0, 1.0),
    ParamDef("FAULT_OFFLINE", 0, 0, 1),  # 1: the node dies (after answering this write)
)
_PARAM_INDEX = {p.name: i for i, p in enumerate(ESC_PARAMS)}


class EscNode:
    """One ESC node. Driven by `SimulatedEscs` (which owns the transport)."""

    def __init__(
        self,
        esc_index: int,
        node_id: int,
        backend: EscBackend,
        transport: Transport,
        now: float,
        status_rate_hz: float,
        command_timeout_s: float,
    ) -> None:
        self.esc_index, self.node_id = esc_index, node_id
        self.backend, self.transport = backend, transport
        self.command_timeout_s = command_timeout_s
        self.started = now
        self.last_command_time = -math.inf
        self.command = 0.0  # what the backend was last told
        self.timeouts = 0  # times the command timeout stopped the thruster: Status.error_count
        self.offline = False  # FAULT_OFFLINE written: silent, thruster at zero, for good
        self.values: list[int | float] = [p.default for p in ESC_PARAMS]
        self._status_period = 1.0 / status_rate_hz
        self._next_status = now + self._status_period * (esc_index % N_ESCS) / N_ESCS  # staggered
        self._next_node_status = now

    def on_command(self, cmd: list[int], now: float) -> None:
        if self.offline or self.esc_index >= len(cmd):
            return  # a shorter command does not address this ESC
        value = max(-1.0, cmd[self.esc_index] / COMMAND_SCALE)  # int14 reaches -8192
        self.backend.set_command(self.esc_index, value)
        self.command = value
        self.last_command_time = now

    def tick(self, now: float) -> None:
        if self.offline:
            return
        if now - self.last_command_time >= self.command_timeout_s and self.last_command_time > -math.inf:
            self.backend.set_command(self.esc_index, 0.0)
            self.command = 0.0
            self.last_command_time = -math.inf
            self.timeouts += 1
        if now >= self._next_status:
            self._publish_status()
            self._next_status = max(self._next_status + self._status_period, now)
        if now >= self._next_node_status:
            self._publish_node_status(now)
            self._next_node_status = max(self._next_node_status + NODE_STATUS_PERIOD_S, now)

    def _publish_status(self) -> None:
        t = self.backend.telemetry(self.esc_index)
        rpm = round(t.rpm) if math.isfinite(t.rpm) else 0  # float fields carry NaN as NaN (float16)
        power = min(max(round(t.power_pct), 0), 100) if math.isfinite(t.power_pct) else 0
        status = EscStatus(
            esc_index=self.esc_index,
            rpm=rpm,
            current_A=t.current_A,
            voltage_V=t.voltage_V,
            temperature_K=t.temperature_C + KELVIN_OFFSET,
            power_rating_pct=power,
            error_count=self.timeouts,
        )
        self.transport.broadcast(ESC_STATUS, status.encode(), self.node_id, PRIORITY_STATUS)

    def _publish_node_status(self, now: float) -> None:
        stopped = self.last_command_time == -math.inf
        status = NodeStatus(
            uptime_sec=int(now - self.started),
            health=NodeHealth.WARNING if stopped else NodeHealth.OK,
            mode=NodeMode.OPERATIONAL,
        )
        self.transport.broadcast(NODE_STATUS, status.encode(), self.node_id, PRIORITY_NODE_STATUS)

    # --- parameters (uavcan.protocol.param.GetSet) -----------------------------------------
    def on_getset(self, rx: RxTransfer) -> None:
        if self.offline:
            return
        req = GetSetRequest.decode(rx.payload)
        i = _PARAM_INDEX.get(req.name) if req.name else (req.index if req.index < len(ESC_PARAMS) else None)
        if i is None:
            resp = GetSetResponse("")  # no such parameter
        else:
            if req.value is not None:
                self._write(i, req.value)
            p = ESC_PARAMS[i]
            resp = GetSetResponse(p.name, self.values[i], p.default, p.min, p.max)
        self.transport.respond(
            PARAM_GETSET, resp.encode(), self.node_id, rx.source, rx.transfer_id, PRIORITY_SERVICE
        )
        if self.param("FAULT_OFFLINE"):
            self._die()

    def _die(self) -> None:
        """The node goes offline for good: its thruster stops, nothing more is heard from it."""
        self.offline = True
        self.backend.set_command(self.esc_index, 0.0)
        self.command = 0.0

    def param(self, name: str) -> float:
        return float(self.values[_PARAM_INDEX[name]])

    def _write(self, i: int, value: ParamScalar) -> None:
        p = ESC_PARAMS[i]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return
        if p.is_integer and not isinstance(value, int):
            return
        if not (math.isfinite(value) and p.min <= value <= p.max):
            return
        new = int(value) if p.is_integer else float(value)
        if p.name != "FAULT_TYPE":  # FAULT_OFFLINE takes effect once its write is answered
            self.values[i] = new
            return
        try:
            self.backend.set_fault(
                self.esc_index,
                int(new),
                self.param("FAULT_LOSS"),
                self.param("FAULT_TAU"),
                self.param("FAULT_PERIOD"),
                self.param("FAULT_DUTY"),
            )
        except ValueError:
            return  # the backend refused this kind: the response shows the old value
        self.values[i] = new


class SimulatedEscs:
    """The ESC nodes a plant runs on one bus. Call `poll()` from the plant's loop."""

    def __init__(
        self,
        bus: can.BusABC,
        backend: EscBackend,
        esc_indices: Iterable[int] = range(N_ESCS),
        *,
        node_id_base: int = ESC_NODE_ID_BASE,
        clock: Callable[[], float] = time.monotonic,
        status_rate_hz: float = ESC_STATUS_RATE_HZ,
        command_timeout_s: float = ESC_COMMAND_TIMEOUT_S,
        command_length: int | None = None,
    ) -> None:
        indices = tuple(esc_indices)
        if not indices or len(set(indices)) != len(indices) or not all(0 <= k < 32 for k in indices):
            raise ValueError(f"esc_indices must be distinct integers in 0..31, got {indices}")
        if not status_rate_hz >= 10.0:
            raise ValueError(f"ESC status rate must be >= 10 Hz, got {status_rate_hz}")
        if not command_timeout_s > 0:
            raise ValueError("command_timeout_s must be positive")
        self.command_length = max(indices) + 1 if command_length is None else command_length
        if self.command_length <= max(indices):
            raise ValueError(f"command_length {command_length} does not reach esc_index {max(indices)}")
        self.clock = clock
        self.transport = Transport(bus, [node_id_base + k for k in indices], clock)
        now = clock()
        self.nodes = tuple(
            EscNode(k, node_id_base + k, backend, self.transport, now, status_rate_hz, command_timeout_s)
            for k in indices
        )
        self._by_node_id = {n.node_id: n for n in self.nodes}
        self.transport.on_message(RAW_COMMAND, self._on_command)
        self.transport.on_request(PARAM_GETSET, self._on_getset)
        self.commands_received = 0
        # None: the nodes hear each RawCommand as it arrives; else it gets (cmd, arrival time)
        self.intercept: Callable[[list[int], float], None] | None = None

    def _on_command(self, rx: RxTransfer) -> None:
        cmd = decode_raw_command(rx.payload)
        if len(cmd) != self.command_length:
            # Not this vehicle's command. DroneCAN single-frame transfers carry no CRC of their own
            # (CAN's frame CRC covers them), so a damaged frame could pass as a short command.
            raise PayloadError(f"RawCommand with {len(cmd)} entries; this vehicle has {self.command_length}")
        self.commands_received += 1
        if self.intercept is not None:
            self.intercept(cmd, rx.timestamp)
        else:
            self.hear(cmd, rx.timestamp)

    def hear(self, cmd: list[int], now: float) -> None:
        """Every node takes its entry of a RawCommand at `now` (its time-out counts from then)."""
        for node in self.nodes:
            node.on_command(cmd, now)

    def _on_getset(self, rx: RxTransfer) -> None:
        node = self._by_node_id.get(rx.dest) if rx.dest is not None else None
        if node is not None:
            node.on_getset(rx)

    def poll(self, timeout: float = 0.0) -> int:
        """Receive (waiting up to `timeout` for a first frame), then time-outs and publications."""
        n = self.transport.poll(timeout)
        now = self.clock()
        for node in self.nodes:
            node.tick(now)
        return n

    def close(self) -> None:
        self.transport.close()
