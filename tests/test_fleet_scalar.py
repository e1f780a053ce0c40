"""The fleet's vehicles one at a time (sil_plant/fleet/scalar.py): the loops the batched kernel
does not fly (the default sensors through the navigation filter, PPATC-paper) go through
`campaign.fly` with everything a `VehicleSpec` says, and come back as the kernel's metrics."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from sil_plant.experiments.campaign import NAV_RHO_INF
from sil_plant.fleet import montecarlo as mc
from sil_plant.fleet.deploy import spiral_to
from sil_plant.fleet.kernel import FleetConfig, FleetKernel, VehicleSpec
from sil_plant.fleet.scalar import fly_vehicles
from sil_plant.sil_cli import main as sil_main
from sil_plant.world.thrusters import FaultKind

EXACT = ("outside", "rearms", "saturated_ticks", "fault_detected", "false_alarm", "t_converged")
CLOSE = ("first_violation_s", "final_error", "energy_J", "mu_hat", "detection_delay_s")


def _vehicles() -> list[VehicleSpec]:
    """Three nodes that differ in everything a VehicleSpec holds: reference, fault, seeds."""
    return [
        VehicleSpec(
            seed=5,
            fault_kind=FaultKind.INCIPIENT,
            fault_thruster=4,
            fault_onset_s=1.0,
            fault_loss=0.6,
            fault_tau_s=0.5,
            helix=spiral_to(np.array([7.0, -3.0, 30.0]), 28.0, 4.0),
            model_seed=11,
            current_seed=13,
        ),
        VehicleSpec(
            seed=6, fault_kind=FaultKind.NONE, helix=spiral_to(np.array([-5.0, 5.0, 30.0]), 28.0, 4.0)
        ),
        VehicleSpec(seed=7, fault_kind=FaultKind.ABRUPT, fault_thruster=2, fault_onset_s=0.5, fault_loss=0.9),
    ]


@pytest.mark.slow
@pytest.mark.parametrize("label", ["PPATC", "ATC", "PID"])
def test_one_at_a_time_equals_the_kernel_on_every_metric_with_perfect_sensors(label: str) -> None:
    """Each vehicle's own reference, fault, model-error and current seeds reach `campaign.fly`
    exactly as they reach the kernel: counts equal, every float within 1e-9 (relative for energy)."""
    vehicles = _vehicles()
    cfg = FleetConfig(duration_s=4.0 if label == "PPATC" else 2.0, detect=True, label=label)
    kernel, scalar = FleetKernel(vehicles, cfg).run(), fly_vehicles(vehicles, cfg)
    assert kernel.fault_detected is not None and kernel.fault_detected[0]  # the incipient loss was seen
    for name in EXACT:
        assert np.array_equal(getattr(kernel, name), getattr(scalar, name)), name
    for name in CLOSE:
        a, b = getattr(kernel, name), getattr(scalar, name)
        assert np.allclose(a, b, rtol=1e-12, atol=1e-9, equal_nan=True), (name, a, b)
    ok = np.isfinite(kernel.max_error_after_convergence)
    assert np.array_equal(ok, np.isfinite(scalar.max_error_after_convergence))
    assert np.allclose(
        kernel.max_error_after_convergence[ok], scalar.max_error_after_convergence[ok], atol=1e-9
    )


def test_the_kernel_refuses_what_it_does_not_fly() -> None:
    for cfg in (FleetConfig(sensors="default", delay_ticks=0), FleetConfig(label="PPATC-paper")):
        assert not cfg.batched
        with pytest.raises(ValueError, match=r"sil_plant\.fleet\.scalar"):
            FleetKernel(_vehicles()[:1], cfg)


@pytest.mark.slow
def test_fleet_with_the_default_sensors_flies_the_navigation_filter(tmp_path) -> None:
    """`obfn-sil fleet --sensors default`: each node on its filter's estimate, judged on its truth
    against ρ∞ = 3σ of the filter declared before the run (engaged at 15 s): both healthy nodes
    hold it, and the estimate they flew on is off the truth by the navigation's error."""
    out = tmp_path / "fleet"
    argv = ["fleet", "--grid", "1x2", "--spacing", "6", "--duration", "20", "--drop", "0,0,20"]
    argv += [
        "--depth",
        "30",
        "--fault-rate",
        "0",
        "--sensors",
        "default",
        "--workers",
        "1",
        "--seed",
        "4",
        "--out",
        str(out),
    ]
    assert sil_main(argv) == 0
    with open(out / "nodes.csv") as f:
        rows = list(csv.DictReader(f))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sensors"] == "default" and summary["engine"] == "scalar" and summary["held"] == 2
    assert [int(r["violations"]) for r in rows] == [0, 0]
    landed = np.array([float(r["landed_error_m"]) for r in rows])
    assert np.all(landed < np.linalg.norm(NAV_RHO_INF[:3]))  # inside the declared funnel's ρ∞ at landing
    # the estimate the nodes flew on is the filter's, not the truth: off by the USBL's noise (5 cm σ
    # at the surface), the filter's σ of 30-50 mm on this spiral (NAV_SIGMA)
    nav = np.array([float(r["nav_error_m"]) for r in rows])
    assert np.all((nav > 1e-3) & (nav < np.linalg.norm(NAV_RHO_INF[:3])))


def _rows(path) -> list[dict]:
    """The runs file's rows, NaN as text (NaN != NaN)."""
    return [{k: "nan" if v != v else v for k, v in r.items()} for r in mc.read_rows(path)]


@pytest.mark.slow
def test_a_default_sensor_campaign_flies_one_run_at_a_time_whatever_the_chunks(tmp_path) -> None:
    spec = {
        "campaign": {"duration_s": 1.0, "seed": 3, "sensors": "default", "chunk_size": 1},
        "grid": {"controller": ["PPATC"], "thruster": [2, 5]},
    }
    camp, runs = mc.parse_spec(spec)
    mc.run_campaign(camp, runs, tmp_path / "one", workers=0, progress=False)
    camp2, runs2 = mc.parse_spec({**spec, "campaign": {**spec["campaign"], "chunk_size": 2}})
    mc.run_campaign(camp2, runs2, tmp_path / "two", workers=0, progress=False)
    one, two = _rows(tmp_path / "one" / "runs.parquet"), _rows(tmp_path / "two" / "runs.parquet")
    assert {r["engine"] for r in one} == {"scalar"} and [r["thruster"] for r in one] == [2, 5]
    assert one == two and one[0] != one[1]
    assert all(0.0 < r["nav_error_m"] < 1.0 for r in one)  # the filter flew them
    with pytest.raises(ValueError, match="sensors must be one of"):
        mc.parse_spec({**spec, "campaign": {**spec["campaign"], "sensors": "noisy"}})
