"""The autopilot's end of the MAVLink sensor link: the plant's sensor messages in, measurement
records (`autopilot.estimation.measurements`) out. Non-blocking; one UDP socket on 127.0.0.1.

The wire (the plant's `sil_plant.io.sensor_link` writes it; MAVLink 2, `common` dialect, one UDP
datagram per plant tick; every time stamp is the plant's simulated clock, µs or ns since its start):

| message | fields used | carries | frame, units | time stamp |
|---|---|---|---|---|
| HIL_SENSOR, fields_updated = accel + gyro bits (0x3F) | xacc..zgyro | IMU | body FRD; m/s² (specific force, ≈ (0, 0, −9.81) level at rest), rad/s | time_usec = sample time |
| HIL_SENSOR, fields_updated = mag bits (0x1C0) | xmag..zmag | compass | body FRD, gauss | time_usec = sample time |
| HIL_SENSOR, fields_updated = abs_pressure bit (0x200) | abs_pressure | pressure (depth: the estimator's) | hPa absolute | time_usec = sample time |
| ODOMETRY, estimator_type UNKNOWN, child_frame_id BODY_FRD | vx, vy, vz; quality | DVL bottom-track velocity over ground | body FRD, m/s; position and quaternion NaN (not measured); quality −1 = no bottom lock | time_usec = ping time |
| VISION_POSITION_ESTIMATE | x, y, z; covariance[0] | USBL fix of the body origin | local NED, m; roll/pitch/yaw NaN (not measured); covariance[0, 6, 11] = σ² per axis | usec = ping time; arrival = the frame's time |
| ODOMETRY, estimator_type MOCAP (perfect-sensor mode only) | x, y, z, q, vx..yawspeed | the exact η and ν | local NED position, ZYX attitude as a quaternion (w, x, y, z), body FRD velocities | time_usec = truth time |
| TIMESYNC (tc1 = 0) | ts1 | closes the frame: the plant's clock t_k | ns | — |

This follows PX4's simulator convention (HIL_SENSOR with `fields_updated`, SI units, body FRD),
with one HIL_SENSOR per sensor sample so that each carries its own sample time (the compass and the
pressure sensor lag behind the IMU). The DVL's velocity is in body axes, which VISION_SPEED_ESTIMATE
(an earth-frame velocity) cannot say: ODOMETRY with a BODY_FRD child frame is how PX4 takes a body
velocity from an external source. The USBL fix is a position without attitude, as
VISION_POSITION_ESTIMATE allows with NaN angles. Ground truth never comes on this link (the plant
sends it to a separate port); perfect-sensor mode is the exception by design, the paper's
Assumption 1 (exact η, η̇ measured).

The link only parses and timestamps: the magnetometer vector and the absolute pressure arrive as
raw records (`MagSample`, `PressureSample`); heading (tilt-compensated with the estimator's roll
and pitch) and depth (pressure → depth, the surface calibration at boot) are the estimator's front
end's (`autopilot.estimation.front_end`).

Clocks: in lockstep the plant's time is the autopilot's time. In real time the link keeps the
offset local − plant as the smallest seen at frame arrival (the lower envelope of a delay that is
never negative) and maps every stamp with it, a frame's own included (its TIMESYNC is read first).
Arrival is the local clock read just after the datagram was, never a time taken before the read:
a process stalled between the two would see the frame early, and the smallest offset keeps such a
sample for good (every later stamp mapped early by the stall, sensors stale, the filter's
measurements out of their window).
A plant clock that jumps back by more than `RESTART_JUMP_S` is a restarted plant: the offset is
measured afresh from that frame.
"""

from __future__ import annotations

import math
import select
import socket
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

from autopilot.estimation.measurements import (
    DvlSample,
    ImuSample,
    MagSample,
    Measurement,
    PerfectState,
    PressureSample,
    SensorKind,
    UsblFix,
)
from autopilot.vehicle.model import kinematics
from obfn_protocol.datagram_reader import DatagramReader
from obfn_protocol.dialect import obfn as mavlink

_LINK_MESSAGES = (
    mavlink.MAVLink_hil_sensor_message,
    mavlink.MAVLink_odometry_message,
    mavlink.MAVLink_vision_position_estimate_message,
    mavlink.MAVLink_timesync_message,
)
MSG_HIL_SENSOR, MSG_ODOMETRY, MSG_USBL, MSG_TIMESYNC = (cls.id for cls in _LINK_MESSAGES)
DEFAULT_SENSOR_PORT = 4560  # PX4's simulator port number (UDP here)
DEFAULT_TRUTH_PORT = 4561  # where the plant sends ground truth; the autopilot never opens it
SENSOR_COMPONENT_ID = mavlink.MAV_COMP_ID_IMU  # the plant's sensors speak as this component
RECEIVE_BUFFER_BYTES = 1 << 20
MAX_DATAGRAM = 65_535
RESTART_JUMP_S = 0.5  # real time: a plant clock this far behind its last frame has restarted

