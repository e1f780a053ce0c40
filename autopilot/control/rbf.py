"""The adaptive part PPATC and ATC share: RBF network (16)-(19), adaptive laws (21)/(22) and (36)/(37),
and the robust term of eqs. (20)/(35).

RBF centres. The paper's centre matrix is missing from the text; Remark 4 asks for about seven
nodes and a matrix symmetric about zero. We take node j (j = 0..6) at c_j = (j − 3)·Δ·1 in the
12-dimensional input x = [e; ė], Δ = 0.05 (m, rad, m/s, rad/s), so c_(6−j) = −c_j and
h(−x) is h(x) reversed. With the paper's
width b = 0.09 the neighbouring nodes overlap (‖c_(j+1) − c_j‖ = Δ√12 ≈ 1.9 b): the outer nodes
cover transients of a few centimetres per DOF, and near the funnel (|x| ≪ b) the middle node is
≈ 1, so its weights act as an adaptive bias that learns the steady part of D (current, model error,
a thruster fault).

Discrete time. Eqs. (21) and (22) are linear in Ŵ and μ̂ for a held s; they are integrated exactly
over the sample period T (zero-order hold of s and h), which keeps μ̂ ≥ 0 as the proof needs:
    Ŵ ← e^(−τ_w β T) Ŵ + (1 − e^(−τ_w β T))/β · h sᵀ,    μ̂ ← e^(−τ_μ γ T) μ̂ + (1 − e^(−τ_μ γ T))/γ · ‖s‖.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from autopilot.control.types import per_dof


@dataclass(frozen=True)
class RbfSpec:
    """Gaussian RBF network (eq. 17): node count, width b and centre spacing Δ (see module doc)."""

    n_nodes: int = 7
    width: float = 0.09  # b_j, paper
    spacing: float = 0.05  # Δ, our choice (the paper's matrix is missing)
    n_inputs: int = 12  # x = [e; ė]

    def __post_init__(self) -> None:
        if self.n_nodes < 1 or self.n_inputs < 1:
            raise ValueError("an RBF network needs at least one node and one input")
        if not (self.width > 0 and self.spacing > 0 and math.isfinite(self.width + self.spacing)):
            raise ValueError("RBF width and spacing must be positive and finite")

    def centres(self) -> np.ndarray:
        """(n_nodes, n_inputs) centre matrix, row j = (j − (m − 1)/2)·Δ·1; symmetric about zero."""
        offsets = (np.arange(self.n_nodes) - 0.5 * (self.n_nodes - 1)) * self.spacing
        return np.repeat(offsets[:, None], self.n_inputs, axis=1)


@dataclass(frozen=True)
class AdaptiveGains:
    """Control and adaptive gains shared by PPATC (eqs. 20-22) and ATC (eqs. 35-37).

    Defaults are the paper's ("Parameters of the controller"). Units in PPATC: λ 1/s; K2 maps the
    transformed s (1/s) to η̈ (so m/s or rad/s per unit of s); σ, μ̂ in η̈ units (m/s², rad/s²).
    """

    lam: float | tuple[float, ...] = 0.125  # λ, 1/s
    k2: float | tuple[float, ...] = 0.6  # K2
    sigma: float = 0.01  # σ of the robust term
    tau_w: float | tuple[float, ...] = 0.5  # τ_wi, RBF adaptation rate
    tau_mu: float = 0.5  # τ_μ
    beta: float = 0.01  # β, leak of eq. (21)
    gamma: float = 0.01  # γ, leak of eq. (22)
    mu0: float = 0.0  # μ̂ at engagement
    rbf: RbfSpec = field(default_factory=RbfSpec)

    def __post_init__(self) -> None:
        for name in ("lam", "k2", "tau_w"):
            object.__setattr__(self, name, per_dof(name, getattr(self, name)))
        for name in ("sigma", "tau_mu", "beta", "gamma"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if not (self.mu0 >= 0 and math.isfinite(self.mu0)):
            raise ValueError(f"mu0 must be non-negative, got {self.mu0!r}")

    def scaled(self, factor: float) -> AdaptiveGains:
        """The same gains with the control gains λ and K2 multiplied by factor (the paper's
        low-gain case halves them); the adaptive rates and leaks are kept."""
        if not (factor > 0 and math.isfinite(factor)):
            raise ValueError(f"gain factor must be positive, got {factor!r}")
        return replace(
            self,
            lam=tuple(factor * v for v in per_dof("lam", self.lam)),
            k2=tuple(factor * v for v in per_dof("k2", self.k2)),
        )


class RbfNetwork:
    """D̂ = Ŵᵀ h(x) (eqs. 16-19) with the weight law (21)/(36), Ŵ ∈ R^(m x 6)."""

    def __init__(self, spec: RbfSpec, tau_w: tuple[float, ...], beta: float) -> None:
        self.spec = spec
        self.centres = spec.centres()
        inv_two_b2 = 1.0 / (2.0 * spec.width**2)
        # −‖x − c_j‖²/(2b²) = (2 c_j·x − ‖x‖² − ‖c_j‖²)/(2b²): precomputed factors
        self._c_scaled = 2.0 * inv_two_b2 * self.centres
        self._c_sq_scaled = inv_two_b2 * np.einsum("ij,ij->i", self.centres, self.centres)
        self._inv_two_b2 = inv_two_b2
        self._tau_w = np.asarray(tau_w, dtype=float)
        self._beta = beta
        self.weights = np.zeros((spec.n_nodes, len(tau_w)))
        self._dt = math.nan  # sample period the cached factors below are for
        self._decay = np.ones(len(tau_w))
        self._gain = np.zeros(len(tau_w))

    def reset(self) -> None:
        self.weights[:] = 0.0

    def basis(self, x: np.ndarray) -> np.ndarray:
        """h_j(x) = exp(−‖x − c_j‖²/(2 b²)) (eq. 17); the exponent is clipped at 0 against rounding."""
        arg = self._c_scaled @ x - (self._c_sq_scaled + self._inv_two_b2 * float(x @ x))
        return np.exp(np.minimum(arg, 0.0))

    def estimate(self, h: np.ndarray) -> np.ndarray:
        """D̂ = Ŵᵀ h (eq. 19)."""
        return h @ self.weights

    def adapt(self, h: np.ndarray, s: np.ndarray, dt: float) -> None:
        """Ŵ̇_i = τ_wi (s_i h − β Ŵ_i) (eq. 21, or 36 with s_e), integrated exactly over dt."""
        if dt != self._dt:
            self._decay = np.exp(-self._tau_w * (self._beta * dt))
            self._gain = (1.0 - self._decay) / self._beta
            self._dt = dt
        self.weights *= self._decay
        self.weights += h[:, None] * (self._gain * s)

    @property
    def norm(self) -> float:
        """‖Ŵ‖_F."""
        w = self.weights.ravel()
        return math.sqrt(float(w @ w))


def adapt_bound(mu: float, s_norm: float, tau_mu: float, gamma: float, dt: float) -> float:
    """μ̂̇ = τ_μ (‖s‖ − γ μ̂) (eq. 22, or 37 with s_e), integrated exactly over dt."""
    decay = math.exp(-tau_mu * gamma * dt)
    return decay * mu + (1.0 - decay) / gamma * s_norm


def robust_term(s: np.ndarray, s_norm: float, mu: float, sigma: float) -> np.ndarray:
    """μ̂² s/(μ̂‖s‖ + σ): the robust term of eq. (20) with the vector s (design.md), as in eq. (35)."""
    return (mu * mu / (mu * s_norm + sigma)) * s
