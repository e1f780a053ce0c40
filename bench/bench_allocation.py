"""Cost of one thrust allocation (issue 3): median µs per ThrustAllocator.allocate() call."""

from __future__ import annotations

import time

import numpy as np

from autopilot.allocation import AllocationStage, ThrustAllocator
from autopilot.vehicle import DEFAULT_VEHICLE
from bench.harness import Figure

TITLE = "Thrust allocation step (issue 3)"
TARGET_US = 50.0
CALLS = 5000
HEALTH_CALLS = 300


def _demands(
    allocator: ThrustAllocator, rng: np.random.Generator, spread: float, stage: AllocationStage
) -> list[np.ndarray]:
    """Demands whose allocation ends in `stage`: random directions, each axis scaled by its own
    limit (`spread` = fraction of the per-DOF limit), so every DOF is loaded alike."""
    limit = allocator.dof_limits().symmetric
    out: list[np.ndarray] = []
    while len(out) < CALLS:
        tau = rng.normal(0.0, spread, 6) * limit
        if allocator.allocate(tau).stage is stage:
            out.append(tau)
    return out


def _median_us(call, args: list[tuple]) -> float:
    times = np.empty(len(args))
    clock = time.perf_counter_ns
    for i, a in enumerate(args):
        t0 = clock()
        call(*a)
        times[i] = clock() - t0
    return float(np.median(times)) / 1e3


def run() -> list[Figure]:
    allocator = ThrustAllocator.for_vehicle(DEFAULT_VEHICLE)
    rng = np.random.default_rng(7)
    # (a) 0.2 of the per-DOF limit: about the steady spiral demand (design.md: under 30 N).
    unsat = _demands(allocator, rng, 0.2, AllocationStage.PSEUDO_INVERSE)
    nulls = _demands(allocator, rng, 0.5, AllocationStage.NULL_SPACE)
    sat = _demands(allocator, rng, 1.5, AllocationStage.SCALED)
    for tau in unsat[:200] + sat[:200]:  # warm caches and branch paths
        allocator.allocate(tau)
    alloc = allocator.allocate
    a = _median_us(alloc, [(t,) for t in unsat])
    b_null = _median_us(alloc, [(t,) for t in nulls])
    b = _median_us(alloc, [(t,) for t in sat])
    # (c) the first call after a health change: a health vector never seen before on every call,
    # so P, the null-space candidates and (for a new set of working thrusters) the envelope's
    # facets are rebuilt before the demand is allocated.
    weights_only = rng.uniform(0.2, 1.0, size=(HEALTH_CALLS, 8))  # same thrusters, new weights
    c_weights = _median_us(alloc, [(sat[i], h) for i, h in enumerate(weights_only)])
    cold = np.empty(HEALTH_CALLS)
    clock = time.perf_counter_ns
    for i in range(HEALTH_CALLS):  # a fresh allocator: one thruster out, nothing cached
        fresh = ThrustAllocator.for_vehicle(DEFAULT_VEHICLE)
        health = rng.uniform(0.2, 1.0, 8)
        health[i % 8] = 0.0
        t0 = clock()
        fresh.allocate(sat[i], health)
        cold[i] = clock() - t0
    c_cold = float(np.median(cold)) / 1e3
    return [
        Figure(
            "allocate, unsaturated",
            a,
            "µs",
            f"<= {TARGET_US:g} µs",
            a <= TARGET_US,
            "median per call, demands at ~0.2 of the per-DOF limit met by the pseudo-inverse",
        ),
        Figure(
            "allocate, null-space desaturation",
            b_null,
            "µs",
            f"<= {TARGET_US:g} µs",
            b_null <= TARGET_US,
            "median per call, feasible demands the pseudo-inverse saturates (null-space shift)",
        ),
        Figure(
            "allocate, saturated (scaled)",
            b,
            "µs",
            f"<= {TARGET_US:g} µs",
            b <= TARGET_US,
            "median per call, demands ~1.5x the per-DOF limit scaled by priority group",
        ),
        Figure(
            "allocate, first call after a weight change",
            c_weights,
            "µs",
            "",
            None,
            "median, new fractional health each call, same thrusters in (P and candidates rebuilt)",
        ),
        Figure(
            "allocate, first call after a thruster drops out",
            c_cold,
            "µs",
            "",
            None,
            "median, one thruster newly removed (P, candidates and envelope facets rebuilt)",
        ),
    ]