IMU_FIELDS = (
    mavlink.HIL_SENSOR_UPDATED_XACC
    | mavlink.HIL_SENSOR_UPDATED_YACC
    | mavlink.HIL_SENSOR_UPDATED_ZACC
    | mavlink.HIL_SENSOR_UPDATED_XGYRO
    | mavlink.HIL_SENSOR_UPDATED_YGYRO
    | mavlink.HIL_SENSOR_UPDATED_ZGYRO
)
MAG_FIELDS = (
    mavlink.HIL_SENSOR_UPDATED_XMAG | mavlink.HIL_SENSOR_UPDATED_YMAG | mavlink.HIL_SENSOR_UPDATED_ZMAG
)
PRESSURE_FIELDS = mavlink.HIL_SENSOR_UPDATED_ABS_PRESSURE
DVL_ESTIMATOR_TYPE = mavlink.MAV_ESTIMATOR_TYPE_UNKNOWN
PERFECT_ESTIMATOR_TYPE = mavlink.MAV_ESTIMATOR_TYPE_MOCAP
DVL_NO_LOCK_QUALITY = -1  # ODOMETRY.quality: "odometry has failed"
COV_XX, COV_YY, COV_ZZ = 0, 6, 11  # diagonal of a 6x6 upper-triangle covariance[21]
PA_PER_HPA = 100.0


