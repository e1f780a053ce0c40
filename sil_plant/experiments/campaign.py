"""The paper's simulation campaign, in process (issues 3 and 16): plant, controller, allocator,
perfect sensors (or the default suite through the navigation filter, `RunSpec.sensors`), no
network, at the autopilot's loop rate.

Cases ("Numerical simulations and comparisons"): the paper's spiral with the Gauss–Markov current
of eq. (31), 20 % model error, and a fault on thruster T-1:
- abrupt:    eq. (32), 50 % loss of effectiveness from t = 30 s;
- incipient: eq. (33), 50 % · (1 − e^(−(t − 15)/5)) from t = 15 s;
- low-gain:  the abrupt case with the control gains λ and K2 halved (Figures 15-20).
Controllers (`RunSpec.label`, the name results.json uses): PPATC (discrete-time-safe robust
term), PPATC-paper (eq. 20 + 22 literally), ATC (eqs. 35-37), PID (the stock ArduSub-style gains),
PID-matched (`PIDGains.bandwidth_matched`: the PID with PPATC's closed-loop bandwidth), and the
ablation rows PPATC-no-robust (`PPATCGains.use_robust_term = False`) and PPATC-no-rbf
(`use_rbf = False`). Every PPATC variant starts from the controller's DEFAULT gains
(`PPATCGains()`), so a redesign of the defaults reaches the campaign without an edit here. Every
controller is told the loop it flies (`loop_spec`: the lag and the state delay as flown, through
`autopilot.control.actuator.LoopSpec`). Estimator → controller → allocator is the vehicle's own
`autopilot.pipeline.Pipeline` (`make_pipeline`: the perfect-state estimator, the spec's controller,
engaged at the first tick), the code autopilot/app.py runs: tests/test_pipeline.py holds the two
to bit-identical commands.

The loop (issue 16, item 2). `LOOPS["ideal"]` is the paper's idealisation: thrust instantaneous
(τ = B0 u, thruster time constant 0) and the exact state of this very instant. `LOOPS["realistic"]`
is the plant's own default thruster spin-up lag (`ThrusterSpec.time_constant_s` of DEFAULT_VEHICLE,
50 ms) and one tick of state delay: at tick i the controller is handed the truth of tick
i − delay_ticks (stamped with the current time, as a loop that reads its last estimate does; a
fixed ring buffer holds the states in flight; the first d ticks see the node on its glide before
engagement, η0 − k T η̇0, k = d − i).

The yardstick (ground_tools/yardstick.py). Before a run starts its funnel is declared from the
spec alone: FunnelSpec()'s k and δ, ρ∞ (the default, or `RunSpec.rho_inf`), and
ρ0 = max(|e0|/z_engage, ρ0_min) from the campaign's fixed initial offset, engaged at t = 0, never
moved. PPATC flies that same funnel (its ρ∞ is overridden with the declared one); every other
controller is judged on it. The true error against it, plus every re-arm of PPATC's own funnel
(`ControlOutput.funnel_events`, timed), is the run's `Verdict`. ATC and PID have no funnel: 0
re-arms.

Choices the paper leaves open (its Table 3 of initial values is missing):
- the vehicle starts 2 cm / 0.01 rad off the reference pose, moving with the reference's
  velocity: the node is already on its glide when the controller engages. (Engaging from rest
  while the reference moves at 0.55 m/s asks for well over 1 kN in heave for an instant.)
- thrust limits are the T200's, through the allocator.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from enum import Enum
from pathlib import Path

import numpy as np

from autopilot.allocation import ThrustAllocator
from autopilot.control import (
    ControllerKind,
    FunnelSpec,
    LoopSpec,
    PIDGains,
    PPATCGains,
    Reference,
    make_controller,
)
from autopilot.control.actuator import MAX_DELAY_TICKS
from autopilot.control.funnel import branch_bounds, performance
from autopilot.control.types import tracking_error
from autopilot.estimation import (
    DEFAULT_SUITE_ESTIMATOR,
    EstimatorKind,
    PerfectState,
    PerfectStateEstimator,
    SensorFrontEnd,
    SensorProcessing,
    make_estimator,
)
from autopilot.guidance.helix import Helix, paper_spiral
from autopilot.pipeline import (
    ESTIMATED_STATE_LOOP,
    HEALTH_PERIOD_S,
    FixedPath,
    Pipeline,
    ReferenceSource,
    TickResult,
)
from autopilot.vehicle.model import VehicleModel, kinematics
from autopilot.vehicle.params import DEFAULT_VEHICLE, GRAVITY_M_S2, SEA_WATER_DENSITY_KG_M3, VehicleParams
from ground_tools.run_record import RunRecord, RunRecorder
from ground_tools.yardstick import DeclaredFunnel, Verdict, judge
from sil_plant.world.measurement_records import RecordConverter
from sil_plant.world.model_error import PAPER_MODEL_ERROR
from sil_plant.world.plant import Plant, PlantConfig
from sil_plant.world.sensors import ATMOSPHERE_PA, SensorMode, SensorSuiteConfig
from sil_plant.world.thrusters import FaultKind, ThrusterFault

DEFAULT_LOOP_RATE_HZ = 400.0  # see autopilot/control/ppatc.py: 2.6x the paper gain's ZOH limit
INITIAL_OFFSET = (0.02, -0.02, 0.02, 0.01, -0.01, 0.01)  # m, m, m, rad, rad, rad
FAULTED_THRUSTER = 0  # T-1
PLANT_DEFAULT_LAG_S = DEFAULT_VEHICLE.thruster.time_constant_s  # 0.05 s: the T200 spin-up lag


@dataclass(frozen=True)
class Loop:
    """What stands between the controller and the plant: thruster lag (s) and state delay (ticks)."""

    name: str
    lag_s: float
    delay_ticks: int


LOOPS = {
    "ideal": Loop("ideal", 0.0, 0),  # the paper's: τ = B0 u, exact state without delay
    "realistic": Loop("realistic", PLANT_DEFAULT_LAG_S, 1),  # the plant's lag, one tick of delay
}
SENSOR_MODES = ("perfect", "default")  # default: the plant's sensor suite through the NavFilter
# The default suite's world: its sensors (SensorSuiteConfig of the scenario's [sensors] table), its
# outage left out, as bench/default_sensors_abrupt.toml flies it
DEFAULT_SENSOR_WORLD = Path(__file__).resolve().parents[2] / "scenarios" / "default_usbl_outage.toml"
ABLATIONS = {"robust": "PPATC-no-robust", "rbf": "PPATC-no-rbf"}


class PaperCase(Enum):
    ABRUPT = "abrupt"
    INCIPIENT = "incipient"
    LOW_GAIN = "low-gain"


@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run. `thrust_scale` shrinks every thruster's limits (Remark 5's sweep).

    lag_s: thruster first-order time constant (s; 0 = instantaneous, the paper's).
    delay_ticks: the controller sees the state of that many ticks ago (0 = the paper's).
    ablate: None, "robust" (PPATC without its robust term) or "rbf" (without its RBF network).
    rho_inf: None (FunnelSpec's default) or ρ∞ for all six DOFs (m and rad), or six values: the
      funnel PPATC flies and the declared one every controller is judged on.
    sensors: "perfect" (the exact state) or "default" (the plant's default sensor suite through the
      vehicle's navigation filter; `make_pipeline`, `fly`).
    pid_tuning: "stock" (PIDGains()) or "matched" (PIDGains.bandwidth_matched).
    stop_on_violation: end the run at the first sample outside the declared funnel or the first
      re-arm (the feasibility sweep needs only held / not held).
    """

    case: PaperCase
    controller: ControllerKind
    loop_rate_hz: float = DEFAULT_LOOP_RATE_HZ
    duration_s: float = 60.0
    seed: int = 1
    thrust_scale: float = 1.0
    limit_k2: bool = True  # False: PPATC with the paper's K2 uncapped (loop-rate study)
    lag_s: float = 0.0
    delay_ticks: int = 0
    ablate: str | None = None
    rho_inf: float | tuple[float, ...] | None = None
    sensors: str = "perfect"
    pid_tuning: str = "stock"
    stop_on_violation: bool = False

    def __post_init__(self) -> None:
        if not (self.loop_rate_hz > 0 and math.isfinite(self.loop_rate_hz)):
            raise ValueError(f"loop rate must be positive, got {self.loop_rate_hz!r}")
        if not self.duration_s > 0:
            raise ValueError(f"duration must be positive, got {self.duration_s!r}")
        if not 0 < self.thrust_scale <= 10:
            raise ValueError(f"thrust_scale must lie in (0, 10], got {self.thrust_scale!r}")
        if not (
            isinstance(self.lag_s, float | int) and math.isfinite(self.lag_s) and 0.0 <= self.lag_s <= 1.0
        ):
            raise ValueError(f"lag_s must be a thruster time constant in [0, 1] s, got {self.lag_s!r}")
        d = self.delay_ticks
        if isinstance(d, bool) or not isinstance(d, int | np.integer) or not 0 <= d <= MAX_DELAY_TICKS:
            raise ValueError(f"delay_ticks must be an integer in 0..{MAX_DELAY_TICKS}, got {d!r}")
        if self.ablate is not None:
            if self.ablate not in ABLATIONS:
                raise ValueError(f"ablate must be None or one of {sorted(ABLATIONS)}, got {self.ablate!r}")
            if self.controller is not ControllerKind.PPATC:
                raise ValueError(f"the ablation is of PPATC, not of {self.controller.value}")
        if self.rho_inf is not None:
            values = np.atleast_1d(np.asarray(self.rho_inf, dtype=float))
            if values.shape not in ((1,), (6,)) or not np.all(np.isfinite(values)) or values.min() <= 0:
                raise ValueError(f"rho_inf must be None or one positive number or six, got {self.rho_inf!r}")
        if self.sensors not in SENSOR_MODES:
            raise ValueError(f"sensors must be one of {SENSOR_MODES}, got {self.sensors!r}")
        if self.sensors == "default" and self.delay_ticks != 0:
            raise ValueError(
                "delay_ticks must be 0 with the default sensors: the estimate's age is the sensors' own"
            )
        if self.pid_tuning not in ("stock", "matched"):
            raise ValueError(f"pid_tuning must be 'stock' or 'matched', got {self.pid_tuning!r}")
        if self.pid_tuning == "matched" and self.controller is not ControllerKind.PID:
            raise ValueError("pid_tuning='matched' is a PID tuning")

    @property
    def label(self) -> str:
        if self.ablate is not None:
            return ABLATIONS[self.ablate]
        if self.controller is ControllerKind.PID and self.pid_tuning == "matched":
            return "PID-matched"
        return self.controller.value

    @property
    def loop(self) -> str:
        """ "ideal", "realistic", or "custom" for any other lag/delay pair."""
        for loop in LOOPS.values():
            if self.lag_s == loop.lag_s and self.delay_ticks == loop.delay_ticks:
                return loop.name
        return "custom"

    @classmethod
    def for_label(cls, label: str, case: PaperCase, **kwargs) -> RunSpec:
        """The spec of a campaign label (`CONTROLLER_LABELS`)."""
        if label == "PID-matched":
            return cls(case, ControllerKind.PID, pid_tuning="matched", **kwargs)
        for key, name in ABLATIONS.items():
            if label == name:
                return cls(case, ControllerKind.PPATC, ablate=key, **kwargs)
        return cls(case, ControllerKind(label), **kwargs)


