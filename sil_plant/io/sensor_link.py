"""The plant's end of the MAVLink sensor link, and its separate ground-truth output.

Each plant tick becomes one UDP datagram to the autopilot: a message for every sensor record that
became available since the last tick, then TIMESYNC(tc1 = 0, ts1 = t_k in ns), which closes the
frame and carries the plant's clock (`autopilot.sensor_link` has the table of messages, frames,
units and time stamps; it decodes what this module encodes). In lockstep the autopilot answers
each frame with one thruster command on the CAN bus before the plant integrates on.

Ground truth goes elsewhere, to a port the autopilot never opens (default 127.0.0.1:4561), at
`truth_rate_hz`: HIL_STATE_QUATERNION (the standard message; position as lat/lon/alt about a
geodetic origin, velocities in cm/s) and ODOMETRY (estimator_type MOCAP, local NED position and
body velocities in float32: the mm-level precision that scoring a 3.5 mm funnel needs).

Sensor outages (an acoustic link lost, a DVL without bottom lock for a while) are windows of
measurement time in which that sensor's records are not sent.
"""

from __future__ import annotations

import ipaddress
import math
import socket
from dataclasses import dataclass
from enum import Enum

import numpy as np

from autopilot.mavlink.telemetry import GeoOrigin
from autopilot.sensor_link import (
    COV_XX,
    COV_YY,
    COV_ZZ,
    DEFAULT_SENSOR_PORT,
    DEFAULT_TRUTH_PORT,
    DVL_ESTIMATOR_TYPE,
    DVL_NO_LOCK_QUALITY,
    IMU_FIELDS,
    MAG_FIELDS,
    PA_PER_HPA,
    PERFECT_ESTIMATOR_TYPE,
    PRESSURE_FIELDS,
    SENSOR_COMPONENT_ID,
    euler_to_quaternion,
)
from autopilot.vehicle.model import euler_rate_matrix, rotation
from obfn_protocol.dialect import obfn as mavlink
from sil_plant.world.plant import TruthState
from sil_plant.world.sensors import (
    DepthRecord,
    DvlRecord,
    HeadingRecord,
    ImuRecord,
    PoseRecord,
    SensorFrame,
    SensorSuiteConfig,
    UsblRecord,
)
from sil_plant.world.thrusters import WATER_TEMPERATURE_C

SYSTEM_ID = 1  # the vehicle's: the sensors are its own
NAN21 = [math.nan] * 21
MILLI_G = 1000.0 / 9.80665  # m/s² → mG for HIL_STATE_QUATERNION


def _source_host(*targets: tuple[str, int] | None) -> str:
    """The address the sender binds: loopback when every target is on loopback (as the autopilot's
    MAVLink links do), else any interface, because a remote target needs a routable source."""
    hosts = [t[0] for t in targets if t is not None]
    try:
        local = all(ipaddress.ip_address(socket.gethostbyname(h)).is_loopback for h in hosts)
    except (OSError, ValueError):
        local = False
    return "127.0.0.1" if local else "0.0.0.0"


class LinkSensor(Enum):
    """The sensor streams on the link (for outages)."""

    IMU = "imu"
    COMPASS = "compass"
    PRESSURE = "pressure"
    DVL = "dvl"
    USBL = "usbl"
    POSE = "pose"  # perfect-sensor mode's exact state


@dataclass(frozen=True)
class SensorOutage:
    """No record of `sensor` measured in [start_s, end_s) reaches the autopilot."""

    sensor: LinkSensor
    start_s: float
    end_s: float

    def __post_init__(self) -> None:
        if not isinstance(self.sensor, LinkSensor):
            raise ValueError(f"outage sensor must be a LinkSensor, got {self.sensor!r}")
        if not (math.isfinite(self.start_s) and math.isfinite(self.end_s) and 0 <= self.start_s < self.end_s):
            raise ValueError(f"outage needs 0 <= start < end, finite; got {self.start_s!r}, {self.end_s!r}")

    def covers(self, t: float) -> bool:
        return self.start_s <= t < self.end_s


def _usec(t: float) -> int:
    return max(0, round(t * 1e6))


