"""The MAVLink sensor link, both ends (sil_plant/io/sensor_link.py → autopilot/sensor_link.py), over
real UDP on 127.0.0.1: what the plant's sensors measured is what the autopilot's records say. The
link delivers the compass and the pressure sensor raw; heading and depth are checked through the
estimator's front end (autopilot/estimation/front_end.py), as the loop makes them."""

from __future__ import annotations

import math
import select
import socket
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autopilot.estimation import (
    DepthSample,
    DvlSample,
    HeadingSample,
    ImuSample,
    MagSample,
    PerfectState,
    PressureSample,
    SensorFrontEnd,
    SensorKind,
    SensorProcessing,
    UsblFix,
)
from autopilot.estimation.front_end import heading_from_mag
from autopilot.sensor_link import (
    ClockMode,
    SensorLinkConfig,
    SensorLinkReceiver,
    euler_to_quaternion,
    quaternion_to_euler,
)
from autopilot.vehicle.params import GRAVITY_M_S2, SEA_WATER_DENSITY_KG_M3
from obfn_protocol.dialect import obfn as mavlink
from sil_plant.io.sensor_link import LinkSensor, SensorLinkSender, SensorOutage
from sil_plant.world.plant import Plant, PlantConfig
from sil_plant.world.sensors import DvlConfig, SensorMode, SensorSuiteConfig

RATE_HZ = 400.0
F32 = 1e-6  # relative precision of a float32 field


class Processed:
    """The receiver with the estimator's front end behind it: `take()` gives heading and depth
    where the link gives the raw compass and pressure readings."""

    def __init__(self, rx: SensorLinkReceiver, processing: SensorProcessing) -> None:
        self.rx = rx
        self.front_end = SensorFrontEnd(processing)

    def take(self) -> list:
        return self.front_end.process(self.rx.take())

    def set_attitude(self, phi: float, theta: float) -> None:
        self.front_end.set_attitude(phi, theta)

    @property
    def calibrated(self) -> bool:
        return self.front_end.calibrated

    @property
    def surface_pressure_pa(self) -> float:
        return self.front_end.surface_pressure_pa

    def __getattr__(self, name: str):
        return getattr(self.rx, name)


def _link(
    config: PlantConfig,
    outages: tuple[SensorOutage, ...] = (),
    link: SensorLinkConfig | None = None,
    truth: tuple[str, int] | None = None,
    processing: SensorProcessing | None = None,
):
    plant = Plant(config)
    rx = Processed(
        SensorLinkReceiver(link or SensorLinkConfig(port=0), ClockMode.LOCKSTEP),
        processing or SensorProcessing(),
    )
    tx = SensorLinkSender(rx.address, truth, outages=outages, sensors=config.sensors)
    plant.set_commands(np.array([0.3, -0.2, 0.25, -0.1, 0.4, 0.35, 0.2, 0.3]))  # moving, turning, diving
    return plant, rx, tx


def _records(plant: Plant, rx: Processed, tx: SensorLinkSender, seconds: float, tilt: bool = True):
    """(record, the plant's matching record, the plant's time at arrival) for every record."""
    out = []
    last: dict[type, object] = {}
    for k in range(1, int(seconds * RATE_HZ) + 1):
        plant.advance_to(k / RATE_HZ)
        frame = plant.sensor_frame()
        if tilt:  # level the compass with the true roll and pitch, as a converged estimator would
            rx.set_attitude(float(plant.state[3]), float(plant.state[4]))
        tx.send_frame(plant.t, frame)
        assert rx.wait_frame(1.0) == pytest.approx(plant.t, abs=1e-9)
        sources = {
            ImuSample: frame.imu,
            HeadingSample: frame.heading,
            DepthSample: frame.depth,
            DvlSample: frame.dvl,
            UsblFix: frame.usbl,
            PerfectState: frame.pose,
        }
        for r in rx.take():
            src = sources[type(r)]
            assert last.get(type(r)) is not src  # each plant record arrives once
            last[type(r)] = src
            out.append((r, src, plant.t))
    return out


