"""Sensor models for the estimator: IMU, compass heading, pressure depth, DVL, USBL; and a perfect
mode that gives the exact η and η̇ (the paper's Assumption 1).

Each sensor samples the truth at its own rate and hands out its record `latency_s` later (a fixed
ring buffer holds the records in flight). The plant offers the truth at its internal steps, so a
sample is taken at the first step at or after its due time: its timestamp `t` is the true time of
the truth it measured (jitter ≤ one internal step, none when the rates divide the step grid).
Sensors sit at the body origin, axes aligned with the body; lever arms are neglected.

Noise figures (1σ, white unless stated; the class each one stands for is named on its config):
datasheet numbers where quoted, the rest assumed and marked so. Every sensor draws from its own
numpy Generator spawned from the plant's seed, so turning one off does not change the others.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum, auto
from typing import TYPE_CHECKING

import numpy as np

from autopilot.vehicle.model import rotation
from autopilot.vehicle.params import GRAVITY_M_S2, SEA_WATER_DENSITY_KG_M3

if TYPE_CHECKING:
    from sil_plant.world.plant import TruthState

ATMOSPHERE_PA = 101_325.0
_DUE_EPS_S = 1e-9  # a sample due at t is taken at a truth time ≥ t − this (float round-off)
_DEG = math.pi / 180.0
_SIGNED_FIELDS = frozenset({"inclination_rad", "seabed_depth_m", "transceiver_ned_m"})  # checked apart


def _check(name: str, value: float, *, positive: bool) -> None:
    ok = math.isfinite(value) and (value > 0 if positive else value >= 0)
    if not ok:
        raise ValueError(
            f"{name} must be {'positive' if positive else 'non-negative'} and finite, got {value!r}"
        )


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


class SensorMode(Enum):
    REALISTIC = auto()  # noise, bias, latency as configured
    PERFECT = auto()  # every sensor exact and without latency, plus the exact pose (Assumption 1)


# -- configurations -------------------------------------------------------------------------------
@dataclass(frozen=True)
class ImuConfig:
    """Tactical-grade MEMS IMU, Analog Devices ADIS16495-1 class. Datasheet: gyro angular random
    walk 0.09 °/√h, in-run bias stability 0.8 °/h; accelerometer in-run bias stability 3.2 µg.
    Assumed: velocity random walk 0.008 m/s/√h, turn-on biases, bias random walks sized so the
    bias wanders by about the in-run stability in 100 s; filter latency neglected."""

    rate_hz: float = 200.0
    latency_s: float = 0.0
    gyro_noise_density: float = 0.09 * _DEG / 60.0  # rad/s/√Hz (ARW 0.09 °/√h)
    gyro_bias_sigma: float = 5e-5  # rad/s, turn-on (≈ 10 °/h, assumed)
    gyro_bias_walk: float = 4e-7  # rad/s/√s (assumed)
    accel_noise_density: float = 0.008 / 60.0  # m/s²/√Hz (VRW 0.008 m/s/√h, assumed)
    accel_bias_sigma: float = 1e-3  # m/s², turn-on (≈ 0.1 mg, assumed)
    accel_bias_walk: float = 3e-6  # m/s²/√s (assumed)


@dataclass(frozen=True)
class HeadingConfig:
    """Tilt-compensated digital compass, PNI TCM class (datasheet heading accuracy ≈ 0.3° rms);
    a constant residual of hard/soft-iron calibration (assumed 0.5° 1σ per run). Its magnetometer
    vector is the earth field seen at the measured heading, so it is consistent with `heading_rad`."""

    rate_hz: float = 20.0
    latency_s: float = 0.02
    noise_rad: float = 0.3 * _DEG
    bias_sigma_rad: float = 0.5 * _DEG
    field_gauss: float = 0.5  # earth field strength (mid-latitude, assumed)
    inclination_rad: float = 60.0 * _DEG  # dip angle; declination taken as 0 (heading = true)


@dataclass(frozen=True)
class DepthConfig:
    """Keller PA-33X class digital pressure sensor, 0-30 bar: resolution 0.002 %FS (0.6 mbar,
    ≈ 6 mm) taken as the noise, total error band 0.01 %FS (3 mbar, ≈ 3 cm) as a per-run offset."""

    rate_hz: float = 20.0
    latency_s: float = 0.05
    noise_m: float = 0.006
    offset_sigma_m: float = 0.03


@dataclass(frozen=True)
class DvlConfig:
    """Nortek DVL1000 class DVL, bottom track: long-term accuracy ±0.1 % ± 0.1 cm/s (datasheet)
    as a per-run scale error; ping noise 0.5 cm/s per axis (assumed); up to 8 Hz; bottom lock
    from 0.1 m to 75 m altitude. seabed_depth_m None: bottom lock always (no seabed modelled)."""

    rate_hz: float = 8.0
    latency_s: float = 0.1
    noise_m_s: float = 0.005
    scale_sigma: float = 0.001
    min_altitude_m: float = 0.1
    max_altitude_m: float = 75.0
    seabed_depth_m: float | None = None


@dataclass(frozen=True)
class UsblConfig:
    """Compact USBL (Sonardyne Micro-Ranger / Blueprint SeaTrac class): fix at 1 Hz, 0.5 s latency
    (acoustic travel and processing), per-axis noise 0.5 % of slant range + 0.05 m (1σ)."""

    rate_hz: float = 1.0
    latency_s: float = 0.5
    noise_fraction_of_range: float = 0.005
    noise_floor_m: float = 0.05
    transceiver_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # on the support ship


@dataclass(frozen=True)
class SensorSuiteConfig:
    mode: SensorMode = SensorMode.REALISTIC
    imu: ImuConfig = field(default_factory=ImuConfig)
    heading: HeadingConfig = field(default_factory=HeadingConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    dvl: DvlConfig = field(default_factory=DvlConfig)
    usbl: UsblConfig = field(default_factory=UsblConfig)
    pose_rate_hz: float = 200.0  # PERFECT mode: exact η, η̇

    def __post_init__(self) -> None:
        if not isinstance(self.mode, SensorMode):
            raise ValueError(f"mode must be a SensorMode, got {self.mode!r}")
        for cfg in (self.imu, self.heading, self.depth, self.dvl, self.usbl):
            for name, value in vars(cfg).items():
                if name in _SIGNED_FIELDS or value is None:
                    continue
                _check(f"{type(cfg).__name__}.{name}", float(value), positive=name == "rate_hz")
        _check("pose_rate_hz", self.pose_rate_hz, positive=True)
        if not math.isfinite(self.heading.inclination_rad):
            raise ValueError("compass inclination must be finite")
        if self.dvl.seabed_depth_m is not None and not math.isfinite(self.dvl.seabed_depth_m):
            raise ValueError("DVL seabed depth must be finite or None")
        if self.dvl.min_altitude_m > self.dvl.max_altitude_m:
            raise ValueError("DVL min altitude exceeds its max altitude")
        origin = np.asarray(self.usbl.transceiver_ned_m, dtype=float)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ValueError("USBL transceiver position must be 3 finite numbers")

    def effective(self) -> SensorSuiteConfig:
        """The config actually used: in PERFECT mode, every noise, bias and latency set to zero."""
        if self.mode is SensorMode.REALISTIC:
            return self
        zero = {"latency_s": 0.0}
        return replace(
            self,
            imu=replace(
                self.imu,
                gyro_noise_density=0.0,
                gyro_bias_sigma=0.0,
                gyro_bias_walk=0.0,
                accel_noise_density=0.0,
                accel_bias_sigma=0.0,
                accel_bias_walk=0.0,
                **zero,
            ),
            heading=replace(self.heading, noise_rad=0.0, bias_sigma_rad=0.0, **zero),
            depth=replace(self.depth, noise_m=0.0, offset_sigma_m=0.0, **zero),
            dvl=replace(self.dvl, noise_m_s=0.0, scale_sigma=0.0, **zero),
            usbl=replace(self.usbl, noise_fraction_of_range=0.0, noise_floor_m=0.0, **zero),
        )


# -- records --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ImuRecord:
    t: float
    gyro_rad_s: np.ndarray  # (3,) body angular rate
    accel_m_s2: np.ndarray  # (3,) specific force, body: −g·z_b at rest and level → (0, 0, −9.81)


@dataclass(frozen=True)
class HeadingRecord:
    t: float
    heading_rad: float  # in [−π, π)
    mag_body_gauss: np.ndarray  # (3,)


@dataclass(frozen=True)
class DepthRecord:
    t: float
    depth_m: float  # z down
    pressure_Pa: float  # absolute


@dataclass(frozen=True)
class DvlRecord:
    t: float
    velocity_body_m_s: np.ndarray  # (3,) over ground (seabed), body axes; zeros when not valid
    valid: bool  # bottom lock
    altitude_m: float | None  # None when no seabed is modelled


@dataclass(frozen=True)
class UsblRecord:
    t: float
    position_ned_m: np.ndarray  # (3,)
    slant_range_m: float


@dataclass(frozen=True)
class PoseRecord:
    """Exact η and η̇ (PERFECT mode only): the paper's Assumption 1."""

    t: float
    eta: np.ndarray
    eta_dot: np.ndarray


