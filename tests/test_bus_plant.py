"""The bus against the plant's real ThrusterBank: faults injected over GetSet and detected from
the ESCs' Status; a healthy bank under hard manoeuvres raises no alarm; the 200 ms stop.

Everything runs in one process on a virtual bus and on the bank's simulated clock, so the
detection times are exact functions of the configuration, checked against their analytic values.
"""

from __future__ import annotations

import math

import can
import numpy as np
import pytest

from autopilot.vehicle.params import ThrusterSpec
from sil_plant.io.escs import plant_escs
from sil_plant.world.thrusters import FaultKind, ThrusterBank
from thruster_bus.commander import ThrusterCommander
from thruster_bus.health import DetectorConfig, ThrusterHealth
from thruster_bus.nodes import ESC_COMMAND_TIMEOUT_S, ESC_STATUS_RATE_HZ

DT = 0.0025  # the autopilot's 400 Hz tick
CFG = DetectorConfig()
STATUS_PERIOD = 1.0 / ESC_STATUS_RATE_HZ


class Loop:
    """Autopilot tick: send → ESCs take it → plant steps → autopilot polls, on the bank's time."""

    def __init__(self, channel: str) -> None:
        self.bank = ThrusterBank(ThrusterSpec(), 8)
        clock = lambda: self.bank.t
        self.escs = plant_escs(can.Bus(interface="virtual", channel=channel), self.bank)
        self.ap = ThrusterCommander(can.Bus(interface="virtual", channel=channel), clock=clock)
        self.ever_flagged = np.zeros(8, dtype=bool)

    def tick(self, u: np.ndarray | None) -> None:
        if u is not None:
            self.ap.send(u)
        self.escs.poll()
        self.bank.step(DT, self.bank.t)
        self.ap.poll()
        self.ever_flagged |= [
            bool(self.ap.state(k).health & ThrusterHealth.UNDERPERFORMING) for k in range(8)
        ]

    def run_until(self, t_end: float, command) -> None:
        while self.bank.t < t_end - 1e-9:
            self.tick(command(self.bank.t))

    def inject(self, esc: int, kind: FaultKind, command, **shape) -> float:
        """Inject over the bus while flying; returns the fault's onset (plant time)."""
        job = self.ap.start_fault_injection(esc, int(kind), **shape)
        while not job.done:
            self.tick(command(self.bank.t))
        assert job.confirmed, job.state
        fault = self.bank.fault(esc)
        assert fault is not None and fault.kind is kind
        return fault.onset_s

    def close(self) -> None:
        self.escs.close()
        self.ap.close()


@pytest.fixture
def loop(request):
    lp = Loop(request.node.name)
    yield lp
    lp.close()


def cruise(t: float) -> np.ndarray:
    """A moderate manoeuvre: every thruster between 0.3 and 0.7 of full thrust, forward or reverse."""
    k = np.arange(8)
    return np.where(k % 2 == 0, 1.0, -1.0) * (0.5 + 0.2 * np.sin(2 * math.pi * 0.3 * t + k))


def test_abrupt_partial_loss_is_flagged_within_the_hold_time(loop):
    loop.run_until(2.0, cruise)
    onset = loop.inject(2, FaultKind.ABRUPT, cruise, loss=0.5)  # eq. (32): half the thrust of T-3
    loop.run_until(onset + 1.5, cruise)
    detected = loop.ap.monitor.first_flagged_at[2]
    assert detected is not None
    # the deficit shows in the first Status after onset; the flag needs trip_time_s of it
    assert CFG.trip_time_s <= detected - onset <= CFG.trip_time_s + 2 * STATUS_PERIOD + DT
    assert loop.ap.state(2).health == ThrusterHealth.UNDERPERFORMING
    assert loop.ap.state(2).delivered_ratio == pytest.approx(0.5, abs=0.02)
    assert loop.ap.weights[2] == pytest.approx(0.5)  # kept in the allocation at its effectiveness
    assert list(np.flatnonzero(loop.ever_flagged)) == [2]  # no other thruster was ever flagged