def test_every_default_sensor_arrives_with_its_values_frame_and_time() -> None:
    plant, rx, tx = _link(PlantConfig(seed=5, eta0=(1.0, 3.0, 4.0, 0.05, -0.04, 2.9)))
    try:
        got = _records(plant, rx, tx, 3.0)
    finally:
        rx.close()
        tx.close()
    kinds = {type(r) for r, _, _ in got}
    assert kinds == {
        ImuSample,
        HeadingSample,
        DepthSample,
        DvlSample,
        UsblFix,
    }  # no exact state: not perfect mode
    counts = {k: sum(isinstance(r, k) for r, _, _ in got) for k in kinds}
    assert counts[ImuSample] == 601 and counts[HeadingSample] == 60 and counts[UsblFix] == 3  # 200, 20, 1 Hz
    for r, src, t_arrival in got:
        if isinstance(r, ImuSample):
            assert r.t == pytest.approx(src.t, abs=1e-6)
            assert np.allclose(r.gyro, src.gyro_rad_s, rtol=F32, atol=1e-9)
            assert np.allclose(r.accel, src.accel_m_s2, rtol=F32, atol=1e-9)
        elif isinstance(r, HeadingSample):  # from the magnetometer vector, tilt-compensated
            assert r.t == pytest.approx(src.t, abs=1e-6) and t_arrival - r.t == pytest.approx(0.02, abs=1e-6)
            assert math.remainder(r.yaw - src.heading_rad, 2 * math.pi) == pytest.approx(0.0, abs=0.02)
        elif isinstance(r, DepthSample):  # through absolute pressure in hPa and ρ g
            assert r.t == pytest.approx(src.t, abs=1e-6)
            assert r.z == pytest.approx(src.depth_m, abs=1e-3)
        elif isinstance(r, DvlSample):
            assert r.valid and np.allclose(r.velocity, src.velocity_body_m_s, rtol=F32, atol=1e-9)
            assert t_arrival - r.t == pytest.approx(0.1, abs=1e-6)
        else:
            assert r.t_measured == pytest.approx(src.t, abs=1e-6) and r.t_received == pytest.approx(t_arrival)
            assert t_arrival - r.t_measured == pytest.approx(0.5, abs=1e-6)  # 0.5 s acoustic latency
            assert np.allclose(r.position, src.position_ned_m, rtol=F32, atol=1e-6)
            assert r.sigma == pytest.approx(0.005 * src.slant_range_m + 0.05, rel=F32)  # the USBL's stated σ


def test_heading_is_levelled_with_the_attitude_it_is_given() -> None:
    """The tilt-compensated heading needs roll and pitch: with the true ones it is the compass's own
    heading to float32 precision; with 0.1 rad of pitch error it is off."""
    phi, theta, psi = 0.2, -0.3, 2.5
    from autopilot.vehicle.model import rotation

    field_ned = 0.5 * np.array([math.cos(1.0), 0.0, math.sin(1.0)])
    mag = rotation(phi, theta, psi).T @ field_ned
    assert heading_from_mag(mag, phi, theta) == pytest.approx(psi, abs=1e-12)
    assert abs(heading_from_mag(mag, phi, theta + 0.1) - psi) > 0.01


def test_perfect_mode_carries_the_exact_state() -> None:
    config = PlantConfig(
        seed=2,
        eta0=(0.5, 1.5, 3.0, 0.1, -0.05, 1.0),
        sensors=SensorSuiteConfig(mode=SensorMode.PERFECT, pose_rate_hz=RATE_HZ),
    )
    plant, rx, tx = _link(config)
    try:
        got = [(r, src) for r, src, _ in _records(plant, rx, tx, 1.0) if isinstance(r, PerfectState)]
    finally:
        rx.close()
        tx.close()
    assert len(got) == RATE_HZ
    for r, src in got:
        assert r.t == pytest.approx(src.t, abs=1e-6)
        assert np.allclose(r.eta, src.eta, rtol=F32, atol=1e-6)
        assert np.allclose(r.eta_dot, src.eta_dot, rtol=1e-5, atol=1e-6)


