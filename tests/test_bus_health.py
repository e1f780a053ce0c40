"""The health monitor: its rules on hand-made telemetry (thresholds, hysteresis, time-outs), its
expected thrust against the plant's thruster model, and, on the plant's ThrusterBank behind the
simulated ESC nodes, PPATC-like ±1 chatter (no alarm) against a 50 % loss (flagged in bounded time,
kept in the allocation at its effectiveness, cleared when it recovers)."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest

from autopilot.allocation import ThrustAllocator
from autopilot.vehicle.params import DEFAULT_VEHICLE, ThrusterSpec
from sil_plant.io.escs import plant_escs
from sil_plant.world.thrusters import FaultKind, ThrusterBank, ThrusterFault
from thruster_bus.commander import ThrusterCommander
from thruster_bus.health import (
    DetectorConfig,
    HealthMonitor,
    ThrusterCurve,
    ThrusterHealth,
)
from thruster_bus.messages import EscStatus, NodeHealth, NodeStatus
from thruster_bus.nodes import ESC_STATUS_RATE_HZ

CURVE = ThrusterCurve(time_constant_s=0.0)  # thrust follows the command at once: the rules alone
DATASHEET = ThrusterCurve()  # the 50 ms lag the ThrusterSpec also gives the plant
CFG = DetectorConfig()
DT = 0.0025  # the autopilot's 400 Hz tick
STATUS_PERIOD = 1.0 / ESC_STATUS_RATE_HZ
# A 50 % loss shows in the first Status sampled after its onset: at most one Status period later,
# plus the tick between the ESC's sample and the autopilot's poll. The deficit must then last
# trip_time_s, and is looked at on Status arrivals only: up to one more period.
DETECTION_BOUND_S = CFG.trip_time_s + 2 * STATUS_PERIOD + DT


def status(k: int, share: float, sign: float = 1.0, current_share: float | None = None) -> EscStatus:
    """What a thruster delivering `share` of full thrust reports."""
    c = share if current_share is None else current_share
    return EscStatus(
        k,
        round(math.copysign(CURVE.rpm_full * math.sqrt(share), sign)),
        CURVE.current_idle_A + CURVE.current_full_A * c**1.5,
        16.0,
        290.0,
        0,
    )


def run(
    monitor: HealthMonitor, u: np.ndarray, shares, t0: float, t1: float, dt: float = 0.05
) -> float | None:
    """Command u and report `shares(t)` for thruster 0 every dt; returns when it was first flagged."""
    t = t0
    flagged = None
    while t < t1:
        monitor.on_command(u, t)
        for k in range(monitor.n):
            monitor.on_status(status(k, shares(t) if k == 0 else abs(u[k]), np.sign(u[k]) or 1.0), t)
            monitor.on_node_status(k, NodeStatus(int(t)), t)
        monitor.update(t)
        if flagged is None and monitor.flags(0) & ThrusterHealth.UNDERPERFORMING:
            flagged = t
        t += dt
    return flagged


# --- the rules --------------------------------------------------------------------------------
def test_share_from_telemetry_inverts_the_curve():
    c = ThrusterCurve()
    assert c.share_from_rpm(c.rpm_full * math.sqrt(0.36), 1.0) == pytest.approx(0.36)
    assert c.share_from_rpm(-c.rpm_full, -0.5) == pytest.approx(1.0)
    assert c.share_from_rpm(1000.0, -0.5) == 0.0  # spinning the wrong way delivers nothing useful
    assert c.share_from_current(c.current_idle_A + c.current_full_A * 0.25**1.5) == pytest.approx(0.25)


def test_a_deficit_trips_after_the_hold_time_keeps_the_thruster_at_its_effectiveness_and_clears():
    m = HealthMonitor(2, 0.0, CURVE, CFG)
    u = np.array([0.6, 0.6])
    assert run(m, u, lambda t: 0.6, 0.0, 1.0) is None
    flagged = run(m, u, lambda t: 0.3, 1.0, 2.0)  # half the thrust from t = 1
    assert flagged == pytest.approx(1.0 + CFG.trip_time_s, abs=0.051)
    assert m.flags(0) is ThrusterHealth.UNDERPERFORMING and m.ratio(0) == pytest.approx(0.5, abs=0.01)
    # not dropped: the allocator keeps it at what it delivers (eq. 2's 1 − k), the other at 1
    assert m.weights[0] == pytest.approx(0.5) and m.weights[1] == 1.0
    assert m.effectiveness(0) == pytest.approx(0.5, abs=0.01)
    run(m, u, lambda t: 0.6, 2.0, 2.0 + CFG.clear_time_s - 0.1)
    assert m.flags(0) is ThrusterHealth.UNDERPERFORMING  # not yet
    run(m, u, lambda t: 0.6, 2.0 + CFG.clear_time_s - 0.1, 2.0 + CFG.clear_time_s + 0.1)
    assert m.flags(0) is ThrusterHealth.OK and m.weights[0] == 1.0


def test_the_effectiveness_weight_moves_in_steps_and_not_on_small_changes():
    m = HealthMonitor(1, 0.0, CURVE, CFG)
    u = np.array([0.8])
    run(m, u, lambda t: 0.8, 0.0, 1.0)
    published = []
    wobble = lambda t: 0.8 * (0.5 + 0.03 * math.sin(7.0 * t))
    t = 1.0
    while t < 6.0:
        run(m, u, wobble, t, t + 0.05)
        published.append(float(m.weights[0]))
        t += 0.05
    after_trip = published[int(1.0 / 0.05) :]
    assert set(after_trip) == {0.5}  # one health vector for the allocator, not a drift
    run(m, u, lambda t: 0.8 * 0.3, 6.0, 8.0)  # the loss grows to 70 %
    assert m.weights[0] == pytest.approx(0.3) and m.flags(0) is ThrusterHealth.UNDERPERFORMING
    run(m, u, lambda t: 0.0, 8.0, 10.0)  # nothing delivered, yet the ESC is alive and reporting
    assert m.weights[0] == CFG.min_effectiveness  # still commanded, so still judged
    assert m.effectiveness(0) < 0.01


def test_a_short_dip_or_a_small_loss_is_not_a_failure():
    m = HealthMonitor(1, 0.0, CURVE, CFG)
    u = np.array([0.6])
    dip = lambda t: 0.0 if 1.0 <= t < 1.0 + CFG.trip_time_s - 0.1 else 0.6
    assert run(m, u, dip, 0.0, 3.0) is None
    assert run(m, u, lambda t: 0.6 * 0.75, 3.0, 6.0) is None  # 25 % loss: above the 70 % line
    assert m.weights[0] == 1.0


def test_a_loss_is_flagged_though_most_status_cannot_be_judged():
    """PPATC's commands cross zero several times a second: here 0.2 s at 0.6, then 0.1 s at 0.05
    (too small to judge), over and over, so no 0.3 s of deficits is ever unbroken. Status without
    evidence neither extend nor end a run: the 50 % loss from t = 2 is flagged within the trip
    time plus one unjudged gap, the same pattern healthy before it never is."""
    m = HealthMonitor(1, 0.0, CURVE, CFG)
    flagged = None
    for k in range(80):  # 4 s of Status at 20 Hz
        t = k * STATUS_PERIOD
        u = np.array([0.6 if k % 6 < 4 else 0.05])
        m.on_command(u, t)
        m.on_status(status(0, u[0] * (0.5 if t >= 2.0 else 1.0)), t)
        m.on_node_status(0, NodeStatus(int(t)), t)
        m.update(t)
        if flagged is None and m.flags(0) & ThrusterHealth.UNDERPERFORMING:
            flagged = t
    assert flagged is not None and m.judged[0] < 0.7 * 80  # a third of the Status had no evidence
    assert 2.0 + CFG.trip_time_s <= flagged <= 2.0 + DETECTION_BOUND_S + 2 * STATUS_PERIOD
    assert m.weights[0] == pytest.approx(0.5)


def test_stray_deficits_far_apart_never_make_a_run():
    """One deficit Status now and then, with only unjudged ones between (more than the evidence
    gap apart): each starts a run of one, and nothing is flagged."""
    m = HealthMonitor(1, 0.0, CURVE, CFG)
    every = round((CFG.evidence_gap_s + 0.1) / STATUS_PERIOD)
    for k in range(200):
        t = k * STATUS_PERIOD
        deficit = k % every == 0
        u = np.array([0.6 if deficit else 0.05])
        m.on_command(u, t - CFG.sample_window_s - 1e-3)  # the window holds one command only
        m.on_status(status(0, 0.1 if deficit else 0.05), t)
        m.on_node_status(0, NodeStatus(int(t)), t)
        m.update(t)
    assert m.deficits[0] >= 200 // every - 1 and m.first_flagged_at[0] is None


def test_not_judged_below_the_command_threshold_or_on_a_stale_command():
    m = HealthMonitor(1, 0.0, CURVE, CFG)
    assert run(m, np.array([0.15]), lambda t: 0.0, 0.0, 3.0) is None
    m.on_command(np.array([0.8]), 3.0)
    for k in range(60):  # commands stopped: the ESC has stopped, which is no thruster failure
        t = 3.0 + CFG.command_timeout_s + 0.01 + 0.05 * k
        m.on_status(status(0, 0.0), t)
        m.update(t)
    assert m.flags(0) & ThrusterHealth.UNDERPERFORMING == 0 and math.isnan(m.ratio(0))


def test_one_sensor_alone_raises_no_alarm():
    m = HealthMonitor(1, 0.0, CURVE, CFG)
    u = np.array([0.7])
    t = 0.0
    while t < 3.0:
        m.on_command(u, t)
        st = status(0, 0.7)
        m.on_status(EscStatus(0, 0, st.current_A, 16.0, 290.0, 0), t)  # rpm sensor reads 0, current fine
        m.update(t)
        t += 0.05
    assert m.flags(0) is ThrusterHealth.OK


def test_reverse_thrust_is_judged_as_a_share_of_full_reverse_thrust():
    m = HealthMonitor(1, 0.0, CURVE, CFG)
    u = np.array([-0.6])  # 60 % of full reverse thrust; a healthy thruster reports that share
    assert run(m, u, lambda t: 0.6, 0.0, 2.0) is None
    assert m.ratio(0) == pytest.approx(1.0, abs=0.01)


def test_offline_no_telemetry_and_error_flags_drop_the_thruster():
    m = HealthMonitor(3, 0.0, CURVE, CFG)
    for t in np.arange(0.0, 4.0, 0.05):
        m.on_node_status(0, NodeStatus(int(t)), t)  # 0: NodeStatus but no Status
        m.on_status(status(1, 0.0), t)  # 1: fine
        m.on_node_status(1, NodeStatus(int(t)), t)
        # 2: silent
    m.update(4.0)
    assert m.flags(0) == ThrusterHealth.NO_TELEMETRY
    assert m.flags(1) == ThrusterHealth.OK
    assert m.flags(2) == ThrusterHealth.OFFLINE | ThrusterHealth.NO_TELEMETRY
    m.on_node_status(1, NodeStatus(4, NodeHealth.ERROR), 4.0)
    m.update(4.0)
    assert m.flags(1) == ThrusterHealth.ERROR
    assert list(m.weights) == [0.0, 0.0, 0.0]  # 0 only for these: nothing known, or nothing delivered
    m.on_node_status(1, NodeStatus(4, NodeHealth.WARNING), 4.01)  # a warning is not a failure
    m.update(4.01)
    assert m.flags(1) == ThrusterHealth.OK and m.weights[1] == 1.0


def test_bad_configuration():
    with pytest.raises(ValueError):
        DetectorConfig(min_delivered_ratio=1.2)
    with pytest.raises(ValueError):
        DetectorConfig(trip_time_s=0.0)
    with pytest.raises(ValueError):
        DetectorConfig(min_evidence=0)
    with pytest.raises(ValueError):
        DetectorConfig(sample_window_s=-0.01)
    with pytest.raises(ValueError):
        DetectorConfig(min_effectiveness=0.0)
    with pytest.raises(ValueError):
        ThrusterCurve(rpm_full=-1.0)
    with pytest.raises(ValueError):
        ThrusterCurve(time_constant_s=0.05, time_constant_min_s=0.06)


# --- the expected thrust is the plant's healthy thrust -------------------------------------------
def test_the_expected_thrust_is_the_lagged_asymmetric_thrust_of_the_plant():
    """Random commands with full reversals at 400 Hz: the monitor's y(t) times full forward thrust is
    the ThrusterBank's thrust (first-order lag of the asymmetric map, eq. 2 with K = 0), exactly."""
    spec = ThrusterSpec()
    bank = ThrusterBank(spec, 8)
    m = HealthMonitor(
        8,
        0.0,
        ThrusterCurve(
            time_constant_s=spec.time_constant_s, reverse_ratio=spec.max_reverse_N / spec.max_forward_N
        ),
    )
    rng = np.random.default_rng(3)
    u = np.zeros(8)
    worst = 0.0
    for _k in range(2000):
        u = np.where(rng.random(8) < 0.3, rng.choice([-1.0, 1.0], 8) * rng.uniform(0.2, 1.0, 8), u)
        bank.set_commands(u)
        m.on_command(u, bank.t)
        bank.step(DT, bank.t)
        y = np.array([m.expected(i, bank.t) for i in range(8)])
        worst = max(worst, float(np.abs(y * spec.max_forward_N - bank.thrust_N).max()))
    assert worst < 1e-9 * spec.max_forward_N


