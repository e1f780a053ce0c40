"""The estimator's front end: the raw compass and pressure readings the sensor link delivers
(`MagSample`, `PressureSample`) made into heading and depth (`HeadingSample`, `DepthSample`).

Heading: like PX4, from the magnetometer vector levelled with the estimator's own roll and pitch
(`set_attitude`, the estimate accepted last; until then the accelerometer's tilt from the newest IMU
sample), ψ = atan2(−h_y, h_x) with h = R_y(θ) R_x(φ) m (declination configurable).

Depth: (p − p_surface)/(ρ g) with p_surface the standard atmosphere, or, with
`surface_calibration_s` > 0, the mean of the first readings (the vehicle boots at the surface, as
ArduSub assumes when it calibrates its pressure sensor at boot), each taken back to the surface by
the vertical displacement the vehicle's own accelerometer measured since the first reading, from
rest there: a disarmed OBFN is positively buoyant and rises ~13 mm in the first second, and the
plain mean of those readings read every later depth ~4.5 mm too deep (issue 16: the navigation's
whole heave bias on the default sensors). The vertical acceleration is g − |f| (f the specific
force; exact for a vertical acceleration, tilt-free, off by a_h²/2g for a horizontal one). Without
IMU samples in the window the readings are taken as they are (the plain mean). No depth sample is
given out during the calibration.

It keeps its calibration and its attitude across a restart of the filter behind it.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from autopilot.estimation.measurements import (
    DepthSample,
    HeadingSample,
    ImuSample,
    MagSample,
    Measurement,
    PressureSample,
)
from autopilot.vehicle.model import rotation
from autopilot.vehicle.params import GRAVITY_M_S2, SEA_WATER_DENSITY_KG_M3

STANDARD_ATMOSPHERE_PA = 101_325.0  # default surface pressure (ArduSub calibrates it at boot)


@dataclass(frozen=True)
class SensorProcessing:
    surface_pressure_pa: float = STANDARD_ATMOSPHERE_PA
    water_density_kg_m3: float = SEA_WATER_DENSITY_KG_M3
    declination_rad: float = 0.0
    surface_calibration_s: float = 0.0  # > 0: the first pressure readings over this long are the surface

    def __post_init__(self) -> None:
        for name in ("surface_pressure_pa", "water_density_kg_m3"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")
        if not (math.isfinite(self.surface_calibration_s) and self.surface_calibration_s >= 0):
            raise ValueError(f"surface_calibration_s must be >= 0, got {self.surface_calibration_s!r}")
        if not math.isfinite(self.declination_rad):
            raise ValueError("declination_rad must be finite")


def heading_from_mag(mag_body: np.ndarray, phi: float, theta: float, declination_rad: float = 0.0) -> float:
    """Tilt-compensated heading: level m with R_y(θ) R_x(φ) (= rotation(φ, θ, 0)), ψ = atan2(−h_y, h_x)."""
    h = rotation(phi, theta, 0.0) @ mag_body
    return math.atan2(-float(h[1]), float(h[0])) + declination_rad


def tilt_from_accel(accel: np.ndarray) -> tuple[float, float]:
    """Roll and pitch from the specific force of a vehicle at rest, f = g(sθ, −cθ sφ, −cθ cφ)."""
    return math.atan2(-accel[1], -accel[2]), math.atan2(accel[0], math.hypot(accel[1], accel[2]))


class SensorFrontEnd:
    """`process(records)`: the records with each MagSample made a HeadingSample and each
    PressureSample a DepthSample (none during the surface calibration); others pass through."""

    def __init__(self, config: SensorProcessing = SensorProcessing()) -> None:
        self.config = config
        self._tilt: tuple[float, float] | None = None
        self._accel_tilt = (0.0, 0.0)
        self._pa_per_m = config.water_density_kg_m3 * GRAVITY_M_S2
        self.surface_pressure_pa = config.surface_pressure_pa
        self._cal_t: list[float] = []  # time and absolute pressure of each calibration reading
        self._cal_pa: list[float] = []
        # time and vertical acceleration g − |f| of each IMU sample during the calibration (its rise
        # is taken out); bounded, should no pressure reading ever come (1 kHz over the window + 1 s)
        keep = math.ceil((config.surface_calibration_s + 1.0) * 1000.0)
        self._cal_imu_t: deque[float] = deque(maxlen=keep)
        self._cal_imu_az: deque[float] = deque(maxlen=keep)
        self._cal_until = math.nan  # the time the calibration ends (set by the first reading)
        self.calibrated = config.surface_calibration_s == 0.0
        self._out: list[Measurement] = []

    def set_attitude(self, phi: float, theta: float) -> None:
        """Roll and pitch to level the magnetometer with (the estimate accepted last)."""
        if math.isfinite(phi) and math.isfinite(theta):
            self._tilt = (phi, theta)

    def process(self, records: Sequence[Measurement]) -> list[Measurement]:
        """The processed records (the list is reused: read it before the next call)."""
        out = self._out
        out.clear()
        for r in records:
            if isinstance(r, ImuSample):
                self._accel_tilt = tilt_from_accel(r.accel)
                if not self.calibrated:
                    a = r.accel
                    self._cal_imu_t.append(r.t)
                    self._cal_imu_az.append(GRAVITY_M_S2 - math.hypot(a[0], a[1], a[2]))
                out.append(r)
            elif isinstance(r, MagSample):
                phi, theta = self._tilt if self._tilt is not None else self._accel_tilt
                out.append(
                    HeadingSample(r.t, heading_from_mag(r.field, phi, theta, self.config.declination_rad))
                )
            elif isinstance(r, PressureSample):
                if not self.calibrated:
                    self._calibrate(r.t, r.pressure_pa)
                    continue
                out.append(DepthSample(r.t, (r.pressure_pa - self.surface_pressure_pa) / self._pa_per_m))
            else:
                out.append(r)
        return out

    def _calibrate(self, t: float, pa: float) -> None:
        """Average the first readings as the surface pressure (ArduSub's calibration at boot: the
        vehicle starts at the surface), each less ρ g times the depth the vehicle moved to since the
        first reading (the module doc); their depth samples are withheld meanwhile."""
        if math.isnan(self._cal_until):
            self._cal_until = t + self.config.surface_calibration_s
        if math.isfinite(pa):
            self._cal_t.append(t)
            self._cal_pa.append(pa)
        if t >= self._cal_until and self._cal_pa:
            moved = self._displacement_since_rest(np.array(self._cal_t))
            self.surface_pressure_pa = float(np.mean(np.array(self._cal_pa) - self._pa_per_m * moved))
            self.calibrated = True
            self._cal_imu_t.clear()
            self._cal_imu_az.clear()

    def _displacement_since_rest(self, times: np.ndarray) -> np.ndarray:
        """Depth gained [m] at `times` since times[0], where the vehicle was at rest: the IMU's
        vertical acceleration integrated twice (trapezoids); held at the last IMU sample after it,
        zero without IMU samples."""
        ti, az = np.array(self._cal_imu_t), np.array(self._cal_imu_az)
        keep = ti > times[0]
        if not keep.any():
            return np.zeros(times.size)
        ti = np.concatenate(([times[0]], ti[keep]))
        az = np.concatenate(([np.interp(times[0], self._cal_imu_t, self._cal_imu_az)], az[keep]))
        dt = np.diff(ti)
        v = np.concatenate(([0.0], np.cumsum(0.5 * (az[1:] + az[:-1]) * dt)))
        d = np.concatenate(([0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)))
        return np.interp(times, ti, d)
