"""Sensor models: physics of each reading, documented noise, rates, latencies, perfect mode, seeds."""

import math
from dataclasses import replace

import numpy as np
import pytest

from autopilot.vehicle.model import kinematics, rotation
from autopilot.vehicle.params import GRAVITY_M_S2, SEA_WATER_DENSITY_KG_M3
from sil_plant.world.plant import STEP_EPS, PlantConfig, TruthState
from sil_plant.world.sensors import (
    ATMOSPHERE_PA,
    DvlConfig,
    ImuConfig,
    SensorMode,
    SensorSuite,
    SensorSuiteConfig,
    UsblConfig,
)

PERFECT = SensorSuiteConfig(mode=SensorMode.PERFECT)
QUIET_IMU = ImuConfig(gyro_bias_sigma=0.0, gyro_bias_walk=0.0, accel_bias_sigma=0.0, accel_bias_walk=0.0)


def _truth(t=0.0, eta=(0,) * 6, nu=(0,) * 6, nu_dot=(0,) * 6) -> TruthState:
    eta, nu = np.asarray(eta, dtype=float), np.asarray(nu, dtype=float)
    return TruthState(
        t=t,
        eta=eta,
        nu=nu,
        eta_dot=kinematics(eta) @ nu,
        nu_dot=np.asarray(nu_dot, float),
        current_ned=np.zeros(3),
        thrust_N=np.zeros(8),
        effectiveness=np.ones(8),
        tau=np.zeros(6),
    )


def _suite(config=SensorSuiteConfig(), seed=0) -> SensorSuite:
    return SensorSuite(config, np.random.SeedSequence(seed))


def _deliveries(suite: SensorSuite, name: str, t_end: float, h: float = 0.001, **truth):
    """Poll like the plant does, every h; return (time it became available, record) per record."""
    out, last = [], None
    for k in range(round(t_end / h) + 1):
        t = k * h
        if t >= suite.next_event - 1e-9:
            suite.poll(_truth(t, **truth))
        rec = getattr(suite.frame(t), name)
        if rec is not None and rec is not last:
            out.append((t, rec))
            last = rec
    return out


def test_imu_reads_gravity_as_specific_force_with_the_documented_noise():
    imu = _suite(SensorSuiteConfig(imu=QUIET_IMU)).imu
    truth = _truth()
    samples = np.array(
        [np.r_[r.gyro_rad_s, r.accel_m_s2] for r in (imu.measure(truth) for _ in range(20000))]
    )
    assert np.allclose(samples.mean(axis=0), [0, 0, 0, 0, 0, -GRAVITY_M_S2], atol=5e-5)
    sd = samples.std(axis=0)
    rate = QUIET_IMU.rate_hz
    assert np.allclose(sd[:3], QUIET_IMU.gyro_noise_density * math.sqrt(rate), rtol=0.03)
    assert np.allclose(sd[3:], QUIET_IMU.accel_noise_density * math.sqrt(rate), rtol=0.03)


def test_perfect_imu_gives_tilted_gravity_and_centripetal_acceleration():
    imu = _suite(PERFECT).imu
    phi, theta = 0.3, -0.2
    rec = imu.measure(_truth(eta=(0, 0, 0, phi, theta, 1.0)))
    g_body = rotation(phi, theta, 1.0).T @ np.array([0, 0, GRAVITY_M_S2])
    assert np.allclose(rec.accel_m_s2, -g_body, atol=1e-12)
    turning = imu.measure(_truth(nu=(1.0, 0, 0, 0, 0, 0.5), nu_dot=(0.2, 0, 0, 0, 0, 0)))
    assert np.allclose(turning.accel_m_s2, [0.2, 0.5, -GRAVITY_M_S2], atol=1e-12)  # ν̇ + ω × v − g
    assert np.array_equal(turning.gyro_rad_s, [0, 0, 0.5])


