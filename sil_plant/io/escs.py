"""The plant's eight simulated ESC nodes: thruster_bus's ESC side driving the ThrusterBank.

`BankEscBackend` is the `thruster_bus.esc_node.EscBackend` over a `ThrusterBank`: commands go to
the bank, telemetry comes from the thrust the bank delivers (faults included), and a fault written
over the bus (param.GetSet, FAULT_TYPE = a MAVLink FAILURE_TYPE number) becomes a `ThrusterFault`
with its onset at the bank's current time. `plant_escs` starts the eight nodes on a bus, on the
bank's clock by default, so in lockstep the ESC time-outs and Status rates run on simulated time.
`run_realtime` is a stand-in plant of thrusters alone, stepped on the wall clock, for the bus's
cross-process tests and benchmark.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from typing import Protocol

import can
import numpy as np

from autopilot.vehicle.params import ThrusterSpec
from sil_plant.world.thrusters import FaultKind, ThrusterBank, ThrusterFault, ThrusterTelemetry
from thruster_bus.bus import BusConfig, open_bus
from thruster_bus.esc_node import SimulatedEscs


class BankEscBackend:
    """EscBackend over a ThrusterBank (thruster index = esc_index)."""

    def __init__(self, bank: ThrusterBank) -> None:
        self.bank = bank
        self._u = np.zeros(bank.n)

    def set_command(self, index: int, value: float) -> None:
        self._u[index] = value
        self.bank.set_commands(self._u)

    def telemetry(self, index: int) -> ThrusterTelemetry:
        return self.bank.telemetry(index)

    def set_fault(
        self, index: int, kind: int, loss: float, tau_s: float, period_s: float, duty: float
    ) -> None:
        """Raises ValueError for a kind FaultKind does not have (the ESC then refuses the write)."""
        fault = ThrusterFault(FaultKind(kind), self.bank.t, loss, tau_s, period_s, duty)
        self.bank.set_fault(index, fault)


def plant_escs(
    bus: can.BusABC, bank: ThrusterBank, clock: Callable[[], float] | None = None
) -> SimulatedEscs:
    """The bank's ESC nodes (ids 20..27) on `bus`; `clock` defaults to the bank's simulated time."""
    return SimulatedEscs(bus, BankEscBackend(bank), range(bank.n), clock=clock or (lambda: bank.t))


class _Event(Protocol):
    def is_set(self) -> bool: ...
    def set(self) -> None: ...


def run_realtime(
    config: BusConfig,
    stop: _Event,
    ready: _Event | None = None,
    step_s: float = 0.001,
    spec: ThrusterSpec = ThrusterSpec(),
    n: int = 8,
) -> None:
    """Step a bank of `n` thrusters in real time with its ESC nodes on the bus until `stop` is set.

    Between steps the loop waits on the bus socket (frames are handled as they come), so a command
    reaches its thruster within one step. Sets `ready` once the nodes are on the bus.
    """
    if not step_s > 0:
        raise ValueError(f"step_s must be positive, got {step_s!r}")
    bank = ThrusterBank(spec, n)
    escs = plant_escs(open_bus(config), bank)
    gc.freeze()  # start-up objects (dronecan's DSDL tables) out of the collector's way: no long pauses
    t0 = time.monotonic()
    if ready is not None:
        ready.set()
    try:
        while not stop.is_set():
            due = bank.t + step_s - (time.monotonic() - t0)
            if due <= 0.0:
                bank.step(step_s, bank.t)
            else:
                escs.poll(timeout=min(due, 0.05))
    finally:
        escs.close()
