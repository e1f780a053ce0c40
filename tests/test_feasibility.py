"""obfn-sil feasibility (issue 16, item 4): the sweep's structure, and a violated rung is never held."""

from __future__ import annotations

import json

import numpy as np

from sil_plant import sil_cli
from sil_plant.experiments import feasibility
from sil_plant.experiments.feasibility import Point, points, sweep


def test_the_points_vary_one_factor_at_a_time_around_the_baseline() -> None:
    pts = points()
    factors = [p.factor for p in pts]
    assert factors[:2] == ["ideal", "baseline"]
    assert {p.lag_s for p in pts if p.factor == "lag"} == {0.0, 0.025, 0.05, 0.1}
    assert {p.delay_ticks for p in pts if p.factor == "delay"} == {0, 1, 2, 4}
    assert {p.rate_hz for p in pts if p.factor == "rate"} == {100.0, 200.0, 400.0}
    for p in pts:
        if p.factor not in ("ideal", "baseline"):
            # the default sensors carry no added state delay: the estimate's age is the sensors' own
            own_delay = 0 if p.sensors == "default" else 1
            changed = [
                p.lag_s != 0.05,
                p.delay_ticks != own_delay,
                p.sensors != "perfect",
                p.rate_hz != 400.0,
            ]
            assert sum(changed) <= 1
    assert [p.delay_ticks for p in pts if p.sensors == "default"] == [0]


def test_a_tiny_sweep_writes_its_json_and_figure_and_never_holds_a_violated_rung(tmp_path) -> None:
    """Two rungs, 2 s: a 20-tick (50 ms) state delay loses both rungs at once; a 1 s thruster lag
    loses 2 mm and holds 50 mm; the undelayed loop holds both in 2 s (the funnel is still wide)."""
    rc = sil_cli.main(
        [
            "feasibility",
            "--out",
            str(tmp_path),
            "--duration",
            "2",
            "--ladder",
            "2",
            "50",
            "--lags-ms",
            "50",
            "1000",
            "--delays",
            "0",
            "20",
            "--rates",
            "400",
            "--sensors",
            "perfect",
            "default",
            "--full-ladder",
        ]
    )
    assert rc == 0 and (tmp_path / "feasibility.png").stat().st_size > 0
    doc = json.loads((tmp_path / "feasibility.json").read_text())
    assert (
        doc["ladder_mm"] == [2.0, 50.0]
        and doc["case"] == "abrupt"
        and doc["baseline"]["state_delay_ticks"] == 1
    )
    rows = {(r["factor"], r["state_delay_ticks"], r["sensors"]): r for r in doc["points"]}
    for row in doc["points"]:
        assert {
            "factor",
            "thruster_lag_s",
            "state_delay_ticks",
            "sensors",
            "loop_rate_hz",
            "rungs",
            "tightest_held_mm",
            "not_run",
        } <= set(row)
        for rung in row["rungs"]:
            assert rung["held"] == (
                rung["violations"] == 0 and rung["rearms"] == 0 and rung["samples_judged"] > 0
            )
        held = [r["rho_inf_mm"] for r in row["rungs"] if r["held"]]
        assert row["tightest_held_mm"] == (min(held) if held else None)
    lost = rows[("delay", 20, "perfect")]
    assert [r["held"] for r in lost["rungs"]] == [False, False] and lost["tightest_held_mm"] is None
    assert all(r["violations"] > 0 and r["flown_to_s"] < 2.0 for r in lost["rungs"])
    assert rows[("delay", 0, "perfect")]["tightest_held_mm"] == 2.0
    slow = next(r for r in doc["points"] if r["factor"] == "lag" and r["thruster_lag_s"] == 1.0)
    assert [r["held"] for r in slow["rungs"]] == [False, True] and slow["tightest_held_mm"] == 50.0
    # the default sensors fly in process now (the navigation filter in the loop), without added
    # state delay; their funnel engages at 15 s, so a 2 s run judges nothing and holds no rung
    nav = rows[("sensors", 0, "default")]
    assert nav["not_run"] is None and [r["held"] for r in nav["rungs"]] == [False, False]
    assert all(r["samples_judged"] == 0 and r["flown_to_s"] == 2.0 for r in nav["rungs"])


class _Verdict:
    def __init__(self, violations: int, rearms: int) -> None:
        self.violations, self.rearms = violations, rearms
        self.samples = 1
        self.held = violations == 0 and rearms == 0
        self.first_violation_s = None if self.held else 1.0
        self.max_true_error_after_convergence = (0.0,) * 6


class _Flight:
    def __init__(self, v: _Verdict) -> None:
        self.verdict = v
        self.record = type("R", (), {"t": np.array([0.0, 1.0])})()


def test_the_scan_stops_at_the_first_rung_held_and_a_rearm_is_not_held(monkeypatch) -> None:
    """rung 2: outside samples; rung 3.5: inside but one re-arm; rung 5: held; 7 is never flown."""
    outcome = {2.0: _Verdict(5, 0), 3.5: _Verdict(1, 1), 5.0: _Verdict(0, 0), 7.0: _Verdict(0, 0)}
    flown = []

    def fake_fly_many(specs, workers=1, progress=False):
        rungs = [round(1e3 * s.rho_inf, 6) for s in specs]
        flown.extend(rungs)
        return [_Flight(outcome[r]) for r in rungs]

    monkeypatch.setattr(feasibility, "fly_many", fake_fly_many)
    doc = sweep([Point("baseline", 0.05, 1, "perfect", 400.0)], (7.0, 2.0, 5.0, 3.5), duration_s=1.0)
    row = doc["points"][0]
    assert row["tightest_held_mm"] == 5.0 and flown == [2.0, 3.5, 5.0]
    assert [r["held"] for r in row["rungs"]] == [False, False, True]
