"""Scenario files: TOML → the plant's configuration, strictly checked.

    name = "paper abrupt fault"
    seed = 1

    [initial]                       # η0 = [x, y, z, φ, θ, ψ] (m, rad, NED), ν0 body velocities
    eta = [0.02, 3.98, 0.02, 0.01, -0.01, 0.01]
    nu = [0.2, 0.0, 0.5144, 0.0, 0.0, 0.0]

    [plant]                         # PlantConfig: internal_rate_hz, model_error, thruster_time_constant_s
    model_error = 0.2
    command_delay_ticks = [0, 2]    # lockstep only: emulated real-time timing (sil_plant.io.command_timing),
    dropped_command_rate = 0.01     #   each command heard 0..2 frames late, 1 % lost; the draws'
    timing_seed = 7                 #   seed (default: the scenario's seed, on a stream of its own)

    [current]                       # CurrentConfig (eq. 31): enabled, direction_ned, mu_per_s, ...

    [sensors]                       # mode "default" (realistic) or "perfect"; pose_rate_hz
    mode = "default"
    [sensors.usbl]                  # any field of ImuConfig, HeadingConfig, DepthConfig, DvlConfig,
    rate_hz = 1.0                   #   UsblConfig under [sensors.imu|heading|depth|dvl|usbl]
    [[sensors.outage]]              # a window in which one sensor's records never arrive
    sensor = "usbl"                 #   imu, compass, pressure, dvl, usbl, pose
    start_s = 10.0
    end_s = 40.0

    [[faults]]                      # the fault schedule: thruster 1..8 (MAVLink's instance)
    thruster = 1
    kind = "abrupt"                 # none, off, stuck, abrupt (eq. 32), incipient (eq. 33), intermittent
    onset_s = 30.0
    loss = 0.5                      # and tau_s, period_s, duty (ThrusterFault)

Every table and key is checked: an unknown one, a value of the wrong type, or a value the
configuration refuses is a `ScenarioError` (a ValueError) that names the file and the key.
"""

from __future__ import annotations

import math
import tomllib
import types
import typing
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from obfn_protocol.thrusters import N_THRUSTERS
from sil_plant.io.command_timing import CommandTiming
from sil_plant.io.sensor_link import LinkSensor, SensorOutage
from sil_plant.world.current import CurrentConfig
from sil_plant.world.plant import PlantConfig
from sil_plant.world.sensors import (
    DepthConfig,
    DvlConfig,
    HeadingConfig,
    ImuConfig,
    SensorMode,
    SensorSuiteConfig,
    UsblConfig,
)
from sil_plant.world.thrusters import FaultKind, ThrusterFault

SENSOR_MODES = {"default": SensorMode.REALISTIC, "perfect": SensorMode.PERFECT}
_SENSOR_TABLES = {
    "imu": ImuConfig,
    "heading": HeadingConfig,
    "depth": DepthConfig,
    "dvl": DvlConfig,
    "usbl": UsblConfig,
}
_TIMING_KEYS = ("command_delay_ticks", "dropped_command_rate", "timing_seed")  # → CommandTiming
_PLANT_KEYS = ("internal_rate_hz", "model_error", "thruster_time_constant_s", *_TIMING_KEYS)
_TOP_KEYS = ("name", "seed", "initial", "plant", "current", "sensors", "faults")


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class Scenario:
    name: str
    plant: PlantConfig
    outages: tuple[SensorOutage, ...] = ()
    source: str = "<scenario>"
    command_timing: CommandTiming | None = None  # None: no emulated timing (any [plant] timing key sets it)

    @property
    def perfect(self) -> bool:
        return self.plant.sensors.mode is SensorMode.PERFECT


def default_scenario() -> Scenario:
    """No file given: the vehicle at rest at the paper's spiral's top (0, 4, 0), the paper's current
    and 20 % model error, the default sensor suite, no fault."""
    return Scenario("built-in", PlantConfig(seed=0, eta0=(0.0, 4.0, 0.0, 0.0, 0.0, 0.0)), (), "<built-in>")


def sensor_mode(name: str) -> SensorMode:
    """`--sensors perfect|default` → SensorMode."""
    try:
        return SENSOR_MODES[name]
    except KeyError:
        raise ValueError(f"sensor mode must be one of {sorted(SENSOR_MODES)}, got {name!r}") from None


def with_sensor_mode(scenario: Scenario, mode: SensorMode) -> Scenario:
    return replace(
        scenario, plant=replace(scenario.plant, sensors=replace(scenario.plant.sensors, mode=mode))
    )


def read_scenario_text(p: Path, error: type[Exception] = ScenarioError) -> str:
    """The scenario file's text (UTF-8); `error` naming the file and why it cannot be read."""
    try:
        return p.read_text(encoding="utf-8")
    except OSError as exc:
        raise error(f"{p}: cannot read the scenario: {exc.strerror or exc}") from None