CONTROLLER_LABELS = tuple(k.value for k in ControllerKind) + ("PID-matched",) + tuple(ABLATIONS.values())


def case_fault(case: PaperCase) -> ThrusterFault:
    """Eq. (32) for the abrupt and low-gain cases, eq. (33) for the incipient one (50 % loss)."""
    if case is PaperCase.INCIPIENT:
        return ThrusterFault(FaultKind.INCIPIENT, onset_s=15.0, loss=0.5, tau_s=5.0)
    return ThrusterFault(FaultKind.ABRUPT, onset_s=30.0, loss=0.5)


def vehicle_for(spec: RunSpec) -> VehicleParams:
    thr = DEFAULT_VEHICLE.thruster
    return replace(
        DEFAULT_VEHICLE,
        thruster=replace(
            thr,
            max_forward_N=thr.max_forward_N * spec.thrust_scale,
            max_reverse_N=thr.max_reverse_N * spec.thrust_scale,
        ),
    )


def funnel_for(spec: RunSpec) -> FunnelSpec:
    """FunnelSpec's defaults with the spec's ρ∞, if it sets one (ρ0_min raised to 2 ρ∞ where it
    would not exceed it, as eq. 5 needs); δ = 1 with the default sensors."""
    base = PPATCGains().funnel
    if spec.sensors == "default":  # the navigation's error has either sign: δ = 1
        base = replace(base, delta=(1.0,) * 6)
    if spec.rho_inf is None:
        return base
    rho_inf = np.broadcast_to(np.asarray(spec.rho_inf, dtype=float), (6,))
    rho0_min = np.maximum(np.asarray(base.rho0_min), 2.0 * rho_inf)
    return replace(base, rho_inf=tuple(float(v) for v in rho_inf), rho0_min=tuple(float(v) for v in rho0_min))