# --- on the plant's thrusters behind the simulated ESC nodes -------------------------------------
class Loop:
    """Autopilot tick: send → ESCs take it (and publish Status of t_k) → plant steps → autopilot
    polls, on the bank's simulated time; records what the monitor says every tick."""

    def __init__(self, channel: str) -> None:
        self.bank = ThrusterBank(ThrusterSpec(), 8)
        clock = lambda: self.bank.t
        self.escs = plant_escs(can.Bus(interface="virtual", channel=channel), self.bank)
        self.ap = ThrusterCommander(can.Bus(interface="virtual", channel=channel), clock=clock)
        self.ever_flagged = np.zeros(8, dtype=bool)
        self.lowest_weight = np.ones(8)
        self.judged = np.zeros(8, dtype=int)
        self.k = 0

    def tick(self, u: np.ndarray) -> None:
        self.ap.send(u)
        self.escs.poll()
        self.bank.step(DT, self.bank.t)
        self.ap.poll()
        self.k += 1
        for i in range(8):
            self.ever_flagged[i] |= bool(self.ap.state(i).health & ThrusterHealth.UNDERPERFORMING)
            self.judged[i] += not math.isnan(self.ap.monitor.ratio(i))
        np.minimum(self.lowest_weight, self.ap.weights, out=self.lowest_weight)

    def close(self) -> None:
        self.escs.close()
        self.ap.close()