class SensorLinkSender:
    """Encodes sensor frames for the autopilot and truth for scoring; sends, never blocks."""

    def __init__(
        self,
        target: tuple[str, int] = ("127.0.0.1", DEFAULT_SENSOR_PORT),
        truth_target: tuple[str, int] | None = ("127.0.0.1", DEFAULT_TRUTH_PORT),
        truth_rate_hz: float = 50.0,
        outages: tuple[SensorOutage, ...] = (),
        origin: GeoOrigin | None = None,
        sensors: SensorSuiteConfig | None = None,
    ) -> None:
        """`sensors` (the suite's configuration) gives the accuracy the DVL and USBL state with
        each record, as real units do; without it the covariances are sent as unknown (NaN)."""
        if not (math.isfinite(truth_rate_hz) and truth_rate_hz > 0):
            raise ValueError(f"truth_rate_hz must be positive, got {truth_rate_hz!r}")
        self.target = target
        self.truth_target = truth_target
        self.truth_period = 1.0 / truth_rate_hz
        self.origin = origin if origin is not None else GeoOrigin()
        c = sensors.effective() if sensors is not None else None
        self._dvl_var = c.dvl.noise_m_s**2 if c is not None else math.nan
        self._usbl_noise = (c.usbl.noise_fraction_of_range, c.usbl.noise_floor_m) if c is not None else None
        self._outages = {s: tuple(o for o in outages if o.sensor is s) for s in LinkSensor}
        self._mav = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=SENSOR_COMPONENT_ID)
        self._truth_mav = mavlink.MAVLink(
            None, srcSystem=SYSTEM_ID, srcComponent=mavlink.MAV_COMP_ID_SYSTEM_CONTROL
        )
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((_source_host(target, truth_target), 0))  # never 0.0.0.0 by a first sendto
        self._sock.setblocking(False)
        self._last: dict[LinkSensor, object] = {}
        self._next_truth = 0.0
        self._out = bytearray()
        self.frames_sent = 0
        self.send_dropped = 0  # datagrams the kernel refused (buffer full, nobody listening)
        self.withheld = dict.fromkeys(LinkSensor, 0)  # records dropped by an outage

    def _new(self, sensor: LinkSensor, record: object | None) -> bool:
        """True if `record` was not sent yet and is not inside an outage (then remembered)."""
        if record is None or self._last.get(sensor) is record:
            return False
        self._last[sensor] = record
        t = record.t  # type: ignore[attr-defined]
        for o in self._outages[sensor]:
            if o.covers(t):
                self.withheld[sensor] += 1
                return False
        return True

    def send_frame(self, t: float, frame: SensorFrame) -> None:
        """One datagram: the records new since the last frame, then TIMESYNC(t)."""
        out = self._out
        out.clear()
        mav = self._mav
        if self._new(LinkSensor.IMU, frame.imu):
            out += self._imu(frame.imu).pack(mav)  # type: ignore[arg-type]
        if self._new(LinkSensor.COMPASS, frame.heading):
            out += self._compass(frame.heading).pack(mav)  # type: ignore[arg-type]
        if self._new(LinkSensor.PRESSURE, frame.depth):
            out += self._pressure(frame.depth).pack(mav)  # type: ignore[arg-type]
        if self._new(LinkSensor.DVL, frame.dvl):
            out += self._dvl(frame.dvl).pack(mav)  # type: ignore[arg-type]
        if self._new(LinkSensor.USBL, frame.usbl):
            out += self._usbl(frame.usbl).pack(mav)  # type: ignore[arg-type]
        if self._new(LinkSensor.POSE, frame.pose):
            out += self._pose(frame.pose).pack(mav)  # type: ignore[arg-type]
        out += mavlink.MAVLink_timesync_message(0, round(t * 1e9)).pack(mav)
        self._send(out, self.target)
        self.frames_sent += 1

    @property
    def last_frame(self) -> bytes:
        """The last frame's datagram, as sent."""
        return bytes(self._out)

    def resend(self) -> None:
        """The last frame again, byte for byte (lockstep start-up: the autopilot drops repeats)."""
        self._send(self._out, self.target)

    def truth_due(self, t: float) -> bool:
        return self.truth_target is not None and t >= self._next_truth - 1e-9

    def send_truth(self, truth: TruthState) -> None:
        """HIL_STATE_QUATERNION and ODOMETRY of the exact state to the truth port."""
        if self.truth_target is None:
            return
        self._next_truth = max(self._next_truth + self.truth_period, truth.t)
        eta, nu = truth.eta, truth.nu
        q = euler_to_quaternion(*eta[3:6].tolist())
        lat, lon = self.origin.lat_lon_deg(float(eta[0]), float(eta[1]))
        v_ned = truth.eta_dot[:3]
        accel = truth.nu_dot[:3] * MILLI_G
        hsq = mavlink.MAVLink_hil_state_quaternion_message(
            _usec(truth.t),
            q,
            float(nu[3]),
            float(nu[4]),
            float(nu[5]),
            round(lat * 1e7),
            round(lon * 1e7),
            round((self.origin.alt_m - float(eta[2])) * 1000.0),
            *(int(np.clip(round(v * 100.0), -32767, 32767)) for v in v_ned),
            0,
            0,
            *(int(np.clip(round(a), -32767, 32767)) for a in accel),
        )
        odo = self._odometry(truth.t, eta, nu, np.zeros(21), mavlink.MAV_FRAME_LOCAL_NED, 100)
        self._send(hsq.pack(self._truth_mav) + odo.pack(self._truth_mav), self.truth_target)

    def _send(self, data: bytes | bytearray, target: tuple[str, int]) -> None:
        try:
            self._sock.sendto(data, target)
        except OSError:  # buffer full, or ICMP port unreachable from an earlier datagram
            self.send_dropped += 1

    # -- encoders ----------------------------------------------------------------------------------
    @staticmethod
    def _imu(r: ImuRecord) -> mavlink.MAVLink_message:
        a, g = r.accel_m_s2.tolist(), r.gyro_rad_s.tolist()
        return mavlink.MAVLink_hil_sensor_message(
            _usec(r.t), *a, *g, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, IMU_FIELDS, 0
        )

    @staticmethod
    def _compass(r: HeadingRecord) -> mavlink.MAVLink_message:
        m = r.mag_body_gauss.tolist()
        return mavlink.MAVLink_hil_sensor_message(
            _usec(r.t), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *m, 0.0, 0.0, 0.0, 0.0, MAG_FIELDS, 0
        )

    @staticmethod
    def _pressure(r: DepthRecord) -> mavlink.MAVLink_message:
        hpa = r.pressure_Pa / PA_PER_HPA
        alt = -r.depth_m  # pressure altitude: up is positive
        bits = (
            PRESSURE_FIELDS | mavlink.HIL_SENSOR_UPDATED_PRESSURE_ALT | mavlink.HIL_SENSOR_UPDATED_TEMPERATURE
        )
        return mavlink.MAVLink_hil_sensor_message(
            _usec(r.t),
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            hpa,
            0.0,
            alt,
            WATER_TEMPERATURE_C,
            bits,
            0,
        )

    def _dvl(self, r: DvlRecord) -> mavlink.MAVLink_message:
        v = r.velocity_body_m_s.tolist()
        cov = list(NAN21)
        cov[COV_XX] = cov[COV_YY] = cov[COV_ZZ] = self._dvl_var
        return mavlink.MAVLink_odometry_message(
            _usec(r.t),
            mavlink.MAV_FRAME_BODY_FRD,
            mavlink.MAV_FRAME_BODY_FRD,
            math.nan,
            math.nan,
            math.nan,
            [math.nan] * 4,
            *v,
            math.nan,
            math.nan,
            math.nan,
            NAN21,
            cov,
            0,
            DVL_ESTIMATOR_TYPE,
            100 if r.valid else DVL_NO_LOCK_QUALITY,
        )

    def _usbl(self, r: UsblRecord) -> mavlink.MAVLink_message:
        p = r.position_ned_m.tolist()
        cov = list(NAN21)
        if self._usbl_noise is not None:
            fraction, floor = self._usbl_noise
            sd = fraction * r.slant_range_m + floor
            cov[COV_XX] = cov[COV_YY] = cov[COV_ZZ] = sd * sd
        return mavlink.MAVLink_vision_position_estimate_message(
            _usec(r.t), *p, math.nan, math.nan, math.nan, cov, 0
        )

    def _pose(self, r: PoseRecord) -> mavlink.MAVLink_message:
        eta = r.eta
        R = rotation(float(eta[3]), float(eta[4]), float(eta[5]))
        nu = np.empty(6)
        nu[:3] = R.T @ r.eta_dot[:3]  # ν₁ = Rᵀ ṗ
        nu[3:] = np.linalg.solve(euler_rate_matrix(float(eta[3]), float(eta[4])), r.eta_dot[3:])  # ω = T⁻¹ Θ̇
        return self._odometry(r.t, eta, nu, np.zeros(21), mavlink.MAV_FRAME_LOCAL_NED, 100)

    @staticmethod
    def _odometry(
        t: float, eta: np.ndarray, nu: np.ndarray, cov: np.ndarray, frame: int, quality: int
    ) -> mavlink.MAVLink_message:
        q = euler_to_quaternion(*eta[3:6].tolist())
        c = cov.tolist()
        return mavlink.MAVLink_odometry_message(
            _usec(t),
            frame,
            mavlink.MAV_FRAME_BODY_FRD,
            *eta[:3].tolist(),
            list(q),
            *nu.tolist(),
            c,
            c,
            0,
            PERFECT_ESTIMATOR_TYPE,
            quality,
        )

    def close(self) -> None:
        self._sock.close()
