"""The autopilot's tunable parameters: a typed registry (a table of `ParamDef`) and its store.

The table is data: the loop, the controllers and the MAVLink parameter protocol all read it, and
`ParamStore.get(DEF)` returns the typed value (int or float). Names are MAVLink parameter ids
(at most 16 characters). The MAVLink side sends every parameter as `MAV_PARAM_TYPE_REAL32`:
every integer parameter here is far below 2**24 in magnitude, so a float32 carries it exactly, and
byte-wise (MAVSDK) and C-cast (pymavlink, MAVProxy) clients read and write the same number.

Files use MAVProxy's parameter format: one "NAME VALUE" per line, '#' starts a comment. A file
with a syntax error, a non-finite or out-of-range value, or a non-integer for an integer parameter
is refused whole (`ParamFileError`) and the store keeps what it had; unknown names are skipped
with a warning (a file from another version), as MAVProxy does.

Defaults are not restated here: the controller's (`AdaptiveGains`, `FunnelSpec`, `PPATCGains`:
the paper's λ, K2, σ, τ_w, τ_μ, β, γ, b, ρ∞ = 0.0035, k = 0.15), the estimator's
(`EstimatorParams`) and the ESC node's fault shape (`thruster_bus.esc_node.ESC_PARAMS`: the
paper's 0.5 loss and 5 s, eqs. 32-33) are imported; FS_GCS_TIMEOUT = 5 s is ArduSub's and the
name SYS_FAILURE_EN PX4's.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Generic, TypeVar

import numpy as np

from autopilot.control import AdaptiveGains, ControllerKind, FunnelSpec, PPATCGains
from autopilot.estimation.params import DEFAULT_SUITE_ESTIMATOR, EstimatorParams
from thruster_bus.esc_node import ESC_PARAMS

T = TypeVar("T", int, float)

PARAM_NAME_MAX = 16
FLOAT32_EXACT_INT = 2**24  # integers of smaller magnitude are exact in a float32


class ParamFileError(ValueError):
    """A parameter file that cannot be applied; the message names the file and line."""


@dataclass(frozen=True)
class ParamDef(Generic[T]):
    """One tunable: its MAVLink name, Python type, default, inclusive range, units and meaning."""

    name: str
    type: type[T]
    default: T
    minimum: T
    maximum: T
    units: str
    description: str
    reboot_required: bool = False
    values: tuple[tuple[int, str], ...] = ()  # documented meanings of an integer's values

    def __post_init__(self) -> None:
        if not (0 < len(self.name) <= PARAM_NAME_MAX) or not self.name.isascii() or " " in self.name:
            raise ValueError(
                f"parameter name {self.name!r} must be 1..{PARAM_NAME_MAX} ASCII characters, no spaces"
            )
        if self.type not in (int, float):
            raise ValueError(f"{self.name}: type must be int or float")
        if not (self.minimum <= self.default <= self.maximum):
            raise ValueError(f"{self.name}: default {self.default} outside [{self.minimum}, {self.maximum}]")
        if self.type is int and max(abs(self.minimum), abs(self.maximum)) >= FLOAT32_EXACT_INT:
            raise ValueError(f"{self.name}: integer range must stay below 2**24 to be exact as REAL32")


def _real(
    name: str, default: float, lo: float, hi: float, units: str, text: str, **kw: object
) -> ParamDef[float]:
    return ParamDef(name, float, float(default), float(lo), float(hi), units, text, **kw)  # type: ignore[arg-type]


def _int(name: str, default: int, lo: int, hi: int, units: str, text: str, **kw: object) -> ParamDef[int]:
    return ParamDef(name, int, default, lo, hi, units, text, **kw)  # type: ignore[arg-type]


# Defaults come from where each value already lives (one source): the controller's gain and
# funnel dataclasses, the estimator's parameters, the ESC node's fault parameters. Per-DOF values
# are set for all six DOF at once here; the default is the first DOF's.
_ADAPT, _FUNNEL, _PPATC, _EST = AdaptiveGains(), FunnelSpec(), PPATCGains(), DEFAULT_SUITE_ESTIMATOR
_ESC = {p.name: p for p in ESC_PARAMS}
CONTROLLER_KINDS: tuple[ControllerKind, ...] = tuple(ControllerKind)  # CTL_TYPE value = index here

# a table, one parameter per line:
# fmt: off
# --- controller (paper eqs. 5, 13, 17, 20-22) -------------------------------------------------
CTL_TYPE = _int("CTL_TYPE", CONTROLLER_KINDS.index(ControllerKind.PPATC), 0, len(CONTROLLER_KINDS) - 1, "",
                "Position controller", values=tuple((i, k.value) for i, k in enumerate(CONTROLLER_KINDS)), reboot_required=True)
PPA_LAMBDA = _real("PPA_LAMBDA", _ADAPT.lam[0], 0.0, 100.0, "1/s", "λ of the sliding variable s (eq. 13), all DOF", reboot_required=True)
PPA_K2 = _real("PPA_K2", _ADAPT.k2[0], 0.0, 1000.0, "", "K2 feedback gain of the control law (eq. 20), all DOF", reboot_required=True)
PPA_SIGMA = _real("PPA_SIGMA", _ADAPT.sigma, 1e-6, 10.0, "", "σ of the robust term (eq. 20)", reboot_required=True)
PPA_TAU_W = _real("PPA_TAU_W", _ADAPT.tau_w[0], 0.0, 100.0, "", "τ_w adaptation gain of the RBF weights (eq. 21)", reboot_required=True)
PPA_TAU_MU = _real("PPA_TAU_MU", _ADAPT.tau_mu, 0.0, 100.0, "", "τ_μ adaptation gain of the bound μ̂ (eq. 22)", reboot_required=True)
PPA_BETA = _real("PPA_BETA", _ADAPT.beta, 0.0, 10.0, "", "β leakage of the RBF weights (eq. 21)", reboot_required=True)
PPA_GAMMA = _real("PPA_GAMMA", _ADAPT.gamma, 0.0, 10.0, "", "γ leakage of μ̂ (eq. 22)", reboot_required=True)
PPA_RBF_B = _real("PPA_RBF_B", _ADAPT.rbf.width, 1e-4, 100.0, "", "Width b of the seven Gaussian RBF nodes (eq. 17)", reboot_required=True)
PPA_RHO_INF = _real("PPA_RHO_INF", _FUNNEL.rho_inf[0], 1e-5, 10.0, "m|rad", "Steady funnel half-width ρ∞ (eq. 5), all DOF", reboot_required=True)
PPA_RHO_K = _real("PPA_RHO_K", _FUNNEL.k[0], 0.0, 10.0, "1/s", "Funnel convergence rate k of ρ(t) (eq. 5), all DOF", reboot_required=True)
PPA_DELTA = _real("PPA_DELTA", _FUNNEL.delta[0], 1e-3, 1.0, "", "Overshoot fraction δ of the funnel (eq. 6); 1 = symmetric", reboot_required=True)
PPA_RHO_NSIG = _real("PPA_RHO_NSIG", 3.0, 0.0, 100.0, "", "n_σ: the funnel's ρ∞ (and each side) at least n_σ x the navigation filter's steady σ, per DOF (0: off)")
PPA_RHO_NAV = _int("PPA_RHO_NAV", 1, 0, 1, "", "A PPA_RHO_INF tighter than PPA_RHO_NSIG·σ of the navigation is",
                   values=((0, "refused (arming, mode change, PARAM_SET)"), (1, "widened to PPA_RHO_NSIG·σ in that DOF")))
PPA_MU_MAX = _real("PPA_MU_MAX", _PPATC.mu_max, 1e-3, 1000.0, "m/s/s", "Projection bound of μ̂ (discrete-time-safe form)", reboot_required=True)
PPA_ZOH_GAIN = _real("PPA_ZOH_GAIN", _PPATC.zoh_gain_limit, 0.01, 1.99, "", "Per-sample loop-gain limit κ (ZOH stability)", reboot_required=True)
# --- estimator (issue 5): 1-sigma measurement noise the filter assumes ---------------------------
EKF_ACC_NOISE = _real("EKF_ACC_NOISE", _EST.accel_noise_m_s2, 1e-6, 10.0, "m/s/s", "Accelerometer noise (1σ)",
                    reboot_required=True)
EKF_GYR_NOISE = _real("EKF_GYR_NOISE", _EST.gyro_noise_rad_s, 1e-7, 1.0, "rad/s", "Gyroscope noise (1σ)",
                    reboot_required=True)
EKF_HDG_NOISE = _real("EKF_HDG_NOISE", _EST.heading_noise_rad, 1e-6, 1.0, "rad", "Heading (magnetometer) noise (1σ)",
                    reboot_required=True)
EKF_DPTH_NOISE = _real("EKF_DPTH_NOISE", _EST.depth_noise_m, 1e-6, 10.0, "m", "Depth (pressure) noise (1σ)",
                    reboot_required=True)
EKF_DVL_NOISE = _real("EKF_DVL_NOISE", _EST.dvl_noise_m_s, 1e-6, 1.0, "m/s", "DVL velocity noise (1σ)",
                    reboot_required=True)
EKF_USBL_NOISE = _real("EKF_USBL_NOISE", _EST.usbl_sigma_base_m, 1e-4, 100.0, "m", "USBL position noise at zero range (1σ)",
                    reboot_required=True)
EKF_GATE_P = _real("EKF_GATE_P", _EST.gate_probability, 0.9, 0.999999, "", "Innovation gate: chi-square probability kept",
                    reboot_required=True)
# --- loop (autopilot.app.AutopilotConfig.rate_hz holds the same 400; it should read this one) ---------
LOOP_RATE_HZ = _int("LOOP_RATE_HZ", 400, 50, 2000, "Hz", "Fixed loop rate (above the rate the funnel needs, with margin)",
                    reboot_required=True)
# --- failsafes -----------------------------------------------------------------------------------
FS_GCS_ENABLE = _int("FS_GCS_ENABLE", 0, 0, 3, "", "Ground station heartbeat loss action (after one was seen)",
                     values=((0, "disabled"), (1, "warn only"), (2, "hold position"), (3, "surface")))
FS_GCS_TIMEOUT = _real("FS_GCS_TIMEOUT", 5.0, 0.1, 120.0, "s", "GCS heartbeat silence that triggers the failsafe")
FS_FUNNEL = _int("FS_FUNNEL", 0, 0, 2, "", "Funnel loss (the error left the funnel; the DOF is re-armed) action",
                 values=((0, "warn and re-arm"), (1, "hold position"), (2, "surface")))
# --- fault injection (design guide: MAV_CMD_INJECT_FAILURE) ------------------------------------
SYS_FAILURE_EN = _int("SYS_FAILURE_EN", 0, 0, 1, "", "Allow MAV_CMD_INJECT_FAILURE (simulation only)",
                      values=((0, "refused"), (1, "allowed")))
FI_SEVERITY = _real("FI_SEVERITY", _ESC["FAULT_LOSS"].default, 0.0, 1.0, "", "Thrust fraction lost by a WRONG/SLOW fault (eqs. 32-33)")
FI_TAU = _real("FI_TAU", _ESC["FAULT_TAU"].default, 0.01, 600.0, "s", "Time constant of an injected SLOW fault (eq. 33)")
# --- MAVLink -------------------------------------------------------------------------------------
MAV_SYSID = _int("MAV_SYSID", 1, 1, 250, "", "MAVLink system id of this vehicle", reboot_required=True)
MAV_COMPID = _int("MAV_COMPID", 1, 1, 255, "", "MAVLink component id (1 = AUTOPILOT1)", reboot_required=True)

def estimator_params(store: ParamStore, base: EstimatorParams = DEFAULT_SUITE_ESTIMATOR) -> EstimatorParams:
    """The navigation filter's parameters with the EKF_* values of `store` (read at start)."""
    return replace(base, accel_noise_m_s2=store.get(EKF_ACC_NOISE), gyro_noise_rad_s=store.get(EKF_GYR_NOISE),
                   heading_noise_rad=store.get(EKF_HDG_NOISE), depth_noise_m=store.get(EKF_DPTH_NOISE),
                   dvl_noise_m_s=store.get(EKF_DVL_NOISE), usbl_sigma_base_m=store.get(EKF_USBL_NOISE),
                   gate_probability=store.get(EKF_GATE_P))


