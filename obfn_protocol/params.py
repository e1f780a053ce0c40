"""The vehicle's parameters as data, and the one parameter-file codec both sides use.

The table (`REGISTRY`, one `ParamDef` per parameter: MAVLink name of at most 16 characters, type,
default, inclusive range, units, meaning) is plain data: the vehicle's store
(`autopilot.params_store.ParamStore`) holds values over it and the ground tools check a file against
it before they talk to a vehicle. Defaults are the paper's and the vehicle's: its controller (λ, K2,
σ, τ_w, τ_μ, β, γ, b; the funnel's ρ∞ = 0.0035, k = 0.15, δ = 0.1 are `obfn_protocol.funnel.
FunnelSpec`'s), its estimator's noise figures and the ESC node's fault shape (the paper's 0.5 loss
and 5 s, eqs. 32-33); FS_GCS_TIMEOUT = 5 s is ArduSub's and the name SYS_FAILURE_EN PX4's. A test
checks every default against the vehicle's own dataclass, so they cannot drift.

On the wire every parameter is `MAV_PARAM_TYPE_REAL32`: every integer parameter here is far below
2**24 in magnitude, so a float32 carries it exactly, and byte-wise (MAVSDK) and C-cast (pymavlink,
MAVProxy) clients read and write the same number.

Files use MAVProxy's parameter format: one "NAME VALUE" per line, '#' starts a comment, commas
count as spaces. A value is a decimal number as Python's `float` reads it (MAVProxy's rule too): no
hexadecimal, no NaN or infinity. `parse_file_text` reads any names (the file may be for another
vehicle version); `check` tells whether a value suits a parameter of the table. Values are written
as the shortest text that reads back to the same float32, so a saved file reloads exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

from obfn_protocol.funnel import FunnelSpec

T = TypeVar("T", int, float)

PARAM_NAME_MAX = 16
FLOAT32_EXACT_INT = 2**24  # integers of smaller magnitude are exact in a float32
# CTL_TYPE's values: the index in this tuple (autopilot.control.ControllerKind's values, a test checks)
CONTROLLER_KINDS: tuple[str, ...] = ("PPATC", "PPATC-paper", "ATC", "PID")
_FUNNEL = FunnelSpec()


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


# a table, one parameter per line:
# fmt: off
# --- controller (paper eqs. 5, 13, 17, 20-22) -------------------------------------------------
CTL_TYPE = _int("CTL_TYPE", CONTROLLER_KINDS.index("PPATC"), 0, len(CONTROLLER_KINDS) - 1, "",
                "Position controller", values=tuple(enumerate(CONTROLLER_KINDS)), reboot_required=True)
PPA_LAMBDA = _real("PPA_LAMBDA", 0.125, 0.0, 100.0, "1/s", "λ of the sliding variable s (eq. 13), all DOF", reboot_required=True)
PPA_K2 = _real("PPA_K2", 0.6, 0.0, 1000.0, "", "K2 feedback gain of the control law (eq. 20), all DOF", reboot_required=True)
PPA_SIGMA = _real("PPA_SIGMA", 0.01, 1e-6, 10.0, "", "σ of the robust term (eq. 20)", reboot_required=True)
PPA_TAU_W = _real("PPA_TAU_W", 0.5, 0.0, 100.0, "", "τ_w adaptation gain of the RBF weights (eq. 21)", reboot_required=True)
PPA_TAU_MU = _real("PPA_TAU_MU", 0.5, 0.0, 100.0, "", "τ_μ adaptation gain of the bound μ̂ (eq. 22)", reboot_required=True)
PPA_BETA = _real("PPA_BETA", 0.01, 0.0, 10.0, "", "β leakage of the RBF weights (eq. 21)", reboot_required=True)
PPA_GAMMA = _real("PPA_GAMMA", 0.01, 0.0, 10.0, "", "γ leakage of μ̂ (eq. 22)", reboot_required=True)
PPA_RBF_B = _real("PPA_RBF_B", 0.09, 1e-4, 100.0, "", "Width b of the seven Gaussian RBF nodes (eq. 17)", reboot_required=True)
PPA_RHO_INF = _real("PPA_RHO_INF", _FUNNEL.rho_inf[0], 1e-5, 10.0, "m|rad", "Steady funnel half-width ρ∞ (eq. 5), all DOF",
                    reboot_required=True)
PPA_RHO_K = _real("PPA_RHO_K", _FUNNEL.k[0], 0.0, 10.0, "1/s", "Funnel convergence rate k of ρ(t) (eq. 5), all DOF",
                  reboot_required=True)
PPA_DELTA = _real("PPA_DELTA", _FUNNEL.delta[0], 1e-3, 1.0, "", "Overshoot fraction δ of the funnel (eq. 6); 1 = symmetric",
                  reboot_required=True)
PPA_RHO_NSIG = _real("PPA_RHO_NSIG", 3.0, 0.0, 100.0, "",
                     "n_σ: the funnel's ρ∞ (and each side) at least n_σ x the navigation filter's steady σ, per DOF (0: off)")
PPA_RHO_NAV = _int("PPA_RHO_NAV", 1, 0, 1, "", "A PPA_RHO_INF tighter than PPA_RHO_NSIG·σ of the navigation is",
                   values=((0, "refused (arming, mode change, PARAM_SET)"),
                           (1, "widened to PPA_RHO_NSIG·σ in that DOF")))
PPA_RHO_FOLLOW = _int("PPA_RHO_FOLLOW", 1, 0, 1, "", "Once declared, the funnel's ρ∞ per DOF",
                      values=((0, "stays as declared"),
                              (1, "follows PPA_RHO_NSIG·σ of the navigation, never below the declaration")))
PPA_MU_MAX = _real("PPA_MU_MAX", 1.0, 1e-3, 1000.0, "m/s/s", "Projection bound of μ̂ (discrete-time-safe form)",
                   reboot_required=True)
PPA_CMD_DELAY = _int("PPA_CMD_DELAY", 3, 0, 16, "ticks",
                     "Command delay PPATC's per-sample gain limit κ allows for (rule v), loop ticks",
                     reboot_required=True)
PPA_ZOH_GAIN = _real("PPA_ZOH_GAIN", 1.0, 0.01, 1.99, "", "Per-sample loop-gain limit κ (ZOH stability)", reboot_required=True)
# --- estimator (issue 5): 1-sigma measurement noise the filter assumes ---------------------------
EKF_ACC_NOISE = _real("EKF_ACC_NOISE", 0.02, 1e-6, 10.0, "m/s/s", "Accelerometer noise (1σ)",
                    reboot_required=True)
EKF_GYR_NOISE = _real("EKF_GYR_NOISE", 0.01, 1e-7, 1.0, "rad/s", "Gyroscope noise (1σ)",
                    reboot_required=True)
EKF_HDG_NOISE = _real("EKF_HDG_NOISE", math.radians(1.0), 1e-6, 1.0, "rad", "Heading (magnetometer) noise (1σ)",
                    reboot_required=True)
EKF_DPTH_NOISE = _real("EKF_DPTH_NOISE", 0.01, 1e-6, 10.0, "m", "Depth (pressure) noise (1σ)",
                    reboot_required=True)
EKF_DVL_NOISE = _real("EKF_DVL_NOISE", 0.005, 1e-6, 1.0, "m/s", "DVL velocity noise (1σ)",
                    reboot_required=True)
EKF_USBL_NOISE = _real("EKF_USBL_NOISE", 0.05, 1e-4, 100.0, "m", "USBL position noise at zero range (1σ)",
                    reboot_required=True)
EKF_GATE_P = _real("EKF_GATE_P", 0.9999, 0.9, 0.999999, "", "Innovation gate: chi-square probability kept",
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
FI_SEVERITY = _real("FI_SEVERITY", 0.5, 0.0, 1.0, "", "Thrust fraction lost by a WRONG/SLOW fault (eqs. 32-33)")
FI_TAU = _real("FI_TAU", 5.0, 0.01, 600.0, "s", "Time constant of an injected SLOW fault (eq. 33)")
# --- MAVLink -------------------------------------------------------------------------------------
MAV_SYSID = _int("MAV_SYSID", 1, 1, 250, "", "MAVLink system id of this vehicle", reboot_required=True)
MAV_COMPID = _int("MAV_COMPID", 1, 1, 255, "", "MAVLink component id (1 = AUTOPILOT1)", reboot_required=True)

REGISTRY: tuple[ParamDef, ...] = (
    CTL_TYPE, PPA_LAMBDA, PPA_K2, PPA_SIGMA, PPA_TAU_W, PPA_TAU_MU, PPA_BETA, PPA_GAMMA, PPA_RBF_B,
    PPA_RHO_INF, PPA_RHO_K, PPA_DELTA, PPA_MU_MAX, PPA_ZOH_GAIN, PPA_CMD_DELAY,
    EKF_ACC_NOISE, EKF_GYR_NOISE, EKF_HDG_NOISE, EKF_DPTH_NOISE, EKF_DVL_NOISE, EKF_USBL_NOISE, EKF_GATE_P,
    LOOP_RATE_HZ, FS_GCS_ENABLE, FS_GCS_TIMEOUT, SYS_FAILURE_EN, FI_SEVERITY, FI_TAU, MAV_SYSID, MAV_COMPID,
    PPA_RHO_NSIG, PPA_RHO_NAV, PPA_RHO_FOLLOW, FS_FUNNEL,
)
# fmt: on


def as_float32(value: float) -> float:
    """The float a REAL32 field carries for `value`."""
    return float(np.float32(value))


def format_text(value: float) -> str:
    """Shortest decimal text of the float32 `value` (integers without a point)."""
    return np.format_float_positional(np.float32(value), trim="-", unique=True)


def format_value(definition: ParamDef, value: float) -> str:
    """Shortest text that reads back to the same stored value (an int, or float32's shortest repr)."""
    if definition.type is int:
        return str(int(value))
    return format_text(value)


BY_NAME: dict[str, ParamDef] = {d.name: d for d in REGISTRY}


def check(definition: ParamDef, value: float) -> str:
    """Why `value` cannot be given to `definition` ("" when it can)."""
    if not math.isfinite(value):
        return f"{definition.name}: {value} is not a finite number"
    if definition.type is int and value != math.floor(value):
        return f"{definition.name}: {value:g} is not an integer"
    lo, hi = definition.minimum, definition.maximum
    if definition.type is float:  # a REAL32 rounds the bounds too
        lo, hi = as_float32(lo), as_float32(hi)
    if not (lo <= value <= hi):
        bounds = f"[{definition.minimum:g}, {definition.maximum:g}]"
        return f"{definition.name}: {value:g} outside {bounds} {definition.units}".rstrip()
    return ""


@dataclass(frozen=True)
class FileEntry:
    line: int
    name: str
    value: float


def parse_file_text(text: str, source: str = "<params>") -> list[FileEntry]:
    """The "NAME VALUE" lines of a MAVProxy parameter file; ParamFileError naming the first bad line
    (not 'NAME VALUE', a value that is not a finite decimal number, a name over 16 characters)."""
    out: list[FileEntry] = []
    for number, line in enumerate(text.splitlines(), start=1):
        body = line.split("#", 1)[0].replace(",", " ").split()
        if not body:
            continue
        if len(body) != 2:
            raise ParamFileError(f"{source} line {number}: expected 'NAME VALUE', got {line.strip()!r}")
        name, raw = body
        try:
            value = float(raw)
        except ValueError:
            raise ParamFileError(f"{source} line {number}: {raw!r} is not a number") from None
        if not math.isfinite(value):
            raise ParamFileError(f"{source} line {number}: {name}: {value} is not a finite number")
        if len(name) > PARAM_NAME_MAX:
            raise ParamFileError(
                f"{source} line {number}: {name!r} is longer than MAVLink's {PARAM_NAME_MAX} characters"
            )
        out.append(FileEntry(number, name, value))
    return out


def check_file_text(
    text: str, source: str = "<params>", registry: tuple[ParamDef, ...] = REGISTRY
) -> tuple[list[tuple[int, float]], list[str]]:
    """A whole file against the table: ([(registry index, value)], warnings); ParamFileError on the
    first bad line (syntax, or a value outside its parameter's type and range). Unknown names are
    warnings (a file from another version), as MAVProxy skips them."""
    index = {d.name: i for i, d in enumerate(registry)}
    values: list[tuple[int, float]] = []
    warnings: list[str] = []
    for entry in parse_file_text(text, source):
        i = index.get(entry.name)
        if i is None:
            warnings.append(f"{source} line {entry.line}: unknown parameter {entry.name!r} skipped")
            continue
        reason = check(registry[i], entry.value)
        if reason:
            raise ParamFileError(f"{source} line {entry.line}: {reason}")
        values.append((i, entry.value))
    return values, warnings


def to_file_text(values: dict[str, float], header: str | None = None) -> str:
    """MAVProxy's parameter file: "NAME VALUE" lines in the order given, after an optional comment."""
    lines = [f"# {header}"] if header else []
    lines += [f"{name:<16.16s} {format_text(value)}" for name, value in values.items()]
    return "\n".join(lines) + "\n"
