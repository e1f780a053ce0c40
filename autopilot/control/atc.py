"""ATC, the paper's baseline (eqs. 35-37): PPATC's structure and gains without the funnel.

    s_e = λ e + ė
    a   = η̈_d − λ ė − D̂ − μ̂² s_e/(μ̂‖s_e‖ + σ) − K2 s_e,     τ = M_η (a − A)           (35)
    Ŵ̇_i = τ_wi (s_ei h(x) − β Ŵ_i),   μ̂̇ = τ_μ (‖s_e‖ − γ μ̂)                          (36), (37)

Eq. (35) prints "K2 s"; with no funnel there is no s, and the closed loop ṡ_e = −K2 s_e + … needs
s_e (design.md). Taken literally, as the baseline should be. Its robust term is safe at the loop
rates we use: with no r in the loop, the sampled slope T μ̂²/σ stays below 2 while μ̂ < √(2σ/T)
(2.8 at 400 Hz), and a chattering relay of height μ̂ feeds law (37) only ~T μ̂, which its leak
outweighs while T/γ < 1 (0.25 at 400 Hz; rates above 100 Hz), so μ̂ cannot run away as
PPATC-paper's does.
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.control.actuator import ControlLoop, LoopController, LoopSpec
from autopilot.control.rbf import AdaptiveGains, RbfNetwork, adapt_bound, robust_term
from autopilot.control.types import (
    ControlOutput,
    Reference,
    VehicleState,
    check_step,
    per_dof,
)
from autopilot.vehicle.model import VehicleModel


class ATC(LoopController):
    """Eqs. (35)-(37) with the paper's gains (AdaptiveGains, as PPATC uses)."""

    def __init__(
        self, model: VehicleModel, gains: AdaptiveGains | None = None, loop: LoopSpec | None = None
    ) -> None:
        self.model = model
        self.loop = ControlLoop(loop, model.params.thruster.time_constant_s)
        self.gains = gains if gains is not None else AdaptiveGains()
        self._lam = np.array(self.gains.lam)
        self._k2 = np.array(self.gains.k2)
        self.rbf = RbfNetwork(self.gains.rbf, per_dof("tau_w", self.gains.tau_w), self.gains.beta)
        self.mu_hat = self.gains.mu0
        self.engaged = False
        self._x = np.empty(12)

    def reset(self, state: VehicleState, ref: Reference) -> None:
        """Engage: Ŵ = 0, μ̂ = μ0."""
        check_step(state, ref)
        self.rbf.reset()
        self.mu_hat = self.gains.mu0
        self.loop.reset()
        self.engaged = True

    def update(self, state: VehicleState, ref: Reference, dt: float) -> ControlOutput:
        """τ for this sample, then one exact step of laws (36), (37) over dt."""
        if not self.engaged:
            raise RuntimeError("ATC.update before reset: engage the controller first")
        e, e_dot = self.loop.errors(state, ref, dt, self._x)  # e over the state's age (actuator.py)
        x = self._x  # RBF input [e; ė]
        g = self.gains
        s_e = self._lam * e + e_dot
        s_norm = math.sqrt(float(s_e @ s_e))
        h = self.rbf.basis(x)
        mu = self.mu_hat
        a = (
            ref.eta_d_ddot
            - self._lam * e_dot
            - self.rbf.estimate(h)
            - robust_term(s_e, s_norm, mu, g.sigma)
            - self._k2 * s_e
        )  # eq. (35)
        tau_d = self.model.earth_frame_force(state.eta, state.eta_dot, a)  # M_η (a − A), eq. (14)
        tau = self.loop.command(tau_d, dt, "ATC")  # the thrusters' lag inverted (actuator.py)
        w_norm = self.rbf.norm
        self.rbf.adapt(h, s_e, dt)  # eq. (36)
        self.mu_hat = adapt_bound(mu, s_norm, g.tau_mu, g.gamma, dt)  # eq. (37)
        return ControlOutput(tau=tau, e=e, s=s_e, mu_hat=mu, w_norm=w_norm)
