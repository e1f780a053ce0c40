"""The loop around the controller, taken into the design (issue 16): the thrusters' first-order lag,
the loop's delay, and saturation. Shared by PPATC, ATC and PID.

Thruster lag. Each thruster's thrust follows Ṫ = (T* − T)/T_a towards the static map of its command
(`sil_plant/world/thrusters.py`; T_a = `ThrusterSpec.time_constant_s`, the T200's spin-up). The map and B0
are linear, so the body force τ_a = B0 T follows the force the allocator achieved, τ_c, through the
same lag; over a sample T held by the zero-order hold, exactly

    τ_a[k+1] = α τ_a[k] + (1 − α) τ_c[k],        α = e^(−T/T_a)                          (L1)

`LagCompensator` runs (L1) on the force the allocator actually achieved (saturation included, so the
model never believes in thrust that was not asked for) and inverts it: the demand

    τ_c[k] = (τ*[k] − α τ̂_a[k]) / (1 − α)                                               (L2)

gives τ_a[k+1] = τ*[k] wherever the thrusters are not saturated. The 50 ms lag, whose pole sits at
20 rad/s below the funnel's ε-loop (r K2 ≈ 300 s⁻¹), becomes one sample of pure delay, which the
gain rule below accounts for. Where (L2) asks more than the thrusters give, the allocator saturates
and (L1) carries on from what was achieved: the inversion catches up over the next samples, and the
adaptive laws are told (`saturated`) so that they do not integrate an error the thrusters could not
have removed.

Loop delay and the gain rule. Per DOF the sampled ε-loop near a sample is s[k+1] = s[k] − κ s[k−d]
(κ = T r_i times the loop's gain, d samples between a state and the force it asks for taking
effect: the command delay, the state's age, and the one sample (L2) leaves of the lag). Its
characteristic polynomial z^(d+1) − z^d + κ has all roots inside the unit circle iff

    0 < κ < κ_max(d) = 2 sin(π / (2 (2d + 1)))                                           (L3)

(d = 0: 2, the zero-order-hold bound; d = 1: 1; d = 2: 0.618; d = 4: 0.347; tests check it against
the roots). `loop_gain_limit(d, fraction)` returns fraction · κ_max(d); PPATC's discrete-time-safe
rule keeps its per-sample gain at or below it, with fraction ½ (a gain margin of 2, 6 dB) by
default — which for d = 0 is the κ = 1 the rule had before the lag and the delay were in it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot.control.types import Reference, VehicleState, check_step, inputs_finite, tracking_error

MAX_DELAY_TICKS = 50  # a loop delayed by more has other problems than its gain
SATURATION_TOLERANCE = 1e-6  # relative shortfall of the achieved force that counts as saturated


def loop_gain_limit(delay_ticks: int, fraction: float = 0.5) -> float:
    """fraction · κ_max(d) of (L3): the largest per-sample loop gain allowed with d samples of delay."""
    if isinstance(delay_ticks, bool) or not isinstance(delay_ticks, int) or delay_ticks < 0:
        raise ValueError(f"delay_ticks must be a non-negative integer, got {delay_ticks!r}")
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction of the stability bound must lie in (0, 1), got {fraction!r}")
    return fraction * 2.0 * math.sin(math.pi / (2.0 * (2 * delay_ticks + 1)))


class LagCompensator:
    """(L1) and (L2) for six DOFs of body force; T_a = 0 passes the demand through (the paper's τ = B0u).

    `gain_max` bounds (L2)'s high-frequency gain, (τ_c − α τ̂_a)/(τ* − α τ̂_a) = 1/(1 − α) (20.5 for
    the T200 at 400 Hz), which amplifies whatever noise τ* carries from an estimated state. With a
    bound G < 1/(1 − α) the compensator asks for a first-order lag T_d instead of none (L2'):

        τ_c = ((β − α) τ̂_a + (1 − β) τ*)/(1 − α),   1 − β = G (1 − α),   T_d = −T/ln β

    so τ_a[k+1] = β τ_a[k] + (1 − β) τ*[k]: the lag shortened from T_a to T_d. G = 1 is no
    compensation (β = α); None is (L2), β = 0. The delay counted in (L3) is then 1 + round(T_d/T)
    samples (a first-order lag's phase near the loop's crossover, read as delay).
    """

    def __init__(self, time_constant_s: float, gain_max: float | None = None) -> None:
        if not (math.isfinite(time_constant_s) and time_constant_s >= 0.0):
            raise ValueError(
                f"thruster time constant must be non-negative and finite, got {time_constant_s!r}"
            )
        if gain_max is not None and not (math.isfinite(gain_max) and gain_max >= 1.0):
            raise ValueError(
                f"the compensator's gain bound must be at least 1 (no compensation), got {gain_max!r}"
            )
        self.time_constant_s = float(time_constant_s)
        self.gain_max = gain_max
        self._beta = 0.0
        self.tau_delivered = np.zeros(6)  # τ̂_a, the model's delivered body force [N, N·m]
        self.saturated = np.zeros(6, dtype=bool)  # DOFs whose last demand was not achieved
        self._demand = np.zeros(6)  # the last τ_c handed to the allocator
        self._dt = math.nan
        self._alpha = 0.0

    @property
    def active(self) -> bool:
        return self.time_constant_s > 0.0

    def delay_ticks(self, dt: float) -> int:
        """Samples of delay the compensated lag leaves at sample period dt: 0 without a lag, 1 for
        (L2), 1 + round(T_d/T) for (L2')."""
        if not self.active:
            return 0
        self._factors(dt)
        if self._beta <= 0.0:
            return 1
        return 1 + round(-1.0 / math.log(self._beta))  # T_d/T = −1/ln β

    def _factors(self, dt: float) -> None:
        if dt != self._dt:
            if not (dt > 0.0 and math.isfinite(dt)):
                raise ValueError(f"sample period must be positive and finite, got {dt!r}")
            self._alpha = math.exp(-dt / self.time_constant_s)
            full = 1.0 / (1.0 - self._alpha)
            g = full if self.gain_max is None else min(self.gain_max, full)
            self._beta = max(0.0, 1.0 - g * (1.0 - self._alpha))
            self._dt = dt

    def reset(self, tau_delivered: np.ndarray | None = None) -> None:
        """Start from a delivered force (default 0: the thrusters at rest) with nothing saturated."""
        self.tau_delivered[:] = 0.0 if tau_delivered is None else tau_delivered
        self._demand[:] = self.tau_delivered
        self.saturated[:] = False

    def demand(self, tau_wanted: np.ndarray, dt: float) -> np.ndarray:
        """τ_c of (L2) for the force τ* wanted one sample from now (a new array)."""
        if not self.active:
            tau = np.array(tau_wanted, dtype=float)
        else:
            self._factors(dt)
            a, b = self._alpha, self._beta
            tau = ((b - a) * self.tau_delivered + (1.0 - b) * tau_wanted) / (1.0 - a)  # (L2), (L2')
        self._demand[:] = tau
        return tau

    def actuated(self, achieved: np.ndarray) -> None:
        """The force the allocator achieved for the last demand: (L1) steps on it; a DOF whose
        demand it fell short of is marked saturated until the next call."""
        np.greater(
            np.abs(self._demand - achieved),
            SATURATION_TOLERANCE * (1.0 + np.abs(self._demand)),
            out=self.saturated,
        )
        if self.active:
            a = self._alpha
            self.tau_delivered *= a
            self.tau_delivered += (1.0 - a) * achieved
        else:
            self.tau_delivered[:] = achieved


@dataclass(frozen=True)
class LoopSpec:
    """What a controller is told of the loop around it.

    actuator_lag_s: the thrusters' first-order time constant T_a (s); None takes the vehicle's
    (`ThrusterSpec.time_constant_s`, 50 ms for the T200); 0 is the paper's instantaneous τ = B0 u.
    state_delay_ticks: samples by which the state handed to the controller is older than its
    reference (the pose is then predicted forward, η + θ η̇, θ = ticks · T).
    command_delay_ticks: samples from a command's computation to its arrival at the thrusters
    (counted in (L3) only: with the state fresh and the reference at the same instant, the error's
    own change over a few samples is negligible).
    compensation_gain_max: the lag compensator's high-frequency gain bound (`LagCompensator`): None
    inverts the lag fully, right for an exact state; an estimated state's noise wants a bound.
    lambda_min: the least λ of eq. (13) PPATC flies (1/s; rule (viii) of `ppatc.py`): 0 keeps the
    gains' λ, right for an exact state; an estimated velocity's slow error b leaves e ≈ b/λ.
    """

    actuator_lag_s: float | None = None
    state_delay_ticks: int = 0
    command_delay_ticks: int = 0
    compensation_gain_max: float | None = None  # (L2') of LagCompensator; None: the full (L2)
    lambda_min: float = 0.0  # rule (viii) of ppatc.py, 1/s

    def __post_init__(self) -> None:
        lag = self.actuator_lag_s
        if lag is not None and not (math.isfinite(lag) and lag >= 0.0):
            raise ValueError(f"actuator_lag_s must be None or non-negative, got {lag!r}")
        g = self.compensation_gain_max
        if g is not None and not (math.isfinite(g) and g >= 1.0):
            raise ValueError(f"compensation_gain_max must be None or at least 1, got {g!r}")
        if not (math.isfinite(self.lambda_min) and self.lambda_min >= 0.0):
            raise ValueError(f"lambda_min must be finite and non-negative, got {self.lambda_min!r}")
        for name in ("state_delay_ticks", "command_delay_ticks"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= MAX_DELAY_TICKS:
                raise ValueError(f"{name} must be an integer in 0..{MAX_DELAY_TICKS}, got {v!r}")


PAPER_LOOP = LoopSpec(actuator_lag_s=0.0)  # the paper's idealisation: instant thrust, no delay


class ControlLoop:
    """The loop as one controller sees it: (L1)-(L2), the state's age, and d of (L3)."""

    def __init__(self, spec: LoopSpec | None, vehicle_lag_s: float) -> None:
        spec = spec if spec is not None else LoopSpec()  # None: the default loop
        self.spec = spec
        lag = vehicle_lag_s if spec.actuator_lag_s is None else spec.actuator_lag_s
        self.compensator = LagCompensator(lag, spec.compensation_gain_max)

    def delay_ticks(self, dt: float) -> int:
        """d of (L3) at sample period dt: the state's age, the command delay and the compensated lag."""
        return self.spec.state_delay_ticks + self.spec.command_delay_ticks + self.compensator.delay_ticks(dt)

    def predict_error(self, e: np.ndarray, eta_dot: np.ndarray, dt: float) -> None:
        """e ← e + θ η̇ in place: the error of the pose θ = state_delay_ticks · T later."""
        if self.spec.state_delay_ticks:
            e += (self.spec.state_delay_ticks * dt) * eta_dot

    def errors(
        self, state: VehicleState, ref: Reference, dt: float, x: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """e (wrapped, predicted over the state's age: `predict_error`) and ė for one sample, the
        step's input checked first (ValueError naming a non-finite one, `check_step`). x (12,): the
        controller's buffer, left holding [e; ė] (the RBF input); ė is its view x[6:]."""
        e = tracking_error(state.eta, ref.eta_d)
        x[:6] = e
        e_dot = np.subtract(state.eta_dot, ref.eta_d_dot, out=x[6:])
        if not inputs_finite(x, ref, state.t, dt):
            check_step(state, ref, dt)  # raises ValueError naming the bad input
        self.predict_error(e, state.eta_dot, dt)  # x[:6] is a copy, so set it again
        x[:6] = e
        return e, e_dot

    def reset(self) -> None:
        self.compensator.reset()

    def demand(self, tau_wanted: np.ndarray, dt: float) -> np.ndarray:
        return self.compensator.demand(tau_wanted, dt)

    def command(self, tau_wanted: np.ndarray, dt: float, controller: str) -> np.ndarray:
        """`demand`, refused (ValueError naming the controller) if the force came out non-finite
        from the finite input `errors` checked."""
        tau = self.compensator.demand(tau_wanted, dt)
        if not math.isfinite(float(tau.sum())):
            raise ValueError(
                f"{controller} produced a non-finite force from finite input (error beyond float range?)"
            )
        return tau

    def actuated(self, achieved: np.ndarray) -> None:
        self.compensator.actuated(achieved)

    @property
    def saturated(self) -> np.ndarray:
        return self.compensator.saturated


class LoopController:
    """The part of a controller that its `ControlLoop` (`self.loop`) serves: the achieved force fed
    back to it (the lag model's input; PPATC's rules (iv) and (vii)). ATC, PID and PPATC build on it."""

    loop: ControlLoop

    def actuated(self, achieved: np.ndarray) -> None:
        """The body force the allocator achieved for the last command (the lag model's input)."""
        self.loop.actuated(achieved)
