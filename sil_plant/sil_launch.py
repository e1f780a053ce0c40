"""Start `obfn-plant` and `obfn-autopilot` as two processes on links of their own, for a scenario
run or the demo (as tests/test_gcs_sil.py does): a private udp_multicast CAN port, a free sensor
link port, MAVLink to one ground station (udpout to its port, no default links), optionally the
whole thruster bus recorded in candump format (`thruster_bus.recorder.BusRecorder`).

In lockstep the plant is behind a clock gate (`sil_plant.io.sim_gate`) whose other end is
`SilProcesses.gate`: the run holds at frame 0 until the caller names a later frame.

Each child writes its console to a file in the run's directory (never a pipe that could fill);
`stop()` sends SIGTERM (the plant first: it ends the run, the autopilot then stops), kills after
a grace period, and returns the exit codes.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import IO, Self

from autopilot.app import FaultAllocation
from autopilot.control import ControllerKind
from sil_plant.io.sim_gate import RunnerGate
from thruster_bus.bus import BusConfig, BusKind, free_udp_port
from thruster_bus.recorder import BusRecorder

STOP_GRACE_S = 10.0


class SensorChoice(Enum):
    PERFECT = "perfect"  # the plant's exact state every tick
    DEFAULT = "default"  # the default sensor suite through the navigation filter


class TimingMode(Enum):
    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


@dataclass(frozen=True)
class LaunchSpec:
    world: Path  # the plant's scenario file (sil_plant.scenarios.scenario)
    workdir: Path
    mavlink_port: int  # the ground station listens here (udpin); the autopilot sends to it
    rate_hz: float = 400.0
    sensors: SensorChoice = SensorChoice.PERFECT
    timing: TimingMode = TimingMode.LOCKSTEP
    speedup: float = 0.0  # lockstep pacing (0: as fast as the two processes go)
    param_file: Path | None = None  # the parameters the autopilot boots with
    controller: ControllerKind | None = None  # None: CTL_TYPE from the parameters
    fault_allocation: FaultAllocation = FaultAllocation.REALLOCATE
    record_can: bool = False
    extra_links: tuple[str, ...] = ()  # more MAVLink links for the autopilot (`--mavlink URL` each)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz!r}")
        if not (math.isfinite(self.speedup) and self.speedup >= 0):
            raise ValueError(f"speedup must be >= 0, got {self.speedup!r}")
        if not 0 < self.mavlink_port < 65536:
            raise ValueError(f"mavlink_port must be a UDP port, got {self.mavlink_port}")


@dataclass(frozen=True)
class SilPaths:
    truth: Path  # the plant's truth record (sil_plant.cli.TRUTH_DTYPE)
    autopilot_log: Path  # the autopilot's tick log (autopilot.app.LOG_DTYPE)
    can_log: Path | None  # candump .log of the whole bus
    plant_console: Path
    autopilot_console: Path
    plant_stats: Path | None = None  # the plant's --stats-json (frames, speed, emulated command timing)


class SilProcesses:
    """The two processes of one run. Use as a context manager: leaving it stops both."""

    def __init__(self, spec: LaunchSpec) -> None:
        self.spec = spec
        d = spec.workdir
        d.mkdir(parents=True, exist_ok=True)
        self.paths = SilPaths(
            d / "truth.bin",
            d / "autopilot.bin",
            d / "can.log" if spec.record_can else None,
            d / "plant.out",
            d / "autopilot.out",
            d / "plant_stats.json",
        )
        can_port, sensor_port = free_udp_port(), free_udp_port()
        self.bus = BusConfig(BusKind.UDP_MULTICAST, BusKind.UDP_MULTICAST.default_channel, can_port)
        timing = ["--realtime"] if spec.timing is TimingMode.REALTIME else ["--lockstep"]
        common = [
            *timing,
            "--rate",
            str(spec.rate_hz),
            "--sensors",
            spec.sensors.value,
            "--sensor-port",
            str(sensor_port),
            "--can-interface",
            "udp_multicast",
            "--can-port",
            str(can_port),
        ]
        autopilot = [
            sys.executable,
            "-m",
            "autopilot.cli",
            *common,
            "--no-default-links",
            "--mavlink",
            f"udpout:127.0.0.1:{spec.mavlink_port}",
            "--log",
            str(self.paths.autopilot_log),
            "--fault-allocation",
            spec.fault_allocation.value,
            "--mission-file",
            str(d / "mission.waypoints"),
        ]
        if spec.param_file is not None:
            autopilot += ["--param-file", str(spec.param_file)]
        if spec.controller is not None:
            autopilot += ["--controller", spec.controller.value]
        for url in spec.extra_links:
            autopilot += ["--mavlink", url]
        plant = [
            sys.executable,
            "-m",
            "sil_plant.cli",
            *common,
            "--scenario",
            str(spec.world),
            "--truth-port",
            "0",
            "--record",
            str(self.paths.truth),
            "--stats-json",
            str(self.paths.plant_stats),
        ]
        self.gate: RunnerGate | None = None
        plant_end: socket.socket | None = None
        if spec.timing is TimingMode.LOCKSTEP:
            ours, plant_end = socket.socketpair()
            self.gate = RunnerGate(ours, spec.rate_hz)
            plant += ["--speedup", str(spec.speedup), "--hold-fd", str(plant_end.fileno())]
        self.recorder = BusRecorder(self.bus, self.paths.can_log) if self.paths.can_log else None
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self._consoles: list[IO[str]] = []
        self.procs: list[subprocess.Popen] = []
        try:
            for cmd, out in ((autopilot, self.paths.autopilot_console), (plant, self.paths.plant_console)):
                f = open(out, "w", encoding="utf-8")  # noqa: SIM115 (closed by stop())
                self._consoles.append(f)
                inherit = (plant_end.fileno(),) if cmd is plant and plant_end is not None else ()
                self.procs.append(
                    subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, pass_fds=inherit)
                )
        except BaseException:
            self.stop()
            raise
        finally:
            if plant_end is not None:
                plant_end.close()  # the plant holds its own copy

    def alive(self) -> bool:
        return all(p.poll() is None for p in self.procs)

    def console(self) -> str:
        """Both consoles, for an error message."""
        parts = []
        for p in (self.paths.autopilot_console, self.paths.plant_console):
            if p.exists():
                parts.append(f"--- {p.name}\n{p.read_text(encoding='utf-8', errors='replace').strip()}")
        return "\n".join(parts)

    def stop(self) -> tuple[int | None, ...]:
        """SIGTERM to each process, a kill after STOP_GRACE_S; the exit codes. Lockstep: the plant
        first (the autopilot waits on its frames). Real time: the autopilot first, so that it never
        flies on the stale state of a world that has stopped (its funnel re-armed on the last
        frame's pose in the 10-50 ms the plant took to exit)."""
        order = self.procs if self.spec.timing is TimingMode.REALTIME else list(reversed(self.procs))
        for p in order:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=STOP_GRACE_S)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        if self.recorder is not None:
            self.recorder.stop()
            self.recorder = None
        if self.gate is not None:
            self.gate.close()
            self.gate = None
        for f in self._consoles:
            f.close()
        self._consoles = []
        return tuple(p.returncode for p in self.procs)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
