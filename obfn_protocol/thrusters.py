"""Thruster conventions on the wire: how many, and the PWM mapping of a normalised command.

Eight thrusters (the vectored 6-DOF heavy frame, `autopilot.vehicle.frame.VECTORED_6DOF_HEAVY`; a
test checks the frame table has this many): SERVO_OUTPUT_RAW servo1..8, two ESC_INFO/ESC_STATUS of
four each (index 0 and 4), MAV_CMD_DO_MOTOR_TEST and MAV_CMD_INJECT_FAILURE instance 1..8.

A command u in [−1, 1] (reversible thrusters, 0 = no thrust) is 1500 + 400·u µs, 1100..1900 µs,
as ArduSub's motors are; 0 µs means "no command" (not finite).
"""

from __future__ import annotations

import math

N_THRUSTERS = 8
ESCS_PER_MESSAGE = 4  # ESC_INFO / ESC_STATUS carry four ESCs each
PWM_NEUTRAL_US = 1500
PWM_SPAN_US = 400  # µs per unit command
PWM_MIN_US = PWM_NEUTRAL_US - PWM_SPAN_US  # 1100
PWM_MAX_US = PWM_NEUTRAL_US + PWM_SPAN_US  # 1900
PWM_NONE = 0  # SERVO_OUTPUT_RAW of a thruster without a finite command


def command_to_pwm(u: float) -> int:
    """Normalised command → SERVO_OUTPUT_RAW µs (saturated to 1100..1900; 0 if u is not finite)."""
    if not math.isfinite(u):
        return PWM_NONE
    return round(PWM_NEUTRAL_US + PWM_SPAN_US * max(-1.0, min(1.0, u)))


def pwm_to_command(pwm: float) -> float:
    """SERVO_OUTPUT_RAW µs → normalised command (NaN for 0, "no command")."""
    return math.nan if pwm == PWM_NONE else (pwm - PWM_NEUTRAL_US) / PWM_SPAN_US


def pwm_in_range(pwm: float) -> bool:
    """A PWM a motor test may ask for (MOTOR_TEST_THROTTLE_PWM)."""
    return PWM_MIN_US <= pwm <= PWM_MAX_US