def test_imu_biases_are_seeded_and_offset_the_readings():
    a, b, c = _suite(seed=4).imu, _suite(seed=4).imu, _suite(seed=5).imu
    assert np.array_equal(a.gyro_bias, b.gyro_bias) and not np.array_equal(a.gyro_bias, c.gyro_bias)
    bias0 = a.gyro_bias.copy()
    gyro = np.array([a.measure(_truth()).gyro_rad_s for _ in range(4000)])
    assert np.allclose(
        gyro.mean(axis=0), bias0, atol=5 * ImuConfig().gyro_noise_density * math.sqrt(200) / 60
    )
    assert np.abs(bias0).max() > 1e-6


def test_compass_heading_noise_wrap_and_consistent_magnetometer():
    suite = _suite(SensorSuiteConfig(heading=replace(SensorSuiteConfig().heading, bias_sigma_rad=0.0)))
    phi, theta, psi = 0.2, -0.3, math.pi - 0.002  # within the noise of ±π
    recs = [suite.heading.measure(_truth(eta=(0, 0, 0, phi, theta, psi))) for _ in range(5000)]
    h = np.array([r.heading_rad for r in recs])
    assert h.min() >= -math.pi and h.max() < math.pi and h.min() < 0 < h.max()  # wrapped near ±π
    err = (h - psi + math.pi) % (2 * math.pi) - math.pi
    assert err.std() == pytest.approx(math.radians(0.3), rel=0.05)
    for r in recs[:50]:
        level = rotation(phi, theta, 0.0) @ r.mag_body_gauss  # tilt compensation with the true φ, θ
        assert math.atan2(-level[1], level[0]) == pytest.approx(r.heading_rad, abs=1e-12)


def test_depth_reading_pressure_and_noise():
    depth = _suite(seed=2).depth
    recs = [depth.measure(_truth(eta=(0, 0, 42.0, 0, 0, 0))) for _ in range(5000)]
    d = np.array([r.depth_m for r in recs])
    for r in recs[:10]:
        assert r.pressure_Pa == pytest.approx(
            ATMOSPHERE_PA + SEA_WATER_DENSITY_KG_M3 * GRAVITY_M_S2 * r.depth_m
        )
    assert d.std() == pytest.approx(0.006, rel=0.05)
    assert d.mean() - 42.0 == pytest.approx(depth.offset, abs=5 * 0.006 / math.sqrt(5000))


def test_dvl_measures_body_velocity_over_ground_and_loses_bottom_lock_out_of_range():
    cfg = SensorSuiteConfig(dvl=DvlConfig(seabed_depth_m=100.0))
    dvl = _suite(cfg, seed=3).dvl
    nu = (0.8, -0.1, 0.3, 0, 0, 0)
    v = np.array(
        [dvl.measure(_truth(eta=(0, 0, 50.0, 0, 0, 0), nu=nu)).velocity_body_m_s for _ in range(4000)]
    )
    assert np.allclose(v.mean(axis=0), dvl.scale * np.array(nu[:3]), atol=5 * 0.005 / math.sqrt(4000))
    assert v.std(axis=0) == pytest.approx([0.005] * 3, rel=0.05)
    near = dvl.measure(_truth(eta=(0, 0, 99.95, 0, 0, 0), nu=nu))
    far = dvl.measure(_truth(eta=(0, 0, 10.0, 0, 0, 0), nu=nu))
    ok = dvl.measure(_truth(eta=(0, 0, 50.0, 0, 0, 0), nu=nu))
    assert not near.valid and not far.valid and ok.valid and ok.altitude_m == pytest.approx(50.0)
    assert not far.velocity_body_m_s.any()


@pytest.mark.parametrize("position, sd", [((0.0, 0.0, 0.0), 0.05), ((120.0, 0.0, 160.0), 0.005 * 200 + 0.05)])
def test_usbl_noise_grows_with_slant_range(position, sd):
    usbl = _suite(seed=6).usbl
    fixes = np.array([usbl.measure(_truth(eta=(*position, 0, 0, 0))).position_ned_m for _ in range(4000)])
    assert np.allclose(fixes.mean(axis=0), position, atol=5 * sd / math.sqrt(4000))
    assert np.allclose(fixes.std(axis=0), sd, rtol=0.05)