@dataclass(frozen=True)
class SensorFrame:
    """The newest record of each sensor available at time t (None before the first one)."""

    t: float
    imu: ImuRecord | None
    heading: HeadingRecord | None
    depth: DepthRecord | None
    dvl: DvlRecord | None
    usbl: UsblRecord | None
    pose: PoseRecord | None


# -- sampling machinery ---------------------------------------------------------------------------
class _DelayLine:
    """Fixed-capacity FIFO of (time available, record)."""

    def __init__(self, capacity: int) -> None:
        self._times = [math.inf] * capacity
        self._items: list[object] = [None] * capacity
        self._head = 0
        self._size = 0

    def push(self, t_available: float, record: object) -> None:
        cap = len(self._items)
        if self._size == cap:  # cannot happen with the capacity `_Sensor` sizes; drop the oldest
            self._head = (self._head + 1) % cap
            self._size -= 1
        tail = (self._head + self._size) % cap
        self._times[tail], self._items[tail] = t_available, record
        self._size += 1

    @property
    def next_time(self) -> float:
        return self._times[self._head] if self._size else math.inf

    def pop_ready(self, t: float) -> object | None:
        """Remove every record available by t; return the newest of them (or None)."""
        newest = None
        cap = len(self._items)
        while self._size and self._times[self._head] <= t + _DUE_EPS_S:
            newest = self._items[self._head]
            self._items[self._head] = None
            self._head = (self._head + 1) % cap
            self._size -= 1
        return newest