@pytest.fixture
def loop(request):
    lp = Loop(request.node.name)
    yield lp
    lp.close()


# ±1 square waves at 100 Hz (4 ticks) and 80 Hz (5 ticks) with reverse for `neg` ticks of each
# period: PPATC's chatter. 20 Hz Status samples each at a fixed phase (20 ticks per Status). The
# forward-biased mean thrust of (5, 3) (−0.05 of full forward while the command's mean is −0.2)
# and the ripple of the others are what an instantaneous lagged-command comparison alarmed on.
CHATTER = ((4, 1), (4, 3), (5, 1), (5, 2), (5, 3), (5, 4), (4, 2), (8, 6))


def chatter(k: int, patterns=CHATTER) -> np.ndarray:
    return np.array([-1.0 if k % period < neg else 1.0 for period, neg in patterns])


def test_a_healthy_thruster_under_100_hz_chatter_raises_no_alarm(loop):
    """60 s of ±1 chatter on all eight thrusters (480 thruster-seconds): no flag, full weight."""
    while loop.bank.t < 60.0:
        loop.tick(chatter(loop.k))
    assert not loop.ever_flagged.any() and loop.ap.monitor.deficits.sum() == 0  # not one deficit Status
    assert loop.lowest_weight.min() == 1.0
    # Not vacuous: the chatter with a real mean thrust (either way) was judged at each Status.
    judged_patterns = [0, 1, 2, 3, 5]  # mean thrust 0.56, −0.32, 0.65, 0.30, −0.40 of full forward
    assert (loop.judged[judged_patterns] > 0.9 * 60.0 / DT).all()  # ticks whose latest Status was judged
    # (5, 3) and the symmetric (4, 2) deliver a twentieth and an eighth of full thrust: too little
    # to judge, where a comparison against the lagged command saw a 20 % command deliver a third.
    assert loop.judged[[4, 6]].max() == 0
    assert loop.ap.transport.errors.total == 0 and loop.escs.transport.errors.total == 0


