"""The navigation filter's state vector: its layout and its angles (one source for the Python
filter and its compiled kernels).

x = [η (6); ν (6); b_g (3); v_c (2); d (3)]  (see `process_model` for what each block is)
"""

from __future__ import annotations

import math

import numpy as np

N_STATE = 20
POS, ATT, LIN, ANG, BIAS, CUR, DACC = (
    slice(0, 3),
    slice(3, 6),
    slice(6, 9),
    slice(9, 12),
    slice(12, 15),
    slice(15, 17),
    slice(17, 20),
)
ROLL, PITCH, YAW = 3, 4, 5
# States that eq. (1) depends on nonlinearly: attitude, velocity, current (position and gyro bias do not
# enter it; d enters linearly, ∂ν̇₁/∂d = I, set once).
FD_COLUMNS = (3, 4, 5, 6, 7, 8, 9, 10, 11, 15, 16)


def wrap_angle(a: float) -> float:
    """a wrapped to [−π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def wrap_state(x: np.ndarray) -> None:
    """Roll and yaw of x wrapped to [−π, π) in place (pitch stays within ±π/2 by the model)."""
    x[ROLL] = wrap_angle(x[ROLL])
    x[YAW] = wrap_angle(x[YAW])
