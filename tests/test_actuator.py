"""The loop taken into the control design (autopilot/control/actuator.py): the gain bound (L3)
against the roots of the delayed loop, the lag inversion (L1)-(L2) against the plant's own
thrusters, and the anti-windup of PPATC's rule (vii) driven into saturation."""

from __future__ import annotations

import numpy as np
import pytest

from autopilot.control import PPATC, LoopSpec, PPATCGains, Reference, VehicleState
from autopilot.control.actuator import LagCompensator, loop_gain_limit
from autopilot.vehicle.model import VehicleModel
from autopilot.vehicle.params import DEFAULT_VEHICLE
from sil_plant.world.thrusters import ThrusterBank

NOMINAL = VehicleModel(DEFAULT_VEHICLE)


def _spectral_radius(kappa: float, d: int) -> float:
    """Largest root modulus of z^(d+1) − z^d + κ (the loop s[k+1] = s[k] − κ s[k−d])."""
    coeffs = np.zeros(d + 2)
    coeffs[0], coeffs[1] = 1.0, -1.0
    coeffs[-1] += kappa
    return float(np.abs(np.roots(coeffs)).max())


@pytest.mark.parametrize("d", range(7))
def test_the_bound_L3_is_where_the_delayed_loop_loses_stability(d: int) -> None:
    kappa_max = loop_gain_limit(d, 0.999999) / 0.999999
    assert _spectral_radius(0.99 * kappa_max, d) < 1.0 < _spectral_radius(1.01 * kappa_max, d)
    assert loop_gain_limit(d) == pytest.approx(0.5 * kappa_max)  # the default: gain margin 2


def test_with_no_delay_the_rule_is_the_zero_order_hold_gain_it_was() -> None:
    assert loop_gain_limit(0) == pytest.approx(1.0)
    assert loop_gain_limit(1) == pytest.approx(0.5) and loop_gain_limit(2) == pytest.approx(
        0.309017, abs=1e-6
    )
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError):
            loop_gain_limit(bad)  # type: ignore[arg-type]


def test_the_inverted_lag_lands_the_wanted_thrust_one_sample_later_on_the_plants_thrusters() -> None:
    spec = DEFAULT_VEHICLE.thruster
    bank = ThrusterBank(spec, n=6)  # six thrusters standing for six DOFs of force, T200 lag 50 ms
    comp = LagCompensator(spec.time_constant_s)
    dt = 1.0 / 400.0
    t = np.arange(200) * dt
    phase = np.arange(6)[None, :]
    wanted = 25.0 + 10.0 * np.sin(2.0 * np.pi * t[:, None] + phase)  # 15..35 N: forward, unsaturated
    bank.set_commands(wanted[0] / spec.max_forward_N)
    for k in range(800):  # settle on the first value (16 time constants)
        bank.step(dt, k * dt)
    comp.reset(bank.thrust_N)
    wanted = wanted[1:]
    for k in range(199):
        demand = comp.demand(wanted[k], dt)
        bank.set_commands(demand / spec.max_forward_N)
        comp.actuated(spec.thrust_N(bank.commands))  # what was achieved (nothing saturated here)
        assert not comp.saturated.any()
        bank.step(dt, k * dt)
        np.testing.assert_allclose(bank.thrust_N, wanted[k], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(comp.tau_delivered, bank.thrust_N, rtol=1e-9, atol=1e-9)


def test_without_the_inversion_the_same_demand_lands_late() -> None:
    spec = DEFAULT_VEHICLE.thruster
    bank = ThrusterBank(spec, n=6)
    bank.set_commands(np.full(6, 20.0 / spec.max_forward_N))
    bank.step(1.0 / 400.0, 0.0)
    assert bank.thrust_N[0] < 0.1 * 20.0  # a step asked for directly: under 5 % of it after a sample


def test_a_shortfall_of_the_achieved_force_marks_that_dof_saturated() -> None:
    comp = LagCompensator(0.05)
    demand = comp.demand(np.array([10.0, 0.0, 0.0, 0.0, 0.0, 0.0]), 0.0025)
    achieved = demand.copy()
    achieved[0] *= 0.3
    comp.actuated(achieved)
    assert comp.saturated.tolist() == [True, False, False, False, False, False]
    comp.actuated(comp.demand(np.zeros(6), 0.0025))
    assert not comp.saturated.any()


def test_no_lag_passes_the_demand_through() -> None:
    comp = LagCompensator(0.0)
    tau = np.arange(6.0)
    assert np.array_equal(comp.demand(tau, 0.0025), tau) and comp.delay_ticks(0.0025) == 0


def _saturated_run(anti_windup: bool, achieved_share: np.ndarray, ticks: int = 800) -> PPATC:
    """PPATC held 1 cm off a hold reference while the thrusters give only `achieved_share` of
    each DOF's demand: the error cannot be removed, as under saturation."""
    ctl = PPATC(NOMINAL, PPATCGains(anti_windup=anti_windup), loop=LoopSpec(actuator_lag_s=0.05))
    z = np.zeros(6)
    ref = Reference(z, z, z)
    state = VehicleState(0.0, np.full(6, 0.01), z)
    ctl.reset(state, ref)
    for k in range(ticks):
        out = ctl.update(VehicleState(k * 0.0025, state.eta, z), ref, 0.0025)
        ctl.actuated(achieved_share * out.tau)
    return ctl


def test_adaptation_does_not_wind_up_while_the_thrusters_are_saturated() -> None:
    none = np.zeros(6)
    held = _saturated_run(True, none)
    wound = _saturated_run(False, none)
    assert (
        held.rbf.norm < 0.01 * wound.rbf.norm and held.mu_hat < 0.01 * wound.mu_hat
    )  # only the first sample adapted
    assert wound.rbf.norm > 0.03 and wound.mu_hat > 0.03  # the same run without rule (vii) winds up (2 s)


def test_only_the_saturated_dofs_stop_adapting() -> None:
    share = np.array([0.0, 1.0, 1.0, 1.0, 1.0, 1.0])  # surge saturated, the rest achieved
    ctl = _saturated_run(True, share, ticks=200)
    w = ctl.rbf.weights
    assert np.abs(w[:, 0]).max() < 0.01 * np.abs(w[:, 1:]).max()  # surge: only its first sample


def test_a_bounded_gain_shortens_the_lag_to_t_d_and_counts_it_as_delay() -> None:
    spec = DEFAULT_VEHICLE.thruster
    dt = 1.0 / 400.0
    comp = LagCompensator(spec.time_constant_s, gain_max=4.0)
    bank = ThrusterBank(spec, n=6)
    alpha = np.exp(-dt / spec.time_constant_s)
    beta = 1.0 - 4.0 * (1.0 - alpha)
    step = np.full(6, 10.0)  # asks 4 × 10 = 40 N at first: inside the T200's 65.7 N
    for k in range(40):
        bank.set_commands(comp.demand(step, dt) / spec.max_forward_N)
        comp.actuated(spec.thrust_N(bank.commands))
        bank.step(dt, k * dt)
        np.testing.assert_allclose(bank.thrust_N, 10.0 * (1.0 - beta ** (k + 1)), rtol=1e-9)  # lag T_d
    t_d = -dt / np.log(beta)
    assert t_d == pytest.approx(0.0115, abs=5e-4) and comp.delay_ticks(dt) == 1 + round(t_d / dt)
    assert LagCompensator(0.05, gain_max=1.0).demand(step, dt).tolist() == step.tolist()  # G = 1: none
    with pytest.raises(ValueError):
        LagCompensator(0.05, gain_max=0.5)
