"""The Autopilot: one tick is sensors → estimator → guidance → controller → allocator → thruster bus,
then the MAVLink side and the log. Modes, pre-arm checks and failsafes live here too.

States: disarmed (the armed bit of HEARTBEAT, zero thrust commanded every tick), and when armed
one of `FlightMode`: HOLD (station keeping at the pose held when entered, roll and pitch
levelled), AUTO (the stored mission through `guidance.mission`), SURFACE (failsafe: stop, rise to
z = 0, level, hold). A thruster command is sent every tick in every state: in lockstep the plant
integrates on only when it arrives, and a real ESC stops 200 ms after the last one.

Engagement: the controller is reset (funnel from the current error, adaptive states cleared) when
it engages (arming, a mode change). PPATC's funnel is then sized (`flight_funnel`): the requested
PPA_RHO_INF, PPA_RHO_K, PPA_DELTA in every sensor mode, and with the navigation filter each DOF's
ρ∞ (and the width of the funnel's narrow side, δρ∞) at least PPA_RHO_NSIG (n_σ, 3) times the
filter's steady σ (the largest σ over the last SIGMA_WINDOW_S): widened to it (PPA_RHO_NAV = 1,
the default, announced). A filter that has just converged is not steady yet (its x, y σ falls
from about 0.065 m at arming to 0.023 m 10 s later): a funnel engaged before the σ has stopped
falling (`navigation_settled`) is provisional, and once it has, the funnel is sized from the
settled σ and engaged from the error then, announced with its time ("Funnel: engaged at t=...
on the settled navigation: rho_inf ..."): that is the funnel's declaration; the adaptive states
are kept. PPA_RHO_NAV = 0: refused (PPA_RHO_NAV = 0: arming, a mode change and a PARAM_SET are
refused with the figure, "PPA_RHO_INF 0.0035 m tighter than 3 sigma = 0.072 m of the navigation
in x"). At a new mission leg only the DOFs whose error under the new reference lies outside the
current funnel are re-engaged (`Funnel.engage`, counted as events); the others keep their funnel,
and the adaptive estimate learnt so far is kept.

Re-arms are events. PPATC's funnel re-engages a DOF in the sample its error reaches the edge
(`Funnel.events`); each such sample is counted per DOF since arming (with the new-leg re-arms:
the log's `funnel_events` and `rearms`, the FUNNEL stream's data[18:25]) and announced by a
WARNING STATUSTEXT ("Funnel: surge, pitch left the funnel at t=31.20 s, re-armed (3 since
engagement)"), at most one per REARM_TEXT_PERIOD_S; the ones held back are counted in the next,
or in a summary within HEALTH_PERIOD_S once the period is over. Funnel loss is a failsafe
(FS_FUNNEL): 0 warn and re-arm (the default), 1 HOLD at the pose the vehicle is at, 2 SURFACE; 1
and 2 are announced at CRITICAL, set Failsafe.FUNNEL (HEARTBEAT CRITICAL), act once, and clear on
disarm or on the operator's next mode change or mission start. A new-leg re-arm is a reference
jump, not a loss of control: counted and announced, never a failsafe.

Pre-arm checks (each failure named, for STATUSTEXT): the estimator converged; eight ESCs online
(a NodeStatus heard, none silent for 3 s) and none reporting an error; every sensor the estimator
uses fresh (perfect mode: the exact state). While `autostart` waits on them, each failure goes out
as a "PreArm: ..." STATUSTEXT every PREARM_REPORT_S. Failsafes while armed: a stale sensor or an unhealthy
estimator switches to SURFACE; an ESC offline is announced (the allocator already drops it).

The allocator gets the ESC health as each thruster's effectiveness, the diagonal of I − K in the
paper's eq. (2) (`FaultAllocation.REALLOCATE`, the default: 0 for an ESC offline, in error or
without telemetry; the delivered ratio the bus estimates for an underperforming one, which stays
commanded and judged; else 1), or none (`PAPER`: faults are left to the controller, as in the
paper's simulation).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Protocol

import numpy as np

from autopilot.allocation import ThrustAllocator
from autopilot.control import (
    PPATC,
    ControllerKind,
    Funnel,
    FunnelSpec,
    Gains,
    LoopSpec,
    PPATCGains,
    Reference,
    VehicleState,
    make_controller,
    tracking_error,
)
from autopilot.estimation import (
    DEFAULT_SUITE_ESTIMATOR,
    DepthSample,
    EstimatorParams,
    HeadingSample,
    ImuSample,
    Measurement,
    NavEstimate,
    NavFilter,
    PerfectStateEstimator,
    SensorKind,
    UsblFix,
    coarse_alignment,
)
from autopilot.guidance.mission import (
    GuidanceConfig,
    MissionGuidance,
    State6,
    build_plan,
    hold_reference,
    surface_plan,
)
from autopilot.loop import RecordLog, Stage, TickTimer
from autopilot.mavlink.vehicle_api import (
    EscTelemetry,
    Failsafe,
    FailsafeEvent,
    FaultInjection,
    FunnelFailsafeAction,
    GcsFailsafeAction,
    InjectDone,
    LoopStats,
    MissionState,
    MotorTest,
    VehicleSnapshot,
)
from autopilot.params_store import ParamStore
from autopilot.vehicle.model import VehicleModel
from autopilot.vehicle.params import DEFAULT_VEHICLE, DOF_NAMES, VehicleParams
from obfn_protocol import params as P
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import MissionItem
from obfn_protocol.modes import FlightMode
from obfn_protocol.params import ParamDef
from obfn_protocol.thrusters import N_THRUSTERS
from thruster_bus.commander import EscState
from thruster_bus.commander import FaultInjection as BusInjection
from thruster_bus.health import ThrusterHealth
from thruster_bus.messages import KELVIN_OFFSET

log = logging.getLogger(__name__)

ESTIMATED_SENSORS = (SensorKind.IMU, SensorKind.HEADING, SensorKind.DEPTH, SensorKind.DVL, SensorKind.USBL)
# Without these the attitude or depth is lost at once: stale in flight → SURFACE. A stale DVL or
# USBL leaves dead reckoning, announced; the estimator's own health (its position σ) decides after.
ESSENTIAL_SENSORS = (SensorKind.IMU, SensorKind.HEADING, SensorKind.DEPTH)
EVENTS_KEPT = 256
HEALTH_PERIOD_S = 0.1  # failsafe checks that allocate run at 10 Hz
PREARM_REPORT_S = 30.0  # --arm waiting: why, every this long (ArduPilot's PreArm display period)
STATS_PERIOD_S = 1.0  # loop percentiles for telemetry
REARM_TEXT_PERIOD_S = 1.0  # at most one "Funnel: ... re-armed" STATUSTEXT this often
SIGMA_WINDOW_S = 2.0  # the filter's steady σ: the largest σ per DOF over this long (sampled at 10 Hz;
SETTLED_FALL = (
    0.1  # two USBL periods): settled once no DOF's fell by more than this fraction from the window before
)
DOF_AXES = ("x", "y", "z", "roll", "pitch", "yaw")  # how a refusal names the navigation's DOF
DOF_UNITS = ("m", "m", "m", "rad", "rad", "rad")


class EstimatorKind(Enum):
    NAV_FILTER = "default"  # the filterpy EKF over the real sensors
    PERFECT = "perfect"  # the plant's exact state (perfect-sensor mode)


class FaultAllocation(Enum):
    REALLOCATE = "reallocate"  # ESC health → allocator effectiveness (a dead ESC dropped, a weak one scaled)
    PAPER = "paper"  # the allocator is not told; faults are the controller's (the paper)


@dataclass(frozen=True)
class AutopilotConfig:
    rate_hz: float = 400.0
    controller: ControllerKind = ControllerKind.PPATC
    gains: Gains | None = None  # None: the controller's defaults
    estimator: EstimatorKind = EstimatorKind.NAV_FILTER
    estimator_params: EstimatorParams = field(default_factory=lambda: DEFAULT_SUITE_ESTIMATOR)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    fault_allocation: FaultAllocation = FaultAllocation.REALLOCATE
    ascent_m_s: float = 0.25  # SURFACE
    # in flight, an essential sensor silent this long raises the SENSORS failsafe; shorter gaps (a
    # scheduling hiccup of the host) are dead-reckoned. Arming needs every sensor within its own
    # EstimatorParams.stale_after_s (a few periods).
    sensor_timeout_s: float = 0.25
    vehicle: VehicleParams = DEFAULT_VEHICLE
    # funnel loss and sizing (FS_FUNNEL, PPA_RHO_NSIG, PPA_RHO_NAV); `Autopilot.params`, when set,
    # overrides these three live
    fs_funnel: FunnelFailsafeAction = FunnelFailsafeAction.WARN
    funnel_nsigma: float = 3.0
    funnel_widen: bool = True  # False: a requested ρ∞ tighter than n_σ σ is refused

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be positive and finite, got {self.rate_hz!r}")
        for name, kind in (
            ("controller", ControllerKind),
            ("estimator", EstimatorKind),
            ("fault_allocation", FaultAllocation),
        ):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"{name} must be a {kind.__name__}, got {getattr(self, name)!r}")
        if not (math.isfinite(self.ascent_m_s) and self.ascent_m_s > 0):
            raise ValueError(f"ascent_m_s must be positive, got {self.ascent_m_s!r}")
        if not (math.isfinite(self.sensor_timeout_s) and self.sensor_timeout_s > 0):
            raise ValueError(f"sensor_timeout_s must be positive, got {self.sensor_timeout_s!r}")
        if not isinstance(self.fs_funnel, FunnelFailsafeAction):
            raise ValueError(f"fs_funnel must be a FunnelFailsafeAction, got {self.fs_funnel!r}")
        if not (math.isfinite(self.funnel_nsigma) and self.funnel_nsigma >= 0):
            raise ValueError(f"funnel_nsigma must be non-negative, got {self.funnel_nsigma!r}")


# What the controller is told of the loop (autopilot/control/actuator.py): the thrusters' lag is the
# vehicle's (ThrusterSpec.time_constant_s, inverted by the controller), and a command may land up to
# one tick after it is computed (real time: the CAN frame and the ESC; in lockstep it lands at once,
# so this is margin, and the lockstep's emulated timing of 0-2 ticks is held with it).
VEHICLE_LOOP = LoopSpec(command_delay_ticks=1)
# With an estimated state the lag is compensated with a bounded gain (LagCompensator's (L2')): the
# full inversion multiplies the estimate's noise in τ* by 20 at 400 Hz (the heave demand then rang
# at thousands of newtons on the default sensors); 4 shortens the T200's 50 ms to 11.5 ms. λ at least
# 1 s⁻¹ (PPATC's rule (viii)): the velocity estimate's slow error b then leaves a few mm (b/λ), not
# the 30-100 mm the paper's 0.125 s⁻¹ would let the funnel's barrier alone hold back.
ESTIMATED_STATE_LOOP = LoopSpec(command_delay_ticks=1, compensation_gain_max=4.0, lambda_min=1.0)

# The funnel for the real sensors (design.md: ρ∞ ≈ 10 σ with a symmetric funnel, δ = 1, held where
# 3.5 mm broke under 1 mm of noise). σ per DOF is the estimate's accuracy on the default suite, as
# the two-process SIL measured it (RMS error over 50 s of the spiral, USBL outage included): x, y
# 2.5-3.6 cm (USBL + DVL), z 4 mm (pressure, calibrated at the surface), yaw 6 mrad (the compass's
# per-run bias); roll and pitch use the filter's own 2 mrad (their error was 3-5 mrad, so their
# funnel is 4-6 times it). tests/test_sil_e2e.py checks that the true error stays inside.
ESTIMATOR_SIGMA = (0.03, 0.03, 0.01, 0.002, 0.002, 0.01)  # m, m, m, rad, rad, rad
FUNNEL_SIGMAS = 10.0


def estimator_funnel(sigma: tuple[float, ...] = ESTIMATOR_SIGMA) -> FunnelSpec:
    """ρ∞ = 10 σ per DOF, δ = 1, ρ0 at least 3 ρ∞ (the fixed funnel the default sensor suite flew
    in before the funnel was sized from the filter's covariance; kept for the in-process tests)."""
    rho_inf = tuple(FUNNEL_SIGMAS * s for s in sigma)
    return FunnelSpec(rho_inf=rho_inf, delta=1.0, rho0_min=tuple(3.0 * r for r in rho_inf))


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


class SensorSource(Protocol):
    """What the loop needs from the sensor link (`SensorLinkReceiver`)."""

    def poll(self, now: float = math.nan) -> int: ...
    def take(self) -> list[Measurement]: ...
    def set_attitude(self, phi: float, theta: float) -> None: ...
    def last_arrival(self, kind: SensorKind) -> float: ...
    @property
    def last_perfect_arrival(self) -> float: ...
    @property
    def clock_offset_s(self) -> float: ...  # local − plant clock (0 in lockstep)


class ThrusterBus(Protocol):
    """What the loop needs from the thruster bus (`ThrusterCommander`)."""

    def send(self, u: np.ndarray) -> bool: ...
    def poll(self, timeout: float = 0.0) -> None: ...
    @property
    def weights(self) -> np.ndarray: ...
    def state(self, esc_index: int) -> EscState: ...
    def start_fault_injection(
        self,
        esc_index: int,
        kind: int,
        loss: float = 0.5,
        tau_s: float = 5.0,
        period_s: float = 2.0,
        duty: float = 0.5,
        timeout_s: float = 1.0,
        on_done: Callable[[BusInjection], None] | None = None,
    ) -> BusInjection: ...


class Telemetry(Protocol):
    """The MAVLink side (`MavlinkServer`): polled once a tick, told about events."""

    def poll(self, now: float) -> int: ...
    def announce(self, severity: int, text: str) -> None: ...
    def item_reached(self, seq: int) -> None: ...


LOG_DTYPE = np.dtype(
    [
        ("t", "f8"),
        ("armed", "u1"),
        ("mode", "u1"),
        ("failsafe", "u1"),
        ("leg", "i2"),
        ("eta", "f8", (6,)),
        ("eta_dot", "f8", (6,)),
        ("sigma", "f8", (6,)),
        ("cov_pos", "f8", (3, 3)),
        ("cov_vel", "f8", (3, 3)),  # of the NED position and of its rate
        ("eta_d", "f8", (6,)),
        ("eta_d_dot", "f8", (6,)),
        ("e", "f8", (6,)),
        ("lower", "f8", (6,)),
        ("upper", "f8", (6,)),
        ("tau", "f8", (6,)),
        ("achieved_tau", "f8", (6,)),
        ("commands", "f8", (8,)),
        ("weights", "f8", (8,)),
        # funnel_events: DOF re-arms since arming (edge events and new-leg re-arms), rearms per DOF;
        # rho_inf: the ρ∞ per DOF of the funnel flown (0 without one)
        ("mu_hat", "f8"),
        ("funnel_events", "i4"),
        ("rearms", "i4", (6,)),
        ("rho_inf", "f8", (6,)),
        ("stage_s", "f8", (8,)),
        ("clock_offset", "f8"),  # the sensor link's local − plant clock: t − clock_offset is plant time
    ]
)


@dataclass
class _Latest:
    """The newest sample of each kind, for coarse alignment before the filter starts."""

    imu: ImuSample | None = None
    heading: HeadingSample | None = None
    depth: DepthSample | None = None
    usbl: UsblFix | None = None


class Autopilot:
    """The vehicle program's loop body. `tick(now)` once per period (or per lockstep frame)."""

    def __init__(
        self,
        config: AutopilotConfig,
        sensors: SensorSource,
        bus: ThrusterBus,
        timer: TickTimer | None = None,
        log_path: Path | None = None,
    ) -> None:
        self.config = c = config
        self.sensors = sensors
        self.bus = bus
        self.telemetry: Telemetry | None = None
        self.dt = 1.0 / c.rate_hz
        self.timer = timer if timer is not None else TickTimer(c.rate_hz)
        self.model = VehicleModel(c.vehicle)
        loop = VEHICLE_LOOP if c.estimator is EstimatorKind.PERFECT else ESTIMATED_STATE_LOOP
        self.controller = make_controller(c.controller, self.model, c.gains, loop)
        self.allocator = ThrustAllocator.for_vehicle(c.vehicle)
        self.estimator: NavFilter | PerfectStateEstimator
        if c.estimator is EstimatorKind.PERFECT:
            self.estimator = PerfectStateEstimator()
        else:
            self.estimator = NavFilter(c.estimator_params, c.vehicle)
        self._log = (
            RecordLog(log_path, LOG_DTYPE, meta={"rate_hz": c.rate_hz}) if log_path is not None else None
        )

        self.now = 0.0
        self.armed = False
        self.mode = FlightMode.HOLD
        self.failsafe = Failsafe.NONE
        self.mission: tuple[MissionItem, ...] = ()
        self.mission_seq = 0
        self.mission_state = MissionState.NO_MISSION
        self._guidance: MissionGuidance | None = None
        self._hold: Reference | None = None
        self._engage = False  # reset the controller at the next armed tick
        self._flying = False  # the controller has run since arming: the reference is in flight
        self._rearm = False  # re-arm the funnel at the next armed tick
        self._latest = _Latest()
        self._estimate: NavEstimate | None = None
        self._ref = hold_reference(np.zeros(6))
        self._zero_u = np.zeros(N_THRUSTERS)
        self._u = np.zeros(N_THRUSTERS)
        self._tau = np.zeros(6)
        self._achieved = np.zeros(6)
        self._e = np.zeros(6)
        self._lower = np.zeros(6)
        self._upper = np.zeros(6)
        self._mu_hat = 0.0
        self.params: ParamStore | None = None  # live FS_FUNNEL, PPA_RHO_NSIG, PPA_RHO_NAV (else the config's)
        self._requested_funnel = (
            c.gains.funnel
            if isinstance(c.gains, PPATCGains)
            else self.controller.funnel.spec
            if isinstance(self.controller, PPATC)
            else FunnelSpec()
        )
        self._rearms = np.zeros(6, dtype=np.int64)  # DOF re-arms since arming, per DOF
        self._rearms_total = 0
        self._ctl_events = np.zeros(6, dtype=np.int64)  # the controller's Funnel.events as last seen
        self._ctl_events_total = 0
        self._rearm_text_next = -math.inf
        self._rearm_held = 0  # re-arms not announced yet (rate limit)
        self._rearm_held_mask = np.zeros(6, dtype=bool)
        self._rearm_held_t = math.nan
        self._rho_inf = np.zeros(6)  # of the funnel flown
        self._sigma_window = max(1, round(SIGMA_WINDOW_S / HEALTH_PERIOD_S))
        self._sigma_ring = np.full((2 * self._sigma_window, 6), np.nan)  # this window and the one before
        self._sigma_n = 0
        self._funnel_provisional = False  # engaged before the navigation settled: declared once it has
        self._declare = False  # size and engage the funnel at the next armed tick
        self._motor_test: tuple[MotorTest, float] | None = None
        self._next_health = 0.0
        self._next_stats = 0.0
        self._stats_window = max(
            1, round(self.timer.rate_hz * STATS_PERIOD_S)
        )  # ticks behind the telemetry figures
        self._loop_stats = LoopStats(rate_hz=c.rate_hz)
        self._offline_announced = [False] * N_THRUSTERS
        self._aiding_lost = {SensorKind.DVL: False, SensorKind.USBL: False}
        self.events: deque[str] = deque(maxlen=EVENTS_KEPT)  # the latest announcements
        self.autostart: FlightMode | None = None  # arm in this mode once the pre-arm checks pass
        self._prearm_report_at = math.nan  # autostart: when to say next what stops it
        self.estimator_failures = 0

    # ------------------------------------------------------------------------------ the tick
    def tick(self, now: float) -> None:
        T = self.timer
        self.now = now
        self.sensors.poll()
        records = self.sensors.take()
        self.bus.poll()  # ESC Status and NodeStatus in (our NodeStatus out); in lockstep the plant waits
        T.mark(Stage.SENSORS)  # for our command now, so what the bus holds is exactly what it sent by t_k
        est = self._estimate_state(now, records)
        if self.autostart is not None and not self.armed:
            self._autostart()
        T.mark(Stage.ESTIMATOR)
        ref = self._reference(now, est)
        T.mark(Stage.GUIDANCE)
        self._control(now, est, ref)
        T.mark(Stage.CONTROLLER)
        self._allocate()
        T.mark(Stage.ALLOCATION)
        self.bus.send(self._u)
        T.mark(Stage.BUS)
        if now >= self._next_health:
            self._next_health = now + HEALTH_PERIOD_S
            self._check_failsafes(now)
        if self.telemetry is not None:
            self.telemetry.poll(now)
        T.mark(Stage.TELEMETRY)
        if self._log is not None:
            self._log_row(now)
        T.mark(Stage.LOG)

    def _autostart(self) -> None:
        """Arm in the requested mode as soon as nothing stops it (`obfn-autopilot --arm`)."""
        mode = self.autostart
        assert mode is not None
        self.mode = mode
        failures = self.prearm_failures()
        if not failures:
            self.autostart = None
            self.arm()
            return
        if math.isnan(self._prearm_report_at):
            self._prearm_report_at = self.now + PREARM_REPORT_S
        elif self.now >= self._prearm_report_at:  # still waiting: one "PreArm: ..." per failed check
            self._prearm_report_at = self.now + PREARM_REPORT_S
            for reason in failures:
                self._announce(f"PreArm: {reason}", mavlink.MAV_SEVERITY_CRITICAL)

    def _estimate_state(self, now: float, records: list[Measurement]) -> NavEstimate | None:
        est = self.estimator
        try:
            if isinstance(est, NavFilter):
                if not est.initialized:
                    self._align(now, records)
                    if not est.initialized:
                        return None
                est.predict(now, self._achieved)
            for r in records:
                est.feed(r)
            e = est.estimate()
        except RuntimeError:  # perfect mode before the first exact state
            return None
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            self._estimator_failed(exc)  # never a crash of the loop: a fresh filter, and a failsafe
            return None
        if not (np.isfinite(e.eta).all() and np.isfinite(e.eta_dot).all()):
            self._estimator_failed(FloatingPointError("non-finite estimate"))
            return None
        self._estimate = e
        self.sensors.set_attitude(float(e.eta[3]), float(e.eta[4]))
        return e

    def _estimator_failed(self, exc: BaseException) -> None:
        """The filter broke (a singular innovation covariance, a non-finite state): start a fresh
        one, which aligns again from the next samples, and let the failsafe act on the gap."""
        self.estimator_failures += 1
        self._announce(
            f"Failsafe: estimator failed ({type(exc).__name__}: {exc}): restarting it",
            mavlink.MAV_SEVERITY_CRITICAL,
        )
        self._estimate = None
        self._latest = _Latest()
        if isinstance(self.estimator, NavFilter):
            self.estimator = NavFilter(self.config.estimator_params, self.config.vehicle)
        else:
            self.estimator = PerfectStateEstimator()
        if self.armed:
            self._raise(Failsafe.ESTIMATOR, True, "Estimator failed")

    def _align(self, now: float, records: list[Measurement]) -> None:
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
            self._announce(f"Alignment failed: {exc}")
            self._latest = _Latest()
            return
        assert isinstance(self.estimator, NavFilter)
        self.estimator.initialize(now, eta0)
        self._announce("Estimator aligned")

    def _reference(self, now: float, est: NavEstimate | None) -> Reference:
        if not self.armed or est is None:
            return self._ref
        if self.mode is FlightMode.HOLD:
            if self._hold is None:
                self._hold = hold_reference(est.eta)
            self._ref = self._hold
        elif self._guidance is not None:
            ref, progress = self._guidance.update(now)
            if progress.new_leg:
                self._rearm = True
            if self.mode is FlightMode.AUTO:
                if progress.reached is not None and self.telemetry is not None:
                    self.telemetry.item_reached(progress.reached)
                if progress.seq >= 0:
                    self.mission_seq = progress.seq
                if progress.complete and self.mission_state is MissionState.ACTIVE:
                    self.mission_state = MissionState.COMPLETE
                    self._announce("Mission complete: holding at the end")
            self._ref = ref
        return self._ref

    def _control(self, now: float, est: NavEstimate | None, ref: Reference) -> None:
        if not self.armed or est is None:
            self._tau[:] = 0.0
            return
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
                self._new_leg(now, state, ref, ctl.funnel)
            self._rearm = False
        try:
            out = ctl.update(state, ref, self.dt)
        except ValueError as exc:  # non-finite input: command nothing this tick, say why
            self._tau[:] = 0.0
            self._announce(f"Controller refused its input: {exc}")
            return
        self._flying = True
        self._tau[:] = out.tau
        self._e[:] = out.e
        if out.lower is not None and out.upper is not None:
            self._lower[:] = out.lower
            self._upper[:] = out.upper
        self._mu_hat = out.mu_hat
        if out.funnel_events != self._ctl_events_total and isinstance(ctl, PPATC):  # an int compare a tick
            self._edge_events(now, est, ctl.funnel)

    # ------------------------------------------------------------------------ the funnel
    def _param(self, definition: ParamDef, default):
        return self.params.get(definition) if self.params is not None else default

    def _nsigma(self) -> float:
        return float(self._param(P.PPA_RHO_NSIG, self.config.funnel_nsigma))

    def _widen(self) -> bool:
        return bool(self._param(P.PPA_RHO_NAV, int(self.config.funnel_widen)))

    def steady_sigma(self) -> np.ndarray | None:
        """The navigation's steady σ per DOF (the largest over the last SIGMA_WINDOW_S; zeros with
        perfect state), or None before the filter has given one."""
        if self.config.estimator is EstimatorKind.PERFECT:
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
        if self.config.estimator is EstimatorKind.PERFECT:
            return True
        if self._sigma_n < 2 * self._sigma_window:
            return False
        return bool(
            np.all(
                np.nanmax(self._window(0), axis=0)
                >= (1.0 - SETTLED_FALL) * np.nanmax(self._window(1), axis=0)
            )
        )

    def _sample_sigma(self) -> None:
        est = self._estimate
        if est is None or self.config.estimator is EstimatorKind.PERFECT:
            return
        ring = self._sigma_ring
        ring[self._sigma_n % len(ring)] = np.sqrt(np.maximum(np.diag(est.covariance)[:6], 0.0))
        self._sigma_n += 1

    def funnel_failures(
        self, rho_inf: float | None = None, nsigma: float | None = None, widen: bool | None = None
    ) -> list[str]:
        """Why the requested funnel cannot be flown on this navigation (PPA_RHO_NAV = 0 only):
        [] when it can, when the controller has no funnel, or before the filter gives a σ."""
        widen = self._widen() if widen is None else widen
        sigma = self.steady_sigma()
        if widen or sigma is None or not isinstance(self.controller, PPATC):
            return []
        req = self._requested_funnel.rho_inf if rho_inf is None else rho_inf
        reason = funnel_refusal(req, sigma, self._nsigma() if nsigma is None else nsigma)
        return [reason] if reason else []

    def check_param(self, name: str, value: float) -> str:
        """A PARAM_SET the navigation cannot support, refused with the figure ("" to accept)."""
        if name == P.PPA_RHO_INF.name:
            failures = self.funnel_failures(rho_inf=value)
        elif name == P.PPA_RHO_NSIG.name:
            failures = self.funnel_failures(nsigma=value)
        elif name == P.PPA_RHO_NAV.name:
            failures = self.funnel_failures(widen=bool(value))
        else:
            return ""
        return f"{name} = {value:g}: {failures[0]}" if failures else ""

    def _sized_funnel(self, ctl: PPATC, settled: bool) -> FunnelSpec:
        """The requested funnel, widened to n_σ σ of the navigation; a new `Funnel` when it differs."""
        sigma = self.steady_sigma()
        if (
            not settled and sigma is not None and self._sigma_n
        ):  # still falling: its newest σ, not the window's
            sigma = self._sigma_ring[(self._sigma_n - 1) % len(self._sigma_ring)]  # largest (pre-convergence)
        spec = self._requested_funnel
        if sigma is not None and self._widen():
            spec = flight_funnel(spec, sigma, self._nsigma())
        if spec != ctl.funnel.spec:
            ctl.funnel = Funnel(spec)
            wide = np.flatnonzero(np.asarray(spec.rho_inf) > np.asarray(self._requested_funnel.rho_inf))
            if wide.size:
                self._announce(
                    f"Funnel: {'' if settled else 'provisional until the navigation settles: '}"
                    "rho_inf widened to "
                    + ", ".join(f"{DOF_AXES[i]} {spec.rho_inf[i]:.3g} {DOF_UNITS[i]}" for i in wide)
                    + f" ({self._nsigma():g} sigma of the navigation)"
                )
        self._rho_inf[:] = spec.rho_inf
        return spec

    def _engage_controller(self, state: VehicleState, ref: Reference) -> None:
        ctl = self.controller
        if isinstance(ctl, PPATC):
            settled = self.navigation_settled()
            self._sized_funnel(ctl, settled)
            self._funnel_provisional = not settled and self._widen()
            self._declare = False
        ctl.reset(state, ref)
        self._ctl_events[:] = 0
        self._ctl_events_total = 0

    def _declare_funnel(self, now: float, state: VehicleState, ref: Reference, ctl: PPATC) -> None:
        """The navigation has settled: the funnel sized from its steady σ, engaged from the error
        now (the adaptive states kept); announced with the time, the funnel's engagement."""
        spec = self._sized_funnel(ctl, True)
        ctl.funnel.reset(now, tracking_error(state.eta, ref.eta_d))
        self._ctl_events[:] = 0
        self._ctl_events_total = 0
        self._announce(
            f"Funnel: engaged at t={now:.2f} s on the settled navigation: rho_inf "
            + ", ".join(f"{DOF_AXES[i]} {spec.rho_inf[i]:.3g}" for i in range(6))
            + f", delta {min(spec.delta):.2g}..{max(spec.delta):.2g}"
        )

    def _new_leg(self, now: float, state: VehicleState, ref: Reference, f: Funnel) -> None:
        """Re-engage only the DOFs whose error under the new reference lies outside the funnel
        (`Funnel.outside`, the edge test of `Funnel.evaluate`); counted."""
        e = tracking_error(state.eta, ref.eta_d)
        outside = f.outside(now, e)
        if not outside.any():
            return
        f.rearm(now, e, outside)
        self._ctl_events[:] = f.events
        self._ctl_events_total = f.events_total
        self._count_rearms(now, outside.astype(np.int64), "outside the funnel at a new leg")

    def _edge_events(self, now: float, est: NavEstimate, f: Funnel) -> None:
        new = f.events - self._ctl_events
        self._ctl_events[:] = f.events
        self._ctl_events_total = f.events_total
        self._count_rearms(now, new, "left the funnel")
        self._funnel_lost(now, est, new > 0)

    def _count_rearms(self, now: float, new: np.ndarray, why: str) -> None:
        n = int(new.sum())
        self._rearms += new
        self._rearms_total += n
        if now < self._rearm_text_next:  # rate limit: held for the next message
            self._rearm_held += n
            self._rearm_held_mask |= new > 0
            self._rearm_held_t = now
            return
        more = ""
        if self._rearm_held:
            more = (
                f"; {self._rearm_held} more since the last message ({self._dof_list(self._rearm_held_mask)})"
            )
        self._rearm_text_next = now + REARM_TEXT_PERIOD_S
        self._rearm_held = 0
        self._rearm_held_mask[:] = False
        self._announce(
            f"Funnel: {self._dof_list(new > 0)} {why} at t={now:.2f} s, re-armed "
            f"({self._rearms_total} since engagement{more})",
            mavlink.MAV_SEVERITY_WARNING,
        )

    def _flush_rearms(self, now: float) -> None:
        """The re-arms held back by the rate limit, once it allows (HEALTH_PERIOD_S)."""
        if self._rearm_held and now >= self._rearm_text_next:
            self._rearm_text_next = now + REARM_TEXT_PERIOD_S
            text = (
                f"Funnel: {self._rearm_held} more re-arms ({self._dof_list(self._rearm_held_mask)}), the last at "
                f"t={self._rearm_held_t:.2f} s ({self._rearms_total} since engagement)"
            )
            self._rearm_held = 0
            self._rearm_held_mask[:] = False
            self._announce(text, mavlink.MAV_SEVERITY_WARNING)

    @staticmethod
    def _dof_list(mask: np.ndarray) -> str:
        return ", ".join(DOF_NAMES[i] for i in np.flatnonzero(mask))

    def _fs_funnel(self) -> FunnelFailsafeAction:
        return FunnelFailsafeAction(self._param(P.FS_FUNNEL, int(self.config.fs_funnel)))

    def _funnel_lost(self, now: float, est: NavEstimate, mask: np.ndarray) -> None:
        """FS_FUNNEL: hold at the pose the vehicle is at, or surface; once, until cleared."""
        action = self._fs_funnel()
        if action is FunnelFailsafeAction.WARN or self.failsafe & Failsafe.FUNNEL:
            return
        self.failsafe |= Failsafe.FUNNEL
        dofs = self._dof_list(mask)
        if action is FunnelFailsafeAction.HOLD:
            self._announce(
                f"Failsafe: funnel lost ({dofs}) at t={now:.2f} s: holding position",
                mavlink.MAV_SEVERITY_CRITICAL,
            )
            if self.mode is not FlightMode.SURFACE:  # already surfacing: that is safer still
                self._enter(FlightMode.HOLD)
                self._hold = hold_reference(est.eta)  # where it is, not the reference it lost
        else:
            self._announce(
                f"Failsafe: funnel lost ({dofs}) at t={now:.2f} s: surfacing", mavlink.MAV_SEVERITY_CRITICAL
            )
            if self.mode is not FlightMode.SURFACE:
                self._enter(FlightMode.SURFACE)

    def _clear_funnel_failsafe(self) -> None:
        """The operator's mode change or mission start acknowledges a funnel failsafe."""
        if self.failsafe & Failsafe.FUNNEL:
            self.failsafe &= ~Failsafe.FUNNEL
            self._announce("Failsafe cleared: funnel", mavlink.MAV_SEVERITY_CRITICAL)

    def _allocate(self) -> None:
        if not self.armed:
            self._achieved[:] = 0.0
            self._u[:] = self._motor_test_command()
            return
        # the bus's weights are each thruster's effectiveness (thruster_bus.health), in steps
        health = self.bus.weights if self.config.fault_allocation is FaultAllocation.REALLOCATE else None
        if health is not None and not health.any():
            health = None  # every thruster dropped (e.g. before any ESC spoke): do not divide by zero
        res = self.allocator.allocate(self._tau, health)
        self.controller.actuated(res.achieved_tau)  # the lag model and the anti-windup (control/actuator.py)
        self._u[:] = res.commands
        self._achieved[:] = res.achieved_tau

    def _motor_test_command(self) -> np.ndarray:
        if self._motor_test is None:
            return self._zero_u
        test, until = self._motor_test
        if self.now >= until:
            self._motor_test = None
            return self._zero_u
        u = np.zeros(N_THRUSTERS)
        u[test.thruster - 1 : test.thruster - 1 + test.count] = test.command
        return u

    @property
    def guidance(self) -> MissionGuidance | None:
        """The plan being flown (AUTO, SURFACE), or None (HOLD, disarmed)."""
        return self._guidance

    # ------------------------------------------------------------------------ checks and failsafes
    def prearm_failures(self) -> list[str]:
        """Every reason not to arm now (empty: ready)."""
        failures: list[str] = []
        h = self.estimator.health()
        if not h.initialized:
            failures.append(
                "Estimator: not initialised" + (f" ({'; '.join(h.problems)})" if h.problems else "")
            )
        elif not h.converged:
            failures.append("Estimator: not converged (" + "; ".join(h.problems) + ")")
        for k in range(N_THRUSTERS):
            s = self.bus.state(k)
            if s.node_status is None or s.health & ThrusterHealth.OFFLINE:
                failures.append(f"ESC {k + 1} (node {s.node_id}): offline")
            elif s.health & ThrusterHealth.ERROR:
                failures.append(f"ESC {k + 1} (node {s.node_id}): reports an error")
        failures += self._stale_sensors(self.now)
        failures += self.funnel_failures()
        if self.mode is FlightMode.AUTO and not self.mission:
            failures.append("Mission: none loaded for AUTO")
        return failures

    def _stale_sensors(
        self, now: float, kinds: tuple[SensorKind, ...] = ESTIMATED_SENSORS, at_least_s: float = 0.0
    ) -> list[str]:
        """The sensors older than their stale age (and than `at_least_s`), described."""
        out = []
        if self.config.estimator is EstimatorKind.PERFECT:
            age = now - self.sensors.last_perfect_arrival
            if age > max(5.0 * self.dt, at_least_s):
                out.append(
                    "Sensor perfect state: "
                    + ("never received" if math.isinf(age) else f"stale ({age:.2f} s)")
                )
            return out
        p = self.config.estimator_params
        for kind in kinds:
            age = now - self.sensors.last_arrival(kind)
            if age > max(p.stale_after_s(kind), at_least_s):
                out.append(
                    f"Sensor {kind.value}: "
                    + ("never received" if math.isinf(age) else f"stale ({age:.2f} s)")
                )
        return out

    def _check_failsafes(self, now: float) -> None:
        self._sample_sigma()
        self._flush_rearms(now)
        if self._funnel_provisional and self.armed and self.navigation_settled():
            self._funnel_provisional = False
            self._declare = True
        for k in range(N_THRUSTERS):
            offline = bool(self.bus.state(k).health & ThrusterHealth.OFFLINE)
            if offline and not self._offline_announced[k]:
                self._announce(f"ESC {k + 1} offline")
            self._offline_announced[k] = offline
        if isinstance(self.estimator, NavFilter) and self.estimator.initialized:
            for kind in (SensorKind.DVL, SensorKind.USBL):
                stale = bool(self._stale_sensors(now, (kind,)))
                if stale != self._aiding_lost[kind]:
                    self._aiding_lost[kind] = stale
                    self._announce(f"{kind.value.upper()} " + ("lost: dead reckoning" if stale else "back"))
        if not self.armed:
            return
        stale = self._stale_sensors(now, ESSENTIAL_SENSORS, self.config.sensor_timeout_s)
        self._raise(Failsafe.SENSORS, bool(stale), "; ".join(stale))
        est = self._estimate
        bad = est is None or not est.healthy
        self._raise(Failsafe.ESTIMATOR, bad, "Estimator unhealthy")

    def _raise(self, kind: Failsafe, active: bool, reason: str) -> None:
        if active and not self.failsafe & kind:
            self.failsafe |= kind
            self._announce(f"Failsafe: {reason}: surfacing", mavlink.MAV_SEVERITY_CRITICAL)
            if self.mode is not FlightMode.SURFACE:
                self._enter(FlightMode.SURFACE)
        elif not active and self.failsafe & kind:
            self.failsafe &= ~kind
            self._announce(f"Failsafe cleared: {kind.name.lower()}", mavlink.MAV_SEVERITY_CRITICAL)

    def _announce(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.events.append(text)
        log.info("%s", text)
        if self.telemetry is not None:
            self.telemetry.announce(severity, text)

    # ------------------------------------------------------------------------ modes
    def _current_state(self) -> State6:
        """Where a new plan starts: the reference in flight (continuous), else the estimated pose
        and velocity, levelled (a vehicle already on its glide starts on it)."""
        if self.armed and self._flying:
            return State6.of(self._ref)
        if self._estimate is None:
            return State6.at_rest(np.zeros(6))
        return State6.moving(self._estimate.eta, self._estimate.eta_dot)

    def _enter(self, mode: FlightMode, first: int = 0) -> list[str]:
        start = self._current_state()
        if mode is FlightMode.AUTO:
            if not self.mission:
                return ["AUTO: no mission loaded"]
            try:
                legs = build_plan(
                    self.mission[first:], self.now, start, self.config.guidance, first_seq=first
                )
            except ValueError as exc:
                return [f"AUTO: mission cannot be flown: {exc}"]
            self._guidance = MissionGuidance(legs)
            self.mission_state = MissionState.ACTIVE
            self.mission_seq = first
        elif mode is FlightMode.SURFACE:
            self._guidance = surface_plan(self.now, start, self.config.ascent_m_s, self.config.guidance)
            if self.mission_state is MissionState.ACTIVE:
                self.mission_state = MissionState.PAUSED
        else:
            self._guidance = None
            self._hold = hold_reference(start.eta) if self._estimate is not None else None
            if self.mission_state is MissionState.ACTIVE:
                self.mission_state = MissionState.PAUSED
        self.mode = mode
        self._engage = True
        return []

    # ------------------------------------------------------------------------ VehicleInterface
    def arm(self, force: bool = False) -> Sequence[str]:
        if self.armed:
            return []
        failures = [] if force else self.prearm_failures()
        if failures:
            return failures
        self.armed = True
        self._motor_test = None
        self._rearms[:] = 0
        self._rearms_total = 0
        self._rearm_held = 0
        self._rearm_held_mask[:] = False
        self._rearm_text_next = -math.inf
        reasons = self._enter(self.mode)
        if reasons:  # e.g. AUTO without a flyable mission: arm in HOLD instead
            self._enter(FlightMode.HOLD)
            self._announce("Armed in HOLD: " + "; ".join(reasons))
        else:
            self._announce(f"Armed in {self.mode.name}")
        return []

    def disarm(self, force: bool = False) -> Sequence[str]:
        if self.armed:
            self.armed = False
            self._flying = False
            self.failsafe = Failsafe.NONE
            self._tau[:] = 0.0
            self._announce("Disarmed")
        return []

    def set_mode(self, mode: FlightMode) -> Sequence[str]:
        if not isinstance(mode, FlightMode):
            return [f"unknown mode {mode!r}"]
        if not self.armed:
            if mode is FlightMode.AUTO and not self.mission:
                return ["AUTO: no mission loaded"]
            self.mode = mode
            return []
        refused = self.funnel_failures() if mode is FlightMode.AUTO else []  # never refuse HOLD, SURFACE
        if refused:
            return refused
        self._clear_funnel_failsafe()
        if mode is self.mode:
            return []
        return self._enter(mode, self.mission_seq if mode is FlightMode.AUTO else 0)

    def start_mission(self, first: int = 0, last: int = -1) -> Sequence[str]:
        if not self.mission:
            return ["MISSION_START: no mission loaded"]
        if not 0 <= first < len(self.mission):
            return [f"MISSION_START: first item {first} outside 0..{len(self.mission) - 1}"]
        if not self.armed:
            return ["MISSION_START: arm first"]
        refused = self.funnel_failures()
        if refused:
            return refused
        self._clear_funnel_failsafe()
        return self._enter(FlightMode.AUTO, first)

    def set_mission_current(self, seq: int) -> Sequence[str]:
        if not 0 <= seq < len(self.mission):
            return [f"item {seq} outside the mission"]
        self.mission_seq = seq
        if self.armed and self.mode is FlightMode.AUTO:
            return self._enter(FlightMode.AUTO, seq)
        return []

    def mission_changed(self, items: tuple) -> None:
        self.mission = tuple(items)
        self.mission_seq = 0
        self.mission_state = MissionState.NOT_STARTED if items else MissionState.NO_MISSION
        if self.armed and self.mode is FlightMode.AUTO:
            self._announce("Mission replaced in flight: holding")
            self._enter(FlightMode.HOLD)

    def motor_test(self, test: MotorTest) -> Sequence[str]:
        if self.armed:
            return ["Motor test: disarmed only"]
        if not (test.thruster >= 1 and test.thruster + test.count - 1 <= N_THRUSTERS):
            return [
                f"Motor test: thrusters {test.thruster}..{test.thruster + test.count - 1} outside 1..{N_THRUSTERS}"
            ]
        if not (math.isfinite(test.command) and -1.0 <= test.command <= 1.0 and test.duration_s > 0):
            return ["Motor test: command must be in [-1, 1] and duration positive"]
        self._motor_test = (test, self.now + test.duration_s)
        return []

    def inject_failure(self, request: FaultInjection, done: InjectDone) -> Sequence[str]:
        if not request.thrusters or not all(1 <= k <= N_THRUSTERS for k in request.thrusters):
            return [f"Inject failure: thrusters must be 1..{N_THRUSTERS}"]
        pending = set(request.thrusters)
        failed: list[str] = []

        def finished(job: BusInjection) -> None:
            pending.discard(job.esc_index + 1)
            if not job.confirmed:
                failed.append(f"ESC {job.esc_index + 1}: {job.state.value}")
            if not pending:
                done(not failed, "; ".join(failed))

        for k in request.thrusters:
            self.bus.start_fault_injection(
                k - 1,
                int(request.kind),
                loss=request.severity,
                tau_s=max(request.time_constant_s, 1e-3),
                on_done=finished,
            )
        return []

    def on_failsafe(self, event: FailsafeEvent) -> None:
        if not event.active:
            self.failsafe &= ~event.kind
            return
        self.failsafe |= event.kind
        if not self.armed:
            return
        if event.action is GcsFailsafeAction.HOLD and self.mode is FlightMode.AUTO:
            self._enter(FlightMode.HOLD)
        elif event.action is GcsFailsafeAction.SURFACE and self.mode is not FlightMode.SURFACE:
            self._enter(FlightMode.SURFACE)

    def snapshot(self) -> VehicleSnapshot:
        if self.now >= self._next_stats:
            self._next_stats = self.now + STATS_PERIOD_S
            compute, jitter = self.timer.recent(self._stats_window)  # the last second: not the whole ring
            self._loop_stats = LoopStats(
                self.timer.rate_hz,
                compute.p50_s,
                compute.p99_s,
                compute.max_s,
                jitter.p99_s,
                self.timer.overruns,
            )
        est = self._estimate
        esc = tuple(self._esc_telemetry(k) for k in range(N_THRUSTERS))
        return VehicleSnapshot(
            time_s=self.now,
            armed=self.armed,
            mode=self.mode,
            failsafe=self.failsafe,
            eta=est.eta if est is not None else np.zeros(6),
            eta_dot=est.eta_dot if est is not None else np.zeros(6),
            error=self._e.copy(),
            funnel_lower=self._lower.copy(),
            funnel_upper=self._upper.copy(),
            funnel_rearms=self._rearms.astype(float),
            funnel_rho_inf=self._rho_inf.copy(),
            thruster_command=self._u.copy(),
            esc=esc,
            loop=self._loop_stats,
            mission_seq=self.mission_seq,
            mission_state=self.mission_state,
            sensors_healthy=not self.failsafe & Failsafe.SENSORS,
        )

    def _esc_telemetry(self, k: int) -> EscTelemetry:
        s = self.bus.state(k)
        online = s.node_status is not None and not s.health & ThrusterHealth.OFFLINE
        st = s.status
        if st is None:
            return EscTelemetry(online=online, healthy=online and s.health == ThrusterHealth.OK)
        return EscTelemetry(
            float(st.rpm),
            st.voltage_V,
            st.current_A,
            st.temperature_K - KELVIN_OFFSET,
            st.error_count,
            online,
            s.health == ThrusterHealth.OK,
        )

    # ------------------------------------------------------------------------ log
    def _log_row(self, now: float) -> None:
        assert self._log is not None
        r = self._log.row()
        est = self._estimate
        r["t"] = now
        r["armed"] = self.armed
        r["mode"] = int(self.mode)
        r["failsafe"] = int(self.failsafe)
        r["leg"] = self._guidance.current.seq if self._guidance is not None else -1
        if est is not None:
            r["eta"] = est.eta
            r["eta_dot"] = est.eta_dot
            r["sigma"] = np.sqrt(np.maximum(np.diag(est.covariance)[:6], 0.0))
            r["cov_pos"] = est.covariance[:3, :3]
            r["cov_vel"] = est.covariance[6:9, 6:9]
        r["eta_d"] = self._ref.eta_d
        r["eta_d_dot"] = self._ref.eta_d_dot
        r["e"] = self._e
        r["lower"] = self._lower
        r["upper"] = self._upper
        r["tau"] = self._tau
        r["achieved_tau"] = self._achieved
        r["commands"] = self._u
        r["weights"] = self.bus.weights
        r["mu_hat"] = self._mu_hat
        r["funnel_events"] = self._rearms_total
        r["rearms"] = self._rearms
        r["rho_inf"] = self._rho_inf
        r["stage_s"] = self.timer.current  # this tick's stage times so far
        r["clock_offset"] = self.sensors.clock_offset_s

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
