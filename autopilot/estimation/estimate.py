"""The estimator's output record, its interface, and the perfect-sensor pass-through.

Both estimators take the same calls each tick: `predict(t, tau)` with the body force commanded for
the interval just ended, `feed(record)` for each record the sensor link produced, then
`estimate()` for the guidance and controller.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Protocol

import numpy as np

from autopilot.estimation.health import NavHealth
from autopilot.estimation.measurements import Measurement, PerfectState


class Outcome(Enum):
    """What the estimator did with one measurement."""

    ACCEPTED = "accepted"
    BYPASSED = "bypassed"  # outside the gate after a run of rejections: taken as a reset (recovery)
    GATED = "gated"  # rejected by the chi-square innovation test
    INVALID = "invalid"  # non-finite value, sensor invalid flag, bad sigma or time stamp
    OUT_OF_WINDOW = "out_of_window"  # measured too long ago (or in the future) to fuse
    IGNORED = "ignored"  # a record this estimator does not use


def _read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class NavEstimate:
    """η (NED position, ZYX Euler angles), η̇ = J(η)ν (Fossen 2011, eq. 2.40) and the 12x12
    covariance of [η; η̇] at time t [s]. Arrays are read-only."""

    t: float
    eta: np.ndarray
    eta_dot: np.ndarray
    covariance: np.ndarray
    healthy: bool

    def position_sigma_m(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance)[:3])


class Estimator(Protocol):
    """`aligns`: True for an estimator started by `initialize` (coarse alignment from the first
    samples) and propagated by `predict`; False for one that passes a measured state through."""

    aligns: bool

    @property
    def initialized(self) -> bool: ...

    def initialize(self, t: float, eta: np.ndarray) -> None: ...

    def preprocess(self, records: Sequence[Measurement]) -> Sequence[Measurement]:
        """The records as this estimator fuses them (raw compass and pressure readings made heading
        and depth); called once a tick before `predict` and `feed`."""
        ...

    def set_attitude(self, phi: float, theta: float) -> None:
        """The roll and pitch of the estimate the loop accepted last (levels the compass)."""
        ...

    def predict(self, t: float, tau: np.ndarray) -> None: ...

    def feed(self, measurement: Measurement) -> Outcome: ...

    def estimate(self) -> NavEstimate: ...

    def health(self) -> NavHealth: ...


_ZERO_COV = _read_only(np.zeros((12, 12)))


MAX_AGE_S = 0.02  # the perfect state is moved on to the tick's instant by up to this much (8 ticks at 400 Hz)
MIN_AGE_S = 1e-6  # below: the wire's nanosecond stamps against the tick's float time, not an age


class PerfectStateEstimator:
    """Perfect-sensor mode (the paper's Assumption 1): the plant's exact η, η̇ passed through.

    Sensor samples are ignored; a non-finite PerfectState is rejected and counted."""

    aligns = False  # nothing to align or propagate: the exact state is measured

    def __init__(self) -> None:
        self._state: PerfectState | None = None
        self._t = -math.inf
        self.invalid = 0

    @property
    def initialized(self) -> bool:
        return self._state is not None

    def initialize(self, t: float, eta: np.ndarray) -> None:
        raise TypeError("the perfect-state pass-through is not aligned: it is handed the state")

    def preprocess(self, records: Sequence[Measurement]) -> Sequence[Measurement]:
        return records  # every record but PerfectState is ignored

    def set_attitude(self, phi: float, theta: float) -> None:
        pass

    def predict(self, t: float, tau: np.ndarray) -> None:
        """The tick's instant: estimate() moves the last exact state on to it (τ is not needed)."""
        if not math.isfinite(t) or t < self._t:
            raise ValueError(f"predict time must be finite and non-decreasing, got {t!r} after {self._t!r}")
        self._t = float(t)

    def feed(self, measurement: Measurement) -> Outcome:
        if isinstance(measurement, PerfectState):
            return self.update_perfect(measurement)
        return Outcome.IGNORED

    def update_perfect(self, state: PerfectState) -> Outcome:
        if not (math.isfinite(state.t) and np.isfinite(state.eta).all() and np.isfinite(state.eta_dot).all()):
            self.invalid += 1
            return Outcome.INVALID
        self._state = state
        return Outcome.ACCEPTED

    def estimate(self) -> NavEstimate:
        """The exact state at the time of the last predict(t): a state measured at t_s < t (in real
        time it arrives up to a tick or two late) is moved on to t to first order, η + (t − t_s) η̇,
        so the controller compares it with the reference of its own instant (at the spiral's
        0.51 m/s dive each 2.5 ms of age is 1.3 mm of heave error). At most MAX_AGE_S: an older
        state is passed as it is (the stale-sensor failsafe is for that). In lockstep t = t_s."""
        if self._state is None:
            raise RuntimeError("no PerfectState received yet: perfect-sensor mode needs the plant's state")
        s = self._state
        age = self._t - s.t
        if MIN_AGE_S < age <= MAX_AGE_S:
            eta = s.eta + age * s.eta_dot
            eta.setflags(write=False)
            return NavEstimate(t=self._t, eta=eta, eta_dot=s.eta_dot, covariance=_ZERO_COV, healthy=True)
        return NavEstimate(t=s.t, eta=s.eta, eta_dot=s.eta_dot, covariance=_ZERO_COV, healthy=True)

    def health(self) -> NavHealth:
        have = self._state is not None
        return NavHealth(
            t=self._state.t if self._state is not None else math.nan,
            initialized=have,
            healthy=have,
            converged=have,
            position_sigma_m=0.0,
            yaw_sigma_rad=0.0,
            covariance_trace=0.0,
            sensors=(),
            problems=() if have else ("no PerfectState received",),
        )