@pytest.mark.parametrize(
    "name, command",
    [
        ("chatter 100 Hz, mean forward", lambda k: chatter(k, ((4, 1),) * 8)),
        ("chatter 100 Hz, mean reverse", lambda k: chatter(k, ((4, 3),) * 8)),
        ("chatter 80 Hz, 60 % forward", lambda k: chatter(k, ((5, 2),) * 8)),
        ("steady forward", lambda k: np.full(8, 0.6)),
        ("steady reverse", lambda k: np.full(8, -0.6)),
    ],
)
def test_a_50_percent_loss_is_flagged_within_the_bound_under_chatter_and_steady(loop, name, command):
    while loop.bank.t < 2.0:
        loop.tick(command(loop.k))
    onset = loop.bank.t
    loop.bank.set_fault(3, ThrusterFault(FaultKind.ABRUPT, onset, loss=0.5))  # eq. (32), T-4
    while loop.bank.t < onset + 2.0:
        loop.tick(command(loop.k))
    detected = loop.ap.monitor.first_flagged_at[3]
    assert detected is not None, name
    assert CFG.trip_time_s <= detected - onset <= DETECTION_BOUND_S, (name, detected - onset)
    assert list(np.flatnonzero(loop.ever_flagged)) == [3]
    # kept in the allocation at what it still gives, never dropped
    assert loop.ap.weights[3] == pytest.approx(0.5, abs=0.1 + 1e-9) and loop.lowest_weight[3] > 0.0
    assert loop.ap.monitor.effectiveness(3) == pytest.approx(0.5, abs=0.1)


