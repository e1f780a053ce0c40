"""The fleet's vehicles one at a time (issue 18): what the batched kernel does not fly.

The default sensor suite and the navigation filter (`FleetConfig.sensors == "default"`) and
PPATC-paper are not batched. Each such vehicle flies `campaign.fly`, the vehicle's own pipeline
(estimator → guidance → controller → allocator) against the plant, with everything its
`VehicleSpec` says (`FlightSetup`: its reference, fault, seeds and model error), and the vehicle's
own ESC fault detector (`detect.FaultWatch` at B = 1, fed what the kernel feeds it). The result is
a `FleetResult` like the kernel's: with perfect sensors the two agree on every metric
(tests/test_fleet_scalar.py), so a campaign may mix them. The cost is a single vehicle's: about a
millisecond per vehicle-tick with the default sensors (BENCHMARKS.md 'Fleet'), not the kernel's.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from sil_plant.experiments.campaign import FlightSetup, fly, vehicle_for
from sil_plant.fleet.detect import FaultWatch
from sil_plant.fleet.kernel import FleetConfig, FleetResult, VehicleSpec, esc_power_W
from sil_plant.world.plant import STEP_EPS
from sil_plant.world.thrusters import FaultKind, ThrusterFault


def _setup(v: VehicleSpec) -> FlightSetup:
    return FlightSetup(
        helix=v.helix,
        fault=v.fault or ThrusterFault(FaultKind.NONE, 0.0),  # NONE: healthy (None: the case's)
        thruster=int(v.fault_thruster),
        model_seed=v.model_seed,
        current_seed=v.current_seed,
        model_error=v.model_error,
    )


def fly_vehicle(v: VehicleSpec, cfg: FleetConfig) -> FleetResult:
    """One vehicle through `campaign.fly`, its metrics as a FleetResult of B = 1."""
    spec = replace(cfg.run_spec(), seed=int(v.seed))
    thr = vehicle_for(spec).thruster
    watch = None
    if cfg.detect:
        watch = FaultWatch(thr, float(spec.lag_s), [v.fault], [int(v.fault_thruster)])
    eps = STEP_EPS / spec.loop_rate_hz  # as the kernel's: a Status due at t goes at a tick ≥ t − eps
    command = np.empty((8, 1))
    energy = 0.0
    dt = 1.0 / spec.loop_rate_hz

    def observe(t, plant, tick) -> None:
        nonlocal energy
        np.clip(tick.u, -1.0, 1.0, out=command[:, 0])
        if watch is not None:
            watch.tick(t, plant.thrusters.response_N.reshape(1, 8), command, eps)
        energy += float(esc_power_W(thr.thrust_N(tick.u).reshape(8, 1), thr)[0]) * dt

    flight = fly(spec, _setup(v), observe)
    verdict, rec = flight.verdict, flight.record
    detection = {}
    if watch is not None:
        detected, delay, false_alarm = watch.result()
        detection = {"fault_detected": detected, "detection_delay_s": delay, "false_alarm": false_alarm}
    first = verdict.first_violation_s
    nav = None
    if flight.nav is not None:  # the navigation filter's own position error at the end
        nav = np.array([float(np.linalg.norm(flight.nav.error[-1, :3]))])
    max_err = np.asarray(verdict.max_true_error_after_convergence, dtype=float)
    return FleetResult(
        t_end=float(rec.t[-1]),
        ticks=int(rec.t.size),
        outside=np.array([verdict.outside]),
        rearms=np.array([verdict.rearms]),
        first_violation_s=np.array([math.nan if first is None else first]),
        max_error_after_convergence=max_err.reshape(1, 6),
        final_error=np.asarray(rec.error[-1], dtype=float).reshape(1, 6),
        energy_J=np.array([energy]),
        saturated_ticks=np.array([flight.saturated_ticks]),
        mu_hat=np.array([math.nan if rec.mu_hat is None else float(rec.mu_hat[-1])]),
        t_converged=np.array([verdict.declared.t_converged]),
        nav_error_m=nav,
        **detection,
    )


def fly_vehicles(vehicles: list[VehicleSpec], cfg: FleetConfig) -> FleetResult:
    """Each vehicle through `fly_vehicle`, the results joined in order."""
    return FleetResult.concat([fly_vehicle(v, cfg) for v in vehicles])
