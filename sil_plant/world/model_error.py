"""Model error: the truth model's parameters differ from the nominal ones by a seeded fraction.

The paper: "Twenty percent nominal values serve as model error". Read as: every uncertain scalar
of the model (mass, three inertias, six added masses, six linear and six quadratic damping terms:
`params.SCALE_LAYOUT`) is off by exactly ±fraction of its nominal value, with a random sign per
scalar. The nominal set is what the autopilot is given; the plant flies the perturbed one.
Geometry (thruster frame, CG/CB positions) and the buoyancy ratio are not perturbed
(`VehicleParams.scaled` explains why buoyancy follows the mass).
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.vehicle.params import SCALE_LAYOUT, VehicleParams

PAPER_MODEL_ERROR = 0.2


def model_error_factors(fraction: float, rng: np.random.Generator) -> np.ndarray:
    """The 22 factors 1 ± fraction (random sign each, `SCALE_LAYOUT` order); fraction in [0, 1)."""
    if not (math.isfinite(fraction) and 0.0 <= fraction < 1.0):
        raise ValueError(f"model error fraction must be in [0, 1), got {fraction!r}")
    signs = rng.choice(np.array([-1.0, 1.0]), size=len(SCALE_LAYOUT))
    return 1.0 + fraction * signs


def perturbed_params(
    nominal: VehicleParams, fraction: float = PAPER_MODEL_ERROR, seed: int | np.random.Generator = 0
) -> VehicleParams:
    """Truth parameters = nominal.scaled(factors); fraction 0 returns the nominal set itself."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    factors = model_error_factors(fraction, rng)
    if fraction == 0.0:
        return nominal
    return nominal.scaled(factors)
