"""The yardstick over the full SIL: a short lockstep flight in the realistic loop (the plant's 50 ms
thruster lag) judged on its true error against the funnel its scenario declares, re-arms counted;
the check passes at the declared funnel and fails on the same flight re-judged with ρ∞ tightened
below what was flown (so it is not a check that cannot fail). results.json carries the verdict.

(The synthetic cases, an error outside, a re-arm with the error inside, a controller without a
funnel, are in tests/test_scenarios.py; the yardstick itself in tests/test_yardstick.py.)
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from obfn_protocol.record_log import read_record_log
from sil_plant.scenarios.scenario_file import Metric, load_suite_scenario
from sil_plant.scenarios.scenario_runner import (
    LinkWatch,
    format_result,
    judge_flight,
    measure,
    on_vehicle_clock,
    run_scenario,
)

SHORT = Path(__file__).resolve().parent / "data" / "yardstick_short.toml"


@pytest.mark.slow
def test_the_true_funnel_check_holds_at_the_declared_funnel_and_fails_it_tightened(tmp_path: Path) -> None:
    sc = load_suite_scenario(SHORT)
    assert sc.run.duration_s <= 15.0 and sc.funnel.k == (0.5,) * 6 and sc.funnel.rho_inf == (0.0035,) * 6
    result = run_scenario(sc, tmp_path / sc.name)
    text = format_result(result)
    assert result.passed, text
    v = result.verdict
    assert v is not None and v.violations == 0 and v.rearms == 0, text
    assert v.samples >= int(sc.run.duration_s * sc.run.rate_hz) - 2  # every frame from t0 judged
    doc = json.loads((tmp_path / sc.name / "results.json").read_text())
    assert doc["scenario"] == sc.name and doc["declared_funnel"] == sc.funnel.as_json()
    assert doc["violations"] == 0 and doc["rearms"] == 0 and len(doc["max_true_error_after_convergence"]) == 6
    assert [c["passed"] for c in doc["checks"]] == [True, True]

    # the same flight re-judged: ρ∞ declared at half the largest true error flown after convergence
    peak = max(v.max_true_error_after_convergence)
    assert 0.0 < peak < 0.0035, text
    tight = replace(sc.funnel, rho_inf=(0.5 * peak,) * 6)
    log = read_record_log(result.paths.autopilot_log)[0]
    truth = on_vehicle_clock(read_record_log(result.paths.truth)[0], log)
    check = next(x for x in sc.expectations if x.metric is Metric.TRUE_FUNNEL_VIOLATIONS)
    hi = result.t0 + sc.run.duration_s
    value, shown = measure(check, "", truth, log, LinkWatch(None), result.t0, hi, result.t0, tight)  # type: ignore[arg-type]
    assert value > check.maximum, shown  # the check fails
    again = judge_flight(truth, log, result.t0, tight, sc.run.duration_s)
    assert again.outside == value > 0 and again.rearms == 0 and again.first_violation_s is not None
    assert again.first_violation_s >= 0.0
    # and at the funnel declared, the same measurement passes
    assert measure(check, "", truth, log, LinkWatch(None), result.t0, hi, result.t0, sc.funnel)[0] == 0.0  # type: ignore[arg-type]
