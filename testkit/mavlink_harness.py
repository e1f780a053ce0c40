"""Test and benchmark support: a stand-in vehicle and a pymavlink ground station on loopback.

Not used in flight. `StandInVehicle` implements `VehicleInterface` with recorded calls;
`Gcs` is a `pymavlink.mavutil` connection (a real MAVLink 2 ground station over UDP) that can drop
its own sends with a seeded RNG; `Bench` drives a server with an explicit clock and waits on
messages with a wall-clock deadline, never sleeping.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from autopilot.mavlink.links import LinkSpec
from autopilot.mavlink.server import MavlinkConfig, MavlinkServer
from autopilot.mavlink.vehicle_api import (
    EscTelemetry,
    FailsafeEvent,
    FaultInjection,
    InjectDone,
    LoopStats,
    MissionState,
    MotorTest,
    VehicleSnapshot,
)
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mavconn import open_connection
from obfn_protocol.mission import MissionItem
from obfn_protocol.mission_messages import item_from_int, item_int_message
from obfn_protocol.modes import FlightMode


@dataclass
class StandInVehicle:
    """Records what the MAVLink side asked; answers like a simple vehicle would."""

    prearm_failures: list[str] = field(default_factory=list)
    armed: bool = False
    mode: FlightMode = FlightMode.HOLD
    time_s: float = 0.0
    calls: dict[str, int] = field(default_factory=dict)
    injections: list[tuple[FaultInjection, InjectDone]] = field(default_factory=list)
    motor_tests: list[MotorTest] = field(default_factory=list)
    failsafe_events: list[FailsafeEvent] = field(default_factory=list)
    missions: list[tuple[MissionItem, ...]] = field(default_factory=list)
    mission_seq: int = 0
    base: VehicleSnapshot = field(
        default_factory=lambda: VehicleSnapshot(
            eta=np.array([1.0, 2.0, 3.0, 0.01, -0.02, 0.5]),
            eta_dot=np.array([0.1, -0.2, 0.5144, 0.0, 0.0, 0.1]),
            error=np.full(6, 0.001),
            funnel_lower=np.full(6, -0.00035),
            funnel_upper=np.full(6, 0.0035),
            thruster_command=np.linspace(-1.0, 1.0, 8),
            esc=tuple(EscTelemetry(1000.0 * k, 16.0, 1.5, 30.0, 0, True, True) for k in range(8)),
            loop=LoopStats(400.0, 150e-6, 300e-6, 900e-6, 80e-6, 0),
        )
    )

    def _count(self, name: str) -> None:
        self.calls[name] = self.calls.get(name, 0) + 1

    def snapshot(self) -> VehicleSnapshot:
        state = MissionState.ACTIVE if self.mode is FlightMode.AUTO else MissionState.NOT_STARTED
        return replace(
            self.base,
            time_s=self.time_s,
            armed=self.armed,
            mode=self.mode,
            mission_seq=self.mission_seq,
            mission_state=state,
        )

    def arm(self, force: bool) -> Sequence[str]:
        self._count("arm")
        if self.prearm_failures and not force:
            return list(self.prearm_failures)
        self.armed = True
        return []

    def disarm(self, force: bool) -> Sequence[str]:
        self._count("disarm")
        self.armed = False
        return []

    def set_mode(self, mode: FlightMode) -> Sequence[str]:
        self._count("set_mode")
        self.mode = mode
        return []

    def start_mission(self, first: int, last: int) -> Sequence[str]:
        self._count("start_mission")
        self.mode, self.mission_seq = FlightMode.AUTO, first
        return []

    def set_mission_current(self, seq: int) -> Sequence[str]:
        self.mission_seq = seq
        return []

    def mission_changed(self, items: tuple[MissionItem, ...]) -> None:
        self.missions.append(items)

    def motor_test(self, test: MotorTest) -> Sequence[str]:
        self.motor_tests.append(test)
        return []

    def inject_failure(self, request: FaultInjection, done: InjectDone) -> Sequence[str]:
        self._count("inject_failure")
        self.injections.append((request, done))
        return []

    def confirm_injections(self, ok: bool = True) -> None:
        """What the thruster bus does when the ESC answers."""
        for _, done in self.injections:
            done(ok, "" if ok else "ESC did not apply it")
        self.injections.clear()

    def on_failsafe(self, event: FailsafeEvent) -> None:
        self.failsafe_events.append(event)


class Gcs:
    """A pymavlink ground station (mavutil UDP connection), optionally losing its own sends."""

    def __init__(
        self,
        url: str,
        system: int = 255,
        component: int = mavlink.MAV_COMP_ID_MISSIONPLANNER,
        drop: float = 0.0,
        seed: int = 0,
    ) -> None:
        self.conn = open_connection(url, source_system=system, source_component=component)
        self.mav: mavlink.MAVLink = self.conn.mav
        self.system, self.component = system, component
        self.sent = self.dropped = 0
        if drop > 0.0:
            rng, write = random.Random(seed), self.conn.write

            def lossy(buf: bytes) -> None:
                self.sent += 1
                if rng.random() < drop:
                    self.dropped += 1
                    return
                write(buf)

            self.conn.write = lossy  # type: ignore[method-assign]

    @property
    def port(self) -> int:
        return self.conn.port.getsockname()[1]

    def recv(self) -> mavlink.MAVLink_message | None:
        m = self.conn.recv_msg()
        return None if m is None or m.get_type() == "BAD_DATA" else m

    def heartbeat(self) -> None:
        self.mav.heartbeat_send(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
        )

    def command_long(self, command: int, *params: float, confirmation: int = 0, target: int = 1) -> None:
        p = (list(params) + [0.0] * 7)[:7]
        self.mav.command_long_send(target, 1, command, confirmation, *p)

    def close(self) -> None:
        self.conn.close()


class Bench:
    """A server, its ground stations, and a clock that the test advances explicitly."""

    def __init__(
        self, server: MavlinkServer, vehicle: StandInVehicle, gcs: Sequence[Gcs], t0: float = 100.0
    ) -> None:
        self.server, self.vehicle, self.gcs = server, vehicle, list(gcs)
        self.now = t0

    @classmethod
    def loopback(
        cls,
        n_gcs: int = 1,
        vehicle: StandInVehicle | None = None,
        drop: float = 0.0,
        seed: int = 0,
        **config: object,
    ) -> Bench:
        """A server with one udpout link to each of `n_gcs` pymavlink ground stations (udpin on
        ephemeral loopback ports); GCS k has system id 255 - k."""
        gcs = [Gcs("udpin:127.0.0.1:0", system=255 - k, drop=drop, seed=seed + k) for k in range(n_gcs)]
        links = tuple(LinkSpec.parse(f"udpout:127.0.0.1:{g.port}") for g in gcs) + tuple(
            config.pop("links", ())
        )  # type: ignore[arg-type]
        vehicle = vehicle or StandInVehicle()
        server = MavlinkServer(vehicle, MavlinkConfig(links=links, **config))  # type: ignore[arg-type]
        bench = cls(server, vehicle, gcs)
        for g in gcs:  # a mavutil udpin station answers only once it has heard the vehicle
            bench.expect(g, mavlink.MAVLINK_MSG_ID_HEARTBEAT, sim_dt=0.1)
        return bench

    def step(self, dt: float = 0.0) -> None:
        self.now += dt
        self.vehicle.time_s = self.now
        self.server.poll(self.now)

    def wait(
        self,
        gcs: Gcs,
        match: Callable[[mavlink.MAVLink_message], bool],
        sim_dt: float = 0.0,
        wall_timeout: float = 5.0,
        on_message: Callable[[mavlink.MAVLink_message], None] | None = None,
        on_idle: Callable[[], None] | None = None,
    ) -> mavlink.MAVLink_message:
        """Poll the server and read `gcs` until a message matches; the simulated clock advances by
        `sim_dt` whenever nothing arrived. TimeoutError after `wall_timeout` wall seconds."""
        deadline = time.monotonic() + wall_timeout
        while time.monotonic() < deadline:
            self.step()
            got = False
            while (m := gcs.recv()) is not None:
                got = True
                if match(m):
                    return m
                if on_message is not None:
                    on_message(m)
            if not got:
                if on_idle is not None:
                    on_idle()
                self.step(sim_dt)
        raise TimeoutError("no matching message before the deadline")

    def until(self, condition: Callable[[], bool], wall_timeout: float = 5.0) -> None:
        """Poll (clock held) until `condition()` holds, e.g. a datagram reached the server."""
        deadline = time.monotonic() + wall_timeout
        while not condition():
            if time.monotonic() > deadline:
                raise TimeoutError("condition not met before the deadline")
            self.step()

    def collect(self, gcs: Gcs, duration_s: float, dt: float = 0.01) -> list[mavlink.MAVLink_message]:
        """Everything `gcs` receives while the clock runs `duration_s` in steps of `dt`. Ends with a
        PARAM_REQUEST_READ round trip, so every datagram sent before it has arrived (one socket to
        one socket on loopback keeps order); the marker itself is not returned."""
        out: list[mavlink.MAVLink_message] = []
        for _ in range(round(duration_s / dt)):
            self.step(dt)
            while (m := gcs.recv()) is not None:
                out.append(m)
        gcs.mav.param_request_read_send(1, 1, b"", 0)
        marker = lambda m: m.get_msgId() == mavlink.MAVLINK_MSG_ID_PARAM_VALUE and m.param_index == 0
        self.wait(gcs, marker, on_message=out.append)
        return out

    def expect(
        self,
        gcs: Gcs,
        msg_id: int,
        where: Callable[[mavlink.MAVLink_message], bool] = lambda m: True,
        sim_dt: float = 0.0,
        wall_timeout: float = 5.0,
    ) -> mavlink.MAVLink_message:
        """The next message of type `msg_id` (a MAVLINK_MSG_ID_*) that satisfies `where`."""
        return self.wait(gcs, lambda m: m.get_msgId() == msg_id and where(m), sim_dt, wall_timeout)

    def upload(
        self,
        gcs: Gcs,
        items: Sequence[MissionItem],
        mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION,
        count_retry_s: float = 1.0,
        sim_dt: float = 0.05,
        wall_timeout: float = 30.0,
    ) -> mavlink.MAVLink_message:
        """The GCS side of a mission upload, answering each request; returns the vehicle's MISSION_ACK.
        It re-sends MISSION_COUNT if no request came within `count_retry_s` (simulated)."""
        state = {"count_at": self.now, "requested": False}
        gcs.mav.mission_count_send(1, 1, len(items), mission_type)

        def on_message(m: mavlink.MAVLink_message) -> None:
            if m.get_msgId() == mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT and m.target_system == gcs.system:
                state["requested"] = True
                gcs.mav.send(item_int_message(items[m.seq], 1, 1, m.seq, mission_type))

        def on_idle() -> None:
            if not state["requested"] and self.now - state["count_at"] >= count_retry_s:
                state["count_at"] = self.now
                gcs.mav.mission_count_send(1, 1, len(items), mission_type)

        return self.wait(
            gcs,
            lambda m: m.get_msgId() == mavlink.MAVLINK_MSG_ID_MISSION_ACK and m.target_system == gcs.system,
            sim_dt,
            wall_timeout,
            on_message,
            on_idle,
        )

    def download(self, gcs: Gcs) -> list[MissionItem]:
        """The GCS side of a mission download with MISSION_REQUEST_INT."""
        gcs.mav.mission_request_list_send(1, 1, mavlink.MAV_MISSION_TYPE_MISSION)
        count = self.expect(gcs, mavlink.MAVLINK_MSG_ID_MISSION_COUNT).count
        items = [MissionItem(0, 0)] * count
        for seq in range(count):
            gcs.mav.mission_request_int_send(1, 1, seq, mavlink.MAV_MISSION_TYPE_MISSION)
            m = self.expect(gcs, mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT, lambda m, s=seq: m.seq == s)
            items[seq] = item_from_int(m)
        gcs.mav.mission_ack_send(1, 1, mavlink.MAV_MISSION_ACCEPTED, mavlink.MAV_MISSION_TYPE_MISSION)
        return items

    def close(self) -> None:
        for g in self.gcs:
            g.close()
        self.server.close()
