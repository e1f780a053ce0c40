"""The batched kernel (issue 18): B = 1 equals `campaign.fly` within 1e-9, vehicles are isolated."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from autopilot.vehicle.model import VehicleModel
from autopilot.vehicle.params import DEFAULT_VEHICLE
from sil_plant.experiments import campaign
from sil_plant.experiments.campaign import LOOPS, PaperCase, RunSpec
from sil_plant.fleet import compiled
from sil_plant.fleet.kernel import FleetConfig, FleetKernel, VehicleSpec
from sil_plant.world.thrusters import FaultKind

REALISTIC = LOOPS["realistic"]
TOL = 1e-9


def _pair(duration_s: float, label: str = "PPATC"):
    spec = RunSpec.for_label(
        label,
        PaperCase.ABRUPT,
        duration_s=duration_s,
        lag_s=REALISTIC.lag_s,
        delay_ticks=REALISTIC.delay_ticks,
    )
    flight = campaign.fly(spec)
    cfg = FleetConfig(
        duration_s=duration_s,
        lag_s=REALISTIC.lag_s,
        delay_ticks=REALISTIC.delay_ticks,
        record=True,
        label=label,
    )
    fleet = FleetKernel([VehicleSpec(seed=spec.seed)], cfg).run()
    return flight, fleet


def _differences(flight, fleet) -> tuple[float, float]:
    d_eta = float(np.abs(fleet.eta[:, 0] - flight.record.eta).max())
    d_u = float(np.abs(fleet.u[:, 0] - flight.record.commands).max())
    return d_eta, d_u


def test_the_compiled_earth_frame_force_is_the_models_m_eta_times_a_minus_a():
    """compiled.earth_frame_force (the fleet's τ = M_η(a − A), numba copies of the vehicle model's
    `terms`) against VehicleModel.earth_frame_terms' M_η (a − A) and M_η a, per vehicle, pitch
    within 1e-6 rad of ±90° included (the guarded cos θ): equal to 1e-12 of the force's size (the
    two group the products differently: M (J⁻¹ y) against (M J⁻¹) y)."""
    rng = np.random.default_rng(3)
    B = 12
    eta = np.ascontiguousarray(np.vstack([rng.normal(0, 5, (3, B)), rng.normal(0, 0.4, (3, B))]))
    eta[4, :2] = (np.pi / 2 - 1e-6, -np.pi / 2 + 1e-7)
    eta_dot = np.ascontiguousarray(rng.normal(0, 0.5, (6, B)))
    a = np.ascontiguousarray(rng.normal(0, 0.2, (6, B)))
    model = VehicleModel(DEFAULT_VEHICLE)
    M = np.ascontiguousarray(model.M)
    for with_A in (True, False):
        tau = np.empty((6, B))
        compiled.earth_frame_force(eta, eta_dot, a, model._kernel_params, *compiled.csr(M), with_A, tau)
        for b in range(B):
            A, M_eta = model.earth_frame_terms(eta[:, b], eta_dot[:, b])
            expected = M_eta @ (a[:, b] - A) if with_A else M_eta @ a[:, b]
            assert np.abs(tau[:, b] - expected).max() <= 1e-12 * np.abs(expected).max(), (with_A, b)


@pytest.mark.parametrize("label", ["PPATC", "ATC", "PID"])
def test_b1_equals_campaign_fly_short(label):
    """Each controller of the campaign's set through the kernel, B = 1, 2 s of the realistic loop."""
    flight, fleet = _pair(2.0, label)
    d_eta, d_u = _differences(flight, fleet)
    assert d_eta <= TOL and d_u <= TOL, (label, d_eta, d_u)
    assert np.abs(flight.record.commands).max() > 0.05  # the controller did fly the vehicle


