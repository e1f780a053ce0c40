"""State estimation: the model-aided navigation filter (EKF with filterpy, process model eq. 1)
and the perfect-sensor pass-through, behind one interface (`Estimator`).

The filter and its factory load on first use (PEP 562): filterpy brings scipy.stats, scipy.linalg
and scipy.ndimage, about a second of a start here (`python -m bench.run startup`), which a process
that only reads the records (the plant, through the sensor link) does not need."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from autopilot.estimation.alignment import coarse_alignment
from autopilot.estimation.estimate import Estimator, NavEstimate, Outcome, PerfectStateEstimator
from autopilot.estimation.front_end import SensorFrontEnd, SensorProcessing
from autopilot.estimation.health import NavHealth, SensorHealth
from autopilot.estimation.measurements import (
    DepthSample,
    DvlSample,
    HeadingSample,
    ImuSample,
    MagSample,
    Measurement,
    PerfectState,
    PressureSample,
    SensorKind,
    UsblFix,
)
from autopilot.estimation.params import DEFAULT_SUITE_ESTIMATOR, EstimatorParams
from autopilot.estimation.state_layout import N_STATE, wrap_angle

if TYPE_CHECKING:
    from autopilot.estimation.factory import EstimatorKind, make_estimator
    from autopilot.estimation.nav_filter import NavFilter

_ON_FIRST_USE = {  # name: the module that defines it
    "EstimatorKind": "factory",
    "make_estimator": "factory",
    "NavFilter": "nav_filter",
}


def __getattr__(name: str) -> Any:
    if name not in _ON_FIRST_USE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_ON_FIRST_USE[name]}"), name)
    globals()[name] = value
    return value


__all__ = [
    "DEFAULT_SUITE_ESTIMATOR",
    "N_STATE",
    "DepthSample",
    "DvlSample",
    "Estimator",
    "EstimatorKind",
    "EstimatorParams",
    "HeadingSample",
    "ImuSample",
    "MagSample",
    "Measurement",
    "NavEstimate",
    "NavFilter",
    "NavHealth",
    "Outcome",
    "PerfectState",
    "PerfectStateEstimator",
    "PressureSample",
    "SensorFrontEnd",
    "SensorHealth",
    "SensorKind",
    "SensorProcessing",
    "UsblFix",
    "coarse_alignment",
    "make_estimator",
    "wrap_angle",
]