# -- attitude conversions (used by both ends of the link) -------------------------------------------
def euler_to_quaternion(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the ZYX Euler angles, R = Rz(ψ) Ry(θ) Rx(φ) (Fossen 2011, eq. 2.18)."""
    cr, sr = math.cos(0.5 * phi), math.sin(0.5 * phi)
    cp, sp = math.cos(0.5 * theta), math.sin(0.5 * theta)
    cy, sy = math.cos(0.5 * psi), math.sin(0.5 * psi)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def quaternion_to_euler(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """ZYX Euler angles (φ, θ, ψ) of a quaternion (normalised here); θ clamped at ±90°."""
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0.0:
        return math.nan, math.nan, math.nan
    w, x, y, z = w / n, x / n, y / n, z / n
    phi = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    theta = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    psi = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return phi, theta, psi


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class ClockMode(Enum):
    LOCKSTEP = "lockstep"  # the plant's time is the loop's time
    REALTIME = "realtime"  # own clocks; stamps mapped with the measured offset


@dataclass(frozen=True)
class SensorLinkConfig:
    host: str = "127.0.0.1"
    port: int = DEFAULT_SENSOR_PORT  # 0: any free port (read `address`)
    usbl_default_sigma_m: float = 0.1  # for a fix that arrives without its covariance

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"sensor link port must be in 0..65535, got {self.port}")
        v = self.usbl_default_sigma_m
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"usbl_default_sigma_m must be positive and finite, got {v!r}")


@dataclass
class LinkStats:
    datagrams: int = 0
    frames: int = 0
    messages: int = 0
    bad: int = 0  # bytes pymavlink could not parse into a message (CRC, truncation)
    ignored: int = 0  # messages of a kind this link does not use
    imu: int = 0
    heading: int = 0
    depth: int = 0
    dvl: int = 0
    usbl: int = 0
    perfect: int = 0
    clock_resets: int = 0  # real time: the plant's clock jumped back (a restarted plant)


_KINDS = (SensorKind.IMU, SensorKind.HEADING, SensorKind.DEPTH, SensorKind.DVL, SensorKind.USBL)


class SensorLinkReceiver:
    """Reads the sensor link; `poll()` or `wait_frame()`, then `take()` the new records."""

    def __init__(
        self,
        config: SensorLinkConfig = SensorLinkConfig(),
        mode: ClockMode = ClockMode.LOCKSTEP,
        clock: Callable[[], float] | None = None,
    ) -> None:
        if mode is ClockMode.REALTIME and clock is None:
            raise ValueError("a real-time sensor link needs the loop's clock, which its frames arrive on")
        self.config = config
        self.mode = mode
        self._clock = clock if mode is ClockMode.REALTIME else None  # the loop's, which frames arrive on
        self.stats = LinkStats()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            self._sock.bind((config.host, config.port))
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)
        self._buf = bytearray(MAX_DATAGRAM)
        self._reader = DatagramReader(mavlink, _LINK_MESSAGES)
        self._parser = mavlink.MAVLink(None)  # for datagrams that are not plain; reset for every one
        self._parser.robust_parsing = True
        self._records: list[Measurement] = []
        self._spare: list[Measurement] = []
        self._pending_usbl: list = []  # VISION_POSITION_ESTIMATE (a message or its fields) of the open frame
        self._offset = 0.0 if mode is ClockMode.LOCKSTEP else math.inf
        self._last = dict.fromkeys(_KINDS, -math.inf)  # local arrival time of each kind's newest record
        self._last_perfect = -math.inf
        self.frame_time = math.nan  # plant time of the newest frame

    @property
    def address(self) -> tuple[str, int]:
        host, port = self._sock.getsockname()
        return str(host), int(port)

    def fileno(self) -> int:
        return self._sock.fileno()

    # -- receiving ---------------------------------------------------------------------------------
    def poll(self) -> int:
        """Read every waiting datagram (never blocks); returns the frames closed. In real time each
        datagram's arrival is the clock read just after it was (the module doc)."""
        frames = 0
        view = memoryview(self._buf)
        while True:
            try:
                n = self._sock.recv_into(self._buf)
            except (BlockingIOError, InterruptedError):
                return frames
            except OSError:  # e.g. ICMP errors surfacing on a UDP socket: not data
                return frames
            self.stats.datagrams += 1
            received = self._clock() if self._clock is not None else math.nan
            frames += self._datagram(bytes(view[:n]), received)

    def wait_frame(self, timeout: float) -> float | None:
        """Lockstep: wait up to `timeout` s for a frame; its plant time, or None."""
        frames = self.poll()
        if frames:
            return self.frame_time
        ready, _, _ = select.select([self._sock], [], [], timeout)
        if not ready:
            return None
        return self.frame_time if self.poll() else None

    def take(self) -> list[Measurement]:
        """The records that arrived since the last take (the list is reused: read it before the
        next poll)."""
        out = self._records
        self._spare.clear()
        self._records, self._spare = self._spare, out
        return out

    def _datagram(self, data: bytes, received: float) -> int:
        """A datagram is read on its own, so a bad one costs only itself: by the dialect's tables
        when it is plain (`DatagramReader`), else by pymavlink's parser from a fresh state."""
        msgs = self._reader.read(data)
        if msgs is None:
            msgs = self._parse(data)
            if msgs is None:
                self.stats.bad += 1
                return 0
        if math.isfinite(received):  # real time
            # the frame's TIMESYNC (its last message) sets the clock its records are read on
            for msgid, m in msgs:
                if msgid == MSG_TIMESYNC:
                    self._measure_offset(m.ts1 * 1e-9, received)
        frames = 0
        for msgid, m in msgs:
            if msgid < 0:
                self.stats.bad += 1
                continue
            self.stats.messages += 1
            if msgid == MSG_TIMESYNC:
                frames += self._close_frame(m.ts1 * 1e-9)
            elif msgid == MSG_HIL_SENSOR:
                self._hil_sensor(m)
            elif msgid == MSG_ODOMETRY:
                self._odometry(m)
            elif msgid == MSG_USBL:
                self._pending_usbl.append(m)  # its arrival time is the frame's
            else:
                self.stats.ignored += 1
        return frames

    def _parse(self, data: bytes) -> list[tuple[int, Any]] | None:
        """pymavlink's parser on a datagram that is not plain: (msgid, message) pairs, −1 for its
        BAD_DATA; None if it refused the datagram."""
        p = self._parser
        # the parse state of a new parser (pymavlink's MAVLink.__init__), without building one (5 µs):
        # whatever a truncated or bad datagram left behind is gone
        p.buf = bytearray()
        p.buf_index = 0
        p.expected_length = mavlink.HEADER_LEN_V1 + 2
        p.have_prefix_error = False
        try:
            msgs = p.parse_buffer(data) or []
        except mavlink.MAVError:
            return None
        return [(-1 if m.get_type() == "BAD_DATA" else m.get_msgId(), m) for m in msgs]

    def _measure_offset(self, t_plant: float, received: float) -> None:
        """Real time: local − plant from a frame read at `received` (the least seen)."""
        if t_plant < self.frame_time - RESTART_JUMP_S:  # a restarted plant: its clock began again
            self._offset = received - t_plant
            self.stats.clock_resets += 1
        else:
            self._offset = min(self._offset, received - t_plant)

    def _close_frame(self, t_plant: float) -> int:
        self.frame_time = t_plant
        arrival = self._local(t_plant)
        for m in self._pending_usbl:
            self._usbl(m, arrival)
        self._pending_usbl.clear()
        for k in _KINDS:
            if self._last[k] == math.inf:  # marked "arrived in this frame"
                self._last[k] = arrival
        if self._last_perfect == math.inf:
            self._last_perfect = arrival
        self.stats.frames += 1
        return 1

    def _local(self, t_plant: float) -> float:
        """A plant time stamp on the local clock (lockstep: unchanged)."""
        off = self._offset
        return t_plant + off if math.isfinite(off) else t_plant

    def _hil_sensor(self, m: Any) -> None:  # HIL_SENSOR: the message, or DatagramReader's fields
        t = self._local(m.time_usec * 1e-6)
        bits = m.fields_updated
        # a reading that is not a number is not a reading: it neither reaches the estimator nor
        # keeps its sensor fresh (a compass sending NaN goes stale and the failsafe sees it)
        if bits & IMU_FIELDS == IMU_FIELDS and _finite(m.xgyro, m.ygyro, m.zgyro, m.xacc, m.yacc, m.zacc):
            self._records.append(ImuSample(t, (m.xgyro, m.ygyro, m.zgyro), (m.xacc, m.yacc, m.zacc)))
            self._last[SensorKind.IMU] = math.inf
            self.stats.imu += 1
        if bits & MAG_FIELDS == MAG_FIELDS and _finite(m.xmag, m.ymag, m.zmag):
            self._records.append(MagSample(t, (m.xmag, m.ymag, m.zmag)))
            self._last[SensorKind.HEADING] = math.inf
            self.stats.heading += 1
        if bits & PRESSURE_FIELDS and math.isfinite(m.abs_pressure):
            self._records.append(PressureSample(t, m.abs_pressure * PA_PER_HPA))
            self._last[SensorKind.DEPTH] = math.inf
            self.stats.depth += 1

    def _odometry(self, m: Any) -> None:  # ODOMETRY, as _hil_sensor's
        t = self._local(m.time_usec * 1e-6)
        if m.estimator_type == PERFECT_ESTIMATOR_TYPE:
            phi, theta, psi = quaternion_to_euler(*m.q)
            pose = (m.x, m.y, m.z, phi, theta, psi)
            twist = (m.vx, m.vy, m.vz, m.rollspeed, m.pitchspeed, m.yawspeed)
            if not (_finite(*pose) and _finite(*twist)):  # on floats: np.isfinite costs more on six
                self.stats.bad += 1  # a perfect state that is not a state
                return
            eta, nu = np.array(pose), np.array(twist)
            self._records.append(PerfectState(t, eta, kinematics(eta) @ nu))  # η̇ = J(η)ν (Fossen eq. 2.40)
            self._last_perfect = math.inf
            self.stats.perfect += 1
            return
        if m.child_frame_id != mavlink.MAV_FRAME_BODY_FRD:
            self.stats.ignored += 1
            return
        valid = m.quality != DVL_NO_LOCK_QUALITY
        self._records.append(DvlSample(t, (m.vx, m.vy, m.vz), valid))
        self._last[SensorKind.DVL] = math.inf
        self.stats.dvl += 1

    def _usbl(self, m: Any, arrival: float) -> None:  # VISION_POSITION_ESTIMATE, as _hil_sensor's
        var = m.covariance[COV_XX] if len(m.covariance) > COV_XX else math.nan
        sigma = math.sqrt(var) if math.isfinite(var) and var > 0 else self.config.usbl_default_sigma_m
        self._records.append(UsblFix(self._local(m.usec * 1e-6), arrival, (m.x, m.y, m.z), sigma))
        self._last[SensorKind.USBL] = arrival
        self.stats.usbl += 1

    # -- freshness ---------------------------------------------------------------------------------
    def last_arrival(self, kind: SensorKind) -> float:
        """Local time the newest record of that kind arrived (−inf: never)."""
        return self._last[kind]

    @property
    def last_perfect_arrival(self) -> float:
        return self._last_perfect

    @property
    def clock_offset_s(self) -> float:
        """local − plant clock (0 in lockstep; inf in real time before the first frame)."""
        return self._offset

    def close(self) -> None:
        self._sock.close()
