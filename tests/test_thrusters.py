"""Thrusters: first-order response, asymmetric saturation, faults of eqs. (32)/(33), ESC telemetry."""

import math

import numpy as np
import pytest

from autopilot.vehicle.params import DEFAULT_VEHICLE
from obfn_protocol.dialect import obfn as mavlink
from sil_plant.world.thrusters import MAX_RPM, FaultKind, ThrusterBank, ThrusterFault

SPEC = DEFAULT_VEHICLE.thruster
U = np.array([0.6, -0.4, 0.3, -0.8, 1.0, -1.0, 0.2, 0.5])


def _run(bank: ThrusterBank, dt: float, t_end: float):
    """Step to t_end; yield (t, delivered thrust) after every step."""
    for k in range(round(t_end / dt)):
        bank.step(dt, k * dt)
        yield bank.t, bank.thrust_N


def test_fault_kinds_are_mavlink_failure_types():
    assert FaultKind.NONE == mavlink.FAILURE_TYPE_OK
    assert FaultKind.OFF == mavlink.FAILURE_TYPE_OFF
    assert FaultKind.STUCK == mavlink.FAILURE_TYPE_STUCK
    assert FaultKind.ABRUPT == mavlink.FAILURE_TYPE_WRONG
    assert FaultKind.INCIPIENT == mavlink.FAILURE_TYPE_SLOW
    assert FaultKind.INTERMITTENT == mavlink.FAILURE_TYPE_INTERMITTENT


def test_asymmetric_saturation_and_clipping():
    bank = ThrusterBank(SPEC, time_constant_s=0.0)
    bank.set_commands(np.array([1.0, -1.0, 2.0, -3.0, 0.5, -0.5, 0.0, 1e-3]))
    t = bank.thrust_N
    assert t[0] == t[2] == SPEC.max_forward_N == pytest.approx(6.7 * 9.80665, abs=0.01)  # T200 @ 20 V forward
    assert (
        t[1] == t[3] == -SPEC.max_reverse_N == pytest.approx(-5.05 * 9.80665, abs=0.01)
    )  # T200 @ 20 V reverse
    assert t[4] == 0.5 * SPEC.max_forward_N and t[5] == -0.5 * SPEC.max_reverse_N and t[6] == 0.0


def test_non_finite_commands_are_zeroed_and_counted():
    bank = ThrusterBank(SPEC, time_constant_s=0.0)
    bank.set_commands(np.array([np.nan, 0.5, np.inf, -np.inf, 0, 0, 0, 0]))
    assert bank.rejected_commands == 3
    assert np.array_equal(bank.commands, [0, 0.5, 0, 0, 0, 0, 0, 0])
    with pytest.raises(ValueError):
        bank.set_commands(np.zeros(7))


@pytest.mark.parametrize("dt", [0.001, 0.013])
def test_first_order_response_is_exact_at_any_step(dt):
    tc = 0.05
    bank = ThrusterBank(SPEC, time_constant_s=tc)
    bank.set_commands(U)
    target = SPEC.thrust_N(U)
    for t, thrust in _run(bank, dt, 0.3):
        assert np.allclose(thrust, target * (1 - math.exp(-t / tc)), rtol=1e-12, atol=1e-12)


def test_step_mean_is_the_exact_average_of_the_lag():
    tc, dt = 0.05, 0.02
    bank = ThrusterBank(SPEC, time_constant_s=tc)
    bank.set_commands(U)
    mean = bank.step(dt, 0.0)
    exact = SPEC.thrust_N(U) * (1 - tc / dt * (1 - math.exp(-dt / tc)))  # (1/h)∫₀ʰ T*(1 − e^{−s/τ}) ds
    assert np.allclose(mean, exact, rtol=1e-12)


@pytest.mark.parametrize(
    "fault, k",
    [
        (ThrusterFault(FaultKind.ABRUPT, onset_s=30.0), lambda t: 0.5 if t >= 30.0 else 0.0),  # eq. (32)
        (
            ThrusterFault(FaultKind.INCIPIENT, onset_s=15.0),  # eq. (33)
            lambda t: 0.5 * (1 - math.exp(-(t - 15.0) / 5.0)) if t >= 15.0 else 0.0,
        ),
        (ThrusterFault(FaultKind.OFF, onset_s=12.34), lambda t: 1.0 if t >= 12.34 else 0.0),
    ],
)
def test_faulty_thruster_follows_the_fault_law_exactly_and_the_others_are_untouched(fault, k):
    bank = ThrusterBank(SPEC, time_constant_s=0.0)
    bank.set_commands(U)
    bank.set_fault(0, fault)
    target = SPEC.thrust_N(U)
    checked = 0
    for t, thrust in _run(bank, 0.01, 60.0):
        assert thrust[0] == pytest.approx((1 - k(t)) * target[0], rel=1e-12, abs=1e-12)
        assert np.array_equal(thrust[1:], target[1:])
        assert bank.effectiveness(t)[0] == pytest.approx(1 - k(t), abs=1e-12)
        checked += 1
    assert checked == 6000 and bank.thrust_N[0] < target[0]


