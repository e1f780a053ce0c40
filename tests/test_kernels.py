"""The compiled eq. (1) (autopilot/vehicle/kernels.py) is the Python arithmetic, bit for bit."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

from autopilot.vehicle.model import VehicleModel, kinematics, rotation
from autopilot.vehicle.params import DEFAULT_VEHICLE

MODEL = VehicleModel(DEFAULT_VEHICLE)
RNG = np.random.default_rng(7)
STATES = [
    np.concatenate([RNG.normal(0, 5, 3), RNG.normal(0, 0.3, 3), RNG.normal(0, 0.5, 6)]) for _ in range(50)
]
TAUS = [RNG.normal(0, 60, 6) for _ in range(50)]
CURRENT = np.array([0.3, -0.1, 0.0])

_TRAJECTORY = """
import json, sys
import numpy as np
from autopilot.vehicle.model import VehicleModel
from autopilot.vehicle.params import DEFAULT_VEHICLE
m = VehicleModel(DEFAULT_VEHICLE)
x = np.array([0.0, 3.0, 2.0, 0.05, -0.03, 0.4, 0.6, 0.05, 0.5, 0.01, -0.02, 0.1])
tau = np.array([20.0, -5.0, 30.0, 1.0, -2.0, 3.0])
cur = np.array([0.3, -0.1, 0.0])
for k in range(2000):
    tau[0] = 20.0 + 10.0 * np.sin(0.01 * k)
    m.rk4_step(x, tau, cur, 0.0025 / 3)
print(json.dumps([float(v).hex() for v in x]))
"""


def _body_current(x: np.ndarray) -> np.ndarray:
    """Rᵀ v_c summed over i in order, as eq. (1)'s ν_r = ν − Rᵀ v_c is formed in the kernel. Not
    numpy's `R.T @ v`: numpy 2.4 rounds that 3 x 3 product differently (28 of these 50 states
    differed in the last bit), which is the test's arithmetic, not the model's."""
    R = rotation(*x[3:6])
    return np.array([R[0, j] * CURRENT[0] + R[1, j] * CURRENT[1] + R[2, j] * CURRENT[2] for j in range(3)])


def test_the_compiled_body_acceleration_is_the_python_one_bit_for_bit() -> None:
    for x, tau in zip(STATES, TAUS):
        xdot = MODEL.state_derivative(x, tau, CURRENT)
        nu_c = np.concatenate([_body_current(x), np.zeros(3)])
        assert np.array_equal(xdot[6:], MODEL.body_acceleration(x[:6], x[6:], tau, nu_c))
        assert np.allclose(xdot[:6], kinematics(x[:6]) @ x[6:], rtol=0, atol=1e-14)  # eq. 2.40


def test_rk4_step_is_the_classical_rk4_of_state_derivative() -> None:
    x0, tau, h = STATES[0].copy(), TAUS[0], 0.001
    f = lambda x: MODEL.state_derivative(x, tau, CURRENT)
    k1 = f(x0)
    k2 = f(x0 + (0.5 * h) * k1)
    k3 = f(x0 + (0.5 * h) * k2)
    k4 = f(x0 + h * k3)
    expected = x0 + (k1 + ((k2 + k3) * 2.0) + k4) * (h / 6.0)
    x = x0.copy()
    MODEL.rk4_step(x, tau, CURRENT, h)
    assert np.allclose(x, expected, rtol=0, atol=1e-15)


def test_a_whole_trajectory_compiled_equals_the_same_code_run_as_python() -> None:
    """numba's NUMBA_DISABLE_JIT runs the very kernels as Python: the two agree to the last bit
    over 2000 RK4 steps (no fastmath, the same operations in the same order)."""
    runs = {}
    for jit in ("0", "1"):
        env = dict(os.environ, NUMBA_DISABLE_JIT=jit)
        out = subprocess.run(
            [sys.executable, "-c", _TRAJECTORY],
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
            check=True,
        )
        runs[jit] = json.loads(out.stdout)
    assert runs["0"] == runs["1"]