def test_no_bottom_lock_arrives_as_an_invalid_dvl_sample() -> None:
    sensors = SensorSuiteConfig(dvl=DvlConfig(seabed_depth_m=200.0))  # 196 m altitude: beyond the DVL's 75 m
    plant, rx, tx = _link(PlantConfig(seed=1, eta0=(0.0, 0.0, 4.0, 0.0, 0.0, 0.0), sensors=sensors))
    try:
        dvl = [r for r, _, _ in _records(plant, rx, tx, 1.0) if isinstance(r, DvlSample)]
    finally:
        rx.close()
        tx.close()
    assert dvl and not any(r.valid for r in dvl)


def test_an_outage_withholds_exactly_the_records_measured_in_it() -> None:
    outage = SensorOutage(LinkSensor.USBL, 1.0, 3.0)
    plant, rx, tx = _link(PlantConfig(seed=1), (outage,))
    try:
        fixes = [r for r, _, _ in _records(plant, rx, tx, 5.0) if isinstance(r, UsblFix)]
    finally:
        rx.close()
        tx.close()
    assert [round(f.t_measured, 6) for f in fixes] == [0.0, 3.0, 4.0]  # 1 and 2 withheld; 5 arrives at 5.5
    assert tx.withheld[LinkSensor.USBL] == 2 and rx.last_arrival(SensorKind.USBL) == pytest.approx(4.5)


def test_surface_calibration_takes_the_first_second_of_pressure_as_the_surface() -> None:
    """ArduSub calibrates its pressure sensor at boot, at the surface: the mean of the first
    second's readings becomes the surface pressure (no depth sample is given out meanwhile), which
    takes the sensor's per-run offset out of every later depth. Each reading is first taken back
    by the depth the vehicle moved since the first one (it rises from rest here, disarmed)."""
    sensors = SensorSuiteConfig(depth=replace(SensorSuiteConfig().depth, offset_sigma_m=0.2))
    config = PlantConfig(seed=11, eta0=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), sensors=sensors)
    plant, rx, tx = _link(config, processing=SensorProcessing(surface_calibration_s=1.0))
    plant.set_commands(np.zeros(8))
    readings, depths, last = [], [], None
    true_z = {0: float(plant.state[2])}
    try:
        for k in range(1, int(3.0 * RATE_HZ) + 1):
            plant.advance_to(k / RATE_HZ)
            true_z[round(plant.t * 1e6)] = float(plant.state[2])
            frame = plant.sensor_frame()
            if frame.depth is not None and frame.depth is not last:
                readings.append(frame.depth)
                last = frame.depth
            tx.send_frame(plant.t, frame)
            assert rx.wait_frame(1.0) is not None
            depths += [r for r in rx.take() if isinstance(r, DepthSample)]
    finally:
        rx.close()
        tx.close()
    window = [r for r in readings if r.t <= readings[0].t + 1.0]
    pa_per_m = SEA_WATER_DENSITY_KG_M3 * GRAVITY_M_S2
    z0 = true_z[round(window[0].t * 1e6)]
    rise = [true_z[round(r.t * 1e6)] - z0 for r in window]
    assert -rise[-1] > 0.01  # the vehicle rose by more than a centimetre meanwhile
    surface = np.mean([r.pressure_Pa - pa_per_m * d for r, d in zip(window, rise)])
    # to the accelerometer's turn-on bias (1e-3 m/s², 1σ), ½ b t² averaged over the second: b/6 ≈ 0.2 mm
    assert rx.calibrated and rx.surface_pressure_pa == pytest.approx(surface, abs=5e-4 * pa_per_m)
    surface = rx.surface_pressure_pa
    assert min(d.t for d in depths) > window[-1].t - 1e-9 and len(depths) == len(readings) - len(window)
    offset = plant.sensors.depth.offset
    assert abs(offset) > 0.01  # the uncalibrated sensor would be this far off
    by_t = {round(r.t, 6): r for r in readings}
    for d in depths:
        assert d.z == pytest.approx((by_t[round(d.t, 6)].pressure_Pa - surface) / pa_per_m, abs=2e-4)