def test_a_partly_failed_thruster_stays_commanded_and_judged_and_clears_when_it_recovers(loop):
    """Closed loop through the allocator: a constant demand, the weights the bus reports as the
    allocator's health. T-1 loses half its thrust, keeps its share of the command (≥ the judging
    threshold), so it is judged all along; the delivered thrust meets the demand again once the
    allocator has its effectiveness; the fault cleared, it is OK and at full weight again."""
    allocator = ThrustAllocator.for_vehicle(DEFAULT_VEHICLE)
    B0 = allocator.B0
    tau = np.array([60.0, 10.0, 90.0, 2.0, -3.0, 5.0])

    def command() -> np.ndarray:
        w = loop.ap.weights
        return allocator.allocate(tau, w if w.any() else None).commands

    while loop.bank.t < 2.0:
        loop.tick(command())
    assert np.abs(B0 @ loop.bank.thrust_N - tau).max() < 0.01 * np.abs(tau).max()
    onset = loop.bank.t
    loop.bank.set_fault(0, ThrusterFault(FaultKind.ABRUPT, onset, loss=0.5))
    judged_before = loop.judged[0]
    while loop.bank.t < onset + 3.0:
        loop.tick(command())
    assert onset < loop.ap.monitor.first_flagged_at[0] <= onset + DETECTION_BOUND_S
    assert loop.ap.state(0).health == ThrusterHealth.UNDERPERFORMING
    assert loop.ap.weights[0] == pytest.approx(0.5, abs=0.1 + 1e-9)
    assert abs(loop.bank.commands[0]) >= CFG.command_threshold
    assert loop.judged[0] - judged_before >= 0.9 * 3.0 / DT  # judged at every tick's latest Status
    # the allocator makes up for the loss: the delivered force is the demand again (within the
    # effectiveness estimate's step), where a healthy-taken T-1 would leave ~half its thrust out
    err = np.abs(B0 @ loop.bank.thrust_N - tau).max()
    assert err < 0.1 * abs(loop.bank.thrust_N[0]) + 0.01 * np.abs(tau).max()
    loop.bank.clear_fault(0)
    cleared = loop.bank.t
    while loop.ap.state(0).health != ThrusterHealth.OK and loop.bank.t < cleared + 2 * CFG.clear_time_s:
        loop.tick(command())
    assert loop.ap.state(0).health == ThrusterHealth.OK
    assert cleared + CFG.clear_time_s <= loop.bank.t <= cleared + CFG.clear_time_s + DETECTION_BOUND_S
    loop.tick(command())
    assert loop.ap.weights[0] == 1.0
    assert list(np.flatnonzero(loop.ever_flagged)) == [0]


def _chattering_bank(
    config: DetectorConfig,
    lag_ticks: int,
    seconds: float,
    loss: float = 0.0,
    curve: ThrusterCurve = DATASHEET,
    plant_lag_s: float | None = None,
    command=chatter,
) -> HealthMonitor:
    """The plant's bank (its lag `plant_lag_s`, default the ThrusterSpec's) under `command(k)` at
    400 Hz, each thruster's telemetry sampled at 20 Hz and handed to the monitor `lag_ticks` later
    (bus delay, plant step); a loss on T-1 from t = 1 s."""
    bank = ThrusterBank(ThrusterSpec(), 8, time_constant_s=plant_lag_s)
    m = HealthMonitor(8, 0.0, curve, config)
    queue: list[tuple[int, EscStatus]] = []
    for k in range(round(seconds / DT)):
        if k == round(1.0 / DT) and loss:
            bank.set_fault(0, ThrusterFault(FaultKind.ABRUPT, bank.t, loss=loss))
        if k % round(STATUS_PERIOD / DT) == 0:
            for i in range(8):
                tm = bank.telemetry(i)
                queue.append((k + lag_ticks, EscStatus(i, round(tm.rpm), tm.current_A, 16.0, 290.0, 0)))
        while queue and queue[0][0] <= k:
            m.on_status(queue.pop(0)[1], bank.t)
        u = command(k)
        bank.set_commands(u)
        m.on_command(u, bank.t)
        bank.step(DT, bank.t)
        m.update(bank.t)
    return m