REGISTRY: tuple[ParamDef, ...] = (
    CTL_TYPE, PPA_LAMBDA, PPA_K2, PPA_SIGMA, PPA_TAU_W, PPA_TAU_MU, PPA_BETA, PPA_GAMMA, PPA_RBF_B,
    PPA_RHO_INF, PPA_RHO_K, PPA_DELTA, PPA_MU_MAX, PPA_ZOH_GAIN,
    EKF_ACC_NOISE, EKF_GYR_NOISE, EKF_HDG_NOISE, EKF_DPTH_NOISE, EKF_DVL_NOISE, EKF_USBL_NOISE, EKF_GATE_P,
    LOOP_RATE_HZ, FS_GCS_ENABLE, FS_GCS_TIMEOUT, SYS_FAILURE_EN, FI_SEVERITY, FI_TAU, MAV_SYSID, MAV_COMPID,
    PPA_RHO_NSIG, PPA_RHO_NAV, FS_FUNNEL,
)
# fmt: on


def as_float32(value: float) -> float:
    """The float a REAL32 field carries for `value`."""
    return float(np.float32(value))


def format_value(definition: ParamDef, value: float) -> str:
    """Shortest text that reads back to the same stored value (an int, or float32's shortest repr)."""
    if definition.type is int:
        return str(int(value))
    return np.format_float_positional(np.float32(value), trim="-", unique=True)