def gains_for(spec: RunSpec) -> PPATCGains | PIDGains:
    """The controller's DEFAULT gains, λ and K2 halved in the low-gain case, the spec's funnel and
    ablation applied. PID has neither λ nor K2: the stock PID keeps its own gains in every case;
    PID-matched is matched to PPATC's gains of the case (so the low-gain case halves it too)."""
    gains = PPATCGains()
    if spec.case is PaperCase.LOW_GAIN:
        gains = replace(gains, adaptive=gains.adaptive.scaled(0.5))
    if spec.rho_inf is not None or spec.sensors == "default":
        gains = replace(gains, funnel=funnel_for(spec))
    if spec.controller is ControllerKind.PID:
        if spec.pid_tuning == "matched":
            return PIDGains.bandwidth_matched(gains.funnel, gains.adaptive)
        return PIDGains()
    if not spec.limit_k2:
        gains = replace(gains, limit_k2=False)
    if spec.ablate == "robust":
        gains = replace(gains, use_robust_term=False)
    elif spec.ablate == "rbf":
        gains = replace(gains, use_rbf=False)
    return gains


def loop_spec(spec: RunSpec) -> LoopSpec:
    """What the controller is told of the loop it flies: the plant's thruster lag and the state's
    age, exactly as flown (`autopilot.control.actuator.LoopSpec`; PPATC-paper ignores it)."""
    return LoopSpec(actuator_lag_s=float(spec.lag_s), state_delay_ticks=int(spec.delay_ticks))


