"""Telemetry: MAVLink messages from a `VehicleSnapshot`, and per-link stream rates.

| message | default | content |
|---|---|---|
| HEARTBEAT | 1 Hz | MAV_TYPE_SUBMARINE, MAV_AUTOPILOT_GENERIC, custom mode = FlightMode |
| SYS_STATUS | 1 Hz | sensor/propulsion health, load = loop p99 compute / period, battery N/A |
| ATTITUDE | 10 Hz | φ, θ, ψ and body rates p, q, r = T_Θ⁻¹ Θ̇ (Fossen 2011, §2.2.1) |
| LOCAL_POSITION_NED | 10 Hz | η[0:3], η̇[0:3] |
| GLOBAL_POSITION_INT | 5 Hz | η about the configured origin (flat Earth, WGS-84 radii), depth as -alt |
| SERVO_OUTPUT_RAW | 5 Hz | thruster i as 1500 + 400·u_i µs (1100..1900), 0 if not finite (`obfn_protocol.thrusters`) |
| ESC_STATUS | 5 Hz | rpm, voltage, current; two messages (index 0 and 4) |
| ESC_INFO | 1 Hz | online bits, failure flags, error counts, temperature, ESC_CONNECTION_TYPE_CAN; two messages |
| MISSION_CURRENT | 1 Hz | seq, total, mission_state, mission_mode (1 in AUTO, else 2) |
| FUNNEL (50500, the OBFN dialect) | 10 Hz | error e, lower and upper bound, rho_inf flown (surge, sway, heave, roll, pitch, yaw; m and rad), rearms since arming per DOF |
| NAMED_VALUE_FLOAT | 1 Hz | LOOP_HZ, LOOP_P50, LOOP_P99, LOOP_MAX, LOOP_JIT99 (µs), LOOP_OVRN (count) |

SET_MESSAGE_INTERVAL changes a rate on the link it came from; REQUEST_MESSAGE sends one now.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from autopilot.mavlink.vehicle_api import Failsafe, VehicleSnapshot
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.modes import FlightMode
from obfn_protocol.thrusters import ESCS_PER_MESSAGE, N_THRUSTERS, command_to_pwm

Msg = mavlink.MAVLink_message

WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3
INT16_MAX = 32767  # ESC_INFO.temperature: not supplied
MIN_INTERVAL_S = 0.01  # 100 Hz: the fastest any stream may be asked for
BASE_PERIOD_S = 0.1  # every default stream period is a multiple of this
SLOTS = 4  # ticks per base period that carry telemetry
# Due times are sums of float periods and the tick's clock is k·dt: the two drift apart by ulps, and a
# stream due at 1.4250000000000003 s would go out one tick late at 1.425 s and stay a tick late. Due
# times therefore compare with this slack (MAVLink's time resolution, far below any tick).
DUE_SLACK_S = 1e-6
LOOP_NAMES = (b"LOOP_HZ", b"LOOP_P50", b"LOOP_P99", b"LOOP_MAX", b"LOOP_JIT99", b"LOOP_OVRN")
SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
)
PROPULSION = mavlink.MAV_SYS_STATUS_SENSOR_PROPULSION


@dataclass(frozen=True)
class GeoOrigin:
    """Where the local NED origin is on Earth, for GLOBAL_POSITION_INT."""

    lat_deg: float = 0.0
    lon_deg: float = 0.0
    alt_m: float = 0.0  # of the sea surface above MSL

    def __post_init__(self) -> None:
        if not (
            -90.0 < self.lat_deg < 90.0 and -180.0 <= self.lon_deg <= 180.0 and math.isfinite(self.alt_m)
        ):
            raise ValueError(f"origin {self.lat_deg}, {self.lon_deg}, {self.alt_m} is not a place on Earth")

    def lat_lon_deg(self, north_m: float, east_m: float) -> tuple[float, float]:
        """Flat-Earth offset with the WGS-84 meridian and prime-vertical radii at the origin."""
        s = math.sin(math.radians(self.lat_deg))
        w = 1.0 - WGS84_E2 * s * s
        r_meridian = WGS84_A_M * (1.0 - WGS84_E2) / w**1.5
        r_prime = WGS84_A_M / math.sqrt(w)
        lat = self.lat_deg + math.degrees(north_m / r_meridian)
        lon = self.lon_deg + math.degrees(east_m / (r_prime * math.cos(math.radians(self.lat_deg))))
        return lat, lon


def clamp_int(value: float, lo: int, hi: int, invalid: int) -> int:
    """An int field from a float that may be NaN or huge: never raises."""
    if not math.isfinite(value):
        return invalid
    return int(max(lo, min(hi, round(value))))


def time_boot_ms(snap: VehicleSnapshot) -> int:
    return clamp_int(snap.time_s * 1000.0, 0, 2**32 - 1, 0)


def time_usec(snap: VehicleSnapshot) -> int:
    return clamp_int(snap.time_s * 1e6, 0, 2**64 - 1, 0)


def body_rates(eta: np.ndarray, eta_dot: np.ndarray) -> tuple[float, float, float]:
    """ω = T_Θ⁻¹ Θ̇ with T_Θ⁻¹ = [[1, 0, −sθ], [0, cφ, cθ sφ], [0, −sφ, cθ cφ]], the inverse of
    `euler_rate_matrix` (Fossen 2011, §2.2.1); written out because it is exact and regular at any θ."""
    phi, theta = float(eta[3]), float(eta[4])
    dphi, dtheta, dpsi = float(eta_dot[3]), float(eta_dot[4]), float(eta_dot[5])
    cphi, sphi, cth, sth = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
    return dphi - sth * dpsi, cphi * dtheta + cth * sphi * dpsi, -sphi * dtheta + cth * cphi * dpsi


def heartbeat(snap: VehicleSnapshot, extra: Failsafe) -> Msg:
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if snap.armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if snap.mode is FlightMode.AUTO:
        base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
    if snap.failsafe or extra:
        status = mavlink.MAV_STATE_CRITICAL
    else:
        status = mavlink.MAV_STATE_ACTIVE if snap.armed else mavlink.MAV_STATE_STANDBY
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_GENERIC, base, int(snap.mode), status, 3
    )


class Encoder:
    """Builds each stream's messages from a snapshot."""

    def __init__(
        self, origin: GeoOrigin, mission_count: Callable[[], int], comm_errors: Callable[[], int]
    ) -> None:
        self.origin = origin
        self.mission_count = mission_count
        self.comm_errors = comm_errors
        self.gcs_failsafe = Failsafe.NONE
        self.streams: dict[int, tuple[float, Callable[[VehicleSnapshot], tuple[Msg, ...]]]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: (1.0, self.heartbeat),
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: (1.0, self.sys_status),
            mavlink.MAVLINK_MSG_ID_ATTITUDE: (10.0, self.attitude),
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: (10.0, self.local_position),
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: (5.0, self.global_position),
            mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: (5.0, self.servo_output),
            mavlink.MAVLINK_MSG_ID_ESC_STATUS: (5.0, self.esc_status),
            mavlink.MAVLINK_MSG_ID_ESC_INFO: (1.0, self.esc_info),
            mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: (1.0, self.mission_current),
            mavlink.MAVLINK_MSG_ID_FUNNEL: (10.0, self.funnel),
            mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: (1.0, self.loop_stats),
        }
        self._esc_counter = 0

    def heartbeat(self, snap: VehicleSnapshot) -> tuple[Msg, ...]:
        return (heartbeat(snap, self.gcs_failsafe),)

    def sys_status(self, snap: VehicleSnapshot) -> tuple[Msg, ...]:
        present = SENSORS | PROPULSION
        health = (SENSORS if snap.sensors_healthy else 0) | (
            PROPULSION if all(e.healthy for e in snap.esc) else 0
        )
        period = 1.0 / snap.loop.rate_hz if snap.loop.rate_hz > 0 else math.nan
        load = clamp_int(1000.0 * snap.loop.compute_p99_s / period, 0, 1000, 0)
        return (
            mavlink.MAVLink_sys_status_message(
                present,
                present,
                health,
                load,
                0xFFFF,
                -1,
                -1,
                0,
                min(self.comm_errors(), 0xFFFF),
                min(snap.loop.overruns, 0xFFFF),
                0,
                0,
                0,
            ),
        )

    def attitude(self, snap: VehicleSnapshot) -> tuple[Msg, ...]:
        p, q, r = body_rates(snap.eta, snap.eta_dot)
        e = snap.eta
        return (mavlink.MAVLink_attitude_message(time_boot_ms(snap), e[3], e[4], e[5], p, q, r),)

    def local_position(self, snap: VehicleSnapshot) -> tuple[Msg, ...]:
        e, v = snap.eta, snap.eta_dot
        return (
            mavlink.MAVLink_local_position_ned_message(
                time_boot_ms(snap), e[0], e[1], e[2], v[0], v[1], v[2]
            ),
        )

    def global_position(self, snap: VehicleSnapshot) -> tuple[Msg, ...]:
        e, v = snap.eta, snap.eta_dot
        lat, lon = self.origin.lat_lon_deg(float(e[0]), float(e[1]))
        i32, i16 = (-(2**31), 2**31 - 1), (-(2**15), 2**15 - 1)
        hdg = math.degrees(float(e[5])) % 360.0 if math.isfinite(e[5]) else math.nan
        return (
            mavlink.MAVLink_global_position_int_message(
                time_boot_ms(snap),
                clamp_int(lat * 1e7, *i32, 0),
                clamp_int(lon * 1e7, *i32, 0),
                clamp_int((self.origin.alt_m - e[2]) * 1000.0, *i32, 0),
                clamp_int(-e[2] * 1000.0, *i32, 0),
                clamp_int(v[0] * 100.0, *i16, 0),
                clamp_int(v[1] * 100.0, *i16, 0),
                clamp_int(v[2] * 100.0, *i16, 0),
                clamp_int(hdg * 100.0, 0, 35999, 0xFFFF),
            ),
        )

    def servo_output(self, snap: VehicleSnapshot) -> tuple[Msg, ...]:
        u = snap.thruster_command
        pwm = [command_to_pwm(float(c)) for c in u]
        return (mavlink.MAVLink_servo_output_raw_message(time_usec(snap) & 0xFFFFFFFF, 0, *pwm[:8]),)

    def esc_status(self, snap: VehicleSnapshot) -> tuple[Msg, ...]:
        out = []
        for first in range(0, N_THRUSTERS, ESCS_PER_MESSAGE):
            esc = snap.esc[first : first + ESCS_PER_MESSAGE]
            out.append(
                mavlink.MAVLink_esc_status_message(
                    first,
                    time_usec(snap),
                    [clamp_int(e.rpm, -(2**31), 2**31 - 1, 0) for e in esc],
                    [e.voltage_V for e in esc],
                    [e.current_A for e in esc],
                )
            )
        return tuple(out)

    def esc_info(self, snap: VehicleSnapshot) -> tuple[Msg, ...]:
        self._esc_counter = (self._esc_counter + 1) & 0xFFFF
        out = []
        for first in range(0, N_THRUSTERS, ESCS_PER_MESSAGE):
            esc = snap.esc[first : first + ESCS_PER_MESSAGE]
            online = sum(1 << k for k, e in enumerate(esc) if e.online)
            out.append(
                mavlink.MAVLink_esc_info_message(
                    first,
                    time_usec(snap),
                    self._esc_counter,
                    N_THRUSTERS,
                    mavlink.ESC_CONNECTION_TYPE_CAN,
                    online,
                    [mavlink.ESC_FAILURE_NONE if e.healthy else mavlink.ESC_FAILURE_GENERIC for e in esc],
                    [clamp_int(e.error_count, 0, 2**32 - 1, 0) for e in esc],
                    [clamp_int(e.temperature_C * 100.0, -(2**15), INT16_MAX - 1, INT16_MAX) for e in esc],
                )
            )
        return tuple(out)

    def mission_current(self, snap: VehicleSnapshot) -> tuple[Msg, ...]:
        total = self.mission_count()
        mode = 1 if snap.mode is FlightMode.AUTO else 2
        state = snap.mission_state if total else mavlink.MISSION_STATE_NO_MISSION
        return (
            mavlink.MAVLink_mission_current_message(
                clamp_int(snap.mission_seq, 0, 0xFFFF, 0), total, int(state), mode
            ),
        )

    def funnel(self, snap: VehicleSnapshot) -> tuple[Msg, ...]:
        return (
            mavlink.MAVLink_funnel_message(
                time_usec(snap),
                snap.error.tolist(),
                snap.funnel_lower.tolist(),
                snap.funnel_upper.tolist(),
                snap.funnel_rho_inf.tolist(),
                [clamp_int(float(n), 0, 2**32 - 1, 0) for n in snap.funnel_rearms],
            ),
        )

    def loop_stats(self, snap: VehicleSnapshot) -> tuple[Msg, ...]:
        s, t = snap.loop, time_boot_ms(snap)
        values = (
            s.rate_hz,
            s.compute_p50_s * 1e6,
            s.compute_p99_s * 1e6,
            s.compute_max_s * 1e6,
            s.jitter_p99_s * 1e6,
            float(s.overruns),
        )
        return tuple(mavlink.MAVLink_named_value_float_message(t, n, v) for n, v in zip(LOOP_NAMES, values))