@dataclass(frozen=True)
class SetResult:
    ok: bool
    value: float  # the value now held (the old one when refused)
    reason: str = ""  # why it was refused, for STATUSTEXT


class ParamStore:
    """Typed values over a registry; values are kept as float32-representable floats (ints exact)."""

    def __init__(self, registry: tuple[ParamDef, ...] = REGISTRY) -> None:
        names = [d.name for d in registry]
        if len(set(names)) != len(names):
            raise ValueError("duplicate parameter names in registry")
        self.registry = registry
        self._index = {d.name: i for i, d in enumerate(registry)}
        self._values = np.array([self._stored(d, d.default) for d in registry], dtype=float)
        self.version = 0  # increments on every change, so a reader can re-read cheaply

    @staticmethod
    def _stored(definition: ParamDef, value: float) -> float:
        return float(int(value)) if definition.type is int else as_float32(value)

    def __len__(self) -> int:
        return len(self.registry)

    def __iter__(self) -> Iterator[ParamDef]:
        return iter(self.registry)

    def index_of(self, name: str) -> int:
        """Registry index of `name`, -1 if unknown."""
        return self._index.get(name, -1)

    def definition(self, name: str) -> ParamDef | None:
        i = self._index.get(name)
        return None if i is None else self.registry[i]

    def get(self, definition: ParamDef[T]) -> T:
        """The typed value of a registered parameter."""
        v = self._values[self._index[definition.name]]
        return definition.type(v)  # type: ignore[return-value]

    def raw(self, index: int) -> float:
        return float(self._values[index])

    def check(self, definition: ParamDef, value: float) -> str:
        """Why `value` cannot be given to `definition` ("" when it can)."""
        if not math.isfinite(value):
            return f"{definition.name}: {value} is not a finite number"
        if definition.type is int and value != math.floor(value):
            return f"{definition.name}: {value:g} is not an integer"
        lo, hi = definition.minimum, definition.maximum
        if definition.type is float:  # a REAL32 rounds the bounds too
            lo, hi = as_float32(lo), as_float32(hi)
        if not (lo <= value <= hi):
            return f"{definition.name}: {value:g} outside [{definition.minimum:g}, {definition.maximum:g}] {definition.units}".rstrip()
        return ""

    def set(self, name: str, value: float) -> SetResult:
        """Set by name; a refusal leaves the old value and says why."""
        i = self._index.get(name)
        if i is None:
            return SetResult(False, math.nan, f"unknown parameter {name!r}")
        definition = self.registry[i]
        reason = self.check(definition, float(value))
        if reason:
            return SetResult(False, float(self._values[i]), reason)
        stored = self._stored(definition, value)
        if stored != self._values[i]:
            self._values[i] = stored
            self.version += 1
        return SetResult(True, stored)

    def reset_defaults(self) -> None:
        for i, d in enumerate(self.registry):
            self._values[i] = self._stored(d, d.default)
        self.version += 1

    # --- MAVProxy parameter file ---------------------------------------------------------------
    def to_text(self) -> str:
        lines = ["# OBFN autopilot parameters (MAVProxy format: NAME VALUE)"]
        lines += [f"{d.name:<16} {format_value(d, self._values[i])}" for i, d in enumerate(self.registry)]
        return "\n".join(lines) + "\n"

    def parse_text(self, text: str, source: str = "<text>") -> tuple[dict[int, float], list[str]]:
        """Validate a whole file: ({index: value}, warnings); ParamFileError on the first bad line."""
        values: dict[int, float] = {}
        warnings: list[str] = []
        for number, line in enumerate(text.splitlines(), start=1):
            body = line.split("#", 1)[0].replace(",", " ").split()
            if not body:
                continue
            if len(body) != 2:
                raise ParamFileError(f"{source} line {number}: expected 'NAME VALUE', got {line.strip()!r}")
            name, text_value = body
            try:
                value = float(text_value)
            except ValueError:
                raise ParamFileError(f"{source} line {number}: {text_value!r} is not a number") from None
            i = self._index.get(name)
            if i is None:
                warnings.append(f"{source} line {number}: unknown parameter {name!r} skipped")
                continue
            reason = self.check(self.registry[i], value)
            if reason:
                raise ParamFileError(f"{source} line {number}: {reason}")
            values[i] = value
        return values, warnings

    def load_text(self, text: str, source: str = "<text>") -> list[str]:
        """Apply a whole file or nothing; returns warnings."""
        values, warnings = self.parse_text(text, source)
        for i, v in values.items():
            self._values[i] = self._stored(self.registry[i], v)
        self.version += 1
        return warnings

    def load_file(self, path: Path) -> list[str]:
        """Load a MAVProxy parameter file; ParamFileError (a ValueError) if it is refused."""
        try:
            text = Path(path).read_text(encoding="ascii")
        except UnicodeDecodeError as exc:
            raise ParamFileError(
                f"{path}: not an ASCII parameter file ({exc.reason} at byte {exc.start})"
            ) from None
        return self.load_text(text, str(path))
