"""The simulated OBFN: truth model with model error, ocean current, thrusters with faults, sensors.

State x = [η; ν] (12), integrated by classic fixed-step RK4 at `internal_rate_hz` (default 1 kHz).
Over one step [t, t + h] the body force is held (zero-order hold) at τ = B0 · T̄, with T̄ each
thruster's delivered thrust averaged exactly over the step (its first-order lag has a closed-form
mean), and the current is held at its value at t (eq. 31 is stepped exactly after the RK4 step).
`advance_to(t)` takes whole steps and then one shorter step, so it reaches any requested time
exactly: the lockstep loop needs that.

Seeds: one integer seeds everything through numpy SeedSequence.spawn, one independent stream for
the model error, the current and the sensors each.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from autopilot.vehicle.model import VehicleModel
from autopilot.vehicle.params import DEFAULT_VEHICLE, VehicleParams
from sil_plant.world.current import CurrentConfig, OceanCurrent
from sil_plant.world.model_error import PAPER_MODEL_ERROR, perturbed_params
from sil_plant.world.sensors import SensorFrame, SensorSuite, SensorSuiteConfig
from sil_plant.world.thrusters import ThrusterBank, ThrusterFault

STEP_EPS = 1e-9  # a remainder below this fraction of a step is round-off, not a step


@dataclass(frozen=True)
class TruthState:
    """The exact state at time t (arrays are read-only copies)."""

    t: float
    eta: np.ndarray  # [x, y, z, φ, θ, ψ] NED position [m] and ZYX Euler angles [rad]
    nu: np.ndarray  # [u, v, w, p, q, r] body velocity over ground [m/s, rad/s]
    eta_dot: np.ndarray  # J(η)ν
    nu_dot: np.ndarray  # body acceleration from eq. (1) under the forces acting at t
    current_ned: np.ndarray  # (3,) [m/s]
    thrust_N: np.ndarray  # (8,) delivered, faults applied
    effectiveness: np.ndarray  # (8,) 1 − k_i(t) (STUCK counts as 0: the command has no effect)
    tau: np.ndarray  # (6,) B0 · thrust_N [N, N·m]


def _six(name: str, values: tuple[float, ...]) -> tuple[float, ...]:
    a = np.asarray(values, dtype=float)
    if a.shape != (6,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 6 finite numbers, got {values!r}")
    return tuple(float(v) for v in a)


def seed_streams(
    seed: int, model_seed: int | None = None, current_seed: int | None = None
) -> tuple[np.random.SeedSequence, np.random.SeedSequence, np.random.SeedSequence]:
    """The plant's three streams, model error, current and sensors: SeedSequence(seed).spawn(3);
    `model_seed` / `current_seed`, when given, replace the model-error or the current stream by
    that seed's own (SeedSequence(that seed).spawn(3)[0] or [1]), so that a campaign can cross them."""
    ss_model, ss_current, ss_sensors = np.random.SeedSequence(seed).spawn(3)
    if model_seed is not None:
        ss_model = np.random.SeedSequence(model_seed).spawn(3)[0]
    if current_seed is not None:
        ss_current = np.random.SeedSequence(current_seed).spawn(3)[1]
    return ss_model, ss_current, ss_sensors


@dataclass(frozen=True)
class PlantConfig:
    seed: int = 0
    model_seed: int | None = None  # None: from `seed` (seed_streams)
    current_seed: int | None = None
    internal_rate_hz: float = 1000.0
    eta0: tuple[float, ...] = (0.0,) * 6
    nu0: tuple[float, ...] = (0.0,) * 6
    model_error: float = PAPER_MODEL_ERROR  # fraction; 0 = the truth is the nominal model
    current: CurrentConfig = field(default_factory=CurrentConfig)
    sensors: SensorSuiteConfig = field(default_factory=SensorSuiteConfig)
    thruster_time_constant_s: float | None = None  # None: the ThrusterSpec's; 0: instantaneous
    faults: tuple[tuple[int, ThrusterFault], ...] = ()  # (thruster index 0-7, fault) schedule
    vehicle: VehicleParams = DEFAULT_VEHICLE  # the nominal parameters

    def __post_init__(self) -> None:
        for name in ("seed", "model_seed", "current_seed"):
            v = getattr(self, name)
            if (v is not None or name == "seed") and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
                raise ValueError(f"{name} must be a non-negative integer, got {v!r}")
        if not (
            isinstance(self.internal_rate_hz, float | int)
            and math.isfinite(self.internal_rate_hz)
            and self.internal_rate_hz > 0
        ):
            raise ValueError(f"internal_rate_hz must be positive and finite, got {self.internal_rate_hz!r}")
        object.__setattr__(self, "eta0", _six("eta0", self.eta0))
        object.__setattr__(self, "nu0", _six("nu0", self.nu0))
        if not (math.isfinite(self.model_error) and 0.0 <= self.model_error < 1.0):
            raise ValueError(f"model_error must be a fraction in [0, 1), got {self.model_error!r}")
        tc = self.thruster_time_constant_s
        if tc is not None and not (math.isfinite(tc) and tc >= 0):
            raise ValueError(f"thruster_time_constant_s must be None or non-negative, got {tc!r}")
        if not isinstance(self.current, CurrentConfig) or not isinstance(self.sensors, SensorSuiteConfig):
            raise ValueError("current and sensors must be CurrentConfig and SensorSuiteConfig")
        faults = tuple(self.faults)
        n = self.vehicle.n_thrusters
        for entry in faults:
            if not (isinstance(entry, tuple) and len(entry) == 2 and isinstance(entry[1], ThrusterFault)):
                raise ValueError(f"each fault is (thruster index, ThrusterFault), got {entry!r}")
            i = entry[0]
            if isinstance(i, bool) or not isinstance(i, int | np.integer) or not 0 <= i < n:
                raise ValueError(f"fault thruster index must be an integer in 0..{n - 1}, got {i!r}")
        object.__setattr__(self, "faults", faults)