def test_ground_truth_goes_to_its_own_port_and_never_to_the_sensor_link() -> None:
    truth_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    truth_sock.bind(("127.0.0.1", 0))
    truth_sock.settimeout(2.0)
    plant, rx, tx = _link(PlantConfig(seed=1), truth=truth_sock.getsockname())
    try:
        for k in range(1, 41):
            plant.advance_to(k / RATE_HZ)
            tx.send_frame(plant.t, plant.sensor_frame())
            if tx.truth_due(plant.t):
                tx.send_truth(plant.truth())
            assert rx.wait_frame(1.0) is not None
            rx.take()
        parser = mavlink.MAVLink(None)
        got = parser.parse_buffer(truth_sock.recv(65535))
    finally:
        rx.close()
        tx.close()
        truth_sock.close()
    assert [m.get_type() for m in got] == ["HIL_STATE_QUATERNION", "ODOMETRY"]
    assert rx.stats.ignored == 0 and rx.stats.perfect == 0  # the sensor link never carried it
    odo = got[1]
    assert odo.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_MOCAP and odo.x == pytest.approx(0.0, abs=1e-2)


def test_bad_datagrams_are_counted_and_cost_only_themselves() -> None:
    rx = SensorLinkReceiver(SensorLinkConfig(port=0))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=200)
    imu = mavlink.MAVLink_hil_sensor_message(
        1_000_000, 0.0, 0.0, -9.8, 0.01, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0x3F, 0
    )
    sync = mavlink.MAVLink_timesync_message(0, 1_000_000_000)
    good = imu.pack(mav) + sync.pack(mav)
    corrupt = bytearray(imu.pack(mav))
    corrupt[12] ^= 0xFF  # a payload byte: the CRC no longer matches
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.sendto(b"\xfd\x00garbage that is not MAVLink", rx.address)
        sock.sendto(bytes(corrupt) + good, rx.address)  # a bad message, then good ones, one datagram
        sock.sendto(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav) + good, rx.address)
        frames = 0
        while frames < 2:
            assert rx.wait_frame(1.0) is not None
            frames = rx.stats.frames
    finally:
        sock.close()
        rx.close()
    records = rx.take()
    assert rx.stats.bad >= 2 and rx.stats.ignored == 1 and rx.stats.frames == 2
    assert [type(r) for r in records] == [ImuSample, ImuSample]
    assert records[0].t == pytest.approx(1.0) and records[0].accel[2] == pytest.approx(-9.8, rel=F32)


def test_a_datagram_cut_short_leaves_nothing_behind_for_the_next() -> None:
    """Each datagram is parsed from a fresh state: the half message at the end of one is not
    completed by the next datagram's bytes (which then arrive whole, both frames)."""
    rx = SensorLinkReceiver(SensorLinkConfig(port=0))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=200)
    frames = [
        mavlink.MAVLink_hil_sensor_message(
            round(t * 1e6), 0.0, 0.0, -9.8, 0.01, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0x3F, 0
        ).pack(mav)
        + mavlink.MAVLink_timesync_message(0, round(t * 1e9)).pack(mav)
        for t in (1.0, 1.0025)
    ]
    half = frames[0][: len(frames[0]) // 3]  # a HIL_SENSOR's header and part of its payload
    try:
        for datagram in (frames[0] + half, frames[1], half, frames[0]):
            rx._datagram(datagram, math.nan)
    finally:
        rx.close()
    records = rx.take()
    assert [type(r) for r in records] == [ImuSample] * 3
    assert [r.t for r in records] == pytest.approx([1.0, 1.0025, 1.0])
    assert rx.stats.frames == 3 and rx.stats.imu == 3


def _real_time_frames(frames: tuple[tuple[float, float], ...]) -> tuple[SensorLinkReceiver, list]:
    """A real-time receiver fed one IMU frame (HIL_SENSOR, then TIMESYNC) per (plant time, local
    arrival time, which the receiver's clock reads); the receiver (closed) and the records it made."""
    arrival = [math.nan]
    rx = SensorLinkReceiver(SensorLinkConfig(port=0), ClockMode.REALTIME, clock=lambda: arrival[0])
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=200)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for t_plant, now in frames:
            imu = mavlink.MAVLink_hil_sensor_message(
                round(t_plant * 1e6), 0.0, 0.0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F, 0
            )
            sock.sendto(
                imu.pack(mav) + mavlink.MAVLink_timesync_message(0, round(t_plant * 1e9)).pack(mav),
                rx.address,
            )
            assert select.select([rx.fileno()], [], [], 1.0)[0]
            arrival[0] = now
            assert rx.poll() == 1
        return rx, list(rx.take())
    finally:
        sock.close()
        rx.close()


