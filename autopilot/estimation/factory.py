"""The estimator chosen through its interface: `make_estimator(kind, ...)`, keyed by `EstimatorKind`."""

from __future__ import annotations

from enum import Enum

from autopilot.estimation.estimate import Estimator, PerfectStateEstimator
from autopilot.estimation.front_end import SensorFrontEnd
from autopilot.estimation.params import DEFAULT_SUITE_ESTIMATOR, EstimatorParams
from autopilot.vehicle.params import DEFAULT_VEHICLE, VehicleParams


class EstimatorKind(Enum):
    NAV_FILTER = "default"  # the filterpy EKF over the real sensors
    PERFECT = "perfect"  # the plant's exact state (perfect-sensor mode)


def make_estimator(
    kind: EstimatorKind,
    params: EstimatorParams = DEFAULT_SUITE_ESTIMATOR,
    vehicle: VehicleParams = DEFAULT_VEHICLE,
    front_end: SensorFrontEnd | None = None,
) -> Estimator:
    """A fresh estimator of that kind (the perfect-state pass-through ignores params, vehicle and
    front end). The navigation filter makes heading and depth of the raw compass and pressure
    readings with `front_end` (a new one: the standard atmosphere, no calibration); pass the same
    one to a restarted filter, so that its calibration and attitude carry over."""
    if kind is EstimatorKind.PERFECT:
        return PerfectStateEstimator()
    if kind is EstimatorKind.NAV_FILTER:
        from autopilot.estimation.nav_filter import NavFilter  # filterpy, scipy: loaded when a filter is made

        return NavFilter(params, vehicle, front_end if front_end is not None else SensorFrontEnd())
    raise ValueError(f"kind must be an EstimatorKind, got {kind!r}")
