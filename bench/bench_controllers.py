"""Cost of one controller step, and the lowest loop rate at which PPATC holds ρ∞ (issue 3).

Step cost: each controller is timed (perf_counter_ns around `update`) over the same 6000 states of
a 15 s closed-loop dive along the paper's spiral (PPATC flying a plant with 20 % model error and a
0.3 m/s current, 400 Hz), so the inputs are realistic: non-zero errors, a live funnel, adapting
weights. Median and 99th percentile per controller.

Loop rate: PPATC engaged at the funnel's settling point (z = 0.45, ρ ≈ ρ∞ from the start, so r
is its steady 2/((1 + δ) ρ∞)) flies 10 s of the spiral at each rate of a descending grid; the
figure is the lowest grid rate at which it and every higher one keep |e| < ρ∞ with no funnel event.
The closed loop is the exact equations of motion integrated by RK4 with τ held over each sample
(thrust instantaneous, no allocation limits), as in the paper's own campaign.
"""

from __future__ import annotations

import time

import numpy as np

from autopilot.app import VEHICLE_LOOP
from autopilot.control import (
    PAPER_LOOP,
    ControllerKind,
    FunnelSpec,
    PPATCGains,
    VehicleState,
    make_controller,
)
from autopilot.control.ppatc import PPATC
from autopilot.guidance import paper_spiral
from autopilot.vehicle import DEFAULT_VEHICLE, VehicleModel, kinematics
from autopilot.vehicle.params import SCALE_LAYOUT
from bench.harness import Figure

TITLE = "Controller step cost and PPATC loop rate (issue 3)"

NOMINAL = VehicleModel(DEFAULT_VEHICLE)
TRUTH = VehicleModel(DEFAULT_VEHICLE.scaled(np.full(len(SCALE_LAYOUT), 1.2)))
CURRENT = np.array([0.3, 0.0, 0.0])
RHO_INF = 0.0035
STEP_TARGET_US = {ControllerKind.PPATC: 100.0}
RATE_GRID_HZ = (400, 300, 250, 200, 175, 160, 150, 140, 125, 100, 80, 60, 50, 40, 30, 25, 20, 16, 12, 10, 8)


def _fly(controller, rate_hz: float, duration_s: float, truth: VehicleModel, current, e0, states=None):
    """RK4 closed loop on the spiral; returns (max |e| per DOF, funnel events, completed)."""
    helix = paper_spiral()
    dt = 1.0 / rate_hz
    ref = helix.reference(0.0)
    eta = ref.eta_d + np.asarray(e0)
    x = np.concatenate([eta, np.linalg.solve(kinematics(eta), ref.eta_d_dot)])
    controller.reset(VehicleState(0.0, x[:6].copy(), kinematics(x[:6]) @ x[6:]), ref)
    f = truth.state_derivative
    worst = np.zeros(6)
    out = None
    for k in range(round(duration_s * rate_hz)):
        t = k * dt
        ref = helix.reference(t)
        state = VehicleState(t, x[:6].copy(), kinematics(x[:6]) @ x[6:])
        if states is not None:
            states.append((state, ref))
        try:
            out = controller.update(state, ref, dt)
        except ValueError:
            return worst, -1, False
        np.maximum(worst, np.abs(out.e), out=worst)
        if worst.max() > 1e3:  # lost: stop before the floats overflow
            return worst, out.funnel_events, False
        tau = out.tau
        k1 = f(x, tau, current)
        k2 = f(x + 0.5 * dt * k1, tau, current)
        k3 = f(x + 0.5 * dt * k2, tau, current)
        k4 = f(x + dt * k3, tau, current)
        x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return worst, (out.funnel_events if out is not None else 0), True


def _step_costs_us(states: list) -> dict[ControllerKind, np.ndarray]:
    costs = {}
    for kind in ControllerKind:
        ctrl = make_controller(
            kind, NOMINAL, loop=VEHICLE_LOOP
        )  # as the vehicle flies it (lag model included)
        ctrl.reset(*states[0])
        dt = 1.0 / 400.0
        ns = np.empty(len(states))
        clock = time.perf_counter_ns
        for i, (state, ref) in enumerate(states):
            t0 = clock()
            ctrl.update(state, ref, dt)
            ns[i] = clock() - t0
        costs[kind] = ns / 1000.0
    return costs


def _holds(rate_hz: float, limit_k2: bool, truth: VehicleModel, current) -> bool:
    spec = FunnelSpec(rho_inf=RHO_INF, rho0_min=1.01 * RHO_INF, z_engage=0.45)
    ctrl = PPATC(NOMINAL, PPATCGains(funnel=spec, limit_k2=limit_k2), loop=PAPER_LOOP)  # _fly: instant thrust
    worst, events, done = _fly(ctrl, rate_hz, 10.0, truth, current, (0.45 * 1.1 * RHO_INF,) * 6)
    return done and events == 0 and worst.max() < RHO_INF


def _lowest_rate(limit_k2: bool, truth: VehicleModel, current) -> float:
    lowest = float("nan")
    for rate in RATE_GRID_HZ:
        if not _holds(rate, limit_k2, truth, current):
            break
        lowest = float(rate)
    return lowest


def run() -> list[Figure]:
    states: list = []
    _fly(
        make_controller(ControllerKind.PPATC, NOMINAL, loop=PAPER_LOOP),
        400.0,
        15.0,
        TRUTH,
        CURRENT,
        (0.02,) * 6,
        states,
    )
    costs = _step_costs_us(states)
    figures = []
    for kind, us in costs.items():
        target = STEP_TARGET_US.get(kind)
        median = float(np.median(us))
        figures.append(
            Figure(
                f"{kind.value} step, median",
                median,
                "µs",
                target=f"<= {target:.0f} µs" if target else "",
                met=(median <= target) if target else None,
                meaning=f"one update() on realistic states, median of {len(us)} steps (earth_frame_terms included)",
            )
        )
        figures.append(
            Figure(
                f"{kind.value} step, p99",
                float(np.percentile(us, 99)),
                "µs",
                meaning="99th percentile of the same steps",
            )
        )
    f_zoh = (2.0 / (1.1 * RHO_INF)) * 0.6 / 2.0
    figures.append(
        Figure(
            "ZOH estimate r K2/2",
            f_zoh,
            "Hz",
            meaning="design.md's f > r K2/2 with r = 2/((1+δ)ρ∞) at the settling point",
        )
    )
    for name, limit_k2, truth, current in (
        ("PPATC, paper K2 (rule i off), nominal", False, NOMINAL, None),
        ("PPATC default, nominal", True, NOMINAL, None),
        ("PPATC default, 20 % model error + 0.3 m/s current", True, TRUTH, CURRENT),
    ):
        figures.append(
            Figure(
                f"lowest rate holding ρ∞: {name}",
                _lowest_rate(limit_k2, truth, current),
                "Hz",
                meaning="lowest rate of the grid at which 10 s of the spiral keep |e| < 3.5 mm, no funnel event",
            )
        )
    return figures
