"""The ocean current of eq. (31): statistics independent of the step, bound, seed, direction."""

import math

import numpy as np
import pytest

from sil_plant.world.current import CurrentConfig, OceanCurrent

PAPER = CurrentConfig()  # μ = 3, ω of mean 1 and variance 1, along +x


def _series(config: CurrentConfig, dt: float, n: int, seed: int = 7) -> np.ndarray:
    current = OceanCurrent(config, np.random.default_rng(seed))
    out = np.empty(n)
    for k in range(n):
        out[k] = current.step(dt)
    return out


@pytest.mark.parametrize("dt, n", [(0.01, 300_000), (0.1, 60_000)])
def test_mean_variance_and_autocorrelation_match_the_analytic_process(dt, n):
    """Stationary mean m/μ = 1/3, variance q/(2μ) = 1/6, autocorrelation e^{−μτ} at τ = 0.2 s,
    each within 4.5 standard errors of an AR(1) sample with a = e^{−μ dt}."""
    x = _series(PAPER, dt, n)
    mu = PAPER.mu_per_s
    a = math.exp(-mu * dt)
    mean, var = PAPER.stationary_mean_m_s, PAPER.stationary_variance
    assert mean == pytest.approx(1 / 3) and var == pytest.approx(1 / 6)
    se_mean = math.sqrt(var / n * (1 + a) / (1 - a))
    se_var = math.sqrt(2 * var**2 / n * (1 + a * a) / (1 - a * a))
    assert abs(x.mean() - mean) < 4.5 * se_mean
    assert abs(x.var() - var) < 4.5 * se_var
    lag = round(0.2 / dt)
    d = x - x.mean()
    r = (d[:-lag] @ d[lag:]) / (d @ d)
    rho = math.exp(-mu * lag * dt)
    # Bartlett's variance of a sample autocorrelation of an AR(1) process
    se_r = math.sqrt(((1 + a * a) * (1 - a ** (2 * lag)) / (1 - a * a) - 2 * lag * a ** (2 * lag)) / n)
    assert abs(r - rho) < 4.5 * se_r


def test_euler_maruyama_variance_would_be_detected_at_the_coarse_step():
    """Guard on the tolerance above: the naive discretisation's variance at dt = 0.1 lies outside it."""
    dt, n, mu = 0.1, 60_000, PAPER.mu_per_s
    naive = PAPER.noise_variance * dt / (1 - (1 - mu * dt) ** 2)
    a = math.exp(-mu * dt)
    var = PAPER.stationary_variance
    se_var = math.sqrt(2 * var**2 / n * (1 + a * a) / (1 - a * a))
    assert abs(naive - var) > 4.5 * se_var
    assert abs(_series(PAPER, dt, n).var() - naive) > 4.5 * se_var


def test_bound_clamps_the_speed():
    x = _series(CurrentConfig(bound_m_s=0.4), 0.05, 20_000)
    assert x.max() == pytest.approx(0.4) and x.min() >= -0.4
    assert np.mean(x == 0.4) > 0.05  # it did bind


def test_direction_is_normalised_and_seed_determines_the_series():
    config = CurrentConfig(direction_ned=(3.0, 4.0, 0.0))
    a, b = OceanCurrent(config, np.random.default_rng(1)), OceanCurrent(config, np.random.default_rng(1))
    c = OceanCurrent(config, np.random.default_rng(2))
    for _ in range(100):
        a.step(0.01), b.step(0.01), c.step(0.01)
    assert a.speed_m_s == b.speed_m_s != c.speed_m_s
    assert np.allclose(a.current_ned, a.speed_m_s * np.array([0.6, 0.8, 0.0]))
    with pytest.raises(ValueError):
        a.current_ned[0] = 1.0  # read-only view


def test_disabled_current_is_zero_and_noise_free_current_relaxes_to_its_mean():
    off = OceanCurrent(CurrentConfig(enabled=False), np.random.default_rng(0))
    off.step(0.1)
    assert off.speed_m_s == 0.0 and not off.current_ned.any()
    calm = OceanCurrent(CurrentConfig(noise_variance=0.0, initial_m_s=1.0), np.random.default_rng(0))
    calm.step(0.5)
    assert calm.speed_m_s == pytest.approx(1 / 3 + (1 - 1 / 3) * math.exp(-1.5), rel=1e-12)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"mu_per_s": 0.0},
        {"mu_per_s": float("nan")},
        {"noise_variance": -1.0},
        {"bound_m_s": 0.0},
        {"direction_ned": (0.0, 0.0, 0.0)},
        {"direction_ned": (1.0, 0.0)},
        {"initial_m_s": float("inf")},
    ],
)
def test_bad_config_is_refused(kwargs):
    with pytest.raises(ValueError):
        CurrentConfig(**kwargs)


def test_bad_step_is_refused():
    current = OceanCurrent(PAPER, np.random.default_rng(0))
    for dt in (0.0, -0.1, float("nan")):
        with pytest.raises(ValueError):
            current.step(dt)
