"""State estimation: the model-aided navigation filter (EKF with filterpy, process model eq. 1)
and the perfect-sensor pass-through, behind one interface (`Estimator`)."""

from autopilot.estimation.estimate import Estimator, NavEstimate, Outcome, PerfectStateEstimator
from autopilot.estimation.factory import EstimatorKind, make_estimator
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
from autopilot.estimation.nav_filter import NavFilter, coarse_alignment
from autopilot.estimation.params import DEFAULT_SUITE_ESTIMATOR, EstimatorParams
from autopilot.estimation.state_layout import N_STATE, wrap_angle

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
