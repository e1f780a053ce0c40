"""The Autopilot: the vehicle program's composition. One tick polls the sensor link and the thruster
bus, runs the control pipeline (`autopilot.pipeline`: estimator → guidance → controller → allocator),
lets the mode manager (`autopilot.mode_manager`: arming, modes, mission progress, pre-arm checks,
failsafes as a transition table) act on what it reported, sends the thruster command, and polls the
MAVLink side; thin adapters here turn the typed events (`autopilot.events`) into STATUSTEXT and log
lines, and the pipeline's state into the telemetry snapshot and the log row.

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
are kept. From then on the funnel follows the navigation (PPA_RHO_FOLLOW = 1, the default): each
DOF's ρ∞ moved to n_σ × the newest σ when that is more than 10 % off, never below the declaration,
ρ continuous (`Pipeline._follow_navigation`, announced "Funnel: rho_inf follows the navigation:
..."; not a re-arm). PPA_RHO_NAV = 0: refused (PPA_RHO_NAV = 0: arming, a mode change and a PARAM_SET are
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
    FunnelSpec,
    Gains,
    LoopSpec,
    PPATCGains,
    make_controller,
)
from autopilot.estimation import (
    DEFAULT_SUITE_ESTIMATOR,
    EstimatorKind,
    EstimatorParams,
    Measurement,
    SensorFrontEnd,
    SensorKind,
    SensorProcessing,
    make_estimator,
)
from autopilot.events import Event, EventCode, Severity, event
from autopilot.guidance.mission import (
    GuidanceConfig,
    MissionGuidance,
    build_plan,
    hold_reference,
    surface_plan,
)
from autopilot.loop import Stage, TickTimer, open_log
from autopilot.mavlink.vehicle_api import (
    EscTelemetry,
    Failsafe,
    FailsafeEvent,
    FaultInjection,
    FunnelFailsafeAction,
    InjectDone,
    LoopStats,
    MissionState,
    MotorTest,
    VehicleSnapshot,
)
from autopilot.mode_manager import PREARM_REPORT_S, ModeManager
from autopilot.params_store import ParamStore
from autopilot.pipeline import (
    DOF_AXES,
    DOF_UNITS,
    ESTIMATED_STATE_LOOP,
    HEALTH_PERIOD_S,
    SETTLED_FALL,
    SIGMA_WINDOW_S,
    VEHICLE_LOOP,
    Pipeline,
    TickResult,
    dof_list,
    flight_funnel,
    funnel_refusal,
)
from autopilot.vehicle.model import VehicleModel
from autopilot.vehicle.params import DEFAULT_VEHICLE, VehicleParams
from obfn_protocol import params as P
from obfn_protocol.dataflash import AUTOPILOT_MESSAGES, DataFlashLog
from obfn_protocol.events import AIDING_SENSORS, EVENT_IDS, dof_bits
from obfn_protocol.mission import MissionItem
from obfn_protocol.modes import FlightMode
from obfn_protocol.params import ParamDef
from obfn_protocol.thrusters import N_THRUSTERS
from thruster_bus.commander import EscState
from thruster_bus.commander import FaultInjection as BusInjection
from thruster_bus.health import ThrusterHealth
from thruster_bus.messages import KELVIN_OFFSET

log = logging.getLogger(__name__)

__all__ = [  # what other modules import from here (the pipeline's names re-exported)
    "DOF_AXES",
    "DOF_UNITS",
    "ESTIMATED_STATE_LOOP",
    "HEALTH_PERIOD_S",
    "PREARM_REPORT_S",
    "SETTLED_FALL",
    "SIGMA_WINDOW_S",
    "VEHICLE_LOOP",
    "Autopilot",
    "AutopilotConfig",
    "EstimatorKind",
    "FaultAllocation",
    "estimator_funnel",
    "flight_funnel",
    "funnel_refusal",
]

ESTIMATED_SENSORS = (SensorKind.IMU, SensorKind.HEADING, SensorKind.DEPTH, SensorKind.DVL, SensorKind.USBL)
# Without these the attitude or depth is lost at once: stale in flight → SURFACE. A stale DVL or
# USBL leaves dead reckoning, announced; the estimator's own health (its position σ) decides after.
ESSENTIAL_SENSORS = (SensorKind.IMU, SensorKind.HEADING, SensorKind.DEPTH)
EVENTS_KEPT = 256
STATS_PERIOD_S = 1.0  # loop percentiles for telemetry
REARM_TEXT_PERIOD_S = 1.0  # at most one "Funnel: ... re-armed" STATUSTEXT this often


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
    # heading and depth from the raw compass and pressure readings (the surface calibration)
    sensor_processing: SensorProcessing = field(default_factory=SensorProcessing)
    # what the controller is told of the loop (None: VEHICLE_LOOP with perfect state, else
    # ESTIMATED_STATE_LOOP)
    loop: LoopSpec | None = None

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


class SensorSource(Protocol):
    """What the loop needs from the sensor link (`SensorLinkReceiver`)."""

    def poll(self, now: float = math.nan) -> int: ...
    def take(self) -> list[Measurement]: ...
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
    def report_event(self, code: EventCode, severity: int, data: tuple, t_s: float) -> None: ...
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


ESC_LOG_HZ = 10.0  # ESC messages in the DataFlash log
MODE_EVENTS = frozenset(
    (
        EventCode.ARMED,
        EventCode.ARMED_IN_HOLD,
        EventCode.DISARMED,
        EventCode.MODE_CHANGED,
        EventCode.MISSION_COMPLETE,
        EventCode.MISSION_REPLACED,
    )
)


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
        perfect = c.estimator is EstimatorKind.PERFECT
        loop = c.loop if c.loop is not None else VEHICLE_LOOP if perfect else ESTIMATED_STATE_LOOP
        controller = make_controller(c.controller, self.model, c.gains, loop)
        requested = (
            c.gains.funnel
            if isinstance(c.gains, PPATCGains)
            else controller.funnel.spec
            if isinstance(controller, PPATC)
            else FunnelSpec()
        )
        self.params: ParamStore | None = None  # live FS_FUNNEL, PPA_RHO_NSIG, PPA_RHO_NAV (else the config's)
        self.front_end = SensorFrontEnd(c.sensor_processing)  # kept across a restart of the filter
        self.pipeline = Pipeline(
            make_estimator(c.estimator, c.estimator_params, c.vehicle, self.front_end),
            controller,
            ThrustAllocator.for_vehicle(c.vehicle),
            self.dt,
            requested,
            restart_estimator=lambda: make_estimator(
                c.estimator, c.estimator_params, c.vehicle, self.front_end
            ),
            perfect_state=perfect,
            nsigma=self._nsigma,
            widen=self._widen,
            follow=self._follow,
            n_thrusters=N_THRUSTERS,
        )
        self.modes = ModeManager(self)
        self._log = (
            open_log(log_path, LOG_DTYPE, AUTOPILOT_MESSAGES, meta={"rate_hz": c.rate_hz})
            if log_path is not None
            else None
        )
        # the DataFlash log's event messages (a RecordLog has none)
        self._df = self._log if isinstance(self._log, DataFlashLog) else None
        self._esc_log_every = max(1, round(c.rate_hz / ESC_LOG_HZ))
        self._esc_log_k = 0
        self.now = 0.0
        self._zero_u = np.zeros(N_THRUSTERS)
        self._rearm_text_next = -math.inf
        self._rearm_held = 0  # re-arms not announced yet (rate limit)
        self._rearm_held_mask = np.zeros(6, dtype=bool)
        self._rearm_held_t = math.nan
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
        self.typed_events: deque[Event] = deque(maxlen=EVENTS_KEPT)  # the same, as typed events

    # ------------------------------------------------------------------------ state (the mode manager's)
    @property
    def armed(self) -> bool:
        return self.modes.armed

    @property
    def mode(self) -> FlightMode:
        return self.modes.mode

    @mode.setter
    def mode(self, mode: FlightMode) -> None:
        self.modes.mode = mode

    @property
    def failsafe(self) -> Failsafe:
        return self.modes.failsafe

    @failsafe.setter
    def failsafe(self, value: Failsafe) -> None:
        self.modes.failsafe = value

    @property
    def mission(self) -> tuple[MissionItem, ...]:
        return self.modes.mission

    @property
    def mission_seq(self) -> int:
        return self.modes.mission_seq

    @property
    def mission_state(self) -> MissionState:
        return self.modes.mission_state

    @property
    def autostart(self) -> FlightMode | None:
        """Arm in this mode once the pre-arm checks pass (None: do not)."""
        return self.modes.autostart

    @autostart.setter
    def autostart(self, mode: FlightMode | None) -> None:
        self.modes.autostart = mode

    @property
    def estimator(self):
        return self.pipeline.estimator

    @estimator.setter
    def estimator(self, estimator) -> None:
        self.pipeline.estimator = estimator

    @property
    def controller(self):
        return self.pipeline.controller

    @property
    def allocator(self) -> ThrustAllocator:
        return self.pipeline.allocator

    @property
    def estimator_failures(self) -> int:
        return self.pipeline.estimator_failures

    @property
    def guidance(self) -> MissionGuidance | None:
        """The plan being flown (AUTO, SURFACE), or None (HOLD, disarmed)."""
        return self.pipeline.plan  # type: ignore[return-value]

    # ------------------------------------------------------------------------------ the tick
    def tick(self, now: float) -> None:
        T = self.timer
        self.now = self.modes.now = now
        self.sensors.poll()
        records = self.sensors.take()
        self.bus.poll()  # ESC Status and NodeStatus in (our NodeStatus out); in lockstep the plant waits
        T.mark(Stage.SENSORS)  # for our command now, so what the bus holds is exactly what it sent by t_k
        pl = self.pipeline
        est = pl.estimate(records, now)
        self.report(pl.take_events())
        if self.modes.autostart is not None and not self.modes.armed:
            self.modes.autostart_tick()
            self._report_modes()
        T.mark(Stage.ESTIMATOR)
        armed = self.modes.armed
        # the bus's weights are each thruster's effectiveness (thruster_bus.health), in steps
        health = (
            self.bus.weights if armed and self.config.fault_allocation is FaultAllocation.REALLOCATE else None
        )
        idle = None if armed else self._motor_test_command()
        result = pl.command(now, est, armed, health, idle, T.mark)
        self._act_on(result)
        self.bus.send(pl.u)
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

    def _act_on(self, r: TickResult) -> None:
        """The mode manager on the tick's result: mission progress, the funnel's events and loss."""
        reached = self.modes.progress(r.progress)
        if reached is not None and self.telemetry is not None:
            self.telemetry.item_reached(reached)
        self._report_modes()
        self.report(r.events)
        if r.funnel_lost is not None and r.funnel_lost.any():
            self.modes.funnel_lost(self._fs_funnel(), dof_list(r.funnel_lost))
            if self.modes.events:
                self._report_modes()

    # ------------------------------------------------------------------------ events → STATUSTEXT, log
    def report(self, events: Sequence[Event]) -> None:
        """The pipeline's typed events announced (the re-arms rate-limited); an estimator failure
        in flight raises the ESTIMATOR failsafe."""
        for ev in events:
            code = ev.code
            if code is EventCode.FUNNEL_EDGE_REARM or code is EventCode.FUNNEL_LEG_REARM:
                new, total = ev.data
                why = (
                    "left the funnel"
                    if code is EventCode.FUNNEL_EDGE_REARM
                    else "outside the funnel at a new leg"
                )
                self._rearm_text(ev.t, new, total, why, code)
                continue
            self._announce_event(ev)
            if code is EventCode.ESTIMATOR_FAILED and self.modes.armed:
                self.modes.raise_failsafe(Failsafe.ESTIMATOR, True, "Estimator failed")
                self._report_modes()

    def _report_modes(self) -> None:
        for ev in self.modes.take_events():
            self._announce_event(ev)

    def _announce_event(self, ev: Event) -> None:
        self.typed_events.append(ev)
        if self._df is not None:
            self._log_event(ev)
        self._announce(ev.text, ev.severity)
        if self.telemetry is not None:
            self.telemetry.report_event(ev.code, int(ev.severity), ev.data, self._event_time(ev))

    def _event_time(self, ev: Event) -> float:
        """When the event happened: its own time, or now for one that carries none."""
        return ev.t if math.isfinite(ev.t) else self.now

    def _log_event(self, ev: Event) -> None:
        """EV (the code's index), and MODE, ERR or FEV where the event is one (DataFlash log)."""
        df, t, code = self._df, self._event_time(ev), ev.code
        df.event("EV", t, EVENT_IDS[code])  # the EVENT id on the wire too
        if code in MODE_EVENTS:
            df.event("MODE", t, int(self.mode), int(self.mode), 0)  # Rsn 0: not logged
        elif code in (EventCode.FAILSAFE_RAISED, EventCode.FAILSAFE_CLEARED, EventCode.FUNNEL_LOST):
            df.event("ERR", t, int(self.failsafe) & 0xFF, 0 if code is EventCode.FAILSAFE_CLEARED else 1)
        elif code.value.startswith("funnel_"):
            total = int(self.pipeline.rearms_total)
            mask = dof_bits(self.pipeline.rearms)
            df.event("FEV", t, EVENT_IDS[code], total, mask)

    def _announce(self, text: str, severity: int = Severity.INFO) -> None:
        self.events.append(text)
        if self._df is not None:
            self._df.event("MSG", self.now, text)
        log.info("%s", text)
        if self.telemetry is not None:
            self.telemetry.announce(int(severity), text)

    def _rearm_text(self, now: float, new: np.ndarray, total: int, why: str, code: EventCode) -> None:
        """A re-arm announced at WARNING, at most one per REARM_TEXT_PERIOD_S (the others held back
        and counted in the next message, or in a summary once the period is over)."""
        n = int(new.sum())
        if now < self._rearm_text_next:  # rate limit: held for the next message
            self._rearm_held += n
            self._rearm_held_mask |= new > 0
            self._rearm_held_t = now
            return
        more = ""
        if self._rearm_held:
            more = f"; {self._rearm_held} more since the last message ({dof_list(self._rearm_held_mask)})"
        self._rearm_text_next = now + REARM_TEXT_PERIOD_S
        self._rearm_held = 0
        self._rearm_held_mask[:] = False
        self._announce(
            f"Funnel: {dof_list(new > 0)} {why} at t={now:.2f} s, re-armed ({total} since engagement{more})",
            Severity.WARNING,
        )
        if self.telemetry is not None:
            self.telemetry.report_event(code, Severity.WARNING, (dof_bits(new > 0),), now)

    def _flush_rearms(self, now: float) -> None:
        """The re-arms held back by the rate limit, once it allows (HEALTH_PERIOD_S)."""
        if self._rearm_held and now >= self._rearm_text_next:
            self._rearm_text_next = now + REARM_TEXT_PERIOD_S
            text = (
                f"Funnel: {self._rearm_held} more re-arms ({dof_list(self._rearm_held_mask)}), the last at "
                f"t={self._rearm_held_t:.2f} s ({self.pipeline.rearms_total} since engagement)"
            )
            bits = dof_bits(self._rearm_held_mask)
            self._rearm_held = 0
            self._rearm_held_mask[:] = False
            self._announce(text, Severity.WARNING)
            if self.telemetry is not None:
                self.telemetry.report_event(EventCode.FUNNEL_REARMS_HELD, Severity.WARNING, (bits,), now)

    # ------------------------------------------------------------------------ the mode manager's port
    def plan_auto(self, first: int) -> list[str]:
        start = self.pipeline.current_state(self.armed)
        try:
            legs = build_plan(self.mission[first:], self.now, start, self.config.guidance, first_seq=first)
        except ValueError as exc:
            return [f"AUTO: mission cannot be flown: {exc}"]
        self.pipeline.fly(MissionGuidance(legs))
        return []

    def plan_surface(self) -> None:
        start = self.pipeline.current_state(self.armed)
        self.pipeline.fly(surface_plan(self.now, start, self.config.ascent_m_s, self.config.guidance))

    def plan_hold(self, here: bool) -> None:
        pl = self.pipeline
        if here:  # where the vehicle is, not the reference it lost
            assert pl.estimate_ is not None
            pl.hold_at(hold_reference(pl.estimate_.eta))
            return
        start = pl.current_state(self.armed)
        pl.hold_at(hold_reference(start.eta) if pl.estimate_ is not None else None)

    def engage(self) -> None:
        self.pipeline.request_engage()

    def started(self) -> None:
        self._motor_test = None
        self.pipeline.arm()
        self._rearm_held = 0
        self._rearm_held_mask[:] = False
        self._rearm_text_next = -math.inf

    def stopped(self) -> None:
        self.pipeline.disarm()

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
        pl = self.pipeline
        pl.sample_sigma()
        self._flush_rearms(now)
        pl.check_declaration(self.armed)
        for k in range(N_THRUSTERS):
            offline = bool(self.bus.state(k).health & ThrusterHealth.OFFLINE)
            if offline and not self._offline_announced[k]:
                self._announce_event(
                    event(EventCode.ESC_OFFLINE, f"ESC {k + 1} offline", t=now, data=(k + 1,))
                )
            self._offline_announced[k] = offline
        est = pl.estimator
        if est.aligns and est.initialized:
            for kind in (SensorKind.DVL, SensorKind.USBL):
                stale = bool(self._stale_sensors(now, (kind,)))
                if stale != self._aiding_lost[kind]:
                    self._aiding_lost[kind] = stale
                    text = f"{kind.value.upper()} " + ("lost: dead reckoning" if stale else "back")
                    code = EventCode.AIDING_LOST if stale else EventCode.AIDING_BACK
                    self._announce_event(event(code, text, t=now, data=(AIDING_SENSORS.index(kind.value),)))
        if not self.armed:
            return
        stale = self._stale_sensors(now, ESSENTIAL_SENSORS, self.config.sensor_timeout_s)
        self.modes.raise_failsafe(Failsafe.SENSORS, bool(stale), "; ".join(stale))
        e = pl.estimate_
        self.modes.raise_failsafe(Failsafe.ESTIMATOR, e is None or not e.healthy, "Estimator unhealthy")
        self._report_modes()

    # ------------------------------------------------------------------------ the funnel's settings
    def _param(self, definition: ParamDef, default):
        return self.params.get(definition) if self.params is not None else default

    def _nsigma(self) -> float:
        return float(self._param(P.PPA_RHO_NSIG, self.config.funnel_nsigma))

    def _widen(self) -> bool:
        return bool(self._param(P.PPA_RHO_NAV, int(self.config.funnel_widen)))

    def _follow(self) -> bool:
        return bool(self._param(P.PPA_RHO_FOLLOW, 1))

    def _fs_funnel(self) -> FunnelFailsafeAction:
        return FunnelFailsafeAction(self._param(P.FS_FUNNEL, int(self.config.fs_funnel)))

    def steady_sigma(self) -> np.ndarray | None:
        return self.pipeline.steady_sigma()

    def navigation_settled(self) -> bool:
        return self.pipeline.navigation_settled()

    def funnel_failures(
        self, rho_inf: float | None = None, nsigma: float | None = None, widen: bool | None = None
    ) -> list[str]:
        """Why the requested funnel cannot be flown on this navigation (`Pipeline.funnel_failures`)."""
        return self.pipeline.funnel_failures(rho_inf, nsigma, widen)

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

    # ------------------------------------------------------------------------ VehicleInterface
    def arm(self, force: bool = False) -> Sequence[str]:
        out = self.modes.arm(force)
        self._report_modes()
        return out

    def disarm(self, force: bool = False) -> Sequence[str]:
        out = self.modes.disarm(force)
        self._report_modes()
        return out

    def set_mode(self, mode: FlightMode) -> Sequence[str]:
        out = self.modes.set_mode(mode)
        self._report_modes()
        return out

    def start_mission(self, first: int = 0, last: int = -1) -> Sequence[str]:
        out = self.modes.start_mission(first, last)
        self._report_modes()
        return out

    def set_mission_current(self, seq: int) -> Sequence[str]:
        out = self.modes.set_mission_current(seq)
        self._report_modes()
        return out

    def mission_changed(self, items: tuple) -> None:
        self.modes.mission_changed(items)
        self._report_modes()

    def on_failsafe(self, event: FailsafeEvent) -> None:
        self.modes.on_failsafe(event)
        self._report_modes()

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

    # ------------------------------------------------------------------------ telemetry and log adapters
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
        pl = self.pipeline
        est = pl.estimate_
        esc = tuple(self._esc_telemetry(k) for k in range(N_THRUSTERS))
        return VehicleSnapshot(
            time_s=self.now,
            armed=self.armed,
            mode=self.mode,
            failsafe=self.failsafe,
            eta=est.eta if est is not None else np.zeros(6),
            eta_dot=est.eta_dot if est is not None else np.zeros(6),
            error=pl.e.copy(),
            funnel_lower=pl.lower.copy(),
            funnel_upper=pl.upper.copy(),
            funnel_rearms=pl.rearms.astype(float),
            funnel_rho_inf=pl.rho_inf.copy(),
            thruster_command=pl.u.copy(),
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

    def _log_row(self, now: float) -> None:
        assert self._log is not None
        pl = self.pipeline
        c, i = self._log.columns()  # each field's column, this row's index (cheaper than a row's fields)
        est = pl.estimate_
        guidance = self.guidance
        c["t"][i] = now
        c["armed"][i] = self.armed
        c["mode"][i] = int(self.mode)
        c["failsafe"][i] = int(self.failsafe)
        c["leg"][i] = guidance.current.seq if guidance is not None else -1
        if est is not None:
            cov = est.covariance
            c["eta"][i] = est.eta
            c["eta_dot"][i] = est.eta_dot
            # σ = √max(P_ii, 0) of η's six on Python floats, bit for bit np.sqrt(np.maximum(·, 0)):
            # −0 and negatives give +0, NaN stays NaN
            c["sigma"][i] = [math.sqrt(v) if v > 0.0 or v != v else 0.0 for v in cov.diagonal()[:6].tolist()]
            c["cov_pos"][i] = cov[:3, :3]
            c["cov_vel"][i] = cov[6:9, 6:9]
        ref = pl.ref
        c["eta_d"][i] = ref.eta_d
        c["eta_d_dot"][i] = ref.eta_d_dot
        c["e"][i] = pl.e
        c["lower"][i] = pl.lower
        c["upper"][i] = pl.upper
        c["tau"][i] = pl.tau
        c["achieved_tau"][i] = pl.achieved
        c["commands"][i] = pl.u
        c["weights"][i] = self.bus.weights
        c["mu_hat"][i] = pl.mu_hat
        c["funnel_events"][i] = pl.rearms_total
        c["rearms"][i] = pl.rearms
        c["rho_inf"][i] = pl.rho_inf
        c["stage_s"][i] = self.timer.current  # this tick's stage times so far
        c["clock_offset"][i] = self.sensors.clock_offset_s
        if self._df is not None:
            self._esc_log_k += 1
            if self._esc_log_k >= self._esc_log_every:  # ESC telemetry at ESC_LOG_HZ
                self._esc_log_k = 0
                for k in range(N_THRUSTERS):
                    st = self.bus.state(k).status
                    if st is not None:
                        self._df.event(
                            "ESC",
                            now,
                            k,
                            float(st.rpm),
                            st.voltage_V,
                            st.current_A,
                            st.temperature_K - KELVIN_OFFSET,
                            st.error_count,
                        )

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