def test_incipient_loss_is_flagged_when_it_crosses_the_line(loop):
    loop.run_until(1.0, cruise)
    onset = loop.inject(5, FaultKind.INCIPIENT, cruise, loss=0.5, tau_s=5.0)  # eq. (33)
    loop.run_until(onset + 7.0, cruise)
    # delivered/expected = 1 − k(t) = 1 − 0.5(1 − e^{−t/5}) falls below 0.7 at t* = 5 ln(0.5/0.2)
    t_cross = 5.0 * math.log(0.5 / (0.5 - (1 - CFG.min_delivered_ratio)))
    detected = loop.ap.monitor.first_flagged_at[5] - onset
    assert (
        t_cross + CFG.trip_time_s - STATUS_PERIOD <= detected <= t_cross + CFG.trip_time_s + 2 * STATUS_PERIOD
    )
    assert list(np.flatnonzero(loop.ever_flagged)) == [5]


def test_total_loss_and_intermittent_stay_flagged_and_clearing_restores(loop):
    loop.run_until(0.5, cruise)
    loop.inject(0, FaultKind.OFF, cruise)
    loop.inject(7, FaultKind.INTERMITTENT, cruise, period_s=2.0, duty=0.5)
    loop.run_until(1.5, cruise)
    assert loop.ever_flagged[0] and loop.ever_flagged[7]
    assert loop.ap.weights[0] == CFG.min_effectiveness  # nothing delivered, the ESC alive: the floor
    flagged_7 = []
    while loop.bank.t < 7.5:
        loop.tick(cruise(loop.bank.t))
        flagged_7.append(bool(loop.ap.state(7).health & ThrusterHealth.UNDERPERFORMING))
    assert all(flagged_7)  # healthy half-periods (1 s) are shorter than clear_time_s (2 s)
    job = loop.ap.start_fault_injection(0, 0)  # clear T-1
    while not job.done:
        loop.tick(cruise(loop.bank.t))
    assert job.confirmed and loop.bank.fault(0) is None
    loop.run_until(loop.bank.t + CFG.clear_time_s + 0.2, cruise)
    assert loop.ap.weights[0] == 1.0 and loop.ap.state(7).health == ThrusterHealth.UNDERPERFORMING


def test_a_healthy_bank_under_hard_manoeuvres_raises_no_alarm(loop):
    """Full-thrust reversals every 0.1-0.5 s, random steps in between, 40 s: no false alarm."""
    rng = np.random.default_rng(7)
    u = np.ones(8)
    next_change = np.zeros(8)
    ratios = []
    while loop.bank.t < 40.0:
        t = loop.bank.t
        due = t >= next_change
        if due.any():
            reverse = rng.random(8) < 0.6
            u = np.where(due & reverse, -np.sign(u) * 1.0, np.where(due, rng.uniform(-1, 1, 8), u))
            next_change = np.where(due, t + rng.uniform(0.1, 0.5, 8), next_change)
        loop.tick(u)
        ratios.append(loop.ap.monitor.ratio(1))
    assert not loop.ever_flagged.any()
    r = np.array(ratios)
    assert np.count_nonzero(~np.isnan(r)) > 100
    # The expected thrust is the lagged asymmetric thrust the plant delivers, taken over the Status'
    # sample window: reversals no longer dip below the line, and no Status is judged a deficit.
    assert np.nanmin(r) > CFG.min_delivered_ratio
    assert loop.ap.monitor.deficits.sum() == 0
    assert loop.ap.transport.errors.total == 0 and loop.escs.transport.errors.total == 0


def test_the_bank_stops_200_ms_after_the_last_command(loop):
    loop.run_until(1.0, lambda t: np.full(8, 0.8))
    last = loop.bank.t
    while loop.bank.commands.any():
        loop.tick(None)
    assert ESC_COMMAND_TIMEOUT_S <= loop.bank.t - last <= ESC_COMMAND_TIMEOUT_S + DT + 1e-9
    loop.run_until(loop.bank.t + 10 * ThrusterSpec().time_constant_s, lambda t: None)
    assert np.all(np.abs(loop.bank.thrust_N) < 1e-3 * ThrusterSpec().max_forward_N)  # e^{-10}: stopped
