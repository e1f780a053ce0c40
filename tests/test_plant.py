"""The assembled plant: exact time stepping, seeds, model error, faults in the loop, bad config."""

import math

import numpy as np
import pytest

from autopilot.vehicle.params import DEFAULT_VEHICLE, SCALE_LAYOUT
from sil_plant.world.current import CurrentConfig
from sil_plant.world.model_error import model_error_factors, perturbed_params
from sil_plant.world.plant import Plant, PlantConfig
from sil_plant.world.sensors import SensorMode, SensorSuiteConfig
from sil_plant.world.thrusters import FaultKind, ThrusterFault

U = np.array([0.4, 0.3, -0.2, 0.1, 0.3, 0.3, 0.25, 0.35])


def _flat(params) -> np.ndarray:
    rb, hd = params.rigid_body, params.hydrodynamics
    return np.r_[rb.mass_kg, rb.inertia_kg_m2, hd.added_mass, hd.linear_damping, hd.quadratic_damping]


def test_advance_to_reaches_arbitrary_times_exactly():
    plant = Plant(PlantConfig(internal_rate_hz=1000.0))
    plant.set_commands(U)
    steps = 0
    for t in (0.0013, 0.01, 0.5, 0.50001, 1.2345678, 1.2345678, 3.0):
        before = plant.t
        plant.advance_to(t)
        assert plant.t == t and plant.truth().t == t
        n_whole = int((t - before) / plant.h + 1e-9)
        remainder = (t - before) - n_whole * plant.h
        steps += n_whole + (1 if remainder > 1e-9 * plant.h else 0)
        assert plant.steps == steps  # whole steps, then one shorter step
    with pytest.raises(ValueError):
        plant.advance_to(2.9)
    with pytest.raises(ValueError):
        plant.advance_to(float("nan"))


def test_odd_advance_pattern_gives_the_same_trajectory():
    """Lockstep at odd tick times agrees with one long advance to RK4 accuracy."""
    config = PlantConfig(seed=3, current=CurrentConfig(noise_variance=0.0))  # deterministic current
    a, b = Plant(config), Plant(config)
    a.set_commands(U), b.set_commands(U)
    a.advance_to(5.0)
    for t in np.arange(0.0037, 5.0, 0.0037):
        b.advance_to(float(t))
    b.advance_to(5.0)
    assert np.allclose(a.state, b.state, rtol=0, atol=1e-8)


def test_same_seed_same_run_and_different_seed_different_run():
    def run(seed):
        plant = Plant(PlantConfig(seed=seed))
        plant.set_commands(U)
        plant.advance_to(3.0)
        frame = plant.sensor_frame()
        return plant.state, frame.imu.accel_m_s2, frame.usbl.position_ned_m, _flat(plant.truth_params)

    a, b, c = run(11), run(11), run(12)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[0], c[0]) and not np.array_equal(a[3], c[3])


@pytest.mark.parametrize("fraction", [0.2, 0.1, 0.0])
def test_model_error_is_a_seeded_plus_minus_fraction_of_every_uncertain_scalar(fraction):
    plant = Plant(PlantConfig(seed=5, model_error=fraction))
    ratio = _flat(plant.truth_params) / _flat(DEFAULT_VEHICLE)
    assert np.allclose(np.abs(ratio - 1.0), fraction, atol=1e-12)
    assert plant.nominal_params is DEFAULT_VEHICLE
    if fraction:
        assert (ratio > 1).any() and (ratio < 1).any()
        assert not np.array_equal(plant.model.M, Plant(PlantConfig(model_error=0.0)).model.M)
    factors = model_error_factors(0.2, np.random.default_rng(0))
    assert factors.shape == (len(SCALE_LAYOUT),)
    assert perturbed_params(DEFAULT_VEHICLE, 0.0) is DEFAULT_VEHICLE


def test_incipient_fault_in_the_plant_follows_eq_33_and_spares_the_others():
    fault = ThrusterFault(FaultKind.INCIPIENT, onset_s=15.0)  # the paper's case 2
    plant = Plant(PlantConfig(thruster_time_constant_s=0.0, faults=[(0, fault)], internal_rate_hz=200.0))
    plant.set_commands(U)
    healthy = DEFAULT_VEHICLE.thruster.thrust_N(U)
    for t in np.arange(0.0, 40.0, 0.5):
        plant.advance_to(float(t))
        truth = plant.truth()
        k = 0.5 * (1 - math.exp(-(t - 15.0) / 5.0)) if t >= 15.0 else 0.0
        assert truth.thrust_N[0] == pytest.approx((1 - k) * healthy[0], rel=1e-12)
        assert np.array_equal(truth.thrust_N[1:], healthy[1:])
        assert truth.effectiveness[0] == pytest.approx(1 - k) and np.all(truth.effectiveness[1:] == 1.0)
        assert np.allclose(truth.tau, plant.model.B0 @ truth.thrust_N)


def test_vehicle_drifts_with_a_steady_current():
    current = CurrentConfig(noise_variance=0.0, initial_m_s=1 / 3)
    plant = Plant(PlantConfig(current=current, model_error=0.0, internal_rate_hz=200.0))
    plant.advance_to(40.0)
    truth = plant.truth()
    assert np.allclose(truth.current_ned, [1 / 3, 0, 0])
    assert truth.eta_dot[0] == pytest.approx(1 / 3, rel=0.01)  # carried along +x of NED


def test_perfect_sensors_in_the_plant_report_the_truth():
    plant = Plant(PlantConfig(sensors=SensorSuiteConfig(mode=SensorMode.PERFECT)))
    plant.set_commands(U)
    plant.advance_to(1.0)
    truth, frame = plant.truth(), plant.sensor_frame()
    assert frame.pose.t == 1.0 and np.array_equal(frame.pose.eta, truth.eta)
    assert np.allclose(frame.pose.eta_dot, truth.eta_dot)
    assert frame.imu.t == 1.0 and np.allclose(frame.imu.gyro_rad_s, truth.nu[3:])


@pytest.mark.parametrize(
    "kwargs",
    [
        {"internal_rate_hz": -100.0},
        {"internal_rate_hz": 0.0},
        {"internal_rate_hz": float("inf")},
        {"eta0": (0, 0, float("nan"), 0, 0, 0)},
        {"nu0": (0, 0, 0)},
        {"seed": -1},
        {"seed": 1.5},
        {"model_error": 1.5},
        {"model_error": float("nan")},
        {"thruster_time_constant_s": -0.01},
        {"faults": [(8, ThrusterFault(FaultKind.OFF, 1.0))]},
        {"faults": [(-1, ThrusterFault(FaultKind.OFF, 1.0))]},
        {"faults": [(True, ThrusterFault(FaultKind.OFF, 1.0))]},
        {"faults": [(0, "off")]},
    ],
)
def test_bad_config_is_refused(kwargs):
    with pytest.raises(ValueError):
        PlantConfig(**kwargs)


def test_bad_commands_are_refused_or_zeroed():
    plant = Plant()
    with pytest.raises(ValueError):
        plant.set_commands(np.zeros(6))
    plant.set_commands(np.full(8, np.nan))
    plant.advance_to(0.1)
    assert plant.thrusters.rejected_commands == 8 and np.all(np.isfinite(plant.state))