def load_scenario(path: Path | str) -> Scenario:
    p = Path(path)
    return parse_scenario(read_scenario_text(p), str(p))


def parse_scenario(text: str, source: str = "<scenario>") -> Scenario:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    return scenario_from_dict(doc, source)


def scenario_from_dict(doc: dict, source: str = "<scenario>") -> Scenario:
    """The plant's configuration from a scenario document (as tomllib gives it, or built in code:
    `sil_plant.scenarios.scenario_file` passes its world table here); `doc` is not changed."""
    if not isinstance(doc, dict):
        raise ScenarioError(f"{source}: a scenario must be a table, got {type(doc).__name__}")
    _known(doc, _TOP_KEYS, source, "")
    name = doc.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise ScenarioError(f"{source}: 'name' must be a string")
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScenarioError(f"{source}: 'seed' must be a non-negative integer, got {seed!r}")
    initial = _table(doc, "initial", source)
    _known(initial, ("eta", "nu"), source, "initial")
    plant_table = dict(_table(doc, "plant", source))
    _known(plant_table, _PLANT_KEYS, source, "plant")
    kwargs: dict[str, Any] = {"seed": seed}
    for key in ("eta", "nu"):
        if key in initial:
            kwargs[key + "0"] = _numbers(initial[key], 6, f"{source}: initial.{key}")
    timing = _command_timing({k: plant_table.pop(k) for k in _TIMING_KEYS if k in plant_table}, source)
    hints = typing.get_type_hints(PlantConfig)
    for key, value in plant_table.items():
        kwargs[key] = _convert(value, hints[key], f"{source}: plant.{key}")
    kwargs["current"] = _dataclass(CurrentConfig, _table(doc, "current", source), source, "current")
    sensors, outages = _sensors(_table(doc, "sensors", source), source)
    kwargs["sensors"] = sensors
    kwargs["faults"] = _faults(doc.get("faults", []), source)
    try:
        plant = PlantConfig(**kwargs)
    except ValueError as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    return Scenario(name, plant, outages, source, timing)


# -- pieces -------------------------------------------------------------------------------------------
def _table(doc: dict, key: str, source: str) -> dict:
    value = doc.get(key, {})
    if not isinstance(value, dict):
        raise ScenarioError(f"{source}: [{key}] must be a table")
    return value


def _known(table: dict, keys: tuple[str, ...], source: str, where: str) -> None:
    for k in table:
        if k not in keys:
            place = f"[{where}] " if where else ""
            raise ScenarioError(f"{source}: {place}unknown key {k!r} (known: {', '.join(keys)})")


def _numbers(value: object, n: int, what: str) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n:
        raise ScenarioError(f"{what} must be a list of {n} numbers, got {value!r}")
    return tuple(_float(v, what) for v in value)


