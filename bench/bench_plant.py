"""Plant speed (issue 2): one RK4 step, and the real-time factor at the default internal rate."""

from __future__ import annotations

import statistics
import time

import numpy as np

from bench.harness import Figure
from sil_plant.world.plant import Plant, PlantConfig
from sil_plant.world.thrusters import FaultKind, ThrusterFault

TITLE = "Plant step and real-time factor (issue 2)"

_U = np.array([0.4, 0.3, -0.2, 0.1, 0.3, 0.3, 0.25, 0.35])
_BATCHES, _PER_BATCH = 200, 100


def _plant() -> Plant:
    """The default plant (1 kHz, 20 % model error, current, realistic sensors) with a fault."""
    plant = Plant(PlantConfig(seed=1, faults=((0, ThrusterFault(FaultKind.INCIPIENT, onset_s=1.0)),)))
    plant.set_commands(_U)
    plant.advance_to(2.0)  # past the fault onset, thrust settled
    return plant


def _median_us(fn, arg) -> float:
    """Median over batches of the mean cost of one call, in µs."""
    costs = []
    for _ in range(_BATCHES):
        t0 = time.perf_counter()
        for _ in range(_PER_BATCH):
            fn(arg)
        costs.append((time.perf_counter() - t0) / _PER_BATCH * 1e6)
    return statistics.median(costs)


def run() -> list[Figure]:
    plant = _plant()
    step_us = _median_us(plant._step, plant.h)
    x, tau, c = plant.state, np.zeros(6), plant.current.current_ned
    deriv_us = _median_us(lambda _: plant.model.state_derivative(x, tau, c), None)

    plant = _plant()
    sim_s = 20.0
    t0 = time.perf_counter()
    for k in range(1, 4001):  # the lockstep pattern: 200 Hz ticks of 5 ms
        plant.set_commands(_U)
        plant.advance_to(2.0 + k * sim_s / 4000)
    wall = time.perf_counter() - t0
    rtf = sim_s / wall
    all_in_us = wall / (sim_s * plant.config.internal_rate_hz) * 1e6
    return [
        Figure(
            "RK4 plant step",
            step_us,
            "µs",
            "<= 100 µs",
            step_us <= 100.0,
            "median over 200 batches of 100 steps: thrusters, current, 4 evaluations of eq. (1)",
        ),
        Figure(
            "eq. (1) state derivative",
            deriv_us,
            "µs",
            "",
            None,
            "one VehicleModel.state_derivative call (median over batches)",
        ),
        Figure(
            "plant step, all in",
            all_in_us,
            "µs",
            "",
            None,
            "wall time per internal step of a 20 s run in 5 ms lockstep ticks, sensors and truth included",
        ),
        Figure(
            "real-time factor at 1 kHz",
            rtf,
            "x",
            ">= 10x",
            rtf >= 10.0,
            "simulated seconds per wall second on one core, default config, realistic sensors",
        ),
    ]