def make_pipeline(
    spec: RunSpec, vehicle: VehicleParams, plan: ReferenceSource, front_end: SensorFrontEnd | None = None
) -> Pipeline:
    """The vehicle's pipeline (autopilot/pipeline.py) as the campaign flies it: the spec's
    controller, gains and loop, the allocator without ESC health (faults are the controller's, as in
    the paper), engaged at the first tick with an estimate on `plan`. Perfect sensors: the exact
    state (`PerfectStateEstimator`). Default sensors: the vehicle's navigation filter
    (`make_estimator(NAV_FILTER)` with `front_end`, DEFAULT_SUITE_ESTIMATOR, restarted on a failure
    as the app does), the controller told the vehicle's ESTIMATED_STATE_LOOP (its command delay,
    bounded lag compensation and λ floor) with the spec's thruster lag, and the funnel sized from
    the filter's σ by the pipeline (provisional until the navigation settles, then declared)."""
    gains = gains_for(spec)
    requested = gains.funnel if isinstance(gains, PPATCGains) else FunnelSpec()
    if spec.sensors == "perfect":
        controller = make_controller(spec.controller, VehicleModel(vehicle), gains, loop_spec(spec))
        pipeline = Pipeline(
            PerfectStateEstimator(),
            controller,
            ThrustAllocator.for_vehicle(vehicle),
            1.0 / spec.loop_rate_hz,
            requested,
            perfect_state=True,
        )
    else:
        fe = front_end if front_end is not None else SensorFrontEnd()
        loop = replace(ESTIMATED_STATE_LOOP, actuator_lag_s=float(spec.lag_s))
        controller = make_controller(spec.controller, VehicleModel(vehicle), gains, loop)

        def estimator():
            return make_estimator(EstimatorKind.NAV_FILTER, DEFAULT_SUITE_ESTIMATOR, vehicle, fe)

        pipeline = Pipeline(
            estimator(),
            controller,
            ThrustAllocator.for_vehicle(vehicle),
            1.0 / spec.loop_rate_hz,
            requested,
            restart_estimator=estimator,
        )
    pipeline.fly(plan)
    pipeline.request_engage()
    return pipeline


def sensor_config(spec: RunSpec) -> SensorSuiteConfig:
    """The plant's sensor suite: perfect, or the default world's (DEFAULT_SENSOR_WORLD)."""
    if spec.sensors == "perfect":
        return SensorSuiteConfig(mode=SensorMode.PERFECT)
    from sil_plant.scenarios.scenario import load_scenario  # the scenario module imports the plant's world

    return load_scenario(DEFAULT_SENSOR_WORLD).plant.sensors