def _float(value: object, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(f"{what} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ScenarioError(f"{what} must be finite, got {value!r}")
    return v


def _convert(value: object, hint: Any, what: str) -> Any:
    """A TOML value as the dataclass field's type: float, int, bool, str, an Enum, tuples, Optional."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(options) == 1:
            return _convert(value, options[0], what)
    if hint is float:
        return _float(value, what)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{what} must be an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"{what} must be true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{what} must be a string, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            if not isinstance(value, list):
                raise ScenarioError(f"{what} must be a list, got {value!r}")
            return tuple(_convert(v, args[0], what) for v in value)
        if not isinstance(value, list) or len(value) != len(args):
            raise ScenarioError(f"{what} must be a list of {len(args)} values, got {value!r}")
        return tuple(_convert(v, a, what) for v, a in zip(value, args))
    raise ScenarioError(f"{what}: this key cannot be set from a scenario")


def _dataclass(cls: type, table: dict, source: str, where: str) -> Any:
    """cls(**table) with every key known and converted to its field's type."""
    _known(table, tuple(f.name for f in fields(cls)), source, where)
    hints = typing.get_type_hints(cls)
    kwargs = {k: _convert(v, hints[k], f"{source}: {where}.{k}") for k, v in table.items()}
    try:
        return cls(**kwargs)
    except ValueError as exc:
        raise ScenarioError(f"{source}: [{where}] {exc}") from None


def _sensors(table: dict, source: str) -> tuple[SensorSuiteConfig, tuple[SensorOutage, ...]]:
    keys = ("mode", "pose_rate_hz", "outage", *_SENSOR_TABLES)
    _known(table, keys, source, "sensors")
    kwargs: dict[str, Any] = {}
    if "mode" in table:
        mode = table["mode"]
        if mode not in SENSOR_MODES:
            raise ScenarioError(f"{source}: sensors.mode must be one of {sorted(SENSOR_MODES)}, got {mode!r}")
        kwargs["mode"] = SENSOR_MODES[mode]
    if "pose_rate_hz" in table:
        kwargs["pose_rate_hz"] = _float(table["pose_rate_hz"], f"{source}: sensors.pose_rate_hz")
    for key, cls in _SENSOR_TABLES.items():
        if key in table:
            if not isinstance(table[key], dict):
                raise ScenarioError(f"{source}: [sensors.{key}] must be a table")
            kwargs[key] = _dataclass(cls, table[key], source, f"sensors.{key}")
    try:
        suite = SensorSuiteConfig(**kwargs)
    except ValueError as exc:
        raise ScenarioError(f"{source}: sensors: {exc}") from None
    raw = table.get("outage", [])
    if not isinstance(raw, list):
        raise ScenarioError(f"{source}: [[sensors.outage]] must be an array of tables")
    outages = []
    for i, o in enumerate(raw):
        where = f"sensors.outage[{i}]"
        if not isinstance(o, dict):
            raise ScenarioError(f"{source}: {where} must be a table")
        _known(o, ("sensor", "start_s", "end_s"), source, where)
        missing = [k for k in ("sensor", "start_s", "end_s") if k not in o]
        if missing:
            raise ScenarioError(f"{source}: {where} needs {', '.join(missing)}")
        try:
            sensor = LinkSensor(o["sensor"])
        except ValueError:
            raise ScenarioError(
                f"{source}: {where}.sensor must be one of {[s.value for s in LinkSensor]}, "
                f"got {o['sensor']!r}"
            ) from None
        try:
            outages.append(
                SensorOutage(
                    sensor,
                    _float(o["start_s"], f"{source}: {where}.start_s"),
                    _float(o["end_s"], f"{source}: {where}.end_s"),
                )
            )
        except ValueError as exc:
            raise ScenarioError(f"{source}: {where}: {exc}") from None
    return suite, tuple(outages)


def _command_timing(t: dict, source: str) -> CommandTiming | None:
    """[plant] command_delay_ticks = [min, max], dropped_command_rate, timing_seed → CommandTiming."""
    if not t:
        return None
    kwargs: dict[str, Any] = {}
    if "command_delay_ticks" in t:
        d = t["command_delay_ticks"]
        if (
            not isinstance(d, list)
            or len(d) != 2
            or any(isinstance(v, bool) or not isinstance(v, int) for v in d)
        ):
            raise ScenarioError(
                f"{source}: plant.command_delay_ticks must be two integers [min, max] (ticks), got {d!r}"
            )
        kwargs["delay_ticks"] = tuple(d)
    if "dropped_command_rate" in t:
        kwargs["dropped_rate"] = _float(t["dropped_command_rate"], f"{source}: plant.dropped_command_rate")
    if "timing_seed" in t:
        kwargs["seed"] = _convert(t["timing_seed"], int, f"{source}: plant.timing_seed")
    try:
        return CommandTiming(**kwargs)
    except ValueError as exc:
        raise ScenarioError(f"{source}: plant.{exc}") from None


_FAULT_KINDS = {k.name.lower(): k for k in FaultKind}


def _faults(raw: object, source: str) -> tuple[tuple[int, ThrusterFault], ...]:
    if not isinstance(raw, list):
        raise ScenarioError(f"{source}: [[faults]] must be an array of tables")
    out = []
    keys = ("thruster", "kind", *(f.name for f in fields(ThrusterFault) if f.name != "kind"))
    for i, f in enumerate(raw):
        where = f"faults[{i}]"
        if not isinstance(f, dict):
            raise ScenarioError(f"{source}: {where} must be a table")
        _known(f, keys, source, where)
        for k in ("thruster", "kind", "onset_s"):
            if k not in f:
                raise ScenarioError(f"{source}: {where} needs {k!r}")
        n = f["thruster"]
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= N_THRUSTERS:
            raise ScenarioError(f"{source}: {where}.thruster must be an integer 1..{N_THRUSTERS}, got {n!r}")
        kind = _FAULT_KINDS.get(f["kind"]) if isinstance(f["kind"], str) else None
        if kind is None:
            raise ScenarioError(
                f"{source}: {where}.kind must be one of {sorted(_FAULT_KINDS)}, got {f['kind']!r}"
            )
        shape = {
            k: _float(v, f"{source}: {where}.{k}") for k, v in f.items() if k not in ("thruster", "kind")
        }
        try:
            out.append((n - 1, ThrusterFault(kind, **shape)))
        except ValueError as exc:
            raise ScenarioError(f"{source}: {where}: {exc}") from None
    return tuple(out)
