"""The in-process campaign with the default sensors (issue 16): the plant's sensor suite, its
records made the autopilot's measurements (`RecordConverter`), the vehicle's navigation filter and
pipeline (ESTIMATED_STATE_LOOP, the funnel sized from the filter's σ)."""

from __future__ import annotations

import numpy as np
import pytest

from autopilot.control import ControllerKind
from autopilot.estimation import DvlSample, ImuSample, MagSample, PressureSample, UsblFix
from sil_plant.experiments.campaign import NAV_ENGAGE_S, PaperCase, RunSpec, declared_funnel, fly
from sil_plant.world.measurement_records import RecordConverter
from sil_plant.world.plant import Plant, PlantConfig
from sil_plant.world.sensors import SensorSuiteConfig

DURATION_S = 20.0
SETTLED_S = 10.0  # the filter's convergence from its coarse alignment, left out of the statistics


def test_the_converter_gives_each_new_record_once_with_the_links_meaning() -> None:
    cfg = SensorSuiteConfig()
    plant = Plant(PlantConfig(seed=2, eta0=(0.0, 4.0, 10.0, 0.0, 0.0, 0.0), sensors=cfg))
    conv = RecordConverter(cfg)
    seen: dict[type, int] = {}
    fixes = []
    for i in range(1, 801):  # 2 s at 400 Hz
        t = i / 400.0
        plant.advance_to(t)
        for m in conv.convert(t, plant.sensor_frame()):
            seen[type(m)] = seen.get(type(m), 0) + 1
            if isinstance(m, UsblFix):
                fixes.append((t, m))
    # sampled from t = 0 on each sensor's grid, handed out after its latency (IMU 200 Hz, none;
    # compass 20 Hz, 20 ms; pressure 20 Hz, 50 ms; DVL 8 Hz, 0.1 s; USBL 1 Hz, 0.5 s) by t = 2 s
    assert seen[ImuSample] == 401 and seen[MagSample] == 40 and seen[PressureSample] == 40
    assert seen[DvlSample] == 16 and seen[UsblFix] == 2
    for t, fix in fixes:  # measured 0.5 s before it arrives; σ as the plant's link states it
        assert fix.t_received == t and fix.t_received - fix.t_measured == pytest.approx(0.5, abs=1e-3)
        slant = float(np.linalg.norm(fix.position))
        assert fix.sigma == pytest.approx(0.05 + 0.005 * slant, rel=0.02)


@pytest.fixture(scope="module")
def flight():
    spec = RunSpec(
        PaperCase.ABRUPT,
        ControllerKind.PPATC,
        duration_s=DURATION_S,
        seed=3,
        lag_s=0.05,
        sensors="default",
        rho_inf=0.15,
    )
    return fly(spec)


def test_a_default_sensor_run_completes_with_the_navigation_filter_in_the_loop(flight) -> None:
    nav = flight.nav
    assert nav is not None and flight.record.t[-1] == pytest.approx(DURATION_S)
    assert np.isfinite(nav.error[nav.t >= 1.0]).all()  # aligned on the first USBL fix (0.5 s)
    d = declared_funnel(flight.spec)
    assert d.engaged_at_s == NAV_ENGAGE_S and d.delta == (1.0,) * 6
    assert flight.verdict.samples > 0 and flight.verdict.rearms == 0


def test_the_estimate_error_of_the_default_sensor_run_is_consistent(flight) -> None:
    """After convergence the filter's error in x, y, z lies within 3σ of its own covariance at
    (nearly) every sample, and its horizontal NEES averages near its 2 degrees of freedom."""
    nav = flight.nav
    m = nav.t >= SETTLED_S
    ratio = np.abs(nav.error[m, :3]) / nav.sigma[m, :3]
    assert (ratio > 3.0).mean(axis=0).max() < 0.01, (ratio > 3.0).mean(axis=0)
    nees = nav.nees_xy()[m]
    assert np.nanmean(nees) < 4.0, np.nanmean(nees)
