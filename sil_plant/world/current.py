"""Ocean current: the first-order Gauss–Markov process of the paper's eq. (31).

    V̇c + μ Vc = ω,   ω white noise of mean m and (two-sided) spectral density q      (eq. 31)

along a fixed earth-frame direction (the paper: +x of NED, μ = 3, m = 1, q = 1). Over a step h the
process is discretised exactly (the exact solution of a linear SDE driven by white noise over one
step; Fossen 2011, ch. 8, models current speed with the same first-order Gauss–Markov process):

    Vc[k+1] = a Vc[k] + (1 − a) m/μ + sqrt(q (1 − a²) / (2μ)) N(0, 1),   a = e^{−μh}

so the stationary mean m/μ = 1/3 m/s, variance q/(2μ) = 1/6 (m/s)² and autocorrelation e^{−μτ}
are the same at every step size.

Bound: the speed is clamped to ±bound_m_s after every step. The default 2 m/s lies
(2 − 1/3)/sqrt(1/6) ≈ 4.1 standard deviations above the mean, so it binds with probability about
2e-5 per independent sample and leaves the statistics unchanged to within that; it exists so a
long run can never produce an implausible current. Speeds below zero (current along −x) are
allowed: the Gauss–Markov process crosses zero about 20 % of the time with the paper's values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_BLOCK = 1024  # standard normals drawn at a time (no per-step RNG call)


@dataclass(frozen=True)
class CurrentConfig:
    """Eq. (31)'s constants; the defaults are the paper's."""

    enabled: bool = True
    direction_ned: tuple[float, float, float] = (1.0, 0.0, 0.0)  # paper: +x of the earth frame
    mu_per_s: float = 3.0  # μ [1/s]
    noise_mean: float = 1.0  # mean of ω [m/s²]
    noise_variance: float = 1.0  # spectral density q of ω [(m/s²)²/Hz]; stationary var q/(2μ)
    bound_m_s: float = 2.0  # |Vc| clamp (see module docstring)
    initial_m_s: float | None = None  # None: drawn from the stationary distribution

    def __post_init__(self) -> None:
        d = np.asarray(self.direction_ned, dtype=float)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or not np.linalg.norm(d) > 0:
            raise ValueError(
                f"current direction must be a non-zero finite 3-vector, got {self.direction_ned!r}"
            )
        if not (math.isfinite(self.mu_per_s) and self.mu_per_s > 0):
            raise ValueError(f"mu_per_s must be positive and finite, got {self.mu_per_s!r}")
        if not math.isfinite(self.noise_mean):
            raise ValueError(f"noise_mean must be finite, got {self.noise_mean!r}")
        if not (math.isfinite(self.noise_variance) and self.noise_variance >= 0):
            raise ValueError(f"noise_variance must be non-negative and finite, got {self.noise_variance!r}")
        if not (math.isfinite(self.bound_m_s) and self.bound_m_s > 0):
            raise ValueError(f"bound_m_s must be positive and finite, got {self.bound_m_s!r}")
        if self.initial_m_s is not None and not math.isfinite(self.initial_m_s):
            raise ValueError(f"initial_m_s must be finite or None, got {self.initial_m_s!r}")

    @property
    def stationary_mean_m_s(self) -> float:
        return self.noise_mean / self.mu_per_s

    @property
    def stationary_variance(self) -> float:
        return self.noise_variance / (2.0 * self.mu_per_s)


class OceanCurrent:
    """Eq. (31) stepped exactly; `current_ned` is the earth-frame current velocity [m/s]."""

    def __init__(self, config: CurrentConfig, rng: np.random.Generator) -> None:
        self.config = config
        self._rng = rng
        d = np.asarray(config.direction_ned, dtype=float)
        self._direction = d / np.linalg.norm(d)
        self._normals = np.empty(_BLOCK)
        self._next = _BLOCK  # index into _normals; refill when exhausted
        self._h = -1.0  # step size the coefficients below were made for
        self._a = self._drift = self._sigma = 0.0
        self._ned = np.zeros(3)
        if not config.enabled:
            self._speed = 0.0
        elif config.initial_m_s is not None:
            self._speed = self._clamp(config.initial_m_s)
        else:
            sd = math.sqrt(config.stationary_variance)
            self._speed = self._clamp(config.stationary_mean_m_s + sd * self._normal())
        self._update_ned()

    @property
    def speed_m_s(self) -> float:
        """Vc, the signed speed along the configured direction [m/s]."""
        return self._speed

    @property
    def current_ned(self) -> np.ndarray:
        """The current velocity in NED [m/s] (3,), read-only view, updated in place by `step`."""
        view = self._ned.view()
        view.flags.writeable = False
        return view

    def step(self, dt: float) -> float:
        """Advance Vc by dt seconds (exact discretisation of eq. 31); returns the new speed."""
        if not self.config.enabled:
            return 0.0
        if dt != self._h:
            if not (dt > 0 and math.isfinite(dt)):
                raise ValueError(f"current step must be positive and finite, got {dt!r}")
            c = self.config
            self._h = dt
            self._a = math.exp(-c.mu_per_s * dt)
            self._drift = (1.0 - self._a) * c.stationary_mean_m_s
            self._sigma = math.sqrt(c.noise_variance * (1.0 - self._a * self._a) / (2.0 * c.mu_per_s))
        self._speed = self._clamp(self._a * self._speed + self._drift + self._sigma * self._normal())
        self._update_ned()
        return self._speed

    def _normal(self) -> float:
        if self._next == _BLOCK:
            self._rng.standard_normal(out=self._normals)
            self._next = 0
        z = self._normals[self._next]
        self._next += 1
        return float(z)

    def _clamp(self, v: float) -> float:
        b = self.config.bound_m_s
        return -b if v < -b else (b if v > b else v)

    def _update_ned(self) -> None:
        np.multiply(self._direction, self._speed, out=self._ned)