@pytest.mark.slow
def test_b1_equals_campaign_fly_whole_abrupt_flight():
    """The paper's abrupt case (T-1 loses 50 % at 30 s), realistic loop, 60 s at 400 Hz."""
    flight, fleet = _pair(60.0)
    d_eta, d_u = _differences(flight, fleet)
    print(f"B = 1 vs campaign.fly over 60 s: max |d eta| = {d_eta:.3g}, max |d u| = {d_u:.3g}")
    assert d_eta <= TOL and d_u <= TOL, (d_eta, d_u)
    v = flight.verdict
    assert int(fleet.violations[0]) == v.violations
    assert int(fleet.rearms[0]) == v.rearms
    np.testing.assert_allclose(
        fleet.max_error_after_convergence[0], v.max_true_error_after_convergence, atol=TOL
    )


def _batch(perturb: int | None) -> FleetKernel:
    vehicles = [
        VehicleSpec(
            seed=10 + b, fault_thruster=b % 8, fault_onset_s=0.2 + 0.05 * b, fault_kind=FaultKind.ABRUPT
        )
        for b in range(8)
    ]
    if perturb is not None:
        vehicles[perturb] = replace(
            vehicles[perturb], seed=999, fault_kind=FaultKind.OFF, fault_thruster=5, fault_onset_s=0.1
        )
    k = FleetKernel(vehicles, FleetConfig(duration_s=0.75, record=True))
    k.run()
    return k


def test_isolation_one_vehicle_perturbed_others_bit_for_bit():
    base, other = _batch(None), _batch(3)
    keep = [b for b in range(8) if b != 3]
    assert not np.array_equal(base.result().eta[:, 3], other.result().eta[:, 3])
    for name in ("eta", "u"):
        a, b = getattr(base.result(), name), getattr(other.result(), name)
        assert np.array_equal(a[:, keep], b[:, keep]), name
    for name in ("outside", "rearms", "energy_J", "mu_hat"):
        assert np.array_equal(getattr(base.result(), name)[keep], getattr(other.result(), name)[keep]), name


def test_batched_vehicle_equals_itself_alone():
    """Vehicle 5 of a batch of 8 flies bit for bit as a batch of one (no BLAS in the kernel: its
    blocking, and so its rounding, would depend on B), so results do not depend on chunking."""
    batch = _batch(None)
    alone = FleetKernel([batch.vehicles[5]], FleetConfig(duration_s=0.75, record=True))
    alone.run()
    assert np.array_equal(batch.result().eta[:, 5], alone.result().eta[:, 0])
    assert np.array_equal(batch.result().u[:, 5], alone.result().u[:, 0])


def test_fault_detection_the_vehicles_monitor_flags_a_fault_within_its_bound_and_a_healthy_node_never():
    """`detect`: the vehicle's HealthMonitor over the batch's thrusters. T-7 losing 50 % (eq. 32) and
    T-5 turned OFF at 3 s are flagged within the lockstep bound of tests/test_bus_health.py (trip
    time + two Status periods + a tick) — these thrusters are commanded steadily enough on the
    spiral to be judged; a healthy node's eight thrusters are never flagged."""
    from tests.test_bus_health import CFG, DETECTION_BOUND_S

    onset = 3.0
    vehicles = [
        VehicleSpec(seed=4, fault_thruster=6, fault_onset_s=onset),
        VehicleSpec(seed=3, fault_kind=FaultKind.OFF, fault_thruster=4, fault_onset_s=onset),
        VehicleSpec(seed=2, fault_kind=FaultKind.NONE),
    ]
    cfg = FleetConfig(duration_s=6.0, lag_s=REALISTIC.lag_s, delay_ticks=REALISTIC.delay_ticks, detect=True)
    r = FleetKernel(vehicles, cfg).run()
    assert r.fault_detected.tolist() == [True, True, False]
    assert (CFG.trip_time_s <= r.detection_delay_s[:2]).all(), r.detection_delay_s
    assert (r.detection_delay_s[:2] <= DETECTION_BOUND_S).all(), r.detection_delay_s
    assert not r.false_alarm.any()


