"""The prescribed-performance funnel's bound, the one formula the vehicle and the ground share.

The vehicle's PPATC flies it (`autopilot.control.funnel.Funnel` builds eqs. 10–15 on these); the
ground draws and judges by it (`ground_tools.tlog`, `ground_tools.report`):

    ρ(t) = (ρ0 − ρ∞) e^(−k t) + ρ∞                                                     (5)
    a ρ(t) < e(t) < b ρ(t),   (a, b) = (−δ, 1) for e(0) ≥ 0, (−1, δ) for e(0) < 0      (6)

Engagement from an error e: ρ0 = max(|e|/z_engage, ρ0_min), the branch from sign(e).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from obfn_protocol.dof import N_DOF


def per_dof(name: str, value: float | tuple[float, ...], *, positive: bool = True) -> tuple[float, ...]:
    """A scalar or six numbers as a tuple of six finite floats (strictly positive if asked)."""
    values = np.asarray(value, dtype=float)
    if values.ndim == 0:
        values = np.full(N_DOF, float(values))
    if values.shape != (N_DOF,) or not np.all(np.isfinite(values)):
        raise ValueError(f"{name} must be one finite number or six, got {value!r}")
    if positive and np.any(values <= 0.0):
        raise ValueError(f"{name} must be positive, got {value!r}")
    return tuple(float(v) for v in values)


@dataclass(frozen=True)
class FunnelSpec:
    """Funnel parameters per DOF (one value or six; m for x, y, z and rad for φ, θ, ψ).

    Defaults are the paper's design targets ("Parameters of the controller"): steady error within
    ρ∞ = 0.0035, convergence faster than e^(−0.15 t), no overshoot (small δ). Its Table 4 is missing;
    δ = 0.1 allows an overshoot of 10 % of ρ(t) (δ = 0 is excluded by Remark 3 when e(0) = 0).
    """

    rho_inf: float | tuple[float, ...] = 0.0035  # ρ∞, m / rad
    k: float | tuple[float, ...] = 0.15  # 1/s, funnel decay rate
    delta: float | tuple[float, ...] = 0.1  # δ, overshoot allowed as a fraction of ρ(t)
    z_engage: float = 0.5  # |e|/ρ0 at engagement and at each re-arm
    rho0_min: float | tuple[float, ...] = 0.05  # m / rad, smallest ρ0 (an error of 0 still gets a funnel)
    edge_margin: float = 1e-3  # fraction of the funnel's width treated as its edge

    def __post_init__(self) -> None:
        for name in ("rho_inf", "k", "delta", "rho0_min"):
            object.__setattr__(self, name, per_dof(name, getattr(self, name)))
        if max(self.delta) > 1.0:
            raise ValueError(f"delta must lie in (0, 1], got {self.delta}")
        if any(r0 <= ri for r0, ri in zip(self.rho0_min, self.rho_inf)):
            raise ValueError("rho0_min must exceed rho_inf in every DOF (eq. 5 is decreasing)")
        if not 0.0 < self.edge_margin < min(d / (1.0 + d) for d in self.delta):
            raise ValueError("edge_margin must be in (0, δ/(1+δ)) so that e = 0 lies inside the funnel")
        if not 0.0 < self.z_engage < 1.0 - self.edge_margin * (1.0 + max(self.delta)):
            raise ValueError("z_engage must lie in (0, 1) inside the funnel's edge margin")


def performance(
    t_rel: np.ndarray, rho0: np.ndarray, rho_inf: np.ndarray, k: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ρ(t) = (ρ0 − ρ∞) e^(−k t) + ρ∞ (eq. 5), with ρ̇ and ρ̈, t measured from engagement."""
    d = (rho0 - rho_inf) * np.exp(-k * t_rel)
    return d + rho_inf, -k * d, (k * k) * d


def branch_bounds(delta: np.ndarray, e0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(a, b) with a < z < b: (−δ, 1) for e(0) ≥ 0, (−1, δ) for e(0) < 0 (eq. 6)."""
    positive = e0 >= 0.0
    return np.where(positive, -delta, -1.0), np.where(positive, 1.0, delta)


def engaged_rho0(e: np.ndarray, z_engage: float, rho0_min: np.ndarray) -> np.ndarray:
    """ρ0 of a funnel engaged at error e: max(|e|/z_engage, ρ0_min)."""
    return np.maximum(np.abs(e) / z_engage, rho0_min)


def edge_product(width: np.ndarray, margin: float) -> np.ndarray:
    """m(b − a)·(1 − m)(b − a) for width b − a and edge margin m: the (z − a)(b − z) at or below
    which z = e/ρ counts as at the funnel's edge (the re-arm test of `Funnel.evaluate`)."""
    return margin * (1.0 - margin) * width * width


def engaged_bounds(spec: FunnelSpec, t_rel: np.ndarray, e0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) over t_rel (n,) → (n, 6) of the funnel engaged at t_rel = 0 from e0 (eqs. 5, 6)."""
    rho0 = engaged_rho0(e0, spec.z_engage, np.asarray(spec.rho0_min))
    a, b = branch_bounds(np.asarray(spec.delta), e0)
    rho = performance(np.asarray(t_rel)[:, None], rho0, np.asarray(spec.rho_inf), np.asarray(spec.k))[0]
    return a * rho, b * rho
