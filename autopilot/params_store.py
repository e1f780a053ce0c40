"""The autopilot's parameter store: typed values over the parameter table (`obfn_protocol.params`).

The table is data shared with the ground tools: names, types, ranges, units, defaults. This module
holds the vehicle's values over it; `ParamStore.get(DEF)` returns the typed value (int or float).
A parameter file (MAVProxy's format, `obfn_protocol.params`' codec) with a syntax error, a
non-finite or out-of-range value, or a non-integer for an integer parameter is refused whole
(`ParamFileError`) and the store keeps what it had; unknown names are skipped with a warning (a
file from another version), as MAVProxy does.

The table's defaults restate the controller's, the estimator's and the ESC node's dataclass
defaults as plain numbers; tests/test_protocol.py checks each against its dataclass.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from autopilot.estimation.params import DEFAULT_SUITE_ESTIMATOR, EstimatorParams
from obfn_protocol.params import (
    EKF_ACC_NOISE,
    EKF_DPTH_NOISE,
    EKF_DVL_NOISE,
    EKF_GATE_P,
    EKF_GYR_NOISE,
    EKF_HDG_NOISE,
    EKF_USBL_NOISE,
    REGISTRY,
    ParamDef,
    ParamFileError,
    T,
    as_float32,
    check,
    check_file_text,
    to_file_text,
)


def estimator_params(store: ParamStore, base: EstimatorParams = DEFAULT_SUITE_ESTIMATOR) -> EstimatorParams:
    """The navigation filter's parameters with the EKF_* values of `store` (read at start)."""
    return replace(
        base,
        accel_noise_m_s2=store.get(EKF_ACC_NOISE),
        gyro_noise_rad_s=store.get(EKF_GYR_NOISE),
        heading_noise_rad=store.get(EKF_HDG_NOISE),
        depth_noise_m=store.get(EKF_DPTH_NOISE),
        dvl_noise_m_s=store.get(EKF_DVL_NOISE),
        usbl_sigma_base_m=store.get(EKF_USBL_NOISE),
        gate_probability=store.get(EKF_GATE_P),
    )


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
        return check(definition, value)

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
        return to_file_text(
            {d.name: self._values[i] for i, d in enumerate(self.registry)},
            "OBFN autopilot parameters (MAVProxy format: NAME VALUE)",
        )

    def parse_text(self, text: str, source: str = "<text>") -> tuple[dict[int, float], list[str]]:
        """Validate a whole file: ({index: value}, warnings); ParamFileError on the first bad line."""
        values, warnings = check_file_text(text, source, self.registry)
        return dict(values), warnings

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
