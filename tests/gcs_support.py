"""Support for the ground-tool tests: the vehicle side (a real `MavlinkServer` with the stand-in
vehicle of `testkit.mavlink_harness`) polled by a thread on loopback, as a loop would poll it.

The thread ticks every 2.5 ms of wall time, waking early when a datagram arrives (select on the
server's sockets: it waits on the event, not for a fixed time). Vehicle time is the wall clock, or
with `sim_dt` advances by exactly that much per tick (a series with no gaps, recorded quickly).
"""

from __future__ import annotations

import select
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from autopilot.mavlink.links import LinkSpec
from autopilot.mavlink.server import MavlinkConfig, MavlinkServer
from autopilot.mavlink.vehicle_api import FaultInjection, InjectDone, VehicleSnapshot
from ground_tools.connection import Connection
from ground_tools.station import GroundStation
from testkit.mavlink_harness import StandInVehicle

TICK_S = 0.0025


class ConfirmingVehicle(StandInVehicle):
    """A stand-in whose simulated ESC confirms every injected fault at once."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.injected_at: list[tuple[float, FaultInjection]] = []

    def inject_failure(self, request: FaultInjection, done: InjectDone):
        self._count("inject_failure")
        self.injected_at.append((self.time_s, request))
        done(True, "")
        return []


class SeriesVehicle(ConfirmingVehicle):
    """Streams a known series: `series(t)` → dict of VehicleSnapshot fields at vehicle time t."""

    def __init__(self, series: Callable[[float], dict], **kw) -> None:
        super().__init__(**kw)
        self.series = series

    def snapshot(self) -> VehicleSnapshot:
        """At the µs its messages carry (time_usec), so a receiver knows the exact instant."""
        t = round(self.time_s * 1e6) * 1e-6
        return replace(super().snapshot(), time_s=t, **self.series(t))


class VehicleThread:
    def __init__(
        self,
        vehicle: StandInVehicle,
        links: Sequence[str | LinkSpec],
        sim_dt: float | None = None,
        param_file: Path | None = None,
        mission_file: Path | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.server = MavlinkServer(
            vehicle,
            MavlinkConfig(
                links=tuple(u if isinstance(u, LinkSpec) else LinkSpec.parse(u) for u in links),
                param_file=param_file,
                mission_file=mission_file,
            ),
        )
        self.sim_dt = sim_dt
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="vehicle", daemon=True)
        self.error: BaseException | None = None

    @property
    def port(self) -> int:
        """The local port of link 0 (a udpin link on port 0 gets one from the system)."""
        return self.server.link_address(0)[1]

    def _run(self) -> None:
        fds = self.server.fds()
        t0 = time.monotonic()
        now = 0.0
        try:
            while not self._stop.is_set():
                now = now + self.sim_dt if self.sim_dt is not None else time.monotonic() - t0
                self.vehicle.time_s = now
                self.server.poll(now)
                select.select(fds, [], [], TICK_S)
        except BaseException as exc:  # surfaced by stop()
            self.error = exc

    def start(self) -> VehicleThread:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.server.close()
        if self.error is not None:
            raise self.error


def station_for(
    make_vehicle: Callable[[str], VehicleThread], tlog: Path | None = None, timeout_s: float = 5.0
) -> tuple[GroundStation, VehicleThread]:
    """A GroundStation listening (udpin) on a free loopback port and a vehicle sending to it."""
    conn = Connection.open("udpin:127.0.0.1:0", tlog=tlog)
    port = conn.local_port
    vt = make_vehicle(f"udpout:127.0.0.1:{port}").start()
    try:
        conn.wait_heartbeat(timeout_s)
    except BaseException:
        conn.close()
        vt.stop()
        raise
    return GroundStation(conn), vt


def spiral_pose(t: float) -> np.ndarray:
    """The paper's spiral as a pose (x = 2 sin 0.1t, y = 2 cos 0.1t + 2, z = 0.5144t)."""
    return np.array([2 * np.sin(0.1 * t), 2 * np.cos(0.1 * t) + 2, 0.5144 * t, 0.0, 0.0, 0.0])