def test_real_time_stamps_are_mapped_by_the_smallest_offset_seen() -> None:
    rx, records = _real_time_frames(
        ((1.0, 101.003), (1.0025, 101.0040), (1.005, 101.0095))
    )  # delays 3, 1.5, 4.5 ms
    assert rx.clock_offset_s == pytest.approx(100.0015, abs=1e-9)  # the 1.5 ms delay: the least seen
    # every stamp on the local clock, with the offset as its own frame left it (the first frame's
    # too, though its TIMESYNC comes after its records)
    offsets = (100.003, 100.0015, 100.0015)
    assert [r.t for r in records] == pytest.approx(
        [t + o for t, o in zip((1.0, 1.0025, 1.005), offsets)], abs=1e-9
    )


def test_real_time_arrival_is_the_clock_read_once_the_datagram_is_in_hand() -> None:
    """A time taken before the read (a tick's start) would make a frame that came during a stall
    look early, and the least offset would keep that for good: every later stamp early by the stall."""
    still_waiting: list[bool] = []

    def clock() -> float:
        still_waiting.append(bool(select.select([rx.fileno()], [], [], 0.0)[0]))
        return 101.003

    rx = SensorLinkReceiver(SensorLinkConfig(port=0), ClockMode.REALTIME, clock=clock)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=200)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.sendto(mavlink.MAVLink_timesync_message(0, round(1.0 * 1e9)).pack(mav), rx.address)
        assert select.select([rx.fileno()], [], [], 1.0)[0]
        assert rx.poll() == 1
    finally:
        sock.close()
        rx.close()
    assert still_waiting == [False]  # read after the datagram, once
    assert rx.clock_offset_s == pytest.approx(100.003, abs=1e-9)
    with pytest.raises(ValueError, match="loop's clock"):  # none by default: it must be the loop's
        SensorLinkReceiver(SensorLinkConfig(port=0), ClockMode.REALTIME)


def test_a_restarted_plants_first_frame_is_read_on_its_new_clock() -> None:
    rx, records = _real_time_frames(
        ((30.0, 130.002), (0.0, 200.002))
    )  # the plant restarted: its clock began again
    assert rx.stats.clock_resets == 1 and rx.clock_offset_s == pytest.approx(200.002, abs=1e-9)
    assert [r.t for r in records] == pytest.approx([130.002, 200.002], abs=1e-9)  # not 0 + the old offset


def test_bad_configuration_is_refused() -> None:
    for kwargs in (
        {"port": 70000},
        {"usbl_default_sigma_m": 0.0},
    ):
        with pytest.raises(ValueError):
            SensorLinkConfig(**kwargs)
    for kwargs in (  # the estimator's front end (heading and depth)
        {"surface_pressure_pa": 0.0},
        {"water_density_kg_m3": float("nan")},
        {"surface_calibration_s": -1.0},
        {"declination_rad": float("inf")},
    ):
        with pytest.raises(ValueError):
            SensorProcessing(**kwargs)


