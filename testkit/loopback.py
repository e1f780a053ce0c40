"""The autopilot's app and the plant in one process, in lockstep: the real MAVLink sensor link over a
loopback UDP socket, and the thrusters either wired straight to the plant (`DirectBus` stands in
for the DroneCAN commander: the same int14 command quantisation, every ESC online and healthy) or
over the real DroneCAN commander and ESC nodes on a python-can `virtual` bus. For tests of modes
and pre-arm checks and for the runtime benchmark: the two-process SIL (`obfn-sil up`,
tests/test_sil_e2e.py) is the real thing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from autopilot.app import Autopilot, AutopilotConfig
from autopilot.loop import TickTimer
from autopilot.sensor_link import ClockMode, SensorLinkConfig, SensorLinkReceiver
from sil_plant.io.escs import BankEscBackend
from sil_plant.io.sensor_link import SensorLinkSender, SensorOutage
from sil_plant.world.plant import Plant, PlantConfig
from sil_plant.world.sensors import SensorMode
from thruster_bus.bus import BusConfig, BusKind, open_bus
from thruster_bus.commander import EscState, FaultInjection, ThrusterCommander
from thruster_bus.esc_node import SimulatedEscs
from thruster_bus.health import ThrusterHealth
from thruster_bus.messages import COMMAND_SCALE, NodeStatus


@dataclass
class DirectBus:
    """The thruster bus as the app sees it, delivering commands to the plant's bank at once; every
    ESC online and healthy."""

    plant: Plant
    sent: int = 0

    def __post_init__(self) -> None:
        self._u = np.zeros(8)
        self._w = np.ones(8)
        self._w.flags.writeable = False

    def send(self, u: np.ndarray) -> bool:
        np.clip(u, -1.0, 1.0, out=self._u)
        np.rint(self._u * COMMAND_SCALE, out=self._u)
        self.plant.set_commands(self._u / COMMAND_SCALE)  # RawCommand's int14 quantisation
        self.sent += 1
        return True

    def poll(self, timeout: float = 0.0) -> None:
        pass

    @property
    def weights(self) -> np.ndarray:
        return self._w

    def state(self, esc_index: int) -> EscState:
        return EscState(esc_index, 20 + esc_index, ThrusterHealth.OK, 1.0, math.nan, None, NodeStatus(0))

    def start_fault_injection(self, *args, **kwargs) -> FaultInjection:
        raise NotImplementedError("DirectBus has no ESC nodes; use the two-process SIL for fault injection")


class Loopback:
    """plant.sensor_frame → UDP → app.tick → thrusters → plant, one frame per tick.

    The thrusters are a `DirectBus` unless `esc_indices` is given: then the real DroneCAN path on a
    python-can `virtual` channel, the app's `ThrusterCommander` and the plant's ESC nodes for those
    thruster indices only (the others are silent: offline)."""

    def __init__(
        self,
        plant_config: PlantConfig,
        app_config: AutopilotConfig,
        outages: tuple[SensorOutage, ...] = (),
        link: SensorLinkConfig | None = None,
        esc_indices: tuple[int, ...] | None = None,
        channel: str = "loopback",
    ) -> None:
        if (
            plant_config.sensors.mode is SensorMode.PERFECT
            and plant_config.sensors.pose_rate_hz < app_config.rate_hz
        ):
            plant_config = replace(
                plant_config, sensors=replace(plant_config.sensors, pose_rate_hz=app_config.rate_hz)
            )
        self.plant = Plant(plant_config)
        self.receiver = SensorLinkReceiver(replace(link or SensorLinkConfig(), port=0), ClockMode.LOCKSTEP)
        self.sender = SensorLinkSender(
            self.receiver.address, None, outages=outages, sensors=plant_config.sensors
        )
        self.escs: SimulatedEscs | None = None
        bank = self.plant.thrusters
        if esc_indices is None:
            self.bus: DirectBus | ThrusterCommander = DirectBus(self.plant)
        else:
            config = BusConfig(BusKind.VIRTUAL, channel)
            self.escs = SimulatedEscs(
                open_bus(config), BankEscBackend(bank), esc_indices, clock=lambda: bank.t
            )
            self.bus = ThrusterCommander(open_bus(config), clock=lambda: bank.t)
        self.timer = TickTimer(app_config.rate_hz)
        self.app = Autopilot(app_config, self.receiver, self.bus, self.timer)
        self.dt = 1.0 / app_config.rate_hz
        self.k = 0

    def tick(self) -> float:
        """The sensor frame of t_k and the app's tick on it (the plant stays at t_k); returns t_k."""
        p = self.plant
        t = p.t
        if self.escs is not None:
            self.escs.poll()  # ESC telemetry of t_k before the frame, as obfn-plant does
        self.sender.send_frame(t, p.sensor_frame())
        if self.receiver.wait_frame(1.0) is None:
            raise RuntimeError("the loopback sensor frame did not arrive")
        self.timer.begin()
        self.app.tick(t)
        self.timer.end()
        if self.escs is not None:
            self.escs.transport.poll()  # the RawCommand, applied at t_k
        return t

    def advance(self) -> None:
        """Integrate to t_k+1 under the command the tick sent."""
        self.k += 1
        self.plant.advance_to(self.k * self.dt)

    def step(self) -> float:
        t = self.tick()
        self.advance()
        return t

    def close(self) -> None:
        self.app.close()
        self.receiver.close()
        self.sender.close()
        if self.escs is not None:
            self.escs.close()
        if isinstance(self.bus, ThrusterCommander):
            self.bus.close()