def _watch_flight(compiled_round: bool):
    """A FaultWatch over 6 vehicles fed 12 s of synthetic commands at 400 Hz (sines of either sign,
    the intermittent thruster steady forward, one steady in reverse, one chattering at 100 Hz, one
    vehicle stopping for a second) and their 50 ms lagged thrust; and whether a flag was cleared."""
    from sil_plant.fleet.detect import FaultWatch
    from sil_plant.world.thrusters import ThrusterFault, ThrusterSpec

    spec, tc, dt, B = ThrusterSpec(), 0.05, 1.0 / 400.0, 6
    faults = [
        ThrusterFault(FaultKind.ABRUPT, 2.0, 0.5),
        ThrusterFault(FaultKind.OFF, 1.0),
        ThrusterFault(FaultKind.INTERMITTENT, 0.5, 1.0, period_s=4.0, duty=0.25),
        ThrusterFault(FaultKind.INCIPIENT, 1.5, 0.8, tau_s=1.0),
        None,
        None,
    ]
    watch = FaultWatch(spec, tc, faults, [3, 5, 0, 7, 1, 2], compiled=compiled_round)
    rng = np.random.default_rng(7)
    amp, freq, phase = (
        rng.uniform(0.3, 1.0, (8, B)),
        rng.uniform(0.05, 0.4, (8, B)),
        rng.uniform(0, 6.3, (8, B)),
    )
    response = np.zeros((B, 8))
    cleared, under = False, watch.monitor._under.copy()
    for i in range(round(12.0 / dt)):
        t = i * dt
        u = np.clip(amp * np.sin(2 * np.pi * freq * t + phase) + 0.3 * np.sign(amp - 0.6), -1.0, 1.0)
        u[0, 2], u[1, 4] = 0.7, -0.7
        u[4, 4] = 0.6 if i % 8 < 4 else -0.6  # chatter at 100 Hz: never judged
        if 5.0 <= t < 6.0:
            u[:, 5] = 0.0  # stopped: not judged
        watch.tick(t, response, u, 1e-9 * dt)
        cleared |= bool((under & ~watch.monitor._under).any())
        under = watch.monitor._under.copy()
        target = np.where(u >= 0.0, u * spec.max_forward_N, u * spec.max_reverse_N).T
        response += (target - response) * (1.0 - np.exp(-dt / tc))
    return watch, cleared


def test_fault_watch_compiled_status_round_equals_the_monitor_fed_one_esc_status_at_a_time():
    """`health_compiled.status_round` (telemetry + HealthMonitor.on_status, restated for speed) leaves
    the monitor in the state the vehicle's own on_status gives it, bit for bit, over 12 s of an
    abrupt, OFF, intermittent and incipient fault, both directions judged and a flag cleared."""
    (ref, cleared), (fast, _) = _watch_flight(False), _watch_flight(True)
    mr, mf = ref.monitor, fast.monitor
    for name in ("_last_heard", "_last_status", "_ratio", "_estimate", "_published", "_under"):
        assert np.array_equal(getattr(mr, name), getattr(mf, name), equal_nan=name != "_under"), name
    for run in ("_deficit_run", "_good_run"):
        for name in ("_since", "_last", "_count"):
            a, b = getattr(getattr(mr, run), name), getattr(getattr(mf, run), name)
            assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), (run, name)
    assert np.array_equal(mr.judged, mf.judged) and np.array_equal(mr.deficits, mf.deficits)
    for a, b in zip(ref.result(), fast.result()):
        assert np.array_equal(a, b, equal_nan=True)
    assert mr.first_flagged_at == mf.first_flagged_at
    # the flight exercised what it claims: deficits, a flag set and cleared, both directions judged
    assert mr.deficits.sum() > 0 and ref.result()[0][:4].all() and cleared
    assert mr.judged[4 * 8 + 1] > 0 and mr.judged[4 * 8 + 4] == 0  # reverse judged, chatter not
