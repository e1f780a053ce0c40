"""What the autopilot receives over its sensor link, as frozen records.

The sensor link (autopilot/sensor_link.py) maps MAVLink (HIL_SENSOR for gyro, accelerometer,
magnetometer and pressure; standard messages for DVL velocity and the USBL fix) onto these records;
the magnetometer and pressure readings arrive raw (`MagSample`, `PressureSample`) and the
estimator's front end (`front_end.py`) makes them heading and depth. Every record
carries the time at which it was *measured*, in seconds of the vehicle clock, so the estimator
can place it in time; a USBL fix also carries the time it arrived.

Frames and units: NED earth frame (z down, metres), body frame x forward, y starboard, z down;
angles in radians (ZYX Euler, Fossen 2011 §2.2). A record may hold NaN: a broken sensor is the
estimator's business (rejected and counted), not the link's. A wrong shape is a programming
error and raises ValueError.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np


class SensorKind(Enum):
    """The measurement channels the navigation filter fuses."""

    IMU = "imu"
    HEADING = "heading"
    DEPTH = "depth"
    DVL = "dvl"
    USBL = "usbl"


def _frozen_vector(record: object, name: str, n: int) -> None:
    """Store attribute `name` of a frozen record as a read-only float copy of shape (n,)."""
    value = np.array(getattr(record, name), dtype=float)
    if value.shape != (n,):
        raise ValueError(f"{type(record).__name__}.{name} must have shape ({n},), got {value.shape}")
    value.setflags(write=False)
    object.__setattr__(record, name, value)


@dataclass(frozen=True)
class ImuSample:
    """One IMU sample: body angular rate [rad/s] and specific force [m/s²] (accelerometer,
    gravity included: about (0, 0, −9.81) at rest and level), at the body origin."""

    t: float
    gyro: np.ndarray
    accel: np.ndarray

    def __post_init__(self) -> None:
        _frozen_vector(self, "gyro", 3)
        _frozen_vector(self, "accel", 3)


@dataclass(frozen=True)
class MagSample:
    """One magnetometer reading: the field in body axes (FRD) [gauss], as the link received it.
    The estimator's front end (`front_end.SensorFrontEnd`) makes it a HeadingSample."""

    t: float
    field: np.ndarray

    def __post_init__(self) -> None:
        _frozen_vector(self, "field", 3)


@dataclass(frozen=True)
class PressureSample:
    """One absolute pressure reading [Pa], as the link received it. The estimator's front end
    makes it a DepthSample."""

    t: float
    pressure_pa: float


@dataclass(frozen=True)
class HeadingSample:
    """Heading ψ [rad] from the magnetometer or compass (any branch; the filter wraps it)."""

    t: float
    yaw: float


@dataclass(frozen=True)
class DepthSample:
    """Depth z [m, down positive] from the pressure sensor."""

    t: float
    z: float


@dataclass(frozen=True)
class DvlSample:
    """DVL bottom-lock velocity over ground in the body frame [m/s]; valid is the DVL's own flag
    (False without bottom lock)."""

    t: float
    velocity: np.ndarray
    valid: bool = True

    def __post_init__(self) -> None:
        _frozen_vector(self, "velocity", 3)


@dataclass(frozen=True)
class UsblFix:
    """USBL position fix of the body origin in NED [m], with its 1-sigma per axis [m].

    t_measured is when the acoustic ping fixed the position; t_received is when the fix reached
    the autopilot (typically 0.5 s later, after the surface unit relayed it)."""

    t_measured: float
    t_received: float
    position: np.ndarray
    sigma: float

    def __post_init__(self) -> None:
        _frozen_vector(self, "position", 3)


@dataclass(frozen=True)
class PerfectState:
    """The plant's exact state for perfect-sensor mode (the paper's Assumption 1): η and η̇."""

    t: float
    eta: np.ndarray
    eta_dot: np.ndarray

    def __post_init__(self) -> None:
        _frozen_vector(self, "eta", 6)
        _frozen_vector(self, "eta_dot", 6)


Measurement = (
    ImuSample | MagSample | PressureSample | HeadingSample | DepthSample | DvlSample | UsblFix | PerfectState
)
