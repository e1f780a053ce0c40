"""The campaign's loop, ablation and yardstick (issue 16): lag and delay reach the plant and the
controller, the ablation switches reach PPATC, every run carries the yardstick's fields. Short runs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from autopilot.control import ControllerKind, PIDGains, PPATCGains
from ground_tools.yardstick import DeclaredFunnel
from sil_plant import sil_cli
from sil_plant.experiments import campaign, paper_cli
from sil_plant.experiments.campaign import (
    LOOPS,
    PLANT_DEFAULT_LAG_S,
    PaperCase,
    RunSpec,
    declared_funnel,
    fly,
)

A, P = PaperCase.ABRUPT, ControllerKind.PPATC


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(lag_s=-0.01), "lag_s"),
        (dict(lag_s=float("nan")), "lag_s"),
        (dict(delay_ticks=-1), "delay_ticks"),
        (dict(delay_ticks=1.5), "delay_ticks"),
        (dict(delay_ticks=True), "delay_ticks"),
        (dict(ablate="mu"), "ablate"),
        (dict(rho_inf=0.0), "rho_inf"),
        (dict(rho_inf=(0.01, 0.02)), "rho_inf"),
        (dict(sensors="noisy"), "sensors"),
        (dict(sensors="default", delay_ticks=1), "delay_ticks"),
        (dict(pid_tuning="matched"), "PID tuning"),
    ],
)
def test_runspec_refuses_bad_loop_fields(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        RunSpec(A, P, **kwargs)
    with pytest.raises(ValueError, match="ablation is of PPATC"):
        RunSpec(A, ControllerKind.ATC, ablate="robust")


def test_labels_and_loops() -> None:
    assert LOOPS["ideal"].lag_s == 0.0 and LOOPS["ideal"].delay_ticks == 0
    assert LOOPS["realistic"].lag_s == PLANT_DEFAULT_LAG_S == 0.05 and LOOPS["realistic"].delay_ticks == 1
    assert RunSpec(A, P).loop == "ideal" and RunSpec(A, P, lag_s=0.05, delay_ticks=1).loop == "realistic"
    assert RunSpec(A, P, lag_s=0.025).loop == "custom"
    for label in campaign.CONTROLLER_LABELS:
        assert RunSpec.for_label(label, A).label == label
    assert RunSpec.for_label("PPATC-no-rbf", A).ablate == "rbf"


def _spy(monkeypatch) -> dict:
    seen: dict = {"states": [], "gains": None, "plant": None}
    real_make, real_plant = campaign.make_controller, campaign.Plant

    def make(kind, model, gains=None, loop=None):
        seen["gains"], seen["loop"] = gains, loop
        ctl = real_make(kind, model, gains, loop)
        update = ctl.update

        def spy_update(state, ref, dt):
            seen["states"].append(state.eta.copy())
            return update(state, ref, dt)

        ctl.update = spy_update
        return ctl

    def plant(config):
        seen["plant"] = p = real_plant(config)
        seen["plant0_eta_dot"] = p.truth().eta_dot.copy()
        return p

    monkeypatch.setattr(campaign, "make_controller", make)
    monkeypatch.setattr(campaign, "Plant", plant)
    return seen


def test_the_controller_sees_the_state_of_delay_ticks_ago(monkeypatch) -> None:
    seen = _spy(monkeypatch)
    f = fly(RunSpec(A, P, duration_s=0.5, delay_ticks=3))
    states = np.array(seen["states"])
    np.testing.assert_array_equal(states[3:], f.record.eta[:-3])  # tick i sees tick i − 3
    eta0, eta_dot0 = f.record.eta[0], seen["plant0_eta_dot"]
    back = np.array([3, 2, 1])[:, None] * (1.0 / 400.0)
    np.testing.assert_allclose(
        states[:3], eta0 - back * eta_dot0, rtol=0, atol=1e-12
    )  # on its glide before t = 0
    assert seen["loop"].state_delay_ticks == 3 and seen["loop"].actuator_lag_s == 0.0
    undelayed = fly(RunSpec(A, P, duration_s=0.5))
    assert np.abs(undelayed.record.eta - f.record.eta).max() > 1e-9


def test_the_lag_reaches_the_plant(monkeypatch) -> None:
    seen = _spy(monkeypatch)
    lagged = fly(RunSpec(A, P, duration_s=0.2, lag_s=0.05))
    assert seen["plant"].config.thruster_time_constant_s == 0.05
    assert seen["plant"].thrusters.time_constant_s == 0.05
    assert (
        seen["loop"].actuator_lag_s == 0.05 and seen["loop"].state_delay_ticks == 0
    )  # the controller is told
    ideal = fly(RunSpec(A, P, duration_s=0.2))
    assert seen["plant"].thrusters.time_constant_s == 0.0
    # one tick after the first command, the lagged thrust is a fraction of the instantaneous one
    i = 1
    assert np.abs(lagged.record.thrust[i]).sum() < 0.5 * np.abs(ideal.record.thrust[i]).sum()


@pytest.mark.parametrize("ablate, field", [("robust", "use_robust_term"), ("rbf", "use_rbf")])
def test_the_ablation_switch_reaches_the_controller(monkeypatch, ablate, field) -> None:
    seen = _spy(monkeypatch)
    f = fly(RunSpec(A, P, duration_s=0.2, ablate=ablate))
    gains = seen["gains"]
    assert isinstance(gains, PPATCGains) and getattr(gains, field) is False
    from dataclasses import replace

    assert replace(gains, **{field: True}) == PPATCGains()  # otherwise the controller's defaults
    assert f.record.label == f"PPATC-no-{ablate}"
    if ablate == "robust":
        assert np.nanmax(f.record.mu_hat) == 0.0


def test_pid_matched_and_rho_inf_reach_the_controller(monkeypatch) -> None:
    seen = _spy(monkeypatch)
    fly(RunSpec.for_label("PID-matched", A, duration_s=0.1, rho_inf=0.01))
    g = PPATCGains()
    from dataclasses import replace

    funnel = replace(g.funnel, rho_inf=(0.01,) * 6)
    assert seen["gains"] == PIDGains.bandwidth_matched(funnel, g.adaptive)
    fly(RunSpec(A, P, duration_s=0.1, rho_inf=0.06))
    assert seen["gains"].funnel.rho_inf == (0.06,) * 6 and min(
        seen["gains"].funnel.rho0_min
    ) == pytest.approx(0.12)


def test_the_declared_funnel_is_written_from_the_spec_before_the_run() -> None:
    d = declared_funnel(RunSpec(A, P))
    assert d == DeclaredFunnel(rho0=0.05, k=0.15, rho_inf=0.0035, delta=0.1, engaged_at_s=0.0)
    assert declared_funnel(RunSpec(A, ControllerKind.ATC, rho_inf=0.01)).rho_inf == (0.01,) * 6
    f = fly(RunSpec(A, P, duration_s=1.0))
    assert f.verdict.declared == d and f.verdict.rearms == 0 and f.verdict.violations == 0


def test_stop_on_violation_ends_a_lost_run_early() -> None:
    f = fly(RunSpec(A, P, duration_s=3.0, thrust_scale=0.02, stop_on_violation=True))  # 2 % of the thrust
    assert f.stopped_early and f.verdict.violations > 0 and f.record.t[-1] < 3.0


def test_results_json_carries_the_interface_fields(tmp_path) -> None:
    """A short campaign (ρ∞ 40 mm so that the funnel converges within 16 s) through the CLI."""
    rc = sil_cli.main(
        [
            "paper",
            "--case",
            "abrupt",
            "--controllers",
            "PPATC",
            "PID-matched",
            "--no-sweeps",
            "--duration",
            "16",
            "--rho-inf",
            "0.04",
            "--workers",
            "1",
            "--loop",
            "realistic",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["config"]["loop"] == "realistic" and doc["config"]["thruster_lag_s"] == 0.05
    assert doc["config"]["state_delay_ticks"] == 1
    for name in ("PPATC", "PID-matched"):
        run_ = doc["cases"]["abrupt"][name]
        assert set(run_["declared_funnel"]) == {"rho0", "k", "rho_inf", "delta", "engaged_at_s"}
        assert (
            run_["declared_funnel"]["rho_inf"] == [0.04] * 6
            and run_["declared_funnel"]["engaged_at_s"] == 0.0
        )
        assert isinstance(run_["violations"], int) and isinstance(run_["rearms"], int)
        assert len(run_["max_true_error_after_convergence"]) == 6
        assert run_["loop"]["name"] == "realistic"
    assert doc["cases"]["abrupt"]["PID-matched"]["rearms"] == 0


def test_loop_overrides() -> None:
    import argparse

    parser = argparse.ArgumentParser()
    paper_cli.add_arguments(parser)
    args = parser.parse_args(["--loop", "realistic", "--lag-ms", "25"])
    assert paper_cli.loop_of(args) == {"lag_s": 0.025, "delay_ticks": 1}
    args = parser.parse_args(["--delay-ticks", "2"])
    assert paper_cli.loop_of(args) == {"lag_s": 0.0, "delay_ticks": 2}
    args = parser.parse_args(["--controllers", "PPATC", "--ablate", "rbf", "robust"])
    assert paper_cli._labels(args) == ["PPATC", "PPATC-no-rbf", "PPATC-no-robust"]
