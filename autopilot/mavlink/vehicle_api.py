"""The narrow interface between the MAVLink side and the vehicle (the runtime's loop).

The MAVLink server never reaches into the loop: it pulls a `VehicleSnapshot` when a telemetry
message is due and calls the `VehicleInterface` methods for commands. Every method is called on
the thread that calls `MavlinkServer.poll`; only the `done` callback of `inject_failure` may be
called from any thread.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag
from typing import Protocol

import numpy as np

from autopilot.vehicle.frame import VECTORED_6DOF_HEAVY
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import MissionItem
from obfn_protocol.modes import FlightMode

N_THRUSTERS = len(VECTORED_6DOF_HEAVY)
N_DOF = 6


class FailureType(IntEnum):
    """MAV_CMD_INJECT_FAILURE types a simulated thruster supports (values are MAVLink's
    FAILURE_TYPE, and the plant's fault kinds use the same numbers)."""

    OK = mavlink.FAILURE_TYPE_OK  # clear the fault
    OFF = mavlink.FAILURE_TYPE_OFF  # total loss
    STUCK = mavlink.FAILURE_TYPE_STUCK  # output frozen at its last value
    WRONG = mavlink.FAILURE_TYPE_WRONG  # abrupt partial loss (paper eq. 32)
    SLOW = mavlink.FAILURE_TYPE_SLOW  # incipient loss, first-order in time (paper eq. 33)
    INTERMITTENT = mavlink.FAILURE_TYPE_INTERMITTENT  # on and off


class MissionState(IntEnum):
    """MISSION_CURRENT.mission_state (MAVLink MISSION_STATE)."""

    UNKNOWN = mavlink.MISSION_STATE_UNKNOWN
    NO_MISSION = mavlink.MISSION_STATE_NO_MISSION
    NOT_STARTED = mavlink.MISSION_STATE_NOT_STARTED
    ACTIVE = mavlink.MISSION_STATE_ACTIVE
    PAUSED = mavlink.MISSION_STATE_PAUSED
    COMPLETE = mavlink.MISSION_STATE_COMPLETE


class Failsafe(IntFlag):
    """Failsafes in force; any of them makes HEARTBEAT.system_status CRITICAL."""

    NONE = 0
    GCS = 1  # ground station heartbeat lost
    SENSORS = 2  # sensor data stale
    ESTIMATOR = 4  # estimator diverged or unhealthy
    THRUSTERS = 8  # an ESC offline or failed
    FUNNEL = 16  # the tracking error left the funnel (FS_FUNNEL hold or surface)


class GcsFailsafeAction(IntEnum):
    """FS_GCS_ENABLE values (ArduSub numbers differently: 2 disarm, 3 depth hold, 4 surface)."""

    DISABLED = 0
    WARN = 1
    HOLD = 2
    SURFACE = 3


class FunnelFailsafeAction(IntEnum):
    """FS_FUNNEL values: what the vehicle does when its error leaves the funnel (a re-arm)."""

    WARN = 0  # announce (WARNING, rate-limited) and re-arm the DOF: fly on
    HOLD = 1  # HOLD at the pose the vehicle is at when it happened (CRITICAL)
    SURFACE = 2  # SURFACE, as the sensor and estimator failsafes do (CRITICAL)


@dataclass(frozen=True)
class FailsafeEvent:
    kind: Failsafe
    action: GcsFailsafeAction
    active: bool  # True when it starts, False when the cause cleared
    reason: str


@dataclass(frozen=True)
class EscTelemetry:
    """One ESC's last status (DroneCAN uavcan.equipment.esc.Status fields)."""

    rpm: float = 0.0
    voltage_V: float = float("nan")
    current_A: float = float("nan")
    temperature_C: float = float("nan")
    error_count: int = 0
    online: bool = False
    healthy: bool = False


@dataclass(frozen=True)
class LoopStats:
    """The loop's own timing (issue 5): compute time per tick and jitter against the deadline over
    the last second (STATS_PERIOD_S of ticks); overruns since start."""

    rate_hz: float = 0.0
    compute_p50_s: float = 0.0
    compute_p99_s: float = 0.0
    compute_max_s: float = 0.0
    jitter_p99_s: float = 0.0
    overruns: int = 0


def _zeros(n: int) -> np.ndarray:
    a = np.zeros(n)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class VehicleSnapshot:
    """What the loop knows at one tick, in SI units, NED earth frame (z down), ZYX Euler angles.

    error = η − η_d per DOF; the funnel keeps funnel_lower < error < funnel_upper (paper eq. 6).
    thruster_command is each thruster's normalised command in [-1, 1]. funnel_rearms: the DOFs
    re-armed since the flight's engagement (arming), per DOF (a sample where two DOFs leave counts
    2; new-leg re-arms included); funnel_rho_inf: the ρ∞ per DOF the funnel flies (0: no funnel).
    """

    time_s: float = 0.0  # since the autopilot started
    armed: bool = False
    mode: FlightMode = FlightMode.HOLD
    failsafe: Failsafe = Failsafe.NONE
    eta: np.ndarray = field(default_factory=lambda: _zeros(N_DOF))  # [x, y, z, φ, θ, ψ]
    eta_dot: np.ndarray = field(default_factory=lambda: _zeros(N_DOF))
    error: np.ndarray = field(default_factory=lambda: _zeros(N_DOF))
    funnel_lower: np.ndarray = field(default_factory=lambda: _zeros(N_DOF))
    funnel_upper: np.ndarray = field(default_factory=lambda: _zeros(N_DOF))
    funnel_rearms: np.ndarray = field(default_factory=lambda: _zeros(N_DOF))
    funnel_rho_inf: np.ndarray = field(default_factory=lambda: _zeros(N_DOF))
    thruster_command: np.ndarray = field(default_factory=lambda: _zeros(N_THRUSTERS))
    esc: tuple[EscTelemetry, ...] = (EscTelemetry(),) * N_THRUSTERS
    loop: LoopStats = LoopStats()
    mission_seq: int = 0
    mission_state: MissionState = MissionState.NO_MISSION
    sensors_healthy: bool = True

    def __post_init__(self) -> None:
        for name, n in (
            ("eta", N_DOF),
            ("eta_dot", N_DOF),
            ("error", N_DOF),
            ("funnel_lower", N_DOF),
            ("funnel_upper", N_DOF),
            ("funnel_rearms", N_DOF),
            ("funnel_rho_inf", N_DOF),
            ("thruster_command", N_THRUSTERS),
        ):
            if np.shape(getattr(self, name)) != (n,):
                raise ValueError(f"VehicleSnapshot.{name} must have shape ({n},)")
        if len(self.esc) != N_THRUSTERS:
            raise ValueError(f"VehicleSnapshot.esc must have {N_THRUSTERS} entries")


@dataclass(frozen=True)
class MotorTest:
    """MAV_CMD_DO_MOTOR_TEST, normalised: spin `count` thrusters from `thruster` (1-based)."""

    thruster: int
    command: float  # normalised thrust command in [-1, 1]
    duration_s: float
    count: int = 1


@dataclass(frozen=True)
class FaultInjection:
    """MAV_CMD_INJECT_FAILURE for thrusters, with severity and time constant from parameters."""

    thrusters: tuple[int, ...]  # 1-based
    kind: FailureType
    severity: float
    time_constant_s: float


InjectDone = Callable[[bool, str], None]  # (confirmed by the ESC, reason if not)


class VehicleInterface(Protocol):
    """What the runtime implements for the MAVLink side. Methods that can refuse return the
    reasons (empty when done); those strings reach the operator as STATUSTEXT."""

    def snapshot(self) -> VehicleSnapshot: ...

    def arm(self, force: bool) -> Sequence[str]:
        """Arm unless a pre-arm check fails (force skips the checks); the failed checks."""
        ...

    def disarm(self, force: bool) -> Sequence[str]: ...

    def set_mode(self, mode: FlightMode) -> Sequence[str]: ...

    def start_mission(self, first: int, last: int) -> Sequence[str]: ...

    def set_mission_current(self, seq: int) -> Sequence[str]: ...

    def mission_changed(self, items: tuple[MissionItem, ...]) -> None:
        """The stored mission was replaced."""
        ...

    def motor_test(self, test: MotorTest) -> Sequence[str]: ...

    def inject_failure(self, request: FaultInjection, done: InjectDone) -> Sequence[str]:
        """Forward to the thruster bus; call `done` once the ESC confirmed (or failed)."""
        ...

    def on_failsafe(self, event: FailsafeEvent) -> None: ...
