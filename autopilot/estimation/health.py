"""Per-sensor bookkeeping and the estimator's health records.

Each channel counts what happened to its measurements (accepted, gated by the chi-square test,
invalid, outside the time window, accepted through a gate bypass) and keeps the normalised
innovation squared (NIS) of its last accepted innovations. For a consistent filter the sum of n
NIS values of an m-dimensional measurement is chi-square with n·m degrees of freedom (Bar-Shalom,
Li & Kirubarajan 2001, §5.4), so the windowed mean per degree of freedom has a known upper quantile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot.estimation.measurements import SensorKind


@dataclass(frozen=True)
class SensorHealth:
    kind: SensorKind
    accepted: int
    gated: int  # rejected by the chi-square innovation gate (outliers)
    invalid: int  # NaN/inf values, a sensor's own invalid flag, a bad sigma or time stamp
    out_of_window: int  # measurement time outside what the filter can fuse
    bypassed: int  # taken outside the gate after max_consecutive_gated rejections (a reset)
    mean_nis_per_dof: float  # over the last nis_window(kind) accepted innovations (nan until full)
    nis_bound_per_dof: float  # the upper alarm quantile of that mean
    last_accepted_t: float  # nan before the first
    stale: bool  # no accepted measurement for longer than its staleness limit

    @property
    def rejected(self) -> int:
        return self.gated + self.invalid + self.out_of_window


@dataclass(frozen=True)
class NavHealth:
    t: float
    initialized: bool
    healthy: bool
    converged: bool
    position_sigma_m: float  # largest 1-sigma of x, y, z
    yaw_sigma_rad: float
    covariance_trace: float
    sensors: tuple[SensorHealth, ...]
    problems: tuple[str, ...]  # human-readable reasons for unhealthy / not converged

    def sensor(self, kind: SensorKind) -> SensorHealth:
        for s in self.sensors:
            if s.kind is kind:
                return s
        raise KeyError(kind)


class SensorStats:
    """Mutable counters and the NIS window of one channel (preallocated; no allocation per update).
    `ok` is False while a full window's mean NIS is above its alarm quantile or a run of
    max_consecutive_gated rejections is in progress."""

    __slots__ = (
        "_filled",
        "_next",
        "_nis",
        "_sum",
        "accepted",
        "bypassed",
        "consecutive_gated",
        "dim",
        "gated",
        "invalid",
        "kind",
        "last_accepted_t",
        "max_consecutive_gated",
        "nis_bound_per_dof",
        "ok",
        "out_of_window",
    )

    def __init__(
        self, kind: SensorKind, dim: int, window: int, alarm_probability: float, max_consecutive_gated: int
    ) -> None:
        self.kind = kind
        self.dim = dim
        self.max_consecutive_gated = max_consecutive_gated
        self._nis = np.zeros(window)
        from scipy.stats import chi2  # not at import: the plant, which judges no filter, skips it

        self.nis_bound_per_dof = float(chi2.isf(alarm_probability, window * dim) / (window * dim))
        self.reset()

    def reset(self) -> None:
        self.accepted = self.gated = self.invalid = self.out_of_window = self.bypassed = 0
        self.consecutive_gated = 0
        self.last_accepted_t = math.nan
        self._nis[:] = 0.0
        self._next = self._filled = 0
        self._sum = 0.0
        self.ok = True

    def record_gated(self) -> None:
        self.gated += 1
        self.consecutive_gated += 1
        self.ok = self.nis_consistent and self.consecutive_gated < self.max_consecutive_gated

    def record_reset(self, t: float) -> None:
        """A measurement taken through a gate bypass (its innovation is not a NIS sample)."""
        self.bypassed += 1
        self.consecutive_gated = 0
        self.last_accepted_t = t
        self.ok = self.nis_consistent

    def record_accepted(self, nis: float, t: float) -> None:
        self.accepted += 1
        self.consecutive_gated = 0
        self.last_accepted_t = t
        n = self._nis.shape[0]
        self._sum += nis - self._nis[self._next]
        self._nis[self._next] = nis
        self._next = (self._next + 1) % n
        if self._filled < n:
            self._filled += 1
        elif self._next == 0:
            self._sum = float(self._nis.sum())  # re-sum once per window: no drift from the running sum
        self.ok = self.nis_consistent

    @property
    def mean_nis_per_dof(self) -> float:
        n = self._nis.shape[0]
        return self._sum / (n * self.dim) if self._filled == n else math.nan

    @property
    def nis_consistent(self) -> bool:
        """False only when a full window's mean NIS exceeds its alarm quantile."""
        n = self._nis.shape[0]
        return self._filled < n or self._sum / (n * self.dim) <= self.nis_bound_per_dof

    def snapshot(self, t: float, stale_after_s: float) -> SensorHealth:
        last = self.last_accepted_t
        return SensorHealth(
            kind=self.kind,
            accepted=self.accepted,
            gated=self.gated,
            invalid=self.invalid,
            out_of_window=self.out_of_window,
            bypassed=self.bypassed,
            mean_nis_per_dof=self.mean_nis_per_dof,
            nis_bound_per_dof=self.nis_bound_per_dof,
            last_accepted_t=last,
            stale=math.isnan(last) or t - last > stale_after_s,
        )