def _ro(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


class Plant:
    """The vehicle in its world. set_commands(u) → advance_to(t) → truth() / sensor_frame()."""

    def __init__(self, config: PlantConfig | None = None) -> None:
        self.config = c = config if config is not None else PlantConfig()
        ss_model, ss_current, ss_sensors = seed_streams(c.seed, c.model_seed, c.current_seed)
        self.nominal_params = c.vehicle
        self.truth_params = perturbed_params(c.vehicle, c.model_error, np.random.default_rng(ss_model))
        self.model = VehicleModel(self.truth_params)
        self.current = OceanCurrent(c.current, np.random.default_rng(ss_current))
        self.thrusters = ThrusterBank(
            self.truth_params.thruster, self.truth_params.n_thrusters, c.thruster_time_constant_s
        )
        for index, fault in c.faults:
            self.thrusters.set_fault(index, fault)
        self.sensors = SensorSuite(c.sensors, ss_sensors)
        self.h = 1.0 / c.internal_rate_hz
        self._B0 = self.model.B0
        self._current_ned = self.current.current_ned if c.current.enabled else None  # live view
        self._f = self.model.state_derivative
        self._x = np.array(c.eta0 + c.nu0, dtype=float)
        self._tau = np.zeros(6)
        self._t = 0.0
        self.steps = 0  # RK4 steps taken
        self.sensors.poll(self.truth())

    # -- inputs ----------------------------------------------------------------------------------
    def set_commands(self, u: np.ndarray) -> None:
        """Thruster commands in [-1, 1] (8,), held until the next call."""
        self.thrusters.set_commands(u)

    def set_fault(self, index: int, fault: ThrusterFault) -> None:
        self.thrusters.set_fault(index, fault)

    def clear_fault(self, index: int) -> None:
        self.thrusters.clear_fault(index)

    # -- time ------------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self._t

    def advance_to(self, t: float) -> None:
        """Integrate from the current time to exactly t (whole steps, then one shorter step)."""
        if not math.isfinite(t) or t < self._t:
            raise ValueError(f"cannot advance from t = {self._t!r} s to t = {t!r} s")
        h, t0, sensors = self.h, self._t, self.sensors
        n = int((t - t0) / h + STEP_EPS)
        for k in range(1, n + 1):
            self._step(h)
            self._t = t0 + k * h
            if self._t >= sensors.next_event - STEP_EPS * h:
                sensors.poll(self.truth())
        rest = t - self._t
        if rest > STEP_EPS * h:
            self._step(rest)
        self._t = t
        if not np.all(np.isfinite(self._x)):
            raise FloatingPointError(f"plant state became non-finite by t = {t} s: {self._x}")
        if t >= sensors.next_event - STEP_EPS * h:
            sensors.poll(self.truth())

    def _step(self, h: float) -> None:
        """One RK4 step of eq. (1) with τ and the current held over the step."""
        thrust = self.thrusters.step(h, self._t)
        tau = np.dot(self._B0, thrust, out=self._tau)
        self.model.rk4_step(self._x, tau, self._current_ned, h)  # compiled (autopilot/vehicle/kernels.py)
        self.current.step(h)
        self.steps += 1

    # -- outputs ---------------------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        """x = [η; ν] (a copy)."""
        return self._x.copy()

    def truth(self) -> TruthState:
        thrust = self.thrusters.thrust_N
        tau = self._B0 @ thrust
        current = self.current.current_ned.copy()
        xdot = self._f(self._x, tau, self._current_ned)
        return TruthState(
            t=self._t,
            eta=_ro(self._x[:6].copy()),
            nu=_ro(self._x[6:].copy()),
            eta_dot=_ro(xdot[:6]),
            nu_dot=_ro(xdot[6:]),
            current_ned=_ro(current),
            thrust_N=_ro(thrust),
            effectiveness=_ro(self.thrusters.effectiveness(self._t)),
            tau=_ro(tau),
        )

    def sensor_frame(self) -> SensorFrame:
        """The newest record of every sensor available at the plant's time."""
        return self.sensors.frame(self._t)
