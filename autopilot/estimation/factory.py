"""The estimator chosen through its interface: `make_estimator(kind, ...)`, keyed by `EstimatorKind`."""

from __future__ import annotations

from enum import Enum

from autopilot.estimation.estimate import Estimator, PerfectStateEstimator
from autopilot.estimation.nav_filter import NavFilter
from autopilot.estimation.params import DEFAULT_SUITE_ESTIMATOR, EstimatorParams
from autopilot.vehicle.params import DEFAULT_VEHICLE, VehicleParams


class EstimatorKind(Enum):
    NAV_FILTER = "default"  # the filterpy EKF over the real sensors
    PERFECT = "perfect"  # the plant's exact state (perfect-sensor mode)


def make_estimator(
    kind: EstimatorKind,
    params: EstimatorParams = DEFAULT_SUITE_ESTIMATOR,
    vehicle: VehicleParams = DEFAULT_VEHICLE,
) -> Estimator:
    """A fresh estimator of that kind (the perfect-state pass-through ignores params and vehicle)."""
    if kind is EstimatorKind.PERFECT:
        return PerfectStateEstimator()
    if kind is EstimatorKind.NAV_FILTER:
        return NavFilter(params, vehicle)
    raise ValueError(f"kind must be an EstimatorKind, got {kind!r}")
