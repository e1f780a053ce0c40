"""Round trips: autopilot → ESCs → thrusters → Status → autopilot, in one process on the virtual
bus and across two processes on udp_multicast (the plant's ESC nodes in a child process)."""

from __future__ import annotations

import multiprocessing
import time

import can
import numpy as np
import pytest

from autopilot.vehicle.params import ThrusterSpec
from sil_plant.io.escs import plant_escs, run_realtime
from sil_plant.world.thrusters import MAX_RPM, ThrusterBank
from thruster_bus.bus import MULTICAST_GROUP, BusConfig, BusKind, free_udp_port, open_bus
from thruster_bus.commander import ThrusterCommander
from thruster_bus.health import DetectorConfig, ThrusterHealth
from thruster_bus.messages import COMMAND_SCALE

U = np.array([-0.9, -0.6, -0.3, 0.25, 0.4, 0.6, 0.8, 1.0])  # a different command per thruster


def expected_rpm(u: np.ndarray, loss: np.ndarray | float = 0.0) -> np.ndarray:
    """The plant's telemetry model at steady state: rpm = MAX_RPM √(delivered share)."""
    share = np.abs(np.rint(u * COMMAND_SCALE) / COMMAND_SCALE) * (1 - loss)
    return np.sign(u) * MAX_RPM * np.sqrt(share)


def rpms(commander: ThrusterCommander) -> np.ndarray:
    return np.array([s.status.rpm if s.status else np.nan for s in map(commander.state, range(8))])


def test_in_process_round_trip_on_the_virtual_bus(request):
    bank = ThrusterBank(ThrusterSpec(), 8)
    escs = plant_escs(can.Bus(interface="virtual", channel=request.node.name), bank)
    ap = ThrusterCommander(can.Bus(interface="virtual", channel=request.node.name), clock=lambda: bank.t)
    while bank.t < 1.0:  # 20 thruster time constants
        ap.send(U)
        escs.poll()
        bank.step(0.0025, bank.t)
        ap.poll()
    np.testing.assert_allclose(bank.commands, np.rint(U * COMMAND_SCALE) / COMMAND_SCALE, rtol=0, atol=0)
    np.testing.assert_allclose(rpms(ap), expected_rpm(U), atol=1.0)  # rpm travels as an integer
    assert all(ap.state(k).health is ThrusterHealth.OK for k in range(8))
    escs.close()
    ap.close()


def drive(ap: ThrusterCommander, u: np.ndarray, until, timeout_s: float) -> bool:
    """Send u at 400 Hz (waiting on the bus between ticks) until `until()` or the timeout."""
    deadline = time.monotonic() + timeout_s
    next_tick = time.monotonic()
    while time.monotonic() < deadline:
        now = time.monotonic()
        if now >= next_tick:
            ap.send(u)
            next_tick += 0.0025
        ap.poll(timeout=max(0.0, next_tick - time.monotonic()))
        if until():
            return True
    return False


def test_across_two_processes_on_udp_multicast():
    config = BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, free_udp_port())  # this test's own port
    ctx = multiprocessing.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    plant = ctx.Process(target=run_realtime, args=(config, stop, ready), daemon=True)
    plant.start()
    ap = ThrusterCommander(open_bus(config))
    try:
        assert ready.wait(30.0), "the plant process did not come up"
        settled = lambda: np.allclose(rpms(ap), expected_rpm(U), atol=2.0)
        assert drive(ap, U, settled, 10.0), rpms(ap)

        assert ap.inject_fault(5, 4, loss=0.5, timeout_s=2.0)  # ABRUPT, confirmed over GetSet
        loss = np.zeros(8)
        loss[5] = 0.5
        flagged = lambda: ap.state(5).health & ThrusterHealth.UNDERPERFORMING
        assert drive(ap, U, flagged, 5.0)
        assert abs(rpms(ap)[5] - expected_rpm(U, loss)[5]) < 0.02 * MAX_RPM
        assert [k for k in range(8) if ap.weights[k] < 1.0] == [5]  # scaled by what it still delivers
        # within one published step (0.1) of the half it delivers: 0.6 is one step, in float 0.6000000000000001
        assert ap.weights[5] == pytest.approx(0.5, abs=DetectorConfig().effectiveness_step + 1e-9)

        assert not ap.inject_fault(5, 3, timeout_s=2.0)  # FAILURE_TYPE 3 (GARBAGE): the plant refuses

        stopped = lambda: np.all(np.abs(rpms(ap)) < 1.0)
        assert not stopped()
        t0 = time.monotonic()
        while not stopped():  # no more commands: the ESCs stop by themselves (200 ms), the rpm decays
            ap.poll(timeout=0.05)
            assert time.monotonic() - t0 < 5.0, rpms(ap)

        assert ap.transport.errors.total == 0
        # multicast looped its own frames back: the bus knew them by their source and dropped them unread
        assert ap.transport.bus.own_datagrams > 0
    finally:
        stop.set()
        plant.join(10.0)
        ap.close()
    assert plant.exitcode == 0