def test_stuck_thruster_holds_its_output_at_the_onset_instant():
    tc, onset = 0.05, 0.0237  # onset inside a step
    bank = ThrusterBank(SPEC, time_constant_s=tc)
    bank.set_commands(U)
    bank.set_fault(2, ThrusterFault(FaultKind.STUCK, onset_s=onset))
    frozen = SPEC.thrust_N(U)[2] * (1 - math.exp(-onset / tc))
    gen = _run(bank, 0.01, 1.0)
    for t, thrust in gen:
        if t > 0.5:
            bank.set_commands(-U)  # new commands move the others, not the stuck one
        if t >= onset:
            assert thrust[2] == pytest.approx(frozen, rel=1e-12)
    assert bank.thrust_N[3] > 0 > bank.thrust_N[0]  # the others followed −U
    assert bank.effectiveness(1.0)[2] == 0.0


def test_stuck_fault_set_after_its_onset_holds_the_last_output():
    bank = ThrusterBank(SPEC, time_constant_s=0.0)
    bank.set_commands(U)
    bank.step(0.1, 0.0)
    bank.set_fault(1, ThrusterFault(FaultKind.STUCK, onset_s=0.0))
    bank.set_commands(np.zeros(8))
    bank.step(0.1, 0.1)
    assert bank.thrust_N[1] == SPEC.thrust_N(U)[1] and not bank.thrust_N[[0, 2, 3]].any()


def test_intermittent_fault_drops_out_for_its_duty_share_of_each_period():
    fault = ThrusterFault(FaultKind.INTERMITTENT, onset_s=1.0, period_s=2.0, duty=0.25)
    bank = ThrusterBank(SPEC, time_constant_s=0.0)
    bank.set_commands(U)
    bank.set_fault(7, fault)
    off = [t for t, thrust in _run(bank, 0.01, 9.0) if thrust[7] == 0.0]
    for t in off:
        assert t >= 1.0 and math.fmod(t - 1.0, 2.0) < 0.5 + 1e-9
    assert len(off) == pytest.approx(4 * 50, abs=4)  # 0.5 s of every 2 s, four periods


def test_clear_fault_restores_full_thrust():
    bank = ThrusterBank(SPEC, time_constant_s=0.0)
    bank.set_commands(U)
    bank.set_fault(4, ThrusterFault(FaultKind.OFF, onset_s=0.0))
    bank.step(0.01, 0.0)
    assert bank.thrust_N[4] == 0.0
    bank.clear_fault(4)
    assert bank.thrust_N[4] == SPEC.thrust_N(U)[4] and bank.fault(4) is None


def test_telemetry_reflects_delivered_thrust():
    bank = ThrusterBank(SPEC, time_constant_s=0.0)
    bank.set_commands(np.array([1.0, -1.0, 0.0, 0.25, 1.0, 0, 0, 0]))
    bank.set_fault(4, ThrusterFault(FaultKind.ABRUPT, onset_s=0.0, loss=0.5))
    full_fwd, full_rev, idle, quarter, half_lost = (bank.telemetry(i) for i in range(5))
    assert full_fwd.rpm == pytest.approx(MAX_RPM) and full_rev.rpm == pytest.approx(-MAX_RPM)
    assert full_fwd.current_A == pytest.approx(24.1) and full_fwd.power_pct == pytest.approx(100.0)
    assert idle.rpm == 0.0 and idle.current_A < 0.5 and idle.voltage_V == SPEC.supply_voltage_V
    assert quarter.rpm == pytest.approx(MAX_RPM * 0.5)  # rpm ∝ √thrust
    assert half_lost.rpm == pytest.approx(MAX_RPM * math.sqrt(0.5))  # the fault shows in the ESC
    assert idle.temperature_C < quarter.temperature_C < full_fwd.temperature_C


@pytest.mark.parametrize(
    "kwargs",
    [
        {"kind": 3},
        {"onset_s": float("nan")},
        {"loss": 1.5},
        {"loss": -0.1},
        {"tau_s": 0.0},
        {"period_s": -1.0},
        {"duty": 2.0},
    ],
)
def test_bad_fault_is_refused(kwargs):
    args = {"kind": FaultKind.ABRUPT, "onset_s": 1.0} | kwargs
    with pytest.raises(ValueError):
        ThrusterFault(**args)


def test_bad_index_and_time_constant_are_refused():
    bank = ThrusterBank(SPEC)
    fault = ThrusterFault(FaultKind.OFF, 0.0)
    for index in (-1, 8, 1.0, True):
        with pytest.raises(ValueError):
            bank.set_fault(index, fault)
        with pytest.raises(ValueError):
            bank.telemetry(index)
    with pytest.raises(ValueError):
        ThrusterBank(SPEC, time_constant_s=-0.1)
    with pytest.raises(ValueError):
        bank.step(0.0, 0.0)