@pytest.mark.parametrize("lag_ticks", [0, 1, 2, 3, 4])
def test_a_status_sampled_at_any_phase_of_the_chatter_gives_no_deficit(lag_ticks: int):
    """A healthy bank under chatter, its Status up to the sample window (10 ms) old on arrival: not
    one Status in 20 s is judged a deficit; a 50 % loss on T-1 is, and is flagged in the bound."""
    healthy = _chattering_bank(CFG, lag_ticks, 20.0)
    assert healthy.deficits.tolist() == [0] * 8 and healthy.first_flagged_at == [None] * 8
    failed = _chattering_bank(CFG, lag_ticks, 3.0, loss=0.5)
    assert failed.first_flagged_at[0] is not None
    assert 1.0 + CFG.trip_time_s <= failed.first_flagged_at[0] <= 1.0 + DETECTION_BOUND_S + lag_ticks * DT
    assert failed.first_flagged_at[1:] == [None] * 7 and failed.deficits[1:].tolist() == [0] * 7


def test_an_instantaneous_comparison_is_fooled_by_the_phase():
    """The same chatter judged against the expected thrust at the arrival instant alone
    (sample_window_s = 0): once Status arrive 5-7.5 ms after their sample, healthy thrusters give
    deficit Status, at the chatter's fixed phase."""
    instant = DetectorConfig(sample_window_s=0.0)
    assert sum(int(_chattering_bank(instant, lag, 20.0).deficits.sum()) for lag in (2, 3)) > 0


def two_level_chatter(k: int) -> np.ndarray:
    """Chatter between two thrusts of one sign (0.9/0.3 forward, −0.9/−0.3 reverse), 80 Hz, each
    thruster its own duty: what a saturating robust term does on a loaded thruster."""
    duty = np.array([1, 2, 3, 4, 1, 2, 3, 4])
    high = (k % 5) < duty
    sign = np.where(np.arange(8) < 4, 1.0, -1.0)
    return sign * np.where(high, 0.9, 0.3)


def test_a_thruster_faster_than_its_model_is_judged_by_the_range_of_lags():
    """An instantaneous plant (the SIL worlds' thruster_time_constant_s = 0, the paper's τ = B0 u)
    judged with a 50 ms lag model: at the chatter's low phase it delivers the low thrust at once
    while the model still expects the mean, so healthy thrusters give deficit Status. With the lag
    known only to be within [0, 50 ms] (time_constant_min_s = 0), not one; a 50 % loss under a
    steady command is still flagged within the bound, and its effectiveness learnt."""
    wrong = _chattering_bank(CFG, 1, 20.0, plant_lag_s=0.0, command=two_level_chatter)
    assert wrong.deficits.sum() > 100 and any(f is not None for f in wrong.first_flagged_at)
    either = ThrusterCurve(time_constant_min_s=0.0)
    healthy = _chattering_bank(CFG, 1, 20.0, curve=either, plant_lag_s=0.0, command=two_level_chatter)
    assert healthy.deficits.tolist() == [0] * 8 and healthy.first_flagged_at == [None] * 8
    assert healthy.judged.min() > 0.9 * 20.0 * ESC_STATUS_RATE_HZ  # judged all along, never a deficit
    for plant_lag_s in (0.0, None):  # instantaneous, and the 50 ms of the model
        failed = _chattering_bank(CFG, 1, 3.0, 0.5, either, plant_lag_s, lambda k: np.full(8, 0.6))
        assert 1.0 + CFG.trip_time_s <= failed.first_flagged_at[0] <= 1.0 + DETECTION_BOUND_S + DT
        assert failed.weights[0] == pytest.approx(0.5) and failed.first_flagged_at[1:] == [None] * 7
