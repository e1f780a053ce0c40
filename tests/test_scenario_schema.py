"""The scenario schema parsed from dicts and the metric registry (issue 17, item 4).

A scenario is one schema read from a document (tomllib's dict, or one built in code): no TOML text
in between. Every metric a file may name is one entry of `METRICS`, with its function, unit,
source and doc; the loader's checks of which keys apply come from that entry.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import pytest

from sil_plant.scenarios.scenario_file import ScenarioFileError, load_suite_scenario, suite_scenario_from_dict
from sil_plant.scenarios.scenario_metrics import METRICS, Metric, describe_metrics

ROOT = Path(__file__).resolve().parents[1]
SUITE = sorted((ROOT / "scenarios" / "suite").glob("*.toml"))


@pytest.mark.parametrize("path", SUITE, ids=lambda p: p.stem)
def test_a_suite_file_and_its_document_give_the_same_scenario_and_the_document_is_untouched(
    path: Path,
) -> None:
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    before = copy.deepcopy(doc)
    from_doc = suite_scenario_from_dict(doc, str(path), path.parent)
    assert doc == before  # world_without / world_merge edit a copy
    assert from_doc == load_suite_scenario(path)


def test_every_metric_has_one_registry_entry_with_a_unit_a_source_and_a_doc() -> None:
    assert set(METRICS) == set(Metric)
    for m, spec in METRICS.items():
        assert spec.unit and spec.doc and spec.source in ("tlog", "truth", "log", "link"), m
        assert m.source == spec.source
    listing = describe_metrics()
    assert all(f"{m.value} [" in listing for m in Metric)
    # the keys a metric takes come from its entry
    assert [m for m, s in METRICS.items() if s.funnel] == [Metric.TRUE_FUNNEL_VIOLATIONS, Metric.REARMS]
    assert [m for m, s in METRICS.items() if s.thruster] == [Metric.THRUSTER_DROPPED, Metric.THRUSTER_FLAGGED]


def _doc() -> dict:
    return {
        "name": "t",
        "world": "paper_abrupt.toml",
        "world_without": ["faults"],
        "run": {"duration_s": 10.0},
        "expect": [{"metric": "true_error", "max": 0.01}],
    }


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(surprise=1), "here.toml: unknown key 'surprise'"),
        (lambda d: d["expect"][0].update(metric="vibes"), "here.toml: expect[0].metric must be one of"),
        (lambda d: d["expect"][0].update(colour="red"), "here.toml: [expect[0]] unknown key 'colour'"),
        (lambda d: d["run"].update(rate=3), "here.toml: [run] unknown key 'rate'"),
        (lambda d: d["expect"][0].update(text="x"), "here.toml: expect[0]: text applies to"),
        (
            lambda d: d.update(world={"seed": 1, "gusts": 2}, world_without=[]),
            "here.toml [world]: unknown key 'gusts'",
        ),
    ],
)
def test_a_bad_document_names_the_file_and_the_key(edit, message: str) -> None:
    doc = _doc()
    edit(doc)
    with pytest.raises(ScenarioFileError) as info:
        suite_scenario_from_dict(doc, "here.toml", ROOT / "scenarios")
    assert message in str(info.value), str(info.value)