@settings(max_examples=200, deadline=None)
@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.14, 3.14))
def test_euler_quaternion_round_trip(phi: float, theta: float, psi: float) -> None:
    q = euler_to_quaternion(phi, theta, psi)
    assert math.fsum(c * c for c in q) == pytest.approx(1.0)
    back = quaternion_to_euler(*q)
    assert back == pytest.approx((phi, theta, psi), abs=1e-9)


def test_a_reading_that_is_not_a_number_neither_arrives_nor_keeps_its_sensor_fresh() -> None:
    """A compass (or IMU, or pressure sensor) sending NaN is not heard: no record reaches the
    estimator and its last arrival stays where it was, so the stale-sensor checks see it."""
    rx = SensorLinkReceiver(SensorLinkConfig(port=0))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=200)
    nan = math.nan
    every = 0x1FFF  # accelerometer, gyro, magnetometer and pressure fields updated
    good = mavlink.MAVLink_hil_sensor_message(
        1_000_000, 0.0, 0.0, -9.8, 0, 0, 0, 0.2, 0.0, 0.4, 1013.25, 0, 0, 20.0, every, 0
    )
    bad = mavlink.MAVLink_hil_sensor_message(
        2_000_000, nan, 0.0, -9.8, 0, 0, 0, nan, 0.0, 0.4, nan, 0, 0, 20.0, every, 0
    )
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for m, t in ((good, 1.0), (bad, 2.0)):
            sock.sendto(
                m.pack(mav) + mavlink.MAVLink_timesync_message(0, round(t * 1e9)).pack(mav), rx.address
            )
            assert rx.wait_frame(1.0) == pytest.approx(t)
            kinds = {type(r) for r in rx.take()}
            assert kinds == ({ImuSample, MagSample, PressureSample} if t == 1.0 else set()), kinds
    finally:
        sock.close()
        rx.close()
    for kind in (SensorKind.IMU, SensorKind.HEADING, SensorKind.DEPTH):
        assert rx.last_arrival(kind) == pytest.approx(1.0)  # the good frame's, not the NaN one's


def test_surface_calibration_of_a_vehicle_rising_at_boot_reads_true_depth_afterwards() -> None:
    """Disarmed at the surface the OBFN is positively buoyant: from rest it rises about 13 mm in
    the calibration's first second (this plant has no free surface to stop it). A calibration
    that averaged those readings as 'the surface' put every later depth ~4.5 mm too deep, the
    navigation's whole heave bias on the default sensors (issue 16). The front end takes the rise out
    with its own accelerometer, from rest at the first reading: with a noiseless pressure sensor
    the depths it gives out afterwards are the truth to within 0.5 mm."""
    sensors = SensorSuiteConfig(depth=replace(SensorSuiteConfig().depth, offset_sigma_m=0.2, noise_m=0.0))
    config = PlantConfig(seed=11, eta0=(0.0, 3.0, 0.0, 0.0, 0.0, 0.0), sensors=sensors)
    plant, rx, tx = _link(config, processing=SensorProcessing(surface_calibration_s=1.0))
    plant.set_commands(np.zeros(8))
    true_z: dict[int, float] = {}
    depths: list[DepthSample] = []
    try:
        for k in range(1, int(3.0 * RATE_HZ) + 1):
            plant.advance_to(k / RATE_HZ)
            true_z[round(plant.t * 1e6)] = float(plant.state[2])
            tx.send_frame(plant.t, plant.sensor_frame())
            assert rx.wait_frame(1.0) is not None
            depths += [r for r in rx.take() if isinstance(r, DepthSample)]
    finally:
        rx.close()
        tx.close()
    rise = -true_z[round(1.0e6)]
    assert rx.calibrated and rise > 0.01  # the vehicle did rise during the calibration
    err = np.array([d.z - true_z[round(d.t * 1e6)] for d in depths])
    assert len(err) >= 35 and abs(err.mean()) < 5e-4 and np.abs(err).max() < 1e-3