class _Sensor:
    def __init__(self, rate_hz: float, latency_s: float, rng: np.random.Generator) -> None:
        self.period = 1.0 / rate_hz
        self.latency = latency_s
        self.rng = rng
        self.next_due = 0.0  # = _index · period: on the grid, never an accumulated sum
        self._index = 0  # samples taken (or skipped) so far
        self.latest: object | None = None
        self._line = _DelayLine(math.ceil(latency_s * rate_hz) + 2)

    @property
    def next_event(self) -> float:
        return min(self.next_due, self._line.next_time)

    def poll(self, truth: TruthState) -> None:
        if truth.t >= self.next_due - _DUE_EPS_S:
            self._line.push(truth.t + self.latency, self.measure(truth))
            # k·period, not next_due += period: the sum drifts off the plant's frame times (by more
            # than the plant's 1e-12 s step tolerance after ~8000 samples), and a sample due at a
            # frame was then taken a step late: a stale pose every other frame from t ≈ 20 s at 400 Hz
            self._index += 1
            self.next_due = self._index * self.period
            if self.next_due <= truth.t:  # fell behind (a long step): resume on the grid
                self._index += math.ceil((truth.t - self.next_due) / self.period + 1e-9)
                self.next_due = self._index * self.period
        ready = self._line.pop_ready(truth.t)
        if ready is not None:
            self.latest = ready

    def measure(self, truth: TruthState) -> object:
        raise NotImplementedError


class Imu(_Sensor):
    """Gyro ω + b_g + n, accelerometer f = ν̇₁ + ω × ν₁ − Rᵀ[0, 0, g] + b_a + n (NED, z down)."""

    def __init__(self, c: ImuConfig, rng: np.random.Generator) -> None:
        super().__init__(c.rate_hz, c.latency_s, rng)
        self.c = c
        self.gyro_bias = c.gyro_bias_sigma * rng.standard_normal(3)
        self.accel_bias = c.accel_bias_sigma * rng.standard_normal(3)
        self._gyro_sd = c.gyro_noise_density * math.sqrt(c.rate_hz)  # white noise sampled at f
        self._accel_sd = c.accel_noise_density * math.sqrt(c.rate_hz)
        self._gyro_walk = c.gyro_bias_walk * math.sqrt(self.period)
        self._accel_walk = c.accel_bias_walk * math.sqrt(self.period)

    def measure(self, truth: TruthState) -> ImuRecord:
        z = self.rng.standard_normal(12)
        self.gyro_bias += self._gyro_walk * z[6:9]
        self.accel_bias += self._accel_walk * z[9:12]
        eta, nu = truth.eta, truth.nu
        R = rotation(eta[3], eta[4], eta[5])
        u, v, w, p, q, r = nu.tolist()
        omega_x_v = np.array([q * w - r * v, r * u - p * w, p * v - q * u])
        f = truth.nu_dot[:3] + omega_x_v - GRAVITY_M_S2 * R[2]  # Rᵀ[0, 0, g] = g·(row 3 of R)
        omega = nu[3:]
        return ImuRecord(
            t=truth.t,
            gyro_rad_s=_readonly(omega + self.gyro_bias + self._gyro_sd * z[0:3]),
            accel_m_s2=_readonly(f + self.accel_bias + self._accel_sd * z[3:6]),
        )


