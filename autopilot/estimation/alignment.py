"""Coarse alignment: the navigation filter's first state from the first measurements at rest.
Plain numpy, no filter: the pipeline aligns before it starts one."""

from __future__ import annotations

import math

import numpy as np

from autopilot.estimation.measurements import DepthSample, HeadingSample, ImuSample, UsblFix
from autopilot.estimation.state_layout import wrap_angle
from autopilot.vehicle.params import GRAVITY_M_S2


def coarse_alignment(imu: ImuSample, heading: HeadingSample, depth: DepthSample, usbl: UsblFix) -> np.ndarray:
    """η from first measurements of a vehicle at rest: roll and pitch from the gravity the
    accelerometer sees (f = g(sθ, −cθ sφ, −cθ cφ)), yaw from the heading, x, y from the USBL fix
    and z from the depth sensor."""
    f = imu.accel
    values = np.concatenate([f, usbl.position, [heading.yaw, depth.z]])
    if not np.isfinite(values).all() or np.linalg.norm(f) < 0.5 * GRAVITY_M_S2:
        raise ValueError("coarse alignment needs finite samples and an accelerometer that sees gravity")
    roll = math.atan2(-f[1], -f[2])
    pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
    return np.array([usbl.position[0], usbl.position[1], depth.z, roll, pitch, wrap_angle(heading.yaw)])