@pytest.mark.parametrize(
    "name, rate, latency", [("usbl", 1.0, 0.5), ("dvl", 8.0, 0.1), ("depth", 20.0, 0.05), ("imu", 200.0, 0.0)]
)
def test_records_arrive_at_their_rate_after_their_latency(name, rate, latency):
    got = _deliveries(_suite(), name, 3.0)
    expected = [k / rate for k in range(int((3.0 - latency) * rate + 1e-9) + 1)]
    assert [rec.t for _, rec in got] == pytest.approx(expected, abs=1e-9)
    assert [avail - rec.t for avail, rec in got] == pytest.approx([latency] * len(got), abs=1e-6)


def test_perfect_mode_is_exact_without_latency_and_gives_the_pose():
    suite = _suite(PERFECT)
    eta, nu = (1.0, -2.0, 30.0, 0.1, -0.05, 0.7), (0.5, 0.1, -0.2, 0.01, 0.02, 0.03)
    truth = _truth(0.0, eta=eta, nu=nu)
    suite.poll(truth)
    f = suite.frame(0.0)
    assert np.array_equal(f.pose.eta, truth.eta) and np.array_equal(f.pose.eta_dot, truth.eta_dot)
    assert np.array_equal(f.imu.gyro_rad_s, nu[3:]) and f.depth.depth_m == 30.0
    assert np.array_equal(f.dvl.velocity_body_m_s, nu[:3]) and np.array_equal(f.usbl.position_ned_m, eta[:3])
    assert f.heading.heading_rad == pytest.approx(0.7, abs=1e-15)
    assert _suite().frame(0.0).pose is None  # no exact pose in realistic mode


def test_the_exact_pose_is_the_frames_own_for_the_whole_paper_spiral():
    """The plant polls its sensors when its time reaches next_event, to within STEP_EPS of an
    internal step, and its frames are at k/rate exactly. A pose due at every 400 Hz frame must be
    sampled at that frame's instant for all 200 s of the paper's spiral. (next_due accumulated by
    `+= period` drifted ~1e-11 s off the frame grid by t = 20 s; from then every other frame sent
    the autopilot the previous frame's pose: a one-tick latency the in-process campaign never had.)"""
    rate = 400.0
    suite = _suite(replace(PERFECT, pose_rate_hz=rate))
    truth = _truth()
    dt, tol = 1.0 / rate, STEP_EPS / PlantConfig().internal_rate_hz  # the plant's frame step and tolerance
    stale = []
    for k in range(int(200 * rate) + 1):
        t = k * dt  # PlantProcess: plant.advance_to(k * dt)
        if t >= suite.next_event - tol:
            suite.poll(replace(truth, t=t))
        if suite.frame(t).pose.t != t:
            stale.append(t)
    assert not stale, f"{len(stale)} frames with an older pose, the first at t = {stale[0]:.4f} s"


def test_same_seed_same_readings():
    runs = [_deliveries(_suite(seed=s), "usbl", 2.0, h=0.01, eta=(50, 0, 20, 0, 0, 0)) for s in (9, 9, 10)]
    pos = [[r.position_ned_m.tolist() for _, r in run] for run in runs]
    assert pos[0] == pos[1] != pos[2]


@pytest.mark.parametrize(
    "config",
    [
        lambda: SensorSuiteConfig(imu=ImuConfig(rate_hz=0.0)),
        lambda: SensorSuiteConfig(imu=ImuConfig(gyro_noise_density=-1.0)),
        lambda: SensorSuiteConfig(dvl=DvlConfig(latency_s=float("nan"))),
        lambda: SensorSuiteConfig(dvl=DvlConfig(min_altitude_m=80.0)),
        lambda: SensorSuiteConfig(mode="perfect"),
        lambda: SensorSuiteConfig(pose_rate_hz=-5.0),
        lambda: SensorSuiteConfig(usbl=UsblConfig(transceiver_ned_m=(0.0, float("nan"), 0.0))),
    ],
)
def test_bad_sensor_config_is_refused(config):
    with pytest.raises(ValueError):
        config()


def test_southern_hemisphere_field_is_accepted():
    heading = replace(SensorSuiteConfig().heading, inclination_rad=-0.9)
    rec = _suite(SensorSuiteConfig(heading=heading)).heading.measure(_truth())
    assert rec.mag_body_gauss[2] < 0  # the field points up