class Schedule:
    """One link's stream rates and due times (plain lists: eleven streams, polled every tick)."""

    def __init__(self, defaults: dict[int, float], phase: float = 0.0) -> None:
        """`phase` in [0, 1) shifts this link's streams so that links do not all send in one tick."""
        self.ids = tuple(defaults)
        self._slot = {mid: i for i, mid in enumerate(self.ids)}
        self.default_interval = tuple(1.0 / hz for hz in defaults.values())
        self.interval = list(self.default_interval)  # s; 0 = off
        # Stagger the streams over SLOTS ticks of each BASE_PERIOD_S (stream i in slot i mod SLOTS,
        # links shifted by `phase`): every default period is a multiple of BASE_PERIOD_S, so the
        # streams of a slot always fall in the same tick and share one snapshot and one datagram,
        # while no tick carries every stream at once. Relative to the first poll.
        n = len(self.ids)
        self._offset = [0.0] + [BASE_PERIOD_S * ((i % SLOTS) + phase) / SLOTS for i in range(1, n)]
        self.due: list[float | None] = [None] * n  # None: not started
        self.next_due = -math.inf  # earliest due time of any active stream (fast path)

    def has(self, msg_id: int) -> bool:
        return msg_id in self._slot

    def set_interval(self, msg_id: int, interval_us: float, now: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: -1 off, 0 default, else µs (validated by caller)."""
        i = self._slot[msg_id]
        if interval_us < 0:
            self.interval[i] = 0.0
        elif interval_us == 0:
            self.interval[i] = self.default_interval[i]
        else:
            self.interval[i] = interval_us * 1e-6
        self.due[i] = now
        self.next_due = min(self.next_due, now)

    def interval_us(self, msg_id: int) -> int:
        i = self._slot[msg_id]
        return -1 if self.interval[i] == 0 else round(self.interval[i] * 1e6)

    def due_now(self, now: float) -> list[int]:
        """Message ids due at `now`; advances their due times."""
        reached = now + DUE_SLACK_S
        if reached < self.next_due:
            return []
        out: list[int] = []
        earliest = math.inf
        for i, interval in enumerate(self.interval):
            if interval <= 0.0:
                continue
            due = self.due[i]
            if due is None:
                due = self.due[i] = now + self._offset[i]
            if due <= reached:
                out.append(self.ids[i])
                nxt = due + interval
                due = self.due[i] = nxt if nxt > reached else now + interval
            earliest = min(earliest, due)
        self.next_due = earliest
        return out