def calibrated_front_end(plant: Plant) -> SensorFrontEnd:
    """The estimator's front end with the surface pressure the vehicle's boot calibration measures
    (the standard atmosphere plus the pressure sensor's per-run offset; the SIL's vehicle boots at
    the surface and takes it over 1 s, `--surface-calibration`): the campaign's vehicle starts on its
    glide at depth, where no calibration can be flown."""
    offset_pa = plant.sensors.depth.offset * SEA_WATER_DENSITY_KG_M3 * GRAVITY_M_S2
    return SensorFrontEnd(SensorProcessing(surface_pressure_pa=ATMOSPHERE_PA + offset_pa))


def initial_state(ref: Reference) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """η0 = η_d(0) + offset and ν0 = J(η0)⁻¹ η̇_d(0)."""
    eta0 = ref.eta_d + np.asarray(INITIAL_OFFSET)
    nu0 = np.linalg.solve(kinematics(eta0), ref.eta_d_dot)
    return tuple(float(v) for v in eta0), tuple(float(v) for v in nu0)


def observer_funnel(spec: FunnelSpec, e0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The funnel PPATC engages at t = 0: ρ0 per DOF, and the branch (a, b) of eq. (6)."""
    rho0 = np.maximum(np.abs(e0) / spec.z_engage, np.asarray(spec.rho0_min))
    a, b = branch_bounds(np.asarray(spec.delta), e0)
    return rho0, a, b


NAV_ENGAGE_S = 15.0  # default sensors: the declared funnel engages here (bench/default_sensors_abrupt.toml)
# the navigation filter's steady σ of η on the paper's spiral with the default suite (m, rad),
# measured once (bench/bench_funnel.py), and the funnel the fleet declares from it: ρ∞ = 3σ
NAV_SIGMA = (0.0496, 0.0487, 0.0029, 0.0050, 0.0054, 0.0090)
NAV_RHO_INF = tuple(round(3.0 * s, 6) for s in NAV_SIGMA)


def declared_funnel(spec: RunSpec) -> DeclaredFunnel:
    """The funnel the run is judged on, from the spec alone, before the run: FunnelSpec's k, δ and
    ρ∞ (or the spec's), ρ0 = max(|e0|/z_engage, ρ0_min) from the fixed initial offset, t_e = 0.
    Default sensors: ρ∞ the spec's (ask for what the navigation can hold: the pipeline flies at
    least 3σ of the filter), δ = 1 (the navigation's error has either sign), engaged at NAV_ENGAGE_S
    with ρ0 = 3ρ∞ (the pipeline's ρ0_min for a funnel sized from σ), as the bench declares it."""
    funnel = funnel_for(spec)
    if spec.sensors == "default":
        rho_inf = np.asarray(funnel.rho_inf)
        return DeclaredFunnel(
            rho0=tuple(3.0 * rho_inf),
            k=funnel.k,
            rho_inf=funnel.rho_inf,
            delta=funnel.delta,
            engaged_at_s=NAV_ENGAGE_S,
        )
    ref0 = paper_spiral().reference(0.0)
    eta0, _ = initial_state(ref0)
    e0 = tracking_error(np.asarray(eta0), ref0.eta_d)
    rho0, _, _ = observer_funnel(funnel, e0)
    return DeclaredFunnel(
        rho0=tuple(rho0), k=funnel.k, rho_inf=funnel.rho_inf, delta=funnel.delta, engaged_at_s=0.0
    )


def convergence_time(spec: FunnelSpec, rho0: np.ndarray) -> float:
    """When ρ(t) of eq. (5) comes within 10 % of ρ∞ in every DOF."""
    rho_inf, k = np.asarray(spec.rho_inf), np.asarray(spec.k)
    return float(np.max(np.log(np.maximum(rho0 - rho_inf, 1e-300) / (0.1 * rho_inf)) / k).clip(min=0.0))


@dataclass(frozen=True)
class NavTrace:
    """Default sensors: the navigation filter's estimate against the truth at the loop rate (NaN
    before the filter aligned): error η̂ − η (angles wrapped), η̇'s, and the filter's σ of both."""

    t: np.ndarray  # (n,)
    error: np.ndarray  # (n, 6)
    sigma: np.ndarray  # (n, 12) of η and η̇
    cov_xy: np.ndarray  # (n, 2, 2) the filter's covariance of (x, y)
    rate_error: np.ndarray  # (n, 6) η̇ estimate − truth

    def nees_xy(self) -> np.ndarray:
        """The 2-dof NEES of the horizontal position, (n,)."""
        e = self.error[:, :2]
        inv = np.linalg.inv(np.where(np.isfinite(self.cov_xy), self.cov_xy, np.eye(2)))
        return np.where(np.isfinite(e).all(axis=1), np.einsum("ni,nij,nj->n", e, inv, e), np.nan)


@dataclass(frozen=True)
class FlightSetup:
    """What one node of a fleet flies beyond its `RunSpec` (the defaults are the paper's case):
    its reference, its fault (None: the case's, `case_fault`; FaultKind.NONE: healthy) on its
    thruster (0-based), and the plant's seeds and model error (`PlantConfig`; `RunSpec.seed` is
    the plant's `seed`)."""

    helix: Helix | None = None  # None: paper_spiral()
    fault: ThrusterFault | None = None
    thruster: int = FAULTED_THRUSTER
    model_seed: int | None = None
    current_seed: int | None = None
    model_error: float = PAPER_MODEL_ERROR


# observe(t, plant, tick): after the tick's commands reached the plant's thrusters, before it advances
TickObserver = Callable[[float, Plant, TickResult], None]


@dataclass(frozen=True)
class Flight:
    """One run: its record, its verdict on the declared funnel and PPATC's re-arm times (s)."""

    spec: RunSpec
    record: RunRecord
    verdict: Verdict
    rearm_times: tuple[float, ...]
    stopped_early: bool = False
    nav: NavTrace | None = None  # default sensors only
    saturated_ticks: int = 0  # ticks where the allocator could not meet the demand

    def as_json(self) -> dict:
        """The yardstick's interface fields and what was flown."""
        doc = self.verdict.as_json()
        doc["loop"] = {
            "name": self.spec.loop,
            "thruster_lag_s": self.spec.lag_s,
            "state_delay_ticks": self.spec.delay_ticks,
            "loop_rate_hz": self.spec.loop_rate_hz,
            "sensors": self.spec.sensors,
        }
        doc["rearm_times_s"] = list(self.rearm_times[:100])
        doc["stopped_early_at_s"] = float(self.record.t[-1]) if self.stopped_early else None
        return doc


def fly(spec: RunSpec, setup: FlightSetup | None = None, observe: TickObserver | None = None) -> Flight:
    """One closed-loop run of the paper's spiral (or `setup`'s reference, fault and seeds), judged
    on its declared funnel. Perfect sensors: the exact state (delayed by the spec's ticks). Default
    sensors: the plant's suite, its records made measurements (`RecordConverter`) for the vehicle's
    pipeline and navigation filter, whose σ is sampled and whose funnel is declared at the app's
    health rate (HEALTH_PERIOD_S). `observe` sees every tick (the fleet's fault detector)."""
    setup = setup if setup is not None else FlightSetup()
    helix = setup.helix if setup.helix is not None else paper_spiral()
    ref0 = helix.reference(0.0)
    eta0, nu0 = initial_state(ref0)
    vehicle = vehicle_for(spec)
    fault = setup.fault if setup.fault is not None else case_fault(spec.case)
    faults = () if fault.kind is FaultKind.NONE else ((setup.thruster, fault),)
    sensors = sensor_config(spec)
    plant = Plant(
        PlantConfig(
            seed=spec.seed,
            model_seed=setup.model_seed,
            current_seed=setup.current_seed,
            eta0=eta0,
            nu0=nu0,
            model_error=setup.model_error,
            sensors=sensors,
            thruster_time_constant_s=float(spec.lag_s),
            faults=faults,
            vehicle=vehicle,
        )
    )
    default = spec.sensors == "default"
    front_end = calibrated_front_end(plant) if default else None
    pipeline = make_pipeline(spec, vehicle, FixedPath(helix.reference), front_end)
    converter = RecordConverter(sensors) if default else None
    declared = declared_funnel(spec)  # written down before the first tick
    e0 = tracking_error(np.asarray(eta0), ref0.eta_d)
    lower_f, upper_f = branch_bounds(np.asarray(declared.delta), e0)  # eq. (6): a ρ < e < b ρ
    rho0 = np.asarray(declared.rho0)
    rho_inf, k = np.asarray(declared.rho_inf), np.asarray(declared.k)

    dt = 1.0 / spec.loop_rate_hz
    n = round(spec.duration_s * spec.loop_rate_hz) + 1
    rec = RunRecorder(spec.label, n, rho_inf, declared.t_converged)
    d = int(spec.delay_ticks)
    ring_eta = np.empty((d + 1, 6))  # the states in flight: slot i % (d + 1) holds tick i's
    ring_eta_dot = np.empty((d + 1, 6))
    nav_err = np.full((n, 6), np.nan) if default else None
    nav_sig = np.full((n, 12), np.nan) if default else None
    nav_cov = np.full((n, 2, 2), np.nan) if default else None
    nav_rate = np.full((n, 6), np.nan) if default else None
    next_health = 0.0
    rearms: list[float] = []
    events_seen = 0
    stopped = False
    saturated = 0
    for i in range(n):
        t = i * dt
        truth = plant.truth()
        if default:
            out = pipeline.step(converter.convert(t, plant.sensor_frame()), t)
            est = out.estimate
            if est is not None:
                err = est.eta - truth.eta
                err[3:] = (err[3:] + math.pi) % (2.0 * math.pi) - math.pi
                nav_err[i] = err
                nav_sig[i] = np.sqrt(np.maximum(np.diag(est.covariance), 0.0))
                nav_cov[i] = est.covariance[:2, :2]
                nav_rate[i] = est.eta_dot - truth.eta_dot
            if t >= next_health - 1e-9:
                next_health = t + HEALTH_PERIOD_S
                pipeline.sample_sigma()
                pipeline.check_declaration(True)
        else:
            if i == 0:  # ticks −d..−1: the node on its glide before engagement, η0 − k T η̇0
                for back in range(1, d + 1):
                    ring_eta[-back % (d + 1)] = truth.eta - (back * dt) * truth.eta_dot
                    ring_eta_dot[-back % (d + 1)] = truth.eta_dot
            ring_eta[i % (d + 1)] = truth.eta
            ring_eta_dot[i % (d + 1)] = truth.eta_dot
            seen = (i - d) % (d + 1)  # tick i − d's slot
            out = pipeline.step((PerfectState(t, ring_eta[seen], ring_eta_dot[seen]),), t)
        if out.funnel_events > events_seen:
            rearms.extend([t] * (out.funnel_events - events_seen))
            events_seen = out.funnel_events
        plant.set_commands(out.u)
        if observe is not None:
            observe(t, plant, out)
        saturated += out.saturated
        ref = out.reference
        rho = performance(max(t - declared.engaged_at_s, 0.0), rho0, rho_inf, k)[0]
        lo, hi = lower_f * rho, upper_f * rho
        rec.add(t, truth.eta, ref.eta_d, hi, lo, truth.tau, truth.thrust_N, out.u, out.mu_hat)
        if spec.stop_on_violation and t >= declared.engaged_at_s:
            e = tracking_error(truth.eta, ref.eta_d)
            if [r for r in rearms if r >= declared.engaged_at_s] or not (np.all(e > lo) and np.all(e < hi)):
                stopped = i + 1 < n
                break
        if i + 1 < n:
            plant.advance_to((i + 1) * dt)
    record = rec.finish(fault_onsets=tuple((f.onset_s, i) for i, f in faults))
    verdict = judge(record.t, record.error, declared, np.asarray(rearms))
    nav = None
    if default:
        m = record.t.size
        nav = NavTrace(record.t, nav_err[:m], nav_sig[:m], nav_cov[:m], nav_rate[:m])
    return Flight(spec, record, verdict, tuple(rearms), stopped, nav, saturated)


def run(spec: RunSpec) -> RunRecord:
    """One closed-loop run of the paper's spiral; returns the record at the loop rate."""
    return fly(spec).record


def _pool_map(fn, specs: list[RunSpec], workers: int, progress: bool) -> list:
    if workers <= 1 or len(specs) == 1:
        return [fn(s) for s in specs]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(fn, s) for s in specs]
        if progress:
            from obfn_protocol.progress import progress_bar

            for _ in progress_bar(iterable=futures, desc="runs", unit="run"):
                _.result()
        return [f.result() for f in futures]


def run_many(specs: list[RunSpec], workers: int = 2, progress: bool = False) -> list[RunRecord]:
    """Runs in a process pool (one run per task); records in the order of `specs`."""
    return _pool_map(run, specs, workers, progress)


def fly_many(specs: list[RunSpec], workers: int = 2, progress: bool = False) -> list[Flight]:
    """`fly` in a process pool; flights in the order of `specs`."""
    return _pool_map(fly, specs, workers, progress)
