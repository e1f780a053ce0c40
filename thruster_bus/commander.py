"""The autopilot's side of the thruster bus: commands out, ESC state and health in, faults injected.

Everything here runs inside the autopilot's fixed-rate loop: `send` and `poll` never block (the
bus is polled), and the per-tick work reuses preallocated arrays. `inject_fault` is the blocking
convenience for tools and tests; the loop uses `start_fault_injection` and polls it (or gives it a
callback), which is what the MAVLink layer turns MAV_CMD_INJECT_FAILURE into.

In a tick: `poll()` first, `send()` last, then sleep to the next deadline. Linux tends to run the
process a datagram wakes on the sender's core, so work done after `send` delays the ESCs: measured
here, polling after sending added about 1 ms to every command it followed.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum

import can
import numpy as np

from thruster_bus.health import DetectorConfig, HealthMonitor, ThrusterCurve, ThrusterHealth
from thruster_bus.messages import (
    COMMAND_SCALE,
    ESC_STATUS,
    NODE_STATUS,
    PARAM_GETSET,
    RAW_COMMAND,
    EscStatus,
    GetSetRequest,
    GetSetResponse,
    NodeStatus,
    ParamScalar,
    encode_raw_command,
)
from thruster_bus.nodes import (
    AUTOPILOT_NODE_ID,
    ESC_NODE_IDS,
    NODE_STATUS_PERIOD_S,
    PRIORITY_COMMAND,
    PRIORITY_NODE_STATUS,
    PRIORITY_SERVICE,
)
from thruster_bus.transport import RxTransfer, Transport

PARAM_RETRY_S = 0.1  # a GetSet request with no response by then is sent again
MAX_DEFERRED = 256  # ESC telemetry kept between ticks (poll(defer_telemetry=True)): many frames' worth


class InjectionState(Enum):
    PENDING = "pending"
    CONFIRMED = "confirmed"  # every parameter read back as written
    REJECTED = "rejected"  # the ESC answered with another value (refused) or knows no such parameter
    TIMED_OUT = "timed out"
    CANCELLED = "cancelled"  # a newer injection for the same ESC replaced it


class FaultInjection:
    """One fault sent to one ESC as a sequence of GetSet writes, FAULT_TYPE last."""

    def __init__(
        self,
        esc_index: int,
        node_id: int,
        writes: Sequence[tuple[str, ParamScalar]],
        deadline: float,
        on_done: Callable[[FaultInjection], None] | None,
    ) -> None:
        self.esc_index, self.node_id = esc_index, node_id
        self.writes = tuple(writes)
        self.deadline = deadline
        self.on_done = on_done
        self.state = InjectionState.PENDING
        self.step = 0
        # every transfer id sent for the current write: a retry gets a new id, and on a slow link
        # the answer to an earlier copy may be the one that arrives (writes are idempotent)
        self.transfer_ids: set[int] = set()
        self.sent_at = -math.inf
        self.last_response: GetSetResponse | None = None

    @property
    def done(self) -> bool:
        return self.state is not InjectionState.PENDING

    @property
    def confirmed(self) -> bool:
        return self.state is InjectionState.CONFIRMED

    def _finish(self, state: InjectionState) -> None:
        self.state = state
        if self.on_done is not None:
            self.on_done(self)


def _same_value(written: ParamScalar, read: ParamScalar) -> bool:
    if isinstance(written, float):  # GetSet carries real values as float32
        return isinstance(read, float) and np.float32(written) == np.float32(read)
    return type(written) is type(read) and written == read


@dataclass(frozen=True)
class EscState:
    """A snapshot of what the autopilot knows about one ESC."""

    esc_index: int
    node_id: int
    health: ThrusterHealth
    weight: float
    delivered_ratio: float  # last delivered/expected thrust (NaN when not judged)
    status: EscStatus | None
    node_status: NodeStatus | None


class ThrusterCommander:
    """RawCommand sender, ESC tracker and health monitor for the autopilot node."""

    def __init__(
        self,
        bus: can.BusABC,
        *,
        node_id: int = AUTOPILOT_NODE_ID,
        esc_node_ids: Sequence[int] = ESC_NODE_IDS,
        clock: Callable[[], float] = time.monotonic,
        curve: ThrusterCurve = ThrusterCurve(),
        detector: DetectorConfig = DetectorConfig(),
    ) -> None:
        self.n = len(esc_node_ids)
        if not 1 <= self.n <= 20 or len(set(esc_node_ids)) != self.n or node_id in esc_node_ids:
            raise ValueError(
                f"need 1..20 distinct ESC node ids other than {node_id}, got {tuple(esc_node_ids)}"
            )
        self.node_id = node_id
        self.esc_node_ids = tuple(esc_node_ids)
        self._index_of_node = {nid: k for k, nid in enumerate(self.esc_node_ids)}
        self.clock = clock
        self.transport = Transport(bus, [node_id], clock)
        now = clock()
        self.started = now
        self.monitor = HealthMonitor(self.n, now, curve, detector)
        self._u = np.zeros(self.n)  # the last command, clipped (the health monitor's)
        self._status: list[EscStatus | None] = [None] * self.n
        self._node_status: list[NodeStatus | None] = [None] * self.n
        self._injections: dict[int, FaultInjection] = {}
        self._next_node_status = now
        self.commands_sent = 0
        self._deferring = False
        self._deferred: deque[RxTransfer] = deque(maxlen=MAX_DEFERRED)  # ESC telemetry kept for the next poll
        self.transport.on_message(ESC_STATUS, self._on_telemetry)
        self.transport.on_message(NODE_STATUS, self._on_telemetry)
        self.transport.on_response(PARAM_GETSET, self._on_getset_response)

    # --- hot path ------------------------------------------------------------------------
    def send(self, u: np.ndarray) -> bool:
        """Send thruster commands u ∈ [-1, 1]^n (clipped) as one RawCommand; False if the bus refused."""
        u = np.asarray(u, dtype=float)  # no copy for a float array
        if u.shape != (self.n,):
            raise ValueError(f"expected {self.n} thruster commands, got shape {u.shape}")
        # eight numbers: Python floats are cheaper than numpy's calls on them (np.clip alone ~6 µs),
        # and give the same values (clip, × COMMAND_SCALE, round half to even as np.rint)
        values = u.tolist()
        if not all(map(math.isfinite, values)):
            raise ValueError(f"thruster commands must be finite, got {u}")
        now = self.clock()
        clipped = [-1.0 if x < -1.0 else 1.0 if x > 1.0 else x for x in values]
        self._u[:] = clipped
        self.monitor.on_command(self._u, now)
        self.commands_sent += 1
        return self.transport.broadcast(
            RAW_COMMAND,
            encode_raw_command([round(x * COMMAND_SCALE) for x in clipped]),
            self.node_id,
            PRIORITY_COMMAND,
        )

    def poll(self, timeout: float = 0.0, defer_telemetry: bool = False) -> None:
        """Take in what the ESCs sent, advance fault injections, update health (non-blocking).

        With `defer_telemetry` (lockstep, between ticks: the plant's next frame is on its way) ESC
        Status and NodeStatus are kept and handed to the health monitor by the next poll without
        it, on that poll's clock: the tick's, as if they had come a moment later. Otherwise what
        arrived between ticks would be judged at the last frame's time or the next one's,
        whichever the host's timing chose. Service responses (GetSet) are handled at once."""
        if not defer_telemetry:
            while self._deferred:
                rx = self._deferred.popleft()
                self._telemetry(rx, self.clock())
        self._deferring = defer_telemetry
        try:
            self.transport.poll(timeout)
        finally:
            self._deferring = False
        now = self.clock()
        if self._injections:
            self._advance_injections(now)
        self.monitor.update(now)
        if now >= self._next_node_status:
            status = NodeStatus(uptime_sec=int(now - self.started))
            self.transport.broadcast(NODE_STATUS, status.encode(), self.node_id, PRIORITY_NODE_STATUS)
            self._next_node_status = max(self._next_node_status + NODE_STATUS_PERIOD_S, now)

    @property
    def weights(self) -> np.ndarray:
        """Each thruster's effectiveness for the allocator (thruster_bus.health): 1 healthy, the delivered
        ratio for an underperforming one, 0 offline, in error or without telemetry (read-only)."""
        return self.monitor.weights

    def state(self, esc_index: int) -> EscState:
        # a plain int in range skips the checks (telemetry asks for all eight, many times a second)
        k = esc_index if type(esc_index) is int and 0 <= esc_index < self.n else self._check_index(esc_index)
        m = self.monitor
        return EscState(
            k,
            self.esc_node_ids[k],
            m.flags(k),
            m.weight(k),
            m.ratio(k),
            self._status[k],
            self._node_status[k],
        )

    # --- receive handlers -----------------------------------------------------------------
    def _on_telemetry(self, rx: RxTransfer) -> None:
        if self._deferring:
            self._deferred.append(rx)
        else:
            self._telemetry(rx, rx.timestamp)

    def _telemetry(self, rx: RxTransfer, now: float) -> None:
        """An ESC Status or NodeStatus from the node of its thruster, to the health monitor at `now`."""
        k = self._index_of_node.get(rx.source)
        if k is None:
            return
        if rx.spec is ESC_STATUS:
            status = EscStatus.decode(rx.payload)
            if status.esc_index == k:  # the ESC node of that index
                self._status[k] = status
                self.monitor.on_status(status, now)
        else:
            node_status = NodeStatus.decode(rx.payload)
            self._node_status[k] = node_status
            self.monitor.on_node_status(k, node_status, now)

    def _on_getset_response(self, rx: RxTransfer) -> None:
        k = self._index_of_node.get(rx.source)
        if k is None:
            return
        self.monitor.heard(k, rx.timestamp)
        job = self._injections.get(k)
        if job is None or rx.transfer_id not in job.transfer_ids:
            return
        resp = GetSetResponse.decode(rx.payload)
        name, value = job.writes[job.step]
        if resp.name != name:
            return  # not the answer to this request
        job.last_response = resp
        if not _same_value(value, resp.value):
            del self._injections[k]
            job._finish(InjectionState.REJECTED)
            return
        job.step += 1
        job.transfer_ids.clear()
        if job.step == len(job.writes):
            del self._injections[k]
            job._finish(InjectionState.CONFIRMED)
        else:
            self._send_write(job, rx.timestamp)

    # --- fault injection -------------------------------------------------------------------
    def start_fault_injection(
        self,
        esc_index: int,
        kind: int,
        loss: float = 0.5,
        tau_s: float = 5.0,
        period_s: float = 2.0,
        duty: float = 0.5,
        timeout_s: float = 1.0,
        on_done: Callable[[FaultInjection], None] | None = None,
    ) -> FaultInjection:
        """Begin setting fault `kind` (MAVLink FAILURE_TYPE; 0 clears) on ESC `esc_index` (0-based)."""
        k = self._check_index(esc_index)
        if isinstance(kind, bool) or not isinstance(kind, int) or kind < 0:
            raise ValueError(f"fault kind must be a non-negative integer (FAILURE_TYPE), got {kind!r}")
        if not (0.0 <= loss <= 1.0 and 0.0 <= duty <= 1.0):
            raise ValueError(f"loss and duty must be in [0, 1], got {loss!r}, {duty!r}")
        if not (tau_s > 0 and period_s > 0 and timeout_s > 0) or not math.isfinite(
            tau_s + period_s + timeout_s
        ):
            raise ValueError("tau_s, period_s and timeout_s must be positive and finite")
        writes: list[tuple[str, ParamScalar]] = []
        if kind != 0:
            writes += [
                ("FAULT_LOSS", float(loss)),
                ("FAULT_TAU", float(tau_s)),
                ("FAULT_PERIOD", float(period_s)),
                ("FAULT_DUTY", float(duty)),
            ]
        writes.append(("FAULT_TYPE", int(kind)))
        return self.start_param_writes(k, writes, timeout_s, on_done)

    def start_param_writes(
        self,
        esc_index: int,
        writes: Sequence[tuple[str, ParamScalar]],
        timeout_s: float = 1.0,
        on_done: Callable[[FaultInjection], None] | None = None,
    ) -> FaultInjection:
        """Begin writing ESC parameters in order with GetSet, each confirmed by its read-back (a
        test harness's faults, e.g. FAULT_OFFLINE); it replaces a pending injection on that ESC."""
        k = self._check_index(esc_index)
        if not writes or not (timeout_s > 0 and math.isfinite(timeout_s)):
            raise ValueError("need at least one write and a positive, finite timeout")
        now = self.clock()
        old = self._injections.pop(k, None)
        if old is not None:
            old._finish(InjectionState.CANCELLED)
        job = FaultInjection(k, self.esc_node_ids[k], writes, now + timeout_s, on_done)
        self._injections[k] = job
        self._send_write(job, now)
        return job

    def inject_fault(
        self,
        esc_index: int,
        kind: int,
        loss: float = 0.5,
        tau_s: float = 5.0,
        timeout_s: float = 1.0,
        period_s: float = 2.0,
        duty: float = 0.5,
    ) -> bool:
        """Blocking: True once the ESC has confirmed every parameter (for tools and tests).

        It waits on the bus, so it needs a clock that moves on its own (the default) and ESC nodes
        in another thread or process; the autopilot's loop uses `start_fault_injection` instead.
        """
        job = self.start_fault_injection(esc_index, kind, loss, tau_s, period_s, duty, timeout_s)
        while not job.done:
            self.poll(timeout=min(max(job.deadline - self.clock(), 0.0), PARAM_RETRY_S / 2))
        return job.confirmed

    def _send_write(self, job: FaultInjection, now: float) -> None:
        name, value = job.writes[job.step]
        job.transfer_ids.add(
            self.transport.request(
                PARAM_GETSET, GetSetRequest(name, value).encode(), self.node_id, job.node_id, PRIORITY_SERVICE
            )
        )
        job.sent_at = now

    def _advance_injections(self, now: float) -> None:
        for k in [k for k, job in self._injections.items() if now >= job.deadline]:
            self._injections.pop(k)._finish(InjectionState.TIMED_OUT)
        for job in self._injections.values():
            if now - job.sent_at >= PARAM_RETRY_S:
                self._send_write(job, now)  # lost request or response: ask again (writes are idempotent)

    def _check_index(self, esc_index: int) -> int:
        if (
            isinstance(esc_index, bool)
            or not isinstance(esc_index, (int, np.integer))
            or not 0 <= esc_index < self.n
        ):
            raise ValueError(f"ESC index must be an integer in 0..{self.n - 1}, got {esc_index!r}")
        return int(esc_index)

    def close(self) -> None:
        self.transport.close()
