"""The control pipeline, written once: estimator → guidance → controller → allocator.

`Pipeline.step(measurements, t)` is one tick: it feeds the tick's measurement records to the
estimator, takes the reference from the plan being flown, runs the controller and allocates its
demand to the thrusters, and returns a `TickResult` (the estimate, the reference, τ demanded, the
thruster command u, τ achieved, the funnel and the tick's typed events). No sockets, no clock, no
logging, no MAVLink: the autopilot (autopilot/app.py), the in-process campaign
(sil_plant/experiments/campaign.py) and the fleet runner call the same code. The autopilot calls the two halves
(`estimate`, then `command`) with its mode manager's autostart between them, which is what `step`
does without it.

What it owns besides the four stages: the controller's engagement (reset when the mode manager
asks, `request_engage`), PPATC's funnel sizing from the navigation's σ (`flight_funnel`), the
funnel's declaration once the navigation has settled, the navigation-following funnel after it
(its ρ∞ moved to n_σ × the newest σ, never below the declaration, when they differ by more than
FOLLOW_STEP: ρ continuous, `Funnel.retarget`, announced, not a re-arm; a 30 s USBL outage grows
the σ 2.5-fold and a funnel sized once would be left behind), the re-arm at a new leg of only the DOFs
outside the funnel, the count of the funnel's edge events, and `controller.actuated(achieved τ)`
after each allocation. The operations and their order are the autopilot's before this module
existed: lockstep runs are bit-for-bit tested against their seeds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from autopilot.allocation import ThrustAllocator
from autopilot.control import (
    PPATC,
    Controller,
    Funnel,
    FunnelSpec,
    LoopSpec,
    Reference,
    VehicleState,
    tracking_error,
)
from autopilot.estimation import (
    DepthSample,
    Estimator,
    HeadingSample,
    ImuSample,
    Measurement,
    NavEstimate,
    UsblFix,
    coarse_alignment,
)
from autopilot.events import NO_EVENTS, Event, EventCode, Severity, event
from autopilot.guidance.mission import MissionProgress, State6, hold_reference
from autopilot.loop import Stage
from autopilot.vehicle.params import DOF_NAMES
from obfn_protocol.params import PPA_CMD_DELAY

HEALTH_PERIOD_S = 0.1  # failsafe checks that allocate run at 10 Hz (the σ is sampled then)
FOLLOW_STEP = 0.1  # the navigation-following funnel moves ρ∞ when n_σ σ is 10 % off the ρ∞ flown
SIGMA_WINDOW_S = 2.0  # the filter's steady σ: the largest σ per DOF over this long (sampled at 10 Hz;
SETTLED_FALL = (
    0.1  # two USBL periods): settled once no DOF's fell by more than this fraction from the window before
)
DOF_AXES = ("x", "y", "z", "roll", "pitch", "yaw")  # how a refusal names the navigation's DOF
DOF_UNITS = ("m", "m", "m", "rad", "rad", "rad")

# What the controller is told of the loop (autopilot/control/actuator.py): the thrusters' lag is the
# vehicle's (ThrusterSpec.time_constant_s, inverted by the controller), and a command may land up to
# PPA_CMD_DELAY ticks after it is computed (default 3, 7.5 ms at 400 Hz). In real time a command
# lands late when the tick is late (this host's real-time ticks: p99 7 ms late, 20 ms at worst) and
# by the CAN frame; in lockstep it lands at once unless the timing is emulated. Measured in lockstep
# on the 3.5 mm funnel (issue 16, README): emulated timing of 0-8 ticks with 5 % of the commands
# lost held with 3 and 4, lost with 1 (40 784 violations) and 2 (19 012); two_thrusters' degraded
# flight keeps sway, heave, roll and pitch in it with 1, 2 and 3, not with 4 (κ too small).
VEHICLE_LOOP = LoopSpec(command_delay_ticks=PPA_CMD_DELAY.default)
# With an estimated state the lag is compensated with a bounded gain (LagCompensator's (L2')): the
# full inversion multiplies the estimate's noise in τ* by 20 at 400 Hz (the heave demand then rang
# at thousands of newtons on the default sensors); 4 shortens the T200's 50 ms to 11.5 ms. λ at least
# 1 s⁻¹ (PPATC's rule (viii)): the velocity estimate's slow error b then leaves a few mm (b/λ), not
# the 30-100 mm the paper's 0.125 s⁻¹ would let the funnel's barrier alone hold back.
ESTIMATED_STATE_LOOP = LoopSpec(
    command_delay_ticks=PPA_CMD_DELAY.default, compensation_gain_max=4.0, lambda_min=1.0
)


def flight_funnel(requested: FunnelSpec, sigma: np.ndarray, nsigma: float, widen: bool = True) -> FunnelSpec:
    """The funnel flown for a requested one and the navigation's σ per DOF: with `widen`, per DOF
    ρ∞ = max(requested, n_σ σ) and δ raised so that the narrow side δρ∞ is at least n_σ σ too
    (δ ≤ 1); ρ0_min kept above 3ρ∞ where ρ∞ grew. Without `widen` (or σ = 0) the request as given."""
    floor = nsigma * np.nan_to_num(np.asarray(sigma, dtype=float), nan=0.0)
    rho = np.asarray(requested.rho_inf, dtype=float)
    if not widen or not (floor > rho * np.asarray(requested.delta)).any():
        return requested
    rho_inf = np.maximum(rho, floor)
    delta = np.maximum(np.asarray(requested.delta), np.minimum(1.0, floor / rho_inf))
    rho0_min = np.asarray(requested.rho0_min, dtype=float)
    rho0_min = np.where(rho_inf > rho, np.maximum(rho0_min, 3.0 * rho_inf), rho0_min)
    return FunnelSpec(
        rho_inf=tuple(rho_inf.tolist()),
        k=requested.k,
        delta=tuple(delta.tolist()),
        z_engage=requested.z_engage,
        rho0_min=tuple(rho0_min.tolist()),
        edge_margin=requested.edge_margin,
    )


def funnel_refusal(rho_inf: float | Sequence[float], sigma: np.ndarray, nsigma: float) -> str:
    """Why a requested ρ∞ cannot be flown on this navigation ("" when it can): the first DOF where
    it is tighter than n_σ σ, named with the figure, and the others."""
    req = np.broadcast_to(np.asarray(rho_inf, dtype=float), (6,))
    floor = nsigma * np.nan_to_num(np.asarray(sigma, dtype=float), nan=0.0)
    bad = np.flatnonzero(req < floor)
    if bad.size == 0:
        return ""
    i = int(bad[0])
    n = f"{nsigma:g} sigma"
    more = f" (and in {', '.join(DOF_AXES[j] for j in bad[1:])})" if bad.size > 1 else ""
    return (
        f"PPA_RHO_INF {req[i]:.4g} {DOF_UNITS[i]} tighter than {n} = {floor[i]:.3g} {DOF_UNITS[i]} "
        f"of the navigation in {DOF_AXES[i]}{more}"
    )


def dof_list(mask: np.ndarray) -> str:
    return ", ".join(DOF_NAMES[i] for i in np.flatnonzero(mask))


class ReferenceSource(Protocol):
    """A plan to fly: `MissionGuidance`, or anything with its `update(t)`."""

    def update(self, t: float) -> tuple[Reference, MissionProgress | None]: ...


class FixedPath:
    """A reference that is a function of time alone (the campaign's spiral, `Helix.reference`):
    one leg, never new after the first tick."""

    def __init__(self, reference: Callable[[float], Reference]) -> None:
        self._reference = reference

    def update(self, t: float) -> tuple[Reference, None]:
        return self._reference(t), None


@dataclass
class _Latest:
    """The newest sample of each kind, for coarse alignment before the filter starts."""

    imu: ImuSample | None = None
    heading: HeadingSample | None = None
    depth: DepthSample | None = None
    usbl: UsblFix | None = None


@dataclass(frozen=True)
class TickResult:
    """One tick of the pipeline. The arrays are the pipeline's own buffers (valid until the next
    tick; copy to keep). `funnel_rearms` holds the DOF re-arms of this tick (edge events and a new
    leg's), `funnel_lost` the DOFs that left the funnel (edge events only: a new leg is no loss)."""

    t: float
    estimate: NavEstimate | None
    reference: Reference
    tau: np.ndarray  # demanded (N, N·m)
    u: np.ndarray  # thruster command in [-1, 1] (the idle command when disarmed)
    achieved_tau: np.ndarray
    error: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    mu_hat: float
    funnel_events: int  # the controller's Funnel.events_total (0 without a funnel)
    progress: MissionProgress | None
    funnel_lost: np.ndarray | None  # bool (6,) when DOFs left the funnel this tick, else None
    events: tuple[Event, ...]
    saturated: bool = False  # the allocator could not meet the demand (AllocationResult.saturated)


class Pipeline:
    """estimator → guidance → controller → allocator, and the funnel's bookkeeping (module doc)."""

    def __init__(
        self,
        estimator: Estimator,
        controller: Controller,
        allocator: ThrustAllocator,
        dt: float,
        requested_funnel: FunnelSpec,
        *,
        restart_estimator: Callable[[], Estimator] | None = None,
        perfect_state: bool = False,
        nsigma: Callable[[], float] = lambda: 3.0,
        widen: Callable[[], bool] = lambda: True,
        follow: Callable[[], bool] = lambda: True,
        n_thrusters: int = 8,
    ) -> None:
        self.estimator = estimator
        self.controller = controller
        self.allocator = allocator
        self.dt = dt
        self.requested_funnel = requested_funnel
        self._restart_estimator = restart_estimator
        self.perfect_state = perfect_state  # σ = 0: the navigation is always settled
        self._nsigma = nsigma
        self._widen = widen
        self._follow = follow
        self.estimator_failures = 0
        self._latest = _Latest()
        self.estimate_: NavEstimate | None = None  # the newest good estimate
        self.plan: ReferenceSource | None = None  # the plan flown (AUTO, SURFACE), else None
        self.hold: Reference | None = None  # HOLD's reference (None: where the next estimate is)
        self.holding = True
        self.ref = hold_reference(np.zeros(6))
        self._zero_u = np.zeros(n_thrusters)
        self.u = np.zeros(n_thrusters)
        self.tau = np.zeros(6)
        self.achieved = np.zeros(6)
        self.saturated = False  # the last allocation fell short of the demand
        self.e = np.zeros(6)
        self.lower = np.zeros(6)
        self.upper = np.zeros(6)
        self.mu_hat = 0.0
        self.funnel_events = 0
        self._engage = False  # reset the controller at the next armed tick
        self.flying = False  # the controller has run since arming: the reference is in flight
        self._rearm = False  # re-arm the funnel at the next armed tick
        self._declare = False  # size and engage the funnel at the next armed tick
        self._retarget: np.ndarray | None = None  # ρ∞ the declared funnel follows to at the next armed tick
        self.funnel_provisional = False  # engaged before the navigation settled: declared once it has
        self.rearms = np.zeros(6, dtype=np.int64)  # DOF re-arms since arming, per DOF
        self.rearms_total = 0
        self._ctl_events = np.zeros(6, dtype=np.int64)  # the controller's Funnel.events as last seen
        self._ctl_events_total = 0
        self.rho_inf = np.zeros(6)  # of the funnel flown
        self._sigma_window = max(1, round(SIGMA_WINDOW_S / HEALTH_PERIOD_S))
        self._sigma_ring = np.full((2 * self._sigma_window, 6), np.nan)  # this window and the one before
        self._sigma_n = 0
        self._events: list[Event] = []

    # ------------------------------------------------------------------------ the plan and engagement
    def fly(self, plan: ReferenceSource) -> None:
        self.plan, self.holding = plan, False

    def hold_at(self, ref: Reference | None) -> None:
        """HOLD: station keeping at `ref` (None: at the next estimate's pose)."""
        self.plan, self.hold, self.holding = None, ref, True

    def request_engage(self) -> None:
        """Reset the controller (funnel from the error, adaptive states cleared) at the next armed tick."""
        self._engage = True

    def arm(self) -> None:
        self.rearms[:] = 0
        self.rearms_total = 0

    def disarm(self) -> None:
        self.flying = False
        self.tau[:] = 0.0

    def current_state(self, armed: bool) -> State6:
        """Where a new plan starts: the reference in flight (continuous), else the estimated pose
        and velocity, levelled (a vehicle already on its glide starts on it)."""
        if armed and self.flying:
            return State6.of(self.ref)
        if self.estimate_ is None:
            return State6.at_rest(np.zeros(6))
        return State6.moving(self.estimate_.eta, self.estimate_.eta_dot)

    # ------------------------------------------------------------------------ the tick
    def step(
        self,
        measurements: Sequence[Measurement],
        t: float,
        armed: bool = True,
        health: np.ndarray | None = None,
        idle_u: np.ndarray | None = None,
    ) -> TickResult:
        """One tick: `estimate` then `command`."""
        est = self.estimate(measurements, t)
        return self.command(t, est, armed, health, idle_u)

    def take_events(self) -> tuple[Event, ...]:
        if not self._events:
            return NO_EVENTS
        out = tuple(self._events)
        self._events.clear()
        return out

    def _emit(
        self, code: EventCode, text: str, severity: Severity = Severity.INFO, t: float = math.nan, data=()
    ):
        self._events.append(event(code, text, severity, t, data))

    def estimate(self, records: Sequence[Measurement], now: float) -> NavEstimate | None:
        est = self.estimator
        records = est.preprocess(records)  # raw compass and pressure readings: heading and depth
        try:
            if est.aligns and not est.initialized:
                self._align(now, records)
                if not est.initialized:
                    return None
            est.predict(now, self.achieved)
            for r in records:
                est.feed(r)
            e = est.estimate()
        except RuntimeError:  # perfect mode before the first exact state
            return None
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            self._estimator_failed(now, exc)  # never a crash of the loop: a fresh filter, and a failsafe
            return None
        if not (np.isfinite(e.eta).all() and np.isfinite(e.eta_dot).all()):
            self._estimator_failed(now, FloatingPointError("non-finite estimate"))
            return None
        self.estimate_ = e
        est.set_attitude(float(e.eta[3]), float(e.eta[4]))  # the compass levelled with it next tick
        return e

    def _estimator_failed(self, now: float, exc: BaseException) -> None:
        """The filter broke (a singular innovation covariance, a non-finite state): start a fresh
        one, which aligns again from the next samples; the mode manager's failsafe acts on the gap."""
        self.estimator_failures += 1
        self._emit(
            EventCode.ESTIMATOR_FAILED,
            f"Failsafe: estimator failed ({type(exc).__name__}: {exc}): restarting it",
            Severity.CRITICAL,
            now,
        )
        self.estimate_ = None
        self._latest = _Latest()
        if self._restart_estimator is not None:
            self.estimator = self._restart_estimator()

    def _align(self, now: float, records: Sequence[Measurement]) -> None:
        """Coarse alignment from the newest IMU, heading, depth and USBL samples (at rest)."""
        L = self._latest
        for r in records:
            if isinstance(r, ImuSample):
                L.imu = r
            elif isinstance(r, HeadingSample):
                L.heading = r
            elif isinstance(r, DepthSample):
                L.depth = r
            elif isinstance(r, UsblFix):
                L.usbl = r
        if L.imu is None or L.heading is None or L.depth is None or L.usbl is None:
            return
        try:
            eta0 = coarse_alignment(L.imu, L.heading, L.depth, L.usbl)
        except ValueError as exc:
            self._emit(EventCode.ALIGNMENT_FAILED, f"Alignment failed: {exc}", t=now)
            self._latest = _Latest()
            return
        self.estimator.initialize(now, eta0)
        self._emit(EventCode.ESTIMATOR_ALIGNED, "Estimator aligned", t=now)

    def command(
        self,
        now: float,
        est: NavEstimate | None,
        armed: bool,
        health: np.ndarray | None = None,
        idle_u: np.ndarray | None = None,
        mark: Callable[[Stage], None] | None = None,
    ) -> TickResult:
        """Guidance, controller and allocator for the estimate `est` (None: none this tick).
        `health`: each thruster's effectiveness for the allocator (None: all 1); `idle_u`: the
        command while disarmed (zeros); `mark`: told when each stage ends (the loop's TickTimer)."""
        ref, progress = self._reference(now, est, armed)
        if mark is not None:
            mark(Stage.GUIDANCE)
        lost = self._control(now, est, ref, armed)
        if mark is not None:
            mark(Stage.CONTROLLER)
        self._allocate(armed, health, idle_u)
        if mark is not None:
            mark(Stage.ALLOCATION)
        return TickResult(
            now,
            est,
            ref,
            self.tau,
            self.u,
            self.achieved,
            self.e,
            self.lower,
            self.upper,
            self.mu_hat,
            self.funnel_events,
            progress,
            lost,
            self.take_events(),
            self.saturated,
        )

    def _reference(self, now: float, est: NavEstimate | None, armed: bool):
        if not armed or est is None:
            return self.ref, None
        progress = None
        if self.holding:
            if self.hold is None:
                self.hold = hold_reference(est.eta)
            self.ref = self.hold
        elif self.plan is not None:
            ref, progress = self.plan.update(now)
            if progress is not None and progress.new_leg:
                self._rearm = True
            self.ref = ref
        return self.ref, progress

    def _control(self, now: float, est: NavEstimate | None, ref: Reference, armed: bool) -> np.ndarray | None:
        if not armed or est is None:
            self.tau[:] = 0.0
            return None
        state = VehicleState(now, est.eta, est.eta_dot)
        ctl = self.controller
        if self._engage:
            self._engage_controller(state, ref)
            self._engage = self._rearm = False
        elif self._declare:
            self._declare = self._rearm = False
            if isinstance(ctl, PPATC):
                self._declare_funnel(now, state, ref, ctl)
        elif self._rearm:
            if isinstance(ctl, PPATC):
                self.new_leg(now, state, ref, ctl.funnel)
            self._rearm = False
        elif self._retarget is not None:
            if isinstance(ctl, PPATC):
                self._follow_navigation(now, ctl.funnel, self._retarget)
            self._retarget = None
        try:
            out = ctl.update(state, ref, self.dt)
        except ValueError as exc:  # non-finite input: command nothing this tick, say why
            self.tau[:] = 0.0
            self._emit(EventCode.CONTROLLER_REFUSED, f"Controller refused its input: {exc}", t=now)
            return None
        self.flying = True
        self.tau[:] = out.tau
        self.e[:] = out.e
        if out.lower is not None and out.upper is not None:
            self.lower[:] = out.lower
            self.upper[:] = out.upper
        self.mu_hat = out.mu_hat
        self.funnel_events = out.funnel_events
        if out.funnel_events != self._ctl_events_total and isinstance(ctl, PPATC):  # an int compare a tick
            return self._edge_events(now, ctl.funnel)
        return None

    def _allocate(self, armed: bool, health: np.ndarray | None, idle_u: np.ndarray | None) -> None:
        if not armed:
            self.achieved[:] = 0.0
            self.u[:] = self._zero_u if idle_u is None else idle_u
            self.saturated = False
            return
        if health is not None and not health.any():
            health = None  # every thruster dropped (e.g. before any ESC spoke): do not divide by zero
        res = self.allocator.allocate(self.tau, health)
        self.controller.actuated(res.achieved_tau)  # the lag model and the anti-windup (control/actuator.py)
        self.u[:] = res.commands
        self.achieved[:] = res.achieved_tau
        self.saturated = res.saturated

    # ------------------------------------------------------------------------ the funnel
    def steady_sigma(self) -> np.ndarray | None:
        """The navigation's steady σ per DOF (the largest over the last SIGMA_WINDOW_S; zeros with
        perfect state), or None before the filter has given one."""
        if self.perfect_state:
            return np.zeros(6)
        if self._sigma_n == 0:
            return None
        return np.nanmax(self._window(0), axis=0)

    def _window(self, back: int) -> np.ndarray:
        """The σ samples of the window `back` windows ago (0: the newest), fewer at the start."""
        w, n = self._sigma_window, self._sigma_n
        stop, start = n - back * w, max(0, n - (back + 1) * w)
        return self._sigma_ring[[k % len(self._sigma_ring) for k in range(start, max(start, stop))]]

    def navigation_settled(self) -> bool:
        """The filter's σ has stopped falling: no DOF's steady σ fell by more than SETTLED_FALL
        from the window before (always with perfect state)."""
        if self.perfect_state:
            return True
        if self._sigma_n < 2 * self._sigma_window:
            return False
        return bool(
            np.all(
                np.nanmax(self._window(0), axis=0)
                >= (1.0 - SETTLED_FALL) * np.nanmax(self._window(1), axis=0)
            )
        )

    def sample_sigma(self) -> None:
        """At the health rate: sample the filter's σ."""
        est = self.estimate_
        if est is not None and not self.perfect_state:
            ring = self._sigma_ring
            ring[self._sigma_n % len(ring)] = np.sqrt(np.maximum(np.diag(est.covariance)[:6], 0.0))
            self._sigma_n += 1

    def check_declaration(self, armed: bool) -> None:
        """Once the navigation has settled under a provisional funnel: declare it at the next armed
        tick. Once declared, the navigation-following funnel (PPA_RHO_FOLLOW): a ρ∞ target when
        the newest σ has moved n_σ σ more than FOLLOW_STEP from the ρ∞ flown."""
        if self.funnel_provisional and armed and self.navigation_settled():
            self.funnel_provisional = False
            self._declare = True
        elif armed and self.flying and not self.funnel_provisional:
            self._retarget = self._follow_target()

    def _follow_target(self) -> np.ndarray | None:
        """ρ∞ per DOF = max(the declared ρ∞, n_σ × the newest σ) when it differs from the ρ∞ flown
        by more than FOLLOW_STEP in some DOF, else None (also: perfect state, no PPATC, PPA_RHO_NAV
        or PPA_RHO_FOLLOW 0, no σ yet)."""
        ctl = self.controller
        if (
            self.perfect_state
            or not isinstance(ctl, PPATC)
            or not ctl.funnel.engaged
            or self._sigma_n == 0
            or not (self._widen() and self._follow())
        ):
            return None
        newest = self._sigma_ring[(self._sigma_n - 1) % len(self._sigma_ring)]
        target = np.maximum(np.asarray(ctl.funnel.spec.rho_inf), self._nsigma() * np.nan_to_num(newest))
        flown = ctl.funnel.rho_inf
        if np.all(np.abs(target - flown) <= FOLLOW_STEP * flown):
            return None
        return target

    def _follow_navigation(self, now: float, f: Funnel, target: np.ndarray) -> None:
        """The declared funnel's ρ∞ moved to the navigation's n_σ σ (`Funnel.retarget`: ρ
        continuous, never below the declaration, not a re-arm); announced."""
        moved = np.flatnonzero(np.abs(target - f.rho_inf) > FOLLOW_STEP * f.rho_inf)
        f.retarget(now, target)
        self.rho_inf[:] = target
        self._emit(
            EventCode.FUNNEL_FOLLOWS,
            "Funnel: rho_inf follows the navigation: "
            + ", ".join(f"{DOF_AXES[i]} {target[i]:.3g} {DOF_UNITS[i]}" for i in moved)
            + f" ({self._nsigma():g} sigma)",
            t=now,
            data=(tuple(target.tolist()),),
        )

    def funnel_failures(
        self, rho_inf: float | None = None, nsigma: float | None = None, widen: bool | None = None
    ) -> list[str]:
        """Why the requested funnel cannot be flown on this navigation (PPA_RHO_NAV = 0 only):
        [] when it can, when the controller has no funnel, or before the filter gives a σ."""
        widen = self._widen() if widen is None else widen
        sigma = self.steady_sigma()
        if widen or sigma is None or not isinstance(self.controller, PPATC):
            return []
        req = self.requested_funnel.rho_inf if rho_inf is None else rho_inf
        reason = funnel_refusal(req, sigma, self._nsigma() if nsigma is None else nsigma)
        return [reason] if reason else []

    def _sized_funnel(self, ctl: PPATC, settled: bool, now: float) -> FunnelSpec:
        """The requested funnel, widened to n_σ σ of the navigation; a new `Funnel` when it differs."""
        sigma = self.steady_sigma()
        if (
            not settled and sigma is not None and self._sigma_n
        ):  # still falling: its newest σ, not the window's
            sigma = self._sigma_ring[(self._sigma_n - 1) % len(self._sigma_ring)]  # largest (pre-convergence)
        spec = self.requested_funnel
        if sigma is not None and self._widen():
            spec = flight_funnel(spec, sigma, self._nsigma())
        if spec != ctl.funnel.spec:
            ctl.funnel = Funnel(spec)
            wide = np.flatnonzero(np.asarray(spec.rho_inf) > np.asarray(self.requested_funnel.rho_inf))
            if wide.size:
                self._emit(
                    EventCode.FUNNEL_WIDENED,
                    f"Funnel: {'' if settled else 'provisional until the navigation settles: '}"
                    "rho_inf widened to "
                    + ", ".join(f"{DOF_AXES[i]} {spec.rho_inf[i]:.3g} {DOF_UNITS[i]}" for i in wide)
                    + f" ({self._nsigma():g} sigma of the navigation)",
                    t=now,
                    data=(settled, spec.rho_inf),
                )
        self.rho_inf[:] = spec.rho_inf
        return spec

    def _engage_controller(self, state: VehicleState, ref: Reference) -> None:
        ctl = self.controller
        if isinstance(ctl, PPATC):
            settled = self.navigation_settled()
            self._sized_funnel(ctl, settled, state.t)
            self.funnel_provisional = not settled and self._widen()
            self._declare = False
        ctl.reset(state, ref)
        self._ctl_events[:] = 0
        self._ctl_events_total = 0

    def _declare_funnel(self, now: float, state: VehicleState, ref: Reference, ctl: PPATC) -> None:
        """The navigation has settled: the funnel sized from its steady σ, engaged from the error
        now (the adaptive states kept); announced with the time, the funnel's engagement."""
        spec = self._sized_funnel(ctl, True, now)
        ctl.funnel.reset(now, tracking_error(state.eta, ref.eta_d))
        self._ctl_events[:] = 0
        self._ctl_events_total = 0
        self._emit(
            EventCode.FUNNEL_DECLARED,
            f"Funnel: engaged at t={now:.2f} s on the settled navigation: rho_inf "
            + ", ".join(f"{DOF_AXES[i]} {spec.rho_inf[i]:.3g}" for i in range(6))
            + f", delta {min(spec.delta):.2g}..{max(spec.delta):.2g}",
            t=now,
            data=(spec.rho_inf,),
        )

    def new_leg(self, now: float, state, ref: Reference, f: Funnel) -> None:
        """Re-engage only the DOFs whose error under the new reference lies outside the funnel
        (`Funnel.outside`, the edge test of `Funnel.evaluate`); counted."""
        e = tracking_error(state.eta, ref.eta_d)
        outside = f.outside(now, e)
        if not outside.any():
            return
        f.rearm(now, e, outside)
        self._ctl_events[:] = f.events
        self._ctl_events_total = f.events_total
        self.count_rearms(now, outside.astype(np.int64), EventCode.FUNNEL_LEG_REARM)

    def _edge_events(self, now: float, f: Funnel) -> np.ndarray:
        new = f.events - self._ctl_events
        self._ctl_events[:] = f.events
        self._ctl_events_total = f.events_total
        self.count_rearms(now, new, EventCode.FUNNEL_EDGE_REARM)
        return new > 0

    def count_rearms(self, now: float, new: np.ndarray, code: EventCode) -> None:
        self.rearms += new
        self.rearms_total += int(new.sum())
        self._events.append(Event(code, now, "", Severity.WARNING, (new, self.rearms_total)))
