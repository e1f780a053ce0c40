"""The sensor link fuzzed: what the plant sends (HIL_SENSOR, ODOMETRY, VISION_POSITION_ESTIMATE,
TIMESYNC) with extreme fields, mutated, mixed with junk, into the autopilot's decoder and on into
the navigation filter (`targets.SensorLinkTarget`)."""

from __future__ import annotations

import random
import socket
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autopilot.app import AutopilotConfig, EstimatorKind, estimator_funnel
from autopilot.control import PPATCGains
from autopilot.estimation import SensorProcessing
from autopilot.guidance.mission import paper_spiral_items
from obfn_protocol.modes import FlightMode
from sil_plant.scenarios.scenario import load_scenario
from testkit.loopback import Loopback
from testkit.robustness.inputs import SENSOR_IDS, MavlinkInputs, sensor_datagram
from testkit.robustness.targets import SensorLinkTarget, Violation

from .fuzzing import SEEDS, ci_settings

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"

CI = ci_settings(60)


@CI
@given(SEEDS)
def test_fuzzed_sensor_frames_decode_to_records_or_are_dropped(rng):
    target = SensorLinkTarget()
    try:
        for _ in range(40):
            target.feed(sensor_datagram(rng, target.inputs))
    finally:
        target.close()


def test_a_long_sensor_fuzz_reaches_every_record_kind():
    target, rng = SensorLinkTarget(), random.Random(11)
    try:
        for _ in range(3000):
            target.feed(sensor_datagram(rng, target.inputs))
        s = target.receiver.stats
        assert min(s.imu, s.heading, s.depth, s.dvl, s.usbl, s.perfect, s.frames) > 0 and s.bad > 0
    finally:
        target.close()


def test_decoded_fuzz_into_the_navigation_filter_never_raises():
    """Readings beyond a sensor's full scale (1e9 m/s², a USBL claiming 1e-14 m) are refused as
    invalid (EstimatorParams' plausibility limits), so the filter never diverges."""
    target, rng = SensorLinkTarget(estimate=True), random.Random(11)
    try:
        for _ in range(3000):
            target.feed(sensor_datagram(rng, target.inputs))
        assert target.diverged == 0 and target.outcomes.get("INVALID", 0) > 0, target.outcomes
        assert target.outcomes.get("ACCEPTED", 0) > 0, target.outcomes
    finally:
        target.close()


@settings(CI, max_examples=20)
@given(st.lists(st.binary(max_size=600), min_size=1, max_size=30), SEEDS)
def test_datagrams_through_the_real_socket(junk, rng):
    target = SensorLinkTarget()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        datagrams = junk + [sensor_datagram(rng, target.inputs) for _ in range(10)]
        for d in datagrams:
            sender.sendto(d, target.receiver.address)
        for _ in range(100):
            if target.receiver.stats.datagrams >= len(datagrams):
                break
            target.receiver.poll()
        assert target.receiver.stats.datagrams == len(datagrams)
        target.receiver.take()
    finally:
        sender.close()
        target.close()


def _flying(sensors: str) -> Loopback:
    """The app and the plant in lockstep (testkit.loopback: the real sensor link over UDP), armed
    in AUTO on the paper's spiral, as tests/test_sil_e2e.py sets them up."""
    sc = load_scenario(
        SCENARIOS / ("paper_abrupt.toml" if sensors == "perfect" else "default_usbl_outage.toml")
    )
    perfect = sensors == "perfect"
    app = AutopilotConfig(
        rate_hz=400.0 if perfect else 200.0,
        estimator=EstimatorKind.PERFECT if perfect else EstimatorKind.NAV_FILTER,
        gains=PPATCGains() if perfect else PPATCGains(funnel=estimator_funnel()),
        sensor_processing=SensorProcessing(surface_calibration_s=1.0),
    )
    lb = Loopback(replace(sc.plant, faults=()), app, ())
    lb.app.mission_changed(paper_spiral_items(1.0)[0 if perfect else 1 :])
    lb.app.autostart = FlightMode.AUTO
    for _ in range(int(10 * app.rate_hz)):
        lb.step()
        if lb.app.armed:
            return lb
    raise AssertionError(f"never armed: {lb.app.prearm_failures()}")


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("sensors", ["perfect", "default"])
def test_fuzz_on_the_sensor_link_while_flying_never_reaches_the_thrusters(sensors):
    """Fuzzed sensor datagrams into the autopilot's sensor socket, one per tick beside the plant's
    real frames, for two seconds of the spiral: the loop never raises, and every command the
    thruster bus is given is finite and in [-1, 1]."""
    lb = _flying(sensors)
    rng, inputs = random.Random(21), MavlinkInputs(SENSOR_IDS)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent: list[np.ndarray] = []
    send = lb.bus.send

    def checked(u: np.ndarray) -> bool:
        if not (np.isfinite(u).all() and np.abs(u).max() <= 1.0):
            raise Violation(f"thruster command {u}")
        sent.append(np.array(u))
        return send(u)

    lb.bus.send = checked  # type: ignore[method-assign]
    try:
        ticks = int(2 * lb.app.config.rate_hz)
        for _ in range(ticks):
            attacker.sendto(sensor_datagram(rng, inputs), lb.receiver.address)
            lb.step()
        assert len(sent) == ticks and lb.receiver.stats.bad > 0
        assert max(np.abs(u).max() for u in sent) > 0.0  # it flew: not all-zero commands
    finally:
        attacker.close()
        lb.close()
