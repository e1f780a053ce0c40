"""Scenario files for `obfn-sil run`: the world, the mission, the ground station's timeline and the
expectations, in one TOML file, strictly checked.

    name = "paper-abrupt"
    world = "../paper_abrupt.toml"       # a plant scenario (sil_plant.scenarios.scenario), relative to this
    world_without = ["faults"]           #   file, or an inline [world] table; dotted keys removed,
    [world_merge]                        #   then this merged in (tables key by key)
    initial.nu = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    [run]
    duration_s = 36.0                    # simulated seconds after the mission starts (required)
    rate_hz = 400.0                      # the loop's rate (plant frames in lockstep)
    sensors = "perfect"                  # or "default"; omitted: the world's sensor mode
    fault_allocation = "reallocate"      # or "paper" (faults left to the controller)
    [params]                             # parameters the autopilot boots with (its registry)
    PPA_K2 = 30.0
    [mission]                            # none: the vehicle is armed in HOLD where it is
    kind = "paper_spiral"                # MissionKind
    duration_s = 60.0
    [[gcs]]                              # the ground station's timeline, s after the mission start
    at_s = 30.0
    action = "inject"                    # ActionKind: inject, clear, param, upload, start, mode,
    thruster = 1                         #   gcs_silent, gcs_back, esc_offline
    type = "abrupt"                      # abrupt, incipient, off, stuck, intermittent
    expect = "accepted"                  # or "refused": either way it becomes an expectation
    [funnel]                             # the funnel declared before the run (ground_tools.yardstick);
    rho_inf = 0.0035                     #   rho0, k, rho_inf, delta: one number or six (m, rad, 1/s);
    engaged_at_s = 0.0                   #   omitted: FunnelSpec's defaults (the paper's targets),
                                         #   rho0 = rho0_min, engaged at t0 (required with default sensors)
    [[expect]]
    metric = "true_funnel_violations"    # a name in sil_plant.scenarios.scenario_metrics.METRICS
    max = 0
    [[expect]]
    metric = "max_error"
    dof = ["surge", "sway", "heave"]
    from_s = 5.0
    max = 0.0035

Several vehicles (issue 20) are `[[vehicle]]` tables, flown together in lockstep (each a plant and
an autopilot of its own, `MAV_SYSID` = sysid, every clock gate held at the same frames):

    [[vehicle]]
    sysid = 3                            # 1..250, one per vehicle
    target = [-10.0, 5.0, 25.0]          # north, east, depth (m): the paper's spiral to it (the fleet
                                         #   plan's, ground_tools.fleet.spiral_to); or a [mission]
    world_merge = { seed = 3, initial = { eta = [-9.98, 6.98, 0.02, 0.01, -0.01, 0.01] } }
    [vehicle.params]                     # over the shared [params]
    [[vehicle.gcs]]                      # this vehicle's own timeline (the shared [[gcs]] goes to all)
    [[vehicle.expect]]                   # judged on this vehicle (the shared [[expect]] on each)
    [isolation]
    faulted = 3                          # flown again without the faults that reach vehicle 3 (its
                                         #   own, and the shared timeline's): every other vehicle's
                                         #   truth record must be the same bit for bit

Times are the vehicle's (simulated) seconds after t0, the MISSION_START's acknowledgement (or
the arming's, without a mission). The true error is judged against the declared funnel from its
engagement (t0 + engaged_at_s) to the window's end (`true_funnel_violations`: its to_s; from_s does
not apply), re-arms included (`rearms`): the vehicle's own moving bounds are never a yardstick.
Every table and key is checked: an unknown one, a value of the
wrong type or out of range is a `ScenarioFileError` (a ValueError) naming the file and the key.
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
from dataclasses import dataclass, replace
from enum import Enum
from pathlib import Path
from typing import Any

from autopilot.app import FaultAllocation
from autopilot.control.funnel import FunnelSpec
from autopilot.control.types import per_dof
from autopilot.params_store import ParamStore
from ground_tools.faults import FaultType
from ground_tools.yardstick import DeclaredFunnel
from obfn_protocol.dof import DOF_NAMES
from obfn_protocol.modes import FlightMode
from obfn_protocol.params import REGISTRY
from obfn_protocol.thrusters import N_THRUSTERS
from sil_plant.scenarios.scenario import Scenario, ScenarioError, read_scenario_text, scenario_from_dict
from sil_plant.scenarios.scenario_metrics import METRICS, Metric
from sil_plant.sil_launch import SensorChoice

POSITION_DOFS = DOF_NAMES[:3]
_SPEC = FunnelSpec()
# the funnel the paper's targets declare (README, "funnel"): ρ0 = ρ0_min, engaged at t0
DEFAULT_FUNNEL = DeclaredFunnel(
    per_dof("rho0_min", _SPEC.rho0_min),
    per_dof("k", _SPEC.k),
    per_dof("rho_inf", _SPEC.rho_inf),
    per_dof("delta", _SPEC.delta),
    0.0,
)


class ScenarioFileError(ValueError):
    """A scenario file that cannot be run; the message names the file and the key."""


class MissionKind(Enum):
    PAPER_SPIRAL = "paper_spiral"  # ground_tools.missions.paper_spiral(duration_s)
    BAD_ITEM = "bad_item"  # the paper's spiral with DO_CHANGE_SPEED speed type 7: INVALID_PARAM1


class ActionKind(Enum):
    INJECT = "inject"  # MAV_CMD_INJECT_FAILURE (FI_SEVERITY / FI_TAU set first if given)
    CLEAR = "clear"  # FAILURE_TYPE_OK
    PARAM = "param"  # PARAM_SET
    UPLOAD = "upload"  # the mission protocol
    START = "start"  # MAV_CMD_MISSION_START
    MODE = "mode"  # MAV_CMD_DO_SET_MODE
    GCS_SILENT = "gcs_silent"  # the ground station stops its heartbeats (link lost)
    GCS_BACK = "gcs_back"  # and starts them again
    ESC_OFFLINE = "esc_offline"  # the thruster's simulated ESC node dies (GetSet FAULT_OFFLINE = 1 on
    #   the CAN bus from a test tool's node, not through the autopilot: a cut cable is not commanded)


class Outcome(Enum):
    ACCEPTED = "accepted"
    REFUSED = "refused"


@dataclass(frozen=True)
class MissionSpec:
    kind: MissionKind
    duration_s: float = 60.0  # the spiral's descent time
    target: tuple[float, float, float] | None = None  # (north, east, depth) m: the paper's spiral about
    #   the target's vertical down to its depth (ground_tools.fleet.spiral_to), as `obfn-gcs fleet upload`


@dataclass(frozen=True)
class Action:
    at_s: float
    kind: ActionKind
    expect: Outcome = Outcome.ACCEPTED
    thruster: int = 0
    fault: FaultType | None = None
    loss: float | None = None
    tau_s: float | None = None
    param: str = ""
    value: float = math.nan
    mission: MissionSpec | None = None
    mode: FlightMode | None = None

    def describe(self) -> str:
        detail = {
            ActionKind.INJECT: lambda: (
                f" {self.fault.name.lower() if self.fault else ''} on T-{self.thruster}"
                + (f" loss {self.loss:g}" if self.loss is not None else "")
            ),
            ActionKind.CLEAR: lambda: f" T-{self.thruster}",
            ActionKind.ESC_OFFLINE: lambda: f" ESC of T-{self.thruster}",
            ActionKind.PARAM: lambda: f" {self.param} = {self.value:g}",
            ActionKind.UPLOAD: lambda: f" {self.mission.kind.value if self.mission else ''}",
            ActionKind.MODE: lambda: f" {self.mode.name if self.mode else ''}",
        }.get(self.kind, lambda: "")()
        return f"{self.kind.value}{detail} at {self.at_s:g} s"


@dataclass(frozen=True)
class Expectation:
    metric: Metric
    label: str
    minimum: float = -math.inf
    maximum: float = math.inf
    from_s: float = 0.0
    to_s: float = math.inf  # clipped to the run's duration
    dofs: tuple[int, ...] = (0, 1, 2)
    mode: FlightMode | None = None
    text: str = ""
    thruster: int = 0  # 1..8, THRUSTER_DROPPED's and THRUSTER_FLAGGED's


@dataclass(frozen=True)
class RunSettings:
    duration_s: float
    rate_hz: float = 400.0
    sensors: SensorChoice = SensorChoice.PERFECT
    fault_allocation: FaultAllocation = FaultAllocation.REALLOCATE
    speedup: float = 0.0


@dataclass(frozen=True)
class SuiteScenario:
    name: str
    world_doc: dict  # the plant scenario, as TOML data (written out for obfn-plant)
    world: Scenario  # the same, checked by sil_plant.scenarios.scenario
    run: RunSettings
    params: dict[str, float]
    mission: MissionSpec | None
    actions: tuple[Action, ...]
    expectations: tuple[Expectation, ...]
    source: str = "<scenario>"
    funnel: DeclaredFunnel = DEFAULT_FUNNEL  # declared before the run; engaged_at_s after t0
    vehicles: tuple[VehicleSpec, ...] = ()  # [[vehicle]]: several flown together (none: one vehicle)
    isolation: Isolation | None = None

    def world_toml(self) -> str:
        return to_toml(self.world_doc)

    def fleet(self) -> tuple[VehicleSpec, ...]:
        """The vehicles flown: the [[vehicle]] tables, or the one the top level describes (sysid None:
        the autopilot's default, as a single-vehicle run always was)."""
        if self.vehicles:
            return self.vehicles
        return (VehicleSpec(None, self.world_doc, self.world, self.params, self.mission, (), ()),)


@dataclass(frozen=True)
class VehicleSpec:
    """One vehicle of a multi-vehicle scenario: its system id, world and mission; the shared
    timeline ([[gcs]]) goes to every vehicle, `actions` to this one only; the shared [[expect]] are
    judged on every vehicle, `expectations` on this one."""

    sysid: int | None
    world_doc: dict
    world: Scenario
    params: dict[str, float]  # MAV_SYSID included
    mission: MissionSpec | None
    actions: tuple[Action, ...]
    expectations: tuple[Expectation, ...]


@dataclass(frozen=True)
class Isolation:
    """[isolation]: the scenario is flown again without the fault actions that reach vehicle
    `faulted` (its own inject/clear/esc_offline, and any in the shared timeline, which reach it
    too), and every other vehicle's truth record must be the same bit for bit."""

    faulted: int  # system id


# -- loading ----------------------------------------------------------------------------------------
_TOP = (
    "name",
    "description",
    "world",
    "world_without",
    "world_merge",
    "run",
    "params",
    "mission",
    "gcs",
    "funnel",
    "expect",
    "vehicle",
    "isolation",
)
_VEHICLE_KEYS = ("sysid", "world_merge", "target", "mission", "params", "gcs", "expect")
_FAULT_ACTIONS = ("inject", "clear", "esc_offline")  # what [isolation]'s reference run leaves out
_ACTION_KEYS = (
    "at_s",
    "action",
    "expect",
    "thruster",
    "type",
    "loss",
    "tau_s",
    "name",
    "value",
    "mission",
    "duration_s",
    "mode",
)
_EXPECT_KEYS = ("metric", "name", "min", "max", "from_s", "to_s", "dof", "mode", "text", "thruster")
_FUNNEL_KEYS = ("rho0", "k", "rho_inf", "delta", "engaged_at_s")


def load_suite_scenario(path: Path | str) -> SuiteScenario:
    p = Path(path)
    return parse_suite_scenario(read_scenario_text(p, ScenarioFileError), str(p), p.parent)


def parse_suite_scenario(text: str, source: str = "<scenario>", base: Path = Path(".")) -> SuiteScenario:
    """A scenario file's TOML text (world files named in it relative to `base`)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioFileError(f"{source}: not valid TOML: {exc}") from None
    return suite_scenario_from_dict(doc, source, base)


def suite_scenario_from_dict(doc: dict, source: str = "<scenario>", base: Path = Path(".")) -> SuiteScenario:
    """The scenario a TOML document (as tomllib gives it, or built in code) describes; `doc` is
    not changed. Every key checked: ScenarioFileError naming `source` and the key."""
    doc = copy.deepcopy(doc)
    _known(doc, _TOP, source, "")
    name = doc.get("name", Path(source).stem)
    _check(isinstance(name, str), f"{source}: 'name' must be a string")
    world_doc = _world(doc, source, base)
    try:
        world = scenario_from_dict(copy.deepcopy(world_doc), f"{source} [world]")
    except ScenarioError as exc:
        raise ScenarioFileError(str(exc)) from None
    run = _run(_table(doc, "run", source, required=True), source, world)
    params = _params(_table(doc, "params", source), source)
    mission = _mission(doc["mission"], source, "mission") if "mission" in doc else None
    actions = tuple(
        _action(a, source, f"gcs[{i}]", run.duration_s) for i, a in enumerate(_array(doc, "gcs", source))
    )
    expectations = tuple(
        _expectation(e, source, f"expect[{i}]") for i, e in enumerate(_array(doc, "expect", source))
    )
    funnel = _funnel(doc, source, run)
    if _injects(actions):
        params.setdefault("SYS_FAILURE_EN", 1.0)
    vehicles = tuple(
        _vehicle(v, source, f"vehicle[{i}]", base, world_doc, run, params, mission, actions)
        for i, v in enumerate(_array(doc, "vehicle", source))
    )
    systems = [v.sysid for v in vehicles]
    _check(len(set(systems)) == len(systems), f"{source}: [[vehicle]] sysid repeated: {systems}")
    isolation = _isolation(doc, source, vehicles)
    _check(
        bool(expectations) or any(v.expectations for v in vehicles) or isolation is not None,
        f"{source}: a scenario needs at least one [[expect]]",
    )
    return SuiteScenario(
        name,
        world_doc,
        world,
        run,
        params,
        mission,
        tuple(sorted(actions, key=lambda a: a.at_s)),
        expectations,
        source,
        funnel,
        vehicles,
        isolation,
    )


def _injects(actions: tuple[Action, ...]) -> bool:
    return any(
        a.kind in (ActionKind.INJECT, ActionKind.CLEAR) and a.expect is Outcome.ACCEPTED for a in actions
    )


def _vehicle(
    t: object,
    source: str,
    where: str,
    base: Path,
    world_doc: dict,
    run: RunSettings,
    params: dict[str, float],
    mission: MissionSpec | None,
    shared: tuple[Action, ...],
) -> VehicleSpec:
    """[[vehicle]]: sysid (1..250), world_merge (into the shared world), target = [north, east,
    depth] (the spiral to it) or [mission], params, its own [[vehicle.gcs]] and [[vehicle.expect]]."""
    _check(isinstance(t, dict), f"{source}: [[vehicle]] must be tables")
    assert isinstance(t, dict)
    _known(t, _VEHICLE_KEYS, source, where)
    w = f"{source}: {where}"
    n = t.get("sysid")
    _check(
        isinstance(n, int) and not isinstance(n, bool) and 1 <= n <= 250,
        f"{w}.sysid must be 1..250, got {n!r}",
    )
    assert isinstance(n, int)
    merge = t.get("world_merge", {})
    _check(isinstance(merge, dict), f"{w}: [world_merge] must be a table")
    doc = copy.deepcopy(world_doc)
    _merge(doc, merge)
    try:
        world = scenario_from_dict(copy.deepcopy(doc), f"{source} [{where}.world]")
    except ScenarioError as exc:
        raise ScenarioFileError(str(exc)) from None
    _check(
        world.perfect == (run.sensors is SensorChoice.PERFECT) or "sensors" not in merge,
        f"{w}: the vehicles share [run] sensors: world_merge may not change the sensor mode",
    )
    own = dict(params)
    own.update(_params(_table(t, "params", source), source))
    _check(
        "MAV_SYSID" not in _table(t, "params", source), f"{w}: the system id is sysid, not params.MAV_SYSID"
    )
    own["MAV_SYSID"] = float(n)
    _check(not ("target" in t and "mission" in t), f"{w}: give target or [mission], not both")
    if "mission" in t:
        mission = _mission(t["mission"], source, f"{where}.mission")
    if "target" in t:
        tg = t["target"]
        _check(
            isinstance(tg, list) and len(tg) == 3, f"{w}.target must be [north, east, depth] (m), got {tg!r}"
        )
        target = tuple(_number(v, f"{w}.target") for v in tg)
        _check(target[2] > 0, f"{w}.target: the depth is below the surface (> 0), got {target[2]!r}")
        base_mission = mission or MissionSpec(MissionKind.PAPER_SPIRAL)
        mission = MissionSpec(base_mission.kind, base_mission.duration_s, target)  # type: ignore[arg-type]
    actions = tuple(
        _action(a, source, f"{where}.gcs[{i}]", run.duration_s)
        for i, a in enumerate(_array(t, "gcs", source))
    )
    if _injects(actions + shared):
        own.setdefault("SYS_FAILURE_EN", 1.0)
    expectations = tuple(
        _expectation(e, source, f"{where}.expect[{i}]") for i, e in enumerate(_array(t, "expect", source))
    )
    return VehicleSpec(n, doc, world, own, mission, actions, expectations)


def _isolation(doc: dict, source: str, vehicles: tuple[VehicleSpec, ...]) -> Isolation | None:
    if "isolation" not in doc:
        return None
    t = _table(doc, "isolation", source)
    _known(t, ("faulted",), source, "isolation")
    systems = [v.sysid for v in vehicles]
    _check(len(systems) >= 2, f"{source}: [isolation] needs two or more [[vehicle]]")
    _check(
        t.get("faulted") in systems,
        f"{source}: isolation.faulted must be one of the sysids {systems}, got {t.get('faulted')!r}",
    )
    return Isolation(t["faulted"])


def without_faults(sc: SuiteScenario, system: int) -> SuiteScenario:
    """The scenario without the fault actions that reach vehicle `system`: its own and the shared
    timeline's (which reach every vehicle); parameters unchanged, no expectations (the reference
    flight of [isolation])."""

    def kept(actions: tuple[Action, ...]) -> tuple[Action, ...]:
        return tuple(a for a in actions if a.kind.value not in _FAULT_ACTIONS)

    vehicles = tuple(
        replace(v, actions=kept(v.actions) if v.sysid == system else v.actions, expectations=())
        for v in sc.vehicles
    )
    return replace(sc, actions=kept(sc.actions), vehicles=vehicles, expectations=(), isolation=None)


def _funnel(doc: dict, source: str, run: RunSettings) -> DeclaredFunnel:
    """[funnel]: the declared funnel (its engagement in s after t0), over FunnelSpec's defaults."""
    if "funnel" not in doc:
        _check(
            run.sensors is not SensorChoice.DEFAULT,
            f"{source}: a scenario with the default sensors must declare its funnel in a [funnel] table "
            "(rho0, k, rho_inf, delta, engaged_at_s): what the navigation can support is not the paper's "
            "3.5 mm",
        )
        return DEFAULT_FUNNEL
    t = _table(doc, "funnel", source)
    _known(t, _FUNNEL_KEYS, source, "funnel")
    base = DEFAULT_FUNNEL
    kw: dict[str, Any] = {}
    for key in ("rho0", "k", "rho_inf", "delta"):
        if key not in t:
            kw[key] = getattr(base, key)
            continue
        v = t[key]
        values = v if isinstance(v, list) else [v]
        _check(len(values) in (1, 6), f"{source}: funnel.{key} must be one number or six, got {v!r}")
        kw[key] = tuple(_number(x, f"{source}: funnel.{key}", 0.0) for x in values) * (6 // len(values))
    engaged = _number(t.get("engaged_at_s", 0.0), f"{source}: funnel.engaged_at_s", 0.0, run.duration_s)
    try:
        return DeclaredFunnel(kw["rho0"], kw["k"], kw["rho_inf"], kw["delta"], engaged)
    except ValueError as exc:
        raise ScenarioFileError(f"{source}: [funnel] {exc}") from None


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ScenarioFileError(message)


def _known(table: dict, keys: tuple[str, ...], source: str, where: str) -> None:
    for k in table:
        if k not in keys:
            raise ScenarioFileError(
                f"{source}: {f'[{where}] ' if where else ''}unknown key {k!r} (known: {', '.join(keys)})"
            )


def _table(doc: dict, key: str, source: str, required: bool = False) -> dict:
    _check(key in doc or not required, f"{source}: needs a [{key}] table")
    value = doc.get(key, {})
    _check(isinstance(value, dict), f"{source}: [{key}] must be a table")
    return value


def _array(doc: dict, key: str, source: str) -> list[dict]:
    value = doc.get(key, [])
    _check(
        isinstance(value, list) and all(isinstance(v, dict) for v in value),
        f"{source}: [[{key}]] must be an array of tables",
    )
    return value


def _number(value: object, what: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    _check(
        not isinstance(value, bool) and isinstance(value, int | float),
        f"{what} must be a number, got {value!r}",
    )
    v = float(value)  # type: ignore[arg-type]
    _check(
        math.isfinite(v) and lo <= v <= hi,
        f"{what} must be finite and within [{lo:g}, {hi:g}], got {value!r}",
    )
    return v


def _enum(cls: type[Enum], value: object, what: str) -> Any:
    for member in cls:
        if value == member.value:
            return member
    raise ScenarioFileError(f"{what} must be one of {[m.value for m in cls]}, got {value!r}")


def _world(doc: dict, source: str, base: Path) -> dict:
    _check("world" in doc, f"{source}: needs 'world' (a plant scenario file) or a [world] table")
    raw = doc["world"]
    if isinstance(raw, str):
        path = (base / raw).resolve()
        try:
            world = tomllib.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise ScenarioFileError(
                f"{source}: world {raw!r}: cannot read {path}: {exc.strerror or exc}"
            ) from None
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioFileError(f"{source}: world {path}: not valid TOML: {exc}") from None
    elif isinstance(raw, dict):
        world = raw
    else:
        raise ScenarioFileError(f"{source}: 'world' must be a file name or a table, got {raw!r}")
    without = doc.get("world_without", [])
    _check(
        isinstance(without, list) and all(isinstance(k, str) for k in without),
        f"{source}: 'world_without' must be a list of dotted keys",
    )
    for dotted in without:
        *parents, leaf = dotted.split(".")
        t = world
        for part in parents:
            t = t.get(part, {}) if isinstance(t, dict) else {}
        _check(isinstance(t, dict) and leaf in t, f"{source}: world_without: the world has no {dotted!r}")
        del t[leaf]
    merge = doc.get("world_merge", {})
    _check(isinstance(merge, dict), f"{source}: [world_merge] must be a table")
    _merge(world, merge)
    return world


def _merge(into: dict, extra: dict) -> None:
    """[world_merge] into the world: tables merge key by key, anything else replaces."""
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = v


def _run(t: dict, source: str, world: Scenario) -> RunSettings:
    _known(t, ("duration_s", "rate_hz", "sensors", "fault_allocation", "speedup"), source, "run")
    _check("duration_s" in t, f"{source}: [run] needs duration_s")
    sensors = (
        _enum(SensorChoice, t["sensors"], f"{source}: run.sensors")
        if "sensors" in t
        else (SensorChoice.PERFECT if world.perfect else SensorChoice.DEFAULT)
    )
    allocation = _enum(
        FaultAllocation,
        t.get("fault_allocation", FaultAllocation.REALLOCATE.value),
        f"{source}: run.fault_allocation",
    )
    return RunSettings(
        _number(t["duration_s"], f"{source}: run.duration_s", 1e-3, 1e5),
        _number(t.get("rate_hz", 400.0), f"{source}: run.rate_hz", 50.0, 2000.0),
        sensors,
        allocation,
        _number(t.get("speedup", 0.0), f"{source}: run.speedup", 0.0, 1e3),
    )


def _params(t: dict, source: str) -> dict[str, float]:
    store = ParamStore()
    out = {}
    for name, value in t.items():
        d = store.definition(name)
        _check(d is not None, f"{source}: [params] unknown parameter {name!r}")
        v = _number(value, f"{source}: params.{name}")
        reason = store.check(d, v)  # type: ignore[arg-type]
        _check(not reason, f"{source}: [params] {reason}")
        out[name] = v
    return out


def _mission(t: object, source: str, where: str) -> MissionSpec:
    _check(isinstance(t, dict), f"{source}: [{where}] must be a table")
    assert isinstance(t, dict)
    _known(t, ("kind", "duration_s"), source, where)
    kind = _enum(MissionKind, t.get("kind", "paper_spiral"), f"{source}: {where}.kind")
    return MissionSpec(kind, _number(t.get("duration_s", 60.0), f"{source}: {where}.duration_s", 1.0, 1e4))


def _action(t: dict, source: str, where: str, duration_s: float) -> Action:
    _known(t, _ACTION_KEYS, source, where)
    w = f"{source}: {where}"
    _check("at_s" in t and "action" in t, f"{w} needs at_s and action")
    kind = _enum(ActionKind, t["action"], f"{w}.action")
    kw: dict[str, Any] = {
        "at_s": _number(t["at_s"], f"{w}.at_s", 0.0, duration_s),
        "kind": kind,
        "expect": _enum(Outcome, t.get("expect", "accepted"), f"{w}.expect"),
    }
    allowed = {
        ActionKind.INJECT: ("thruster", "type", "loss", "tau_s"),
        ActionKind.CLEAR: ("thruster",),
        ActionKind.PARAM: ("name", "value"),
        ActionKind.UPLOAD: ("mission", "duration_s"),
        ActionKind.MODE: ("mode",),
        ActionKind.ESC_OFFLINE: ("thruster",),
    }.get(kind, ())
    for k in t:
        _check(k in ("at_s", "action", "expect", *allowed), f"{w}: {k!r} does not apply to {kind.value}")
    if kind in (ActionKind.INJECT, ActionKind.CLEAR):
        n = t.get("thruster", 0 if kind is ActionKind.CLEAR else None)
        _check(
            isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= N_THRUSTERS,
            f"{w}.thruster must be 0..{N_THRUSTERS}, got {n!r}",
        )
        kw["thruster"] = n
    elif kind is ActionKind.ESC_OFFLINE:
        kw["thruster"] = _thruster(t.get("thruster"), f"{w}.thruster")
    if kind is ActionKind.INJECT:
        _check("type" in t, f"{w} needs type")
        try:
            kw["fault"] = FaultType.parse(t["type"]) if isinstance(t["type"], str) else FaultType.parse("?")
        except ValueError as exc:
            raise ScenarioFileError(f"{w}.type: {exc}") from None
        if "loss" in t:
            kw["loss"] = _number(t["loss"], f"{w}.loss", 0.0, 1.0)
        if "tau_s" in t:
            kw["tau_s"] = _number(t["tau_s"], f"{w}.tau_s", 1e-2, 600.0)
    elif kind is ActionKind.PARAM:
        _check("name" in t and "value" in t, f"{w} needs name and value")
        kw["param"] = t["name"]
        _check(any(d.name == t["name"] for d in REGISTRY), f"{w}.name: unknown parameter {t['name']!r}")
        kw["value"] = _number(t["value"], f"{w}.value")
    elif kind is ActionKind.UPLOAD:
        kw["mission"] = _mission(
            {"kind": t.get("mission", "paper_spiral"), "duration_s": t.get("duration_s", 60.0)}, source, where
        )
    elif kind is ActionKind.MODE:
        _check(
            isinstance(t.get("mode"), str) and t["mode"].upper() in FlightMode.__members__,
            f"{w}.mode must be one of {list(FlightMode.__members__)}, got {t.get('mode')!r}",
        )
        kw["mode"] = FlightMode[t["mode"].upper()]
    return Action(**kw)


def _thruster(n: object, what: str) -> int:
    _check(
        isinstance(n, int) and not isinstance(n, bool) and 1 <= n <= N_THRUSTERS,
        f"{what} must be 1..{N_THRUSTERS}, got {n!r}",
    )
    return n  # type: ignore[return-value]


def _expectation(t: dict, source: str, where: str) -> Expectation:
    _known(t, _EXPECT_KEYS, source, where)
    w = f"{source}: {where}"
    _check("metric" in t, f"{w} needs metric")
    metric = _enum(Metric, t["metric"], f"{w}.metric")
    spec = METRICS[metric]
    _check("min" in t or "max" in t or spec.counted, f"{w} needs a bound: min, max or both")
    _check(not spec.mode or ("min" not in t and "max" not in t), f"{w}: the mode metric takes no bound")
    kw: dict[str, Any] = {
        "metric": metric,
        "minimum": _number(t["min"], f"{w}.min") if "min" in t else (1.0 if spec.counted else -math.inf),
        "maximum": _number(t["max"], f"{w}.max") if "max" in t else math.inf,
        "from_s": _number(t.get("from_s", 0.0), f"{w}.from_s", 0.0),
    }
    if "to_s" in t:
        kw["to_s"] = _number(t["to_s"], f"{w}.to_s", kw["from_s"])
    if spec.funnel:
        _check(
            "from_s" not in t,
            f"{w}: from_s does not apply to {metric.value}: it is judged from the declared "
            "funnel's engagement ([funnel] engaged_at_s)",
        )
        kw["dofs"] = tuple(range(6))  # all six unless dof says otherwise
    _check(kw["minimum"] <= kw["maximum"], f"{w}: min {kw['minimum']:g} is above max {kw['maximum']:g}")
    if "dof" in t:
        dof = t["dof"]
        _check(
            isinstance(dof, list) and len(dof) > 0 and all(d in DOF_NAMES for d in dof),
            f"{w}.dof must be a list of {list(DOF_NAMES)}, got {dof!r}",
        )
        _check(spec.dofs, f"{w}: dof does not apply to {metric.value}")
        kw["dofs"] = tuple(DOF_NAMES.index(d) for d in dof)
    if spec.mode:
        _check(
            isinstance(t.get("mode"), str) and t["mode"].upper() in FlightMode.__members__,
            f"{w}.mode must be one of {list(FlightMode.__members__)}, got {t.get('mode')!r}",
        )
        kw["mode"] = FlightMode[t["mode"].upper()]
    else:
        _check("mode" not in t, f"{w}: mode applies to the mode metric only")
    if spec.text:
        _check(isinstance(t.get("text"), str) and t["text"], f"{w}.text must be a non-empty string")
        kw["text"] = t["text"]
    else:
        _check("text" not in t, f"{w}: text applies to the statustext and text_delay metrics only")
    if spec.thruster:
        kw["thruster"] = _thruster(t.get("thruster"), f"{w}.thruster")
    else:
        _check(
            "thruster" not in t,
            f"{w}: thruster applies to the thruster_dropped and thruster_flagged metrics only",
        )
    label = t.get("name", metric.value)
    _check(isinstance(label, str), f"{w}.name must be a string")
    return Expectation(label=label, **kw)


# -- writing the world back for obfn-plant ----------------------------------------------------------
def to_toml(doc: dict, prefix: str = "") -> str:
    """TOML for the plant scenario's shapes: scalars, lists of scalars, tables, arrays of tables."""
    lines, tables, arrays = [], [], []
    for k, v in doc.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            arrays.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    for k, v in tables:
        lines += ["", f"[{prefix}{k}]", to_toml(v, f"{prefix}{k}.")]
    for k, items in arrays:
        for item in items:
            lines += ["", f"[[{prefix}{k}]]", to_toml(item, f"{prefix}{k}.")]
    return "\n".join(lines)


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return (
            repr(v)
            if not isinstance(v, float) or math.isfinite(v)
            else ("inf" if v > 0 else "-inf" if v < 0 else "nan")
        )
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ScenarioFileError(f"cannot write {v!r} to TOML")
