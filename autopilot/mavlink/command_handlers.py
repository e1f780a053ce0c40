"""What each supported MAV_CMD does on this vehicle, and the MAV_RESULT it answers.

| command | result |
|---|---|
| COMPONENT_ARM_DISARM (400) | ACCEPTED; FAILED with one "PreArm: ..." STATUSTEXT per failed check; DENIED if param1 is not 0/1 |
| DO_SET_MODE (176) | ACCEPTED; DENIED without MAV_MODE_FLAG_CUSTOM_MODE_ENABLED or for an unknown custom mode; TEMPORARILY_REJECTED if the vehicle refuses |
| MISSION_START (300) | ACCEPTED; FAILED with no mission; DENIED for a first item outside it; TEMPORARILY_REJECTED if the vehicle refuses |
| DO_SET_MISSION_CURRENT (224) | ACCEPTED (MISSION_CURRENT follows); DENIED outside the mission |
| DO_MOTOR_TEST (209) | ACCEPTED; TEMPORARILY_REJECTED while armed; DENIED for a bad thruster, throttle type, value or timeout |
| REQUEST_MESSAGE (512), REQUEST_AUTOPILOT_CAPABILITIES (520) | ACCEPTED, then the message; DENIED for one it cannot send |
| SET_MESSAGE_INTERVAL (511), GET_MESSAGE_INTERVAL (510) | ACCEPTED (per link); DENIED for HEARTBEAT, an unknown stream, or an interval under 10 ms or beyond MESSAGE_INTERVAL's int32 µs |
| PREFLIGHT_STORAGE (245) | param1 0 load, 1 save (IN_PROGRESS, then ACCEPTED once on disk), 2 defaults; TEMPORARILY_REJECTED for load/defaults while armed |
| INJECT_FAILURE (420) | DENIED unless SYS_FAILURE_EN = 1; UNSUPPORTED for a unit other than FAILURE_UNIT_SYSTEM_MOTOR or a type a thruster has not; DENIED for an instance outside 0..8; else IN_PROGRESS, then ACCEPTED when the ESC confirmed (a FUNNEL sample just before it marks the onset), FAILED after INJECT_TIMEOUT_S |
| anything else | UNSUPPORTED |
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from autopilot.mavlink.commands import CommandArgs, Outcome
from autopilot.mavlink.links import Partner
from autopilot.mavlink.telemetry import MIN_INTERVAL_S
from autopilot.mavlink.vehicle_api import N_THRUSTERS, FailureType, FaultInjection, MotorTest
from obfn_protocol import params as P
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.modes import FlightMode
from obfn_protocol.params import ParamFileError
from obfn_protocol.thrusters import pwm_in_range, pwm_to_command

if TYPE_CHECKING:
    from autopilot.mavlink.server import MavlinkServer

ARM_FORCE_MAGIC = 21196  # MAVLink: param2 = 21196 forces arming/disarming
INJECT_TIMEOUT_S = 2.0
SAVE_TIMEOUT_S = 5.0
MOTOR_TEST_MAX_S = 30.0
INTERVAL_MAX_US = (
    2**31 - 1
)  # MESSAGE_INTERVAL.interval_us is an int32: a longer interval could not be reported
R = mavlink  # MAV_RESULT_* names
AUTOPILOT_VERSION_ID = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION


def _is_int(v: float) -> bool:
    return math.isfinite(v) and v == math.floor(v)


class VehicleCommands:
    def __init__(self, server: MavlinkServer) -> None:
        self.s = server
        self.table = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self.arm_disarm,
            mavlink.MAV_CMD_DO_SET_MODE: self.set_mode,
            mavlink.MAV_CMD_MISSION_START: self.mission_start,
            mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: self.set_mission_current,
            mavlink.MAV_CMD_DO_MOTOR_TEST: self.motor_test,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self.request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self.request_capabilities,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self.set_message_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self.get_message_interval,
            mavlink.MAV_CMD_PREFLIGHT_STORAGE: self.preflight_storage,
            mavlink.MAV_CMD_INJECT_FAILURE: self.inject_failure,
        }

    def _refused(self, result: int, what: str, reasons) -> Outcome:
        return Outcome.done(result, f"{what} refused: {'; '.join(reasons)}")

    def arm_disarm(self, a: CommandArgs, who: Partner, now: float) -> Outcome:
        want, force = a.params[0], a.params[1] == ARM_FORCE_MAGIC
        if want == 1.0:
            reasons = list(self.s.vehicle.arm(force))
            for r in reasons:
                self.s.announce(mavlink.MAV_SEVERITY_CRITICAL, f"PreArm: {r}")
            return Outcome.done(R.MAV_RESULT_FAILED if reasons else R.MAV_RESULT_ACCEPTED)
        if want == 0.0:
            reasons = list(self.s.vehicle.disarm(force))
            return (
                self._refused(R.MAV_RESULT_FAILED, "Disarm", reasons)
                if reasons
                else Outcome.done(R.MAV_RESULT_ACCEPTED)
            )
        return Outcome.done(R.MAV_RESULT_DENIED, f"ARM_DISARM: param1 must be 0 or 1, got {want}")

    def set_mode(self, a: CommandArgs, who: Partner, now: float) -> Outcome:
        base, custom = a.params[0], a.params[1]
        if not _is_int(base) or not int(base) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Outcome.done(
                R.MAV_RESULT_DENIED, "DO_SET_MODE: set MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and a custom mode"
            )
        try:
            mode = FlightMode.from_custom_mode(int(custom) if _is_int(custom) else -1)
        except ValueError as exc:
            return Outcome.done(R.MAV_RESULT_DENIED, f"DO_SET_MODE: {exc}")
        reasons = list(self.s.vehicle.set_mode(mode))
        return (
            self._refused(R.MAV_RESULT_TEMPORARILY_REJECTED, mode.name, reasons)
            if reasons
            else Outcome.done(R.MAV_RESULT_ACCEPTED)
        )

    def mission_start(self, a: CommandArgs, who: Partner, now: float) -> Outcome:
        n = len(self.s.mission)
        if n == 0:
            return Outcome.done(R.MAV_RESULT_FAILED, "MISSION_START: no mission stored")
        first, last = a.params[0], a.params[1]
        if not _is_int(first) or not 0 <= first < n:
            return Outcome.done(R.MAV_RESULT_DENIED, f"MISSION_START: first item {first} outside 0..{n - 1}")
        last_i = int(last) if _is_int(last) and first <= last < n else n - 1
        reasons = list(self.s.vehicle.start_mission(int(first), last_i))
        return (
            self._refused(R.MAV_RESULT_TEMPORARILY_REJECTED, "Mission start", reasons)
            if reasons
            else Outcome.done(R.MAV_RESULT_ACCEPTED)
        )

    def set_mission_current(self, a: CommandArgs, who: Partner, now: float) -> Outcome:
        return self.s.set_mission_current(a.params[0])

    def motor_test(self, a: CommandArgs, who: Partner, now: float) -> Outcome:
        instance, kind, value, timeout, count = a.params[:5]
        if self.s.vehicle.snapshot().armed:
            return Outcome.done(R.MAV_RESULT_TEMPORARILY_REJECTED, "DO_MOTOR_TEST: disarm first")
        if not _is_int(instance) or not 1 <= instance <= N_THRUSTERS:
            return Outcome.done(R.MAV_RESULT_DENIED, f"DO_MOTOR_TEST: thruster must be 1..{N_THRUSTERS}")
        if kind == mavlink.MOTOR_TEST_THROTTLE_PERCENT and -100.0 <= value <= 100.0:
            command = value / 100.0
        elif kind == mavlink.MOTOR_TEST_THROTTLE_PWM and pwm_in_range(value):
            command = pwm_to_command(value)
        else:
            return Outcome.done(
                R.MAV_RESULT_DENIED, "DO_MOTOR_TEST: throttle as percent -100..100 or PWM 1100..1900 µs"
            )
        if not (0.0 < timeout <= MOTOR_TEST_MAX_S):
            return Outcome.done(
                R.MAV_RESULT_DENIED, f"DO_MOTOR_TEST: timeout must be in (0, {MOTOR_TEST_MAX_S:g}] s"
            )
        n = int(count) if _is_int(count) and count >= 1 else 1
        test = MotorTest(int(instance), command, float(timeout), min(n, N_THRUSTERS - int(instance) + 1))
        reasons = list(self.s.vehicle.motor_test(test))
        return (
            self._refused(R.MAV_RESULT_TEMPORARILY_REJECTED, "Motor test", reasons)
            if reasons
            else Outcome.done(R.MAV_RESULT_ACCEPTED)
        )

    def request_message(self, a: CommandArgs, who: Partner, now: float) -> Outcome:
        msg_id = a.params[0]
        if not _is_int(msg_id) or not self.s.can_send_once(int(msg_id)):
            return Outcome.done(R.MAV_RESULT_DENIED, f"REQUEST_MESSAGE: cannot send message {msg_id:g}")
        self.s.send_once(who.endpoint, int(msg_id))
        return Outcome.done(R.MAV_RESULT_ACCEPTED)

    def request_capabilities(self, a: CommandArgs, who: Partner, now: float) -> Outcome:
        self.s.send_once(who.endpoint, AUTOPILOT_VERSION_ID)
        return Outcome.done(R.MAV_RESULT_ACCEPTED)

    def _stream_id(self, value: float, who: Partner) -> int | None:
        msg_id = int(value) if _is_int(value) else -1
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT or not self.s.schedule(who).has(msg_id):
            return None
        return msg_id

    def set_message_interval(self, a: CommandArgs, who: Partner, now: float) -> Outcome:
        msg_id, interval = self._stream_id(a.params[0], who), a.params[1]
        if msg_id is None:
            return Outcome.done(
                R.MAV_RESULT_DENIED, f"SET_MESSAGE_INTERVAL: message {a.params[0]:g} is not a stream here"
            )
        if not math.isfinite(interval) or not (
            interval in (-1.0, 0.0) or MIN_INTERVAL_S * 1e6 <= interval <= INTERVAL_MAX_US
        ):
            return Outcome.done(
                R.MAV_RESULT_DENIED,
                f"SET_MESSAGE_INTERVAL: -1, 0 or {MIN_INTERVAL_S * 1e6:.0f}..{INTERVAL_MAX_US} µs",
            )
        self.s.schedule(who).set_interval(msg_id, interval, now)
        return Outcome.done(R.MAV_RESULT_ACCEPTED)

    def get_message_interval(self, a: CommandArgs, who: Partner, now: float) -> Outcome:
        msg_id = self._stream_id(a.params[0], who)
        if msg_id is None:
            return Outcome.done(R.MAV_RESULT_DENIED)
        interval = self.s.schedule(who).interval_us(msg_id)
        self.s.send_later(who.endpoint, mavlink.MAVLink_message_interval_message(msg_id, interval))
        return Outcome.done(R.MAV_RESULT_ACCEPTED)

    def preflight_storage(self, a: CommandArgs, who: Partner, now: float) -> Outcome:
        action, mission = a.params[0], a.params[1]
        if mission not in (0.0, 1.0, -1.0):
            return Outcome.done(
                R.MAV_RESULT_DENIED,
                "PREFLIGHT_STORAGE: the mission is always stored; param2 must be 0, 1 or -1",
            )
        if self.s.config.param_file is None:
            return Outcome.done(R.MAV_RESULT_FAILED, "PREFLIGHT_STORAGE: no parameter file configured")
        if action == 1.0:
            token = self.s.commands.new_token()
            self.s.save_params(
                lambda err: self.s.commands.complete(
                    token, err is None, "Parameters saved" if err is None else f"Parameter save failed: {err}"
                )
            )
            return Outcome(R.MAV_RESULT_IN_PROGRESS, timeout_s=SAVE_TIMEOUT_S, token=token)
        if action not in (0.0, 2.0):
            return Outcome.done(
                R.MAV_RESULT_DENIED, "PREFLIGHT_STORAGE: param1 0 (load), 1 (save) or 2 (defaults)"
            )
        if self.s.vehicle.snapshot().armed:
            return Outcome.done(
                R.MAV_RESULT_TEMPORARILY_REJECTED, "PREFLIGHT_STORAGE: disarm before replacing parameters"
            )
        if action == 2.0:
            self.s.params.reset_defaults()
            self.s.announce(mavlink.MAV_SEVERITY_NOTICE, "Parameters reset to defaults (not saved)")
            return Outcome.done(R.MAV_RESULT_ACCEPTED)
        try:
            for warning in self.s.params.load_file(self.s.config.param_file):
                self.s.announce(mavlink.MAV_SEVERITY_WARNING, warning)
        except (ParamFileError, OSError) as exc:
            return Outcome.done(R.MAV_RESULT_FAILED, f"Parameter load refused: {exc}")
        return Outcome.done(R.MAV_RESULT_ACCEPTED)

    def inject_failure(self, a: CommandArgs, who: Partner, now: float) -> Outcome:
        unit, kind, instance = a.params[:3]
        if self.s.params.get(P.SYS_FAILURE_EN) != 1:
            return Outcome.done(R.MAV_RESULT_DENIED, "INJECT_FAILURE: set SYS_FAILURE_EN = 1 to allow it")
        if unit != mavlink.FAILURE_UNIT_SYSTEM_MOTOR:
            return Outcome.done(
                R.MAV_RESULT_UNSUPPORTED, "INJECT_FAILURE: only FAILURE_UNIT_SYSTEM_MOTOR (thrusters)"
            )
        try:
            failure = FailureType(int(kind)) if _is_int(kind) else None
        except ValueError:
            failure = None
        if failure is None:
            return Outcome.done(
                R.MAV_RESULT_UNSUPPORTED, f"INJECT_FAILURE: type {kind:g} not supported on a thruster"
            )
        if not _is_int(instance) or not 0 <= instance <= N_THRUSTERS:
            return Outcome.done(
                R.MAV_RESULT_DENIED, f"INJECT_FAILURE: instance must be 1..{N_THRUSTERS}, or 0 for all"
            )
        thrusters = tuple(range(1, N_THRUSTERS + 1)) if instance == 0 else (int(instance),)
        request = FaultInjection(
            thrusters, failure, self.s.params.get(P.FI_SEVERITY), self.s.params.get(P.FI_TAU)
        )
        token = self.s.commands.new_token()
        label = f"Thruster {'all' if instance == 0 else int(instance)} {failure.name}"
        reasons = list(
            self.s.vehicle.inject_failure(
                request,
                lambda ok, why: self.s.commands.complete(
                    token, ok, f"{label} confirmed" if ok else f"{label} failed: {why}"
                ),
            )
        )
        if reasons:
            return self._refused(R.MAV_RESULT_TEMPORARILY_REJECTED, "INJECT_FAILURE", reasons)
        # the FUNNEL sample just before ACCEPTED stamps the onset on the vehicle's clock (ground_tools.tlog)
        return Outcome(
            R.MAV_RESULT_IN_PROGRESS,
            timeout_s=INJECT_TIMEOUT_S,
            token=token,
            mark=mavlink.MAVLINK_MSG_ID_FUNNEL,
        )
