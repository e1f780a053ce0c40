"""Multi-vehicle scenario files (issue 20): `[[vehicle]]` tables flown together in lockstep, and
`[isolation]`, the check that a fault injected in one vehicle leaves the others bit for bit
unchanged (their DataFlash truth records, read with pymavlink's DFReader, compared frame by frame
with a second flight without that fault).

Each vehicle is its own plant and autopilot (its own CAN bus and sensor link, MAV_SYSID = sysid);
the runner holds every vehicle's clock gate at the same frames, so an action for one vehicle is no
event in another's run.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import pytest

from sil_plant.scenarios.scenario_file import (
    ActionKind,
    ScenarioFileError,
    suite_scenario_from_dict,
    without_faults,
)
from sil_plant.scenarios.scenario_runner import format_result, run_scenario
from sil_plant.sil_launch import TimingMode

ROOT = Path(__file__).resolve().parents[1]
FOUR = ROOT / "scenarios" / "fleet" / "four_vehicles.toml"


def _four() -> dict:
    return tomllib.loads(FOUR.read_text(encoding="utf-8"))


def _two(shared_fault: bool = False, duration_s: float = 3.0) -> dict:
    """Vehicles 1 and 3 of four_vehicles.toml; vehicle 3's fault at 1 s, or (shared_fault) the same
    fault in the shared timeline, which every vehicle gets: the vehicles coupled through it."""
    doc = _four()
    doc["vehicle"] = [doc["vehicle"][0], doc["vehicle"][2]]
    doc["run"]["duration_s"] = duration_s
    doc["vehicle"][1]["gcs"][0]["at_s"] = 1.0
    if shared_fault:
        doc["gcs"] = doc["vehicle"][1].pop("gcs")
    return doc


def _load(doc: dict):
    return suite_scenario_from_dict(doc, str(FOUR), FOUR.parent)


def test_each_vehicle_gets_its_sysid_world_spiral_and_own_timeline() -> None:
    sc = _load(_four())
    assert [v.sysid for v in sc.fleet()] == [1, 2, 3, 4]
    assert [v.params["MAV_SYSID"] for v in sc.vehicles] == [1.0, 2.0, 3.0, 4.0]
    assert [v.world.plant.seed for v in sc.vehicles] == [1, 2, 3, 4]
    assert sc.vehicles[1].mission is not None and sc.vehicles[1].mission.target == (10.0, -5.0, 30.0)
    assert sc.vehicles[1].world.plant.eta0[:2] == (10.02, -3.02)  # merged into the shared world
    assert sc.world.plant.eta0[:2] == (0.02, 3.98)  # which is untouched
    (fault,) = sc.vehicles[2].actions
    assert fault.kind is ActionKind.INJECT and not sc.actions
    assert sc.vehicles[2].params["SYS_FAILURE_EN"] == 1.0 and "SYS_FAILURE_EN" not in sc.vehicles[0].params
    assert sc.isolation is not None and sc.isolation.faulted == 3
    ref = without_faults(sc, 3)
    assert all(not v.actions for v in ref.vehicles) and ref.isolation is None
    assert [v.params for v in ref.vehicles] == [v.params for v in sc.vehicles]  # the same boot
    coupled = without_faults(_load(_two(shared_fault=True)), 3)
    assert not coupled.actions  # a shared fault reaches vehicle 3 too: left out for every vehicle


def test_a_single_vehicle_file_is_one_vehicle_as_before() -> None:
    doc = _four()
    for k in ("vehicle", "isolation"):
        del doc[k]
    sc = _load(doc)
    (v,) = sc.fleet()
    assert v.sysid is None and v.params == sc.params and v.world == sc.world


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["vehicle"][0].update(colour=1), "[vehicle[0]] unknown key 'colour'"),
        (lambda d: d["vehicle"][1].update(sysid=1), "[[vehicle]] sysid repeated: [1, 1, 3, 4]"),
        (lambda d: d["vehicle"][0].update(sysid=0), "vehicle[0].sysid must be 1..250"),
        (
            lambda d: d["vehicle"][0].update(target=[1.0, 2.0]),
            "vehicle[0].target must be [north, east, depth]",
        ),
        (lambda d: d["vehicle"][0].update(params={"MAV_SYSID": 7}), "the system id is sysid"),
        (
            lambda d: d["isolation"].update(faulted=9),
            "isolation.faulted must be one of the sysids [1, 2, 3, 4]",
        ),
        (lambda d: d["isolation"].update(vehicle=3), "[isolation] unknown key 'vehicle'"),
        (lambda d: d["vehicle"][2]["gcs"][0].update(thruster=12), "vehicle[2].gcs[0].thruster must be 0..8"),
        (
            lambda d: d["vehicle"][0].update(world_merge={"seed": -1}),
            "[vehicle[0].world]: 'seed' must be a non-negative integer",
        ),
    ],
)
def test_bad_vehicle_tables_name_the_file_and_the_key(edit, message: str) -> None:
    doc = _four()
    edit(doc)
    with pytest.raises(ScenarioFileError) as info:
        _load(doc)
    assert message in str(info.value) and str(info.value).startswith(str(FOUR)), str(info.value)


def test_several_vehicles_fly_in_lockstep_only(tmp_path: Path) -> None:
    with pytest.raises(ScenarioFileError, match="several \\[\\[vehicle\\]\\] fly in lockstep only"):
        run_scenario(_load(_two()), tmp_path, TimingMode.REALTIME)


def _isolation(result) -> dict[str, bool]:
    return {c.label: c.passed for c in result.checks if c.label.startswith("isolation:")}


@pytest.mark.sil
@pytest.mark.slow
def test_a_fault_in_one_vehicle_leaves_the_other_bit_for_bit_unchanged(tmp_path: Path) -> None:
    r = run_scenario(_load(_two()), tmp_path)
    assert _isolation(r) == {
        "isolation: vehicle 1's truth bit for bit without vehicle 3's fault": True,
        "isolation: vehicle 3's truth changed by its fault": True,
    }, format_result(r)
    assert r.passed, format_result(r)


@pytest.mark.sil
@pytest.mark.slow
def test_the_isolation_check_fails_when_the_fault_reaches_every_vehicle(tmp_path: Path) -> None:
    """Coupled on purpose: the fault in the shared timeline is sent to both vehicles, so leaving it
    out changes vehicle 1's flight too; the check must see it."""
    r = run_scenario(_load(_two(shared_fault=True)), tmp_path)
    checks = {c.label: c for c in r.checks}
    other = checks["isolation: vehicle 1's truth bit for bit without vehicle 3's fault"]
    assert not other.passed and other.measured > 0, format_result(r)
    assert checks["isolation: vehicle 3's truth changed by its fault"].passed


@pytest.mark.sil
@pytest.mark.slow
def test_four_vehicles_each_on_its_own_spiral_one_faulted_the_others_unchanged(tmp_path: Path) -> None:
    """scenarios/fleet/four_vehicles.toml: four plants and four autopilots in lockstep on this
    two-core machine, each inside the paper's funnel on its own spiral; vehicle 3's T-1 at half
    thrust from 1.5 s, and vehicles 1, 2 and 4 the same bit for bit as without it."""
    sc = _load(copy.deepcopy(_four()))
    r = run_scenario(sc, tmp_path)
    assert len(r.vehicles) == 4 and {v.sysid for v in r.vehicles} == {1, 2, 3, 4}
    assert sum(label.startswith("isolation:") for label in _isolation(r)) == 4
    assert r.passed, format_result(r)
