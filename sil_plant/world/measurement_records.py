"""The plant's sensor records made the autopilot's measurement records, in process.

The two-process SIL carries the plant's records (sil_plant/world/sensors.py) over MAVLink: the plant's
sensor link encodes them (sil_plant/io/sensor_link.py) and the autopilot's decodes them
(autopilot/sensor_link.py) into `autopilot.estimation` measurements. In process there is no link:
`RecordConverter.convert(t, frame)` gives the same measurement types for the records new in a
sensor frame, with the same meaning:

    ImuRecord     → ImuSample(t, gyro, accel)
    HeadingRecord → MagSample(t, magnetometer field in body axes)   (the front end levels it)
    DepthRecord   → PressureSample(t, absolute pressure)            (the front end makes it depth)
    DvlRecord     → DvlSample(t, body velocity over ground, bottom lock)
    UsblRecord    → UsblFix(t measured, t received = the frame's time, position, σ)
    PoseRecord    → PerfectState(t, η, η̇)

The USBL's σ is what the plant's link states with each fix (the suite's 0.5 % of slant range +
0.05 m); a record is new when it is not the one the last frame held (the link's own test). The
link's float32 fields and microsecond stamps are not reproduced: the in-process figures are within
that rounding of the SIL's, not bit for bit.
"""

from __future__ import annotations

from autopilot.estimation import (
    DvlSample,
    ImuSample,
    MagSample,
    Measurement,
    PerfectState,
    PressureSample,
    UsblFix,
)
from sil_plant.world.sensors import SensorFrame, SensorSuiteConfig


class RecordConverter:
    """Records new since the last frame, as measurements (one per sensor and frame at most)."""

    def __init__(self, sensors: SensorSuiteConfig) -> None:
        c = sensors.effective()
        self._usbl_fraction = c.usbl.noise_fraction_of_range
        self._usbl_floor = c.usbl.noise_floor_m
        self._last: list[object | None] = [None] * 6

    def convert(self, t: float, frame: SensorFrame) -> list[Measurement]:
        out: list[Measurement] = []
        last = self._last
        records = (frame.imu, frame.heading, frame.depth, frame.dvl, frame.usbl, frame.pose)
        for i, r in enumerate(records):
            if r is None or r is last[i]:
                continue
            last[i] = r
            if i == 0:
                out.append(ImuSample(r.t, r.gyro_rad_s, r.accel_m_s2))
            elif i == 1:
                out.append(MagSample(r.t, r.mag_body_gauss))
            elif i == 2:
                out.append(PressureSample(r.t, r.pressure_Pa))
            elif i == 3:
                out.append(DvlSample(r.t, r.velocity_body_m_s, r.valid))
            elif i == 4:
                sigma = self._usbl_fraction * r.slant_range_m + self._usbl_floor
                out.append(UsblFix(r.t, t, r.position_ned_m, sigma))
            else:
                out.append(PerfectState(r.t, r.eta, r.eta_dot))
        return out
