"""SIL-level faults, on the real two-process SIL in real time (obfn-plant and obfn-autopilot over
udp_multicast and the sensor link; a pymavlink ground station on the autopilot's MAVLink link):
kill the plant mid-run, and the autopilot sees its sensors stop, surfaces and says so; restart it.

(The estimator-divergence reaction is tests/test_sil_e2e.py::test_a_broken_estimator_never_stops_the_loop;
killing the autopilot is test_faults.py's command-sender kill, with exact timing.)
"""

from __future__ import annotations

import time

import pytest

from autopilot.mavlink.vehicle_api import Failsafe
from obfn_protocol.events import EventCode, decode
from obfn_protocol.modes import FlightMode
from testkit.robustness.runs import DETECT_S, Sil, mavlink

FAILSAFE_RAISED, FAILSAFE_CLEARED = EventCode.FAILSAFE_RAISED, EventCode.FAILSAFE_CLEARED


@pytest.fixture
def sil(tmp_path):
    """Plant and autopilot in real time, default sensors at 200 Hz, armed in HOLD: a SIL of the
    test's own (one test's kill or restart is no other test's starting point)."""
    s = Sil.start(tmp_path)
    try:
        assert s.arm(), f"never armed: {s.texts()}"
        s.listen(1.0)  # a second of flight in HOLD
        yield s
    finally:
        s.close()


def test_killing_the_plant_mid_run_the_autopilot_surfaces_and_says_so(sil):
    assert sil.plant is not None
    sil.plant.kill()
    sil.plant.wait(10)
    killed = time.monotonic()
    sil.listen(4.0)
    failsafe = [(t, e) for t, e in sil.events() if e.code in (FAILSAFE_RAISED, FAILSAFE_CLEARED)]
    # the state at the kill plus half a second: in failsafe (a stale-sensor one may already have
    # been raised by real-time jitter just before the kill; see the report), and it stays raised
    upto = [e for t, e in failsafe if t <= killed + DETECT_S]
    assert upto and (upto[-1].code, upto[-1].arguments[0]) == (FAILSAFE_RAISED, Failsafe.SENSORS), failsafe
    assert not any(e.code is FAILSAFE_CLEARED for t, e in failsafe if t > killed + DETECT_S)
    beats = [
        m
        for t, m in sil.heard
        if t > killed + DETECT_S and m.get_type() == "HEARTBEAT" and m.type == mavlink.MAV_TYPE_SUBMARINE
    ]
    assert len(beats) >= 2
    assert all(
        m.system_status == mavlink.MAV_STATE_CRITICAL and m.custom_mode == FlightMode.SURFACE for m in beats
    )
    offline = {e.arguments[0] for t, e in sil.events(killed) if e.code is EventCode.ESC_OFFLINE}
    assert offline == set(range(1, 9))  # a node silent 3 s is offline: ESC_OFFLINE for thrusters 1-8


def test_a_restarted_plant_is_picked_up_again(sil):
    assert sil.plant is not None
    sil.plant.kill()
    sil.plant.wait(10)
    sil.listen(1.0)
    restarted = time.monotonic()
    sil.start_plant()
    cleared = sil.listen(10.0, lambda m: m.get_type() == "EVENT" and decode(m).code is FAILSAFE_CLEARED)
    assert cleared is not None, sil.texts(restarted)