class Compass(_Sensor):
    def __init__(self, c: HeadingConfig, rng: np.random.Generator) -> None:
        super().__init__(c.rate_hz, c.latency_s, rng)
        self.c = c
        self.bias = c.bias_sigma_rad * float(rng.standard_normal())
        ci, si = math.cos(c.inclination_rad), math.sin(c.inclination_rad)
        self._field_ned = c.field_gauss * np.array([ci, 0.0, si])

    def measure(self, truth: TruthState) -> HeadingRecord:
        phi, theta, psi = truth.eta[3:6].tolist()
        psi_m = psi + self.bias + self.c.noise_rad * float(self.rng.standard_normal())
        psi_m = (psi_m + math.pi) % (2.0 * math.pi) - math.pi
        mag = rotation(phi, theta, psi_m).T @ self._field_ned
        return HeadingRecord(t=truth.t, heading_rad=float(psi_m), mag_body_gauss=_readonly(mag))


class PressureDepth(_Sensor):
    _PA_PER_M = SEA_WATER_DENSITY_KG_M3 * GRAVITY_M_S2

    def __init__(self, c: DepthConfig, rng: np.random.Generator) -> None:
        super().__init__(c.rate_hz, c.latency_s, rng)
        self.c = c
        self.offset = c.offset_sigma_m * float(rng.standard_normal())

    def measure(self, truth: TruthState) -> DepthRecord:
        depth = float(truth.eta[2]) + self.offset + self.c.noise_m * float(self.rng.standard_normal())
        return DepthRecord(t=truth.t, depth_m=depth, pressure_Pa=ATMOSPHERE_PA + self._PA_PER_M * depth)


class Dvl(_Sensor):
    def __init__(self, c: DvlConfig, rng: np.random.Generator) -> None:
        super().__init__(c.rate_hz, c.latency_s, rng)
        self.c = c
        self.scale = 1.0 + c.scale_sigma * float(rng.standard_normal())

    def measure(self, truth: TruthState) -> DvlRecord:
        c = self.c
        noise = c.noise_m_s * self.rng.standard_normal(3)
        altitude = None if c.seabed_depth_m is None else c.seabed_depth_m - float(truth.eta[2])
        valid = altitude is None or c.min_altitude_m <= altitude <= c.max_altitude_m
        v = self.scale * truth.nu[:3] + noise if valid else np.zeros(3)
        return DvlRecord(t=truth.t, velocity_body_m_s=_readonly(v), valid=valid, altitude_m=altitude)


class Usbl(_Sensor):
    def __init__(self, c: UsblConfig, rng: np.random.Generator) -> None:
        super().__init__(c.rate_hz, c.latency_s, rng)
        self.c = c
        self._origin = np.asarray(c.transceiver_ned_m, dtype=float)

    def measure(self, truth: TruthState) -> UsblRecord:
        p = truth.eta[:3]
        slant = float(np.linalg.norm(p - self._origin))
        sd = self.c.noise_fraction_of_range * slant + self.c.noise_floor_m
        fix = p + sd * self.rng.standard_normal(3)
        return UsblRecord(t=truth.t, position_ned_m=_readonly(fix), slant_range_m=slant)


class Pose(_Sensor):
    def measure(self, truth: TruthState) -> PoseRecord:
        return PoseRecord(t=truth.t, eta=truth.eta, eta_dot=truth.eta_dot)


class SensorSuite:
    """All sensors of the vehicle. The plant calls `poll(truth)` whenever its time reaches
    `next_event`; `frame(t)` gives the newest record of each sensor available then."""

    def __init__(self, config: SensorSuiteConfig, seed: np.random.SeedSequence) -> None:
        self.config = config
        c = config.effective()
        rngs = [np.random.default_rng(s) for s in seed.spawn(6)]
        self.imu = Imu(c.imu, rngs[0])
        self.heading = Compass(c.heading, rngs[1])
        self.depth = PressureDepth(c.depth, rngs[2])
        self.dvl = Dvl(c.dvl, rngs[3])
        self.usbl = Usbl(c.usbl, rngs[4])
        self._sensors: list[_Sensor] = [self.imu, self.heading, self.depth, self.dvl, self.usbl]
        self.pose: Pose | None = None
        if config.mode is SensorMode.PERFECT:
            self.pose = Pose(config.pose_rate_hz, 0.0, rngs[5])
            self._sensors.append(self.pose)
        self.next_event = 0.0

    def poll(self, truth: TruthState) -> None:
        for s in self._sensors:
            if truth.t >= s.next_event - _DUE_EPS_S:
                s.poll(truth)
        self.next_event = min(s.next_event for s in self._sensors)

    def frame(self, t: float) -> SensorFrame:
        return SensorFrame(
            t=t,
            imu=self.imu.latest,  # type: ignore[arg-type]
            heading=self.heading.latest,  # type: ignore[arg-type]
            depth=self.depth.latest,  # type: ignore[arg-type]
            dvl=self.dvl.latest,  # type: ignore[arg-type]
            usbl=self.usbl.latest,  # type: ignore[arg-type]
            pose=None if self.pose is None else self.pose.latest,  # type: ignore[arg-type]
        )
