"""PPATC, the paper's prescribed performance adaptive tracking controller (eqs. 5-22), in two forms.

Both forms: the funnel (eqs. 5-15, `funnel.py`), the RBF estimate D̂ of eqs. (16)-(19) with law (21)
and the bound μ̂ of law (22) (`rbf.py`), and the control law (20) read as a desired η̈,

    a = −R⁻¹L − D̂ − μ̂² s/(μ̂‖s‖ + σ) − K2 s,       τ = M_η (a − A)                      (20)

with A, M_η of eq. (14) from the NOMINAL model (H = M_η⁻¹B0 is 6x8: the allocator applies B0's
pseudo-inverse to τ). RobustForm.PAPER is that, literally. RobustForm.ZOH_SAFE (the default) adds
the rule derived below; where the rule is inactive it is eq. (20) exactly.

Why the literal form fails in discrete time. The loop holds a_k for one period T. Linearising
eq. (15) about a sample (exact model, small T): s_(k+1) ≈ s_k + T (L + R a_k), so per DOF

    s_(k+1) ≈ (1 − T r_i (K2_i + μ̂²/σ)) s_k        (robust term near s = 0 has slope μ̂²/σ)

which converges iff T r_i (K2_i + μ̂²/σ) < 2, and without sign alternation iff it is ≤ 1. At ε = 0,
r = 2/((1 + δ) ρ∞) = 519 m⁻¹ for δ = 0.1: K2 alone needs f > r K2/2 ≈ 156 Hz, but μ̂ = 1 already
needs f > r μ̂²/(2σ) ≈ 26 kHz. Outside its linear zone (‖s‖ > σ/μ̂) the term is a relay of height
μ̂; held for T it moves s by about T r μ̂ a sample, so ‖s‖ ~ T r μ̂ persists and law (22) pulls μ̂
towards ‖s‖/γ ~ (T r/γ) μ̂, with T r/γ ≈ 130 at 400 Hz: μ̂ grows geometrically at any usable rate.

The discrete-time-safe rule keeps the per-sample loop gain T r_i (K2_i + slope) ≤ κ
(`zoh_gain_limit`, default 1: the fastest response a zero-order hold gives without alternation):

  (i)   K2_eff,i = min(K2_i, κ/(T r_i)). r grows without bound towards the funnel's edge (and ρ∞
        sets it); there the continuous-time gain would make the sampled loop unstable exactly when
        the funnel is being defended. At 400 Hz near ε = 0 this is inactive (T r K2 = 0.78).
        `limit_k2 = False` drops this rule, leaving the paper's K2 and its f > r K2/2 bound.
  (ii)  a boundary layer: σ_eff = max(σ, μ̂²/g), g = min_i(κ/(T r_i) − K2_eff,i), so the robust
        term's slope μ̂²/σ_eff ≤ g. Its relay step T r μ̂ then lies inside its linear zone μ̂/g
        (T r g ≤ κ ≤ 1), so it cannot chatter; with g = 0 the term is off. The bound (27) of the
        proof becomes σ_eff instead of σ: s stays uniformly ultimately bounded, with a larger set.
  (iii) projection of μ̂ onto [0, μ_max] after each exact step of law (22); μ_max (default
        1 m/s² or rad/s²) is about the eight thrusters' whole authority in η̈ (4 x 51.5 N on
        214.6 kg of heave mass is 0.96 m/s²): a larger bound cannot be delivered anyway.

Loop rate (bench/bench_controllers.py measures it): with the paper's K2 the funnel at ρ∞ = 3.5 mm
holds down to 150 Hz (estimate r K2/2 = 156 Hz); with rule (i) it held down to 16 Hz on the nominal
model (20 Hz with 20 % model error and a current), but below f = r K2/κ (312 Hz) the gain is no
longer the paper's even at the funnel's centre. The recommended loop rate, 400 Hz, keeps eq. (20)'s
K2 for 0.19 < z < 0.71 around the settling point z = 0.45 and is 2.6x the literal law's limit.

The loop around it (issue 16). Rules (i)-(iii) were derived for a loop whose force acts the instant
it is asked for. The plant's thrusters lag (T200: 50 ms) and a real loop is late by a sample or
two; with both, the rule's per-sample gain of 1 left a loop s[k+1] = s[k] − s[k−2] (unstable) and
the abrupt case lost its funnel 0.3 s after the fault. The ZOH_SAFE form now takes the loop into
the design (`actuator.py`, `LoopSpec`):
  (iv)  the lag is inverted, (L1)-(L2) of `actuator.py`, on the force the allocator achieved, so
        the thrust lands one sample after it is asked for instead of 50 ms later;
  (v)   κ of rules (i)-(ii) is the gain-margin-2 limit of the loop with its delay, (L3):
        κ = (zoh_gain_limit/2) · 2 sin(π/(2(2d + 1))), d = the command delay + the state's age +
        the sample (iv) leaves (d = 0 gives κ = zoh_gain_limit, the rule as it was). With the
        T200's lag and one sample of delay (d = 2) κ = 0.31: r_i K2_eff,i ≤ 124 s⁻¹ at 400 Hz;
        the vehicle allows for PPA_CMD_DELAY = 3 (d = 4, κ = 0.17, 69 s⁻¹), the late commands of a
        real-time loop (autopilot/pipeline.py VEHICLE_LOOP).
        The ε-loop's pole is then the loop's to give, not the paper's r K2 ≈ 300 s⁻¹;
  (vi)  a state older than its reference by θ is predicted forward, e ← e + θ η̇ (at the spiral's
        0.51 m/s dive one 2.5 ms sample is a 1.3 mm bias in heave);
  (vii) no wind-up under saturation: μ̂ keeps its projection (iii), and for a DOF whose last force
        the allocator could not achieve, s_i is taken out of laws (21) and (22) for that sample
        (conditional integration; the leaks β, γ still act), so the adaptive states do not
        integrate an error the thrusters could not have removed;
  (viii) with an estimated state, λ of eq. (13) at least `LoopSpec.lambda_min`. The fast loop
        holds s ≈ 0, so near ε = 0 the error follows ė ≈ −λ e − b where b is the velocity
        estimate's own error: a b that is slow against 1/λ leaves e ≈ b/λ. The default sensors'
        heave velocity errs by 4 mm/s RMS, up to 12 mm/s over seconds (the two-process SIL): at
        the paper's λ = 0.125 s⁻¹ that is 30-100 mm, held only by the funnel's barrier at 75-85 %
        of its width, and the estimate's own error then carried the true error outside. λ = 1 s⁻¹
        leaves b/λ at a few mm (heave control error 8.5 → 1.6 mm at its largest, measured). The
        ε-loop's fast pole (r K2_eff of (v)) stays 100 times faster than λ.
Stability: with (iv) the force lands one sample late where the thrusters are not saturated, so
near a sample each DOF's ε-loop is the delayed integrator of (L3) with its gain at half its bound:
s decays without oscillation growing, and the proof's bound (27)-(30) holds with σ_eff as before.
RobustForm.PAPER is eq. (20) literally and ignores the loop (no (iv)-(vii)).

Funnel edge: see `funnel.py` (the event is counted and the DOF re-armed at that instant; ε, r, L
and τ stay finite). Non-finite input: ValueError, and the controller's state is left unchanged;
what is safe to command then is the caller's decision (hold, surface), not the controller's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from autopilot.control.actuator import PAPER_LOOP, ControlLoop, LoopController, LoopSpec, loop_gain_limit
from autopilot.control.funnel import Funnel, FunnelSpec
from autopilot.control.rbf import AdaptiveGains, RbfNetwork, adapt_bound, robust_term
from autopilot.control.types import (
    ControlOutput,
    Reference,
    VehicleState,
    check_step,
    per_dof,
    tracking_error,
)
from autopilot.vehicle.model import VehicleModel


class RobustForm(Enum):
    PAPER = "paper"  # eq. (20) with law (22), literally
    ZOH_SAFE = "zoh-safe"  # rules (i)-(iii) of the module docstring


@dataclass(frozen=True)
class PPATCGains:
    """PPATC gains: the paper's (adaptive, funnel) and the discrete-time rule's (κ, μ_max)."""

    adaptive: AdaptiveGains = field(default_factory=AdaptiveGains)
    funnel: FunnelSpec = field(default_factory=FunnelSpec)
    zoh_gain_limit: float = 1.0  # κ with no delay, dimensionless per-sample loop gain, in (0, 2); rule (v)
    mu_max: float = 1.0  # μ̂ projection bound, m/s² / rad/s²
    limit_k2: bool = True  # rule (i); False keeps the paper's K2 (for the loop-rate study)
    use_robust_term: bool = True  # False: the ablation without the robust term (μ̂ kept at 0)
    use_rbf: bool = True  # False: the ablation without the RBF network (D̂ = 0, Ŵ not adapted)
    anti_windup: bool = True  # rule (vii); False integrates s whatever the thrusters achieved

    def __post_init__(self) -> None:
        if not 0.0 < self.zoh_gain_limit < 2.0:
            raise ValueError(
                f"zoh_gain_limit must lie in (0, 2) (ZOH stability), got {self.zoh_gain_limit!r}"
            )
        if not (self.mu_max > 0 and math.isfinite(self.mu_max)):
            raise ValueError(f"mu_max must be positive and finite, got {self.mu_max!r}")


class PPATC(LoopController):
    """Eqs. (5)-(22); `form` picks the literal robust term or the discrete-time-safe one."""

    def __init__(
        self,
        model: VehicleModel,
        gains: PPATCGains | None = None,
        form: RobustForm = RobustForm.ZOH_SAFE,
        loop: LoopSpec | None = None,
    ) -> None:
        self.model = model
        self.gains = gains if gains is not None else PPATCGains()
        self.form = form
        spec = PAPER_LOOP if form is RobustForm.PAPER else loop
        self.loop = ControlLoop(spec, model.params.thruster.time_constant_s)
        self._kappa = math.nan  # rule (v)'s κ for the sample period in _kappa_dt
        self._kappa_dt = math.nan
        g = self.gains.adaptive
        self._lam = np.array(g.lam)
        if form is RobustForm.ZOH_SAFE:
            np.maximum(self._lam, self.loop.spec.lambda_min, out=self._lam)  # rule (viii)
        self._k2 = np.array(g.k2)
        self._sigma = g.sigma
        self._safe = form is RobustForm.ZOH_SAFE
        self._limit_k2 = self.gains.limit_k2
        self._use_robust = self.gains.use_robust_term
        self._use_rbf = self.gains.use_rbf
        self._anti_windup = self._safe and self.gains.anti_windup
        self.funnel = Funnel(self.gains.funnel)
        self.rbf = RbfNetwork(g.rbf, per_dof("tau_w", g.tau_w), g.beta)
        self.mu_hat = g.mu0
        self._x = np.empty(12)  # RBF input [e; ė]
        self._zero6 = np.zeros(6)
        self._zero6.setflags(write=False)

    def reset(self, state: VehicleState, ref: Reference) -> None:
        """Engage at state.t: ρ0 and the branch of eq. (7) per DOF from e(t0); Ŵ = 0, μ̂ = μ0."""
        check_step(state, ref)
        self.funnel.reset(state.t, tracking_error(state.eta, ref.eta_d))
        self.rbf.reset()
        self.mu_hat = self.gains.adaptive.mu0
        self.loop.reset()

    def update(self, state: VehicleState, ref: Reference, dt: float) -> ControlOutput:
        """τ for this sample, then one exact step of laws (21), (22) over dt."""
        if not self.funnel.engaged:
            raise RuntimeError("PPATC.update before reset: engage the controller first")
        e, e_dot = self.loop.errors(state, ref, dt, self._x)  # e over the state's age (rule (vi))
        x = self._x  # RBF input [e; ė]
        f = self.funnel.evaluate(state.t, e, e_dot, ref.eta_d_ddot, self._lam)
        s = f.s
        s_norm = math.sqrt(float(s @ s))
        h = self.rbf.basis(x)
        mu = self.mu_hat if self._use_robust else 0.0
        if self._safe:
            if dt != self._kappa_dt:
                self._kappa = loop_gain_limit(self.loop.delay_ticks(dt), 0.5 * self.gains.zoh_gain_limit)
                self._kappa_dt = dt
            cap = self._kappa / (dt * f.r)  # κ/(T r_i), rule (v)
            k2 = np.minimum(self._k2, cap) if self._limit_k2 else self._k2  # rule (i)
            slope = float((cap - k2).min())  # rule (ii)
            if slope > 0.0 and mu > 0.0:
                robust = robust_term(s, s_norm, mu, max(self._sigma, mu * mu / slope))
            else:
                robust = self._zero6
        else:
            k2 = self._k2
            robust = robust_term(s, s_norm, mu, self._sigma)
        d_hat = self.rbf.estimate(h) if self._use_rbf else self._zero6
        a = -f.r_inv_L - d_hat - robust - k2 * s  # eq. (20), desired η̈
        tau_d = self.model.earth_frame_force(state.eta, state.eta_dot, a)  # M_η (a − A), eq. (20)
        tau = self.loop.command(tau_d, dt, "PPATC")  # rule (iv)
        w_norm = self.rbf.norm
        s_adapt, s_adapt_norm = s, s_norm
        if self._anti_windup and self.loop.saturated.any():  # rule (vii): conditional integration
            s_adapt = np.where(self.loop.saturated, 0.0, s)
            s_adapt_norm = math.sqrt(float(s_adapt @ s_adapt))
        if self._use_rbf:
            self.rbf.adapt(h, s_adapt, dt)  # eq. (21)
        if self._use_robust:
            g = self.gains.adaptive
            mu_next = adapt_bound(mu, s_adapt_norm, g.tau_mu, g.gamma, dt)  # eq. (22)
            self.mu_hat = min(mu_next, self.gains.mu_max) if self._safe else mu_next  # rule (iii)
        return ControlOutput(
            tau=tau,
            e=e,
            rho=f.rho,
            lower=f.lower,
            upper=f.upper,
            s=s,
            mu_hat=mu,
            w_norm=w_norm,
            funnel_events=self.funnel.events_total,
        )
