"""The scenario suite over the full SIL (plant and autopilot as processes in lockstep, the ground
station over MAVLink), and the scenario loader's validation.

Each suite file's expectations are its own bounds (see the comments in scenarios/suite/*.toml):
funnel violations, errors and drifts measured from the tlog and the plant's ground truth, modes
and STATUSTEXTs from the link, and every timeline action's answer (a refusal expected where the
file says so). A broken controller leaves the funnel, a broken estimator drifts, a broken
protocol refuses the good upload or takes the bad one, a broken failsafe never surfaces.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import can
import numpy as np
import pytest

from autopilot.vehicle.params import DEFAULT_VEHICLE
from ground_tools.run_record import RunRecord
from ground_tools.tlog import TlogRun
from ground_tools.yardstick import DeclaredFunnel
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import validate
from obfn_protocol.modes import FlightMode
from obfn_protocol.record_log import read_record_log
from sil_plant.io.escs import plant_escs
from sil_plant.scenarios.scenario_file import (
    ActionKind,
    Expectation,
    Metric,
    Outcome,
    ScenarioFileError,
    load_suite_scenario,
    parse_suite_scenario,
    to_toml,
)
from sil_plant.scenarios.scenario_runner import (
    OFFLINE_PARAM,
    LinkWatch,
    format_result,
    judge_flight,
    measure,
    mission_items,
    on_vehicle_clock,
    rearm_times,
    run_scenario,
    vehicle_mission_start,
)
from sil_plant.sil_launch import TimingMode
from sil_plant.world.thrusters import ThrusterBank
from thruster_bus.commander import InjectionState, ThrusterCommander
from thruster_bus.health import ThrusterHealth
from thruster_bus.messages import ESC_STATUS
from thruster_bus.nodes import (
    ESC_NODE_IDS,
    NODE_STATUS_PERIOD_S,
    OFFLINE_TIMEOUT_S,
    TOOL_NODE_ID,
)
from thruster_bus.transport import RxTransfer, Transport

ROOT = Path(__file__).resolve().parents[1]
SUITE = sorted((ROOT / "scenarios" / "suite").glob("*.toml"))
SCENARIOS = ROOT / "scenarios"

GOOD = """
name = "t"
world = "paper_abrupt.toml"
world_without = ["faults"]
[run]
duration_s = 10.0
[[gcs]]
at_s = 2.0
action = "inject"
thruster = 1
type = "abrupt"
[[expect]]
metric = "true_funnel_violations"
max = 0
"""


def parse(text: str):
    return parse_suite_scenario(text, "bad.toml", SCENARIOS)


# -- the loader -------------------------------------------------------------------------------------
def test_a_good_file_loads_with_its_world_checked_and_fault_injection_enabled() -> None:
    sc = parse(GOOD)
    assert sc.world.plant.faults == ()  # world_without removed the scheduled fault
    assert sc.world.plant.seed == 1 and sc.world.perfect
    assert sc.actions[0].kind is ActionKind.INJECT and sc.actions[0].expect is Outcome.ACCEPTED
    assert sc.params["SYS_FAILURE_EN"] == 1.0  # an accepted injection needs it
    assert sc.expectations[0].metric is Metric.TRUE_FUNNEL_VIOLATIONS and sc.expectations[0].maximum == 0
    assert sc.expectations[0].dofs == tuple(range(6))  # the yardstick judges all six unless told
    # no [funnel]: the paper's targets, declared before the run (FunnelSpec defaults, ρ0 = ρ0_min, at t0)
    assert sc.funnel == DeclaredFunnel(0.05, 0.15, 0.0035, 0.1, 0.0)


def test_a_declared_funnel_takes_one_number_or_six_per_key_over_the_papers() -> None:
    sc = parse(
        GOOD + "[funnel]\nrho_inf = [0.05, 0.0035, 0.0035, 0.0035, 0.0035, 0.0035]\nrho0 = 0.1\n"
        "delta = [1.0, 0.1, 0.1, 0.1, 0.1, 0.1]\nengaged_at_s = 2.0\n"
    )
    assert sc.funnel.rho_inf[:2] == (0.05, 0.0035) and sc.funnel.rho0 == (0.1,) * 6
    assert sc.funnel.delta[0] == 1.0 and sc.funnel.k == (0.15,) * 6 and sc.funnel.engaged_at_s == 2.0


def test_the_self_referential_funnel_metrics_are_gone() -> None:
    """The vehicle's estimated error against its own moving bounds cannot fail (it re-arms at the
    edge): no check may pass on it, so the loader refuses the old names."""
    for old in ("funnel_violations", "funnel_widenings"):
        with pytest.raises(ScenarioFileError, match="metric must be one of"):
            parse(GOOD.replace('"true_funnel_violations"', f'"{old}"'))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s + "\nsurprise = 1\n", "unknown key 'surprise'"),
        (lambda s: s.replace("[run]\nduration_s = 10.0", "[run]"), "[run] needs duration_s"),
        (
            lambda s: s.replace("duration_s = 10.0", "duration_s = -1.0"),
            "run.duration_s must be finite and within",
        ),
        (lambda s: s.replace("duration_s = 10.0", "duration_s = 10.0\nrate = 3"), "[run] unknown key 'rate'"),
        (
            lambda s: s.replace('metric = "true_funnel_violations"', 'metric = "vibes"'),
            "expect[0].metric must be one of",
        ),
        (lambda s: s.replace('action = "inject"', 'action = "explode"'), "gcs[0].action must be one of"),
        (lambda s: s.replace("at_s = 2.0", "at_s = 11.0"), "gcs[0].at_s must be finite and within [0, 10]"),
        (lambda s: s.replace('type = "abrupt"', 'type = "gentle"'), "gcs[0].type: fault type 'gentle'"),
        (lambda s: s.replace("thruster = 1", "thruster = 9"), "gcs[0].thruster must be 0..8"),
        (
            lambda s: s.replace('type = "abrupt"', 'type = "abrupt"\nmode = "AUTO"'),
            "'mode' does not apply to inject",
        ),
        (lambda s: s + "[params]\nNO_SUCH_PARAM = 1\n", "unknown parameter 'NO_SUCH_PARAM'"),
        (lambda s: s + "[params]\nFS_GCS_TIMEOUT = 1000\n", "FS_GCS_TIMEOUT: 1000 outside [0.1, 120]"),
        (lambda s: s.split("[[expect]]")[0], "at least one [[expect]]"),
        (lambda s: s.replace("max = 0", ""), "needs a bound"),
        (lambda s: s.replace("max = 0", "min = 2\nmax = 1"), "min 2 is above max 1"),
        (lambda s: s.replace("max = 0", 'max = 0\ndof = ["sideways"]'), "dof must be a list of"),
        (
            lambda s: s.replace(
                'metric = "true_funnel_violations"\nmax = 0', 'metric = "mode"\nmode = "AUTO"\nmax = 1'
            ),
            "the mode metric takes no bound",
        ),
        (
            lambda s: s.replace(
                'metric = "true_funnel_violations"\nmax = 0', 'metric = "mode"\nmode = "FLYING"'
            ),
            "mode must be one of",
        ),
        (
            lambda s: s.replace('metric = "true_funnel_violations"\nmax = 0', 'metric = "statustext"'),
            "text must be a non-empty string",
        ),
        (lambda s: s.replace('world = "paper_abrupt.toml"', 'world = "nowhere.toml"'), "cannot read"),
        (
            lambda s: s.replace('world_without = ["faults"]', 'world_without = ["current.gusts"]'),
            "the world has no 'current.gusts'",
        ),
        (
            lambda s: s.replace('world = "paper_abrupt.toml"\n', "").replace(
                'world_without = ["faults"]\n', ""
            ),
            "needs 'world'",
        ),
        (lambda s: s.replace("[run]", '[mission]\nkind = "circle"\n[run]'), "mission.kind must be one of"),
        (lambda s: s.replace("duration_s = 10.0", "duration_s = 10.0\n[[x]]"), "unknown key 'x'"),
        (lambda s: s + "[[expect]\n", "not valid TOML"),
        (
            lambda s: s.replace(
                'action = "inject"\nthruster = 1\ntype = "abrupt"', 'action = "esc_offline"\nthruster = 0'
            ),
            "gcs[0].thruster must be 1..8",
        ),
        (
            lambda s: s.replace('action = "inject"', 'action = "esc_offline"'),
            "'type' does not apply to esc_offline",
        ),
        (
            lambda s: s.replace('metric = "true_funnel_violations"', 'metric = "thruster_dropped"'),
            "expect[0].thruster must be 1..8",
        ),
        (
            lambda s: s.replace('metric = "true_funnel_violations"', 'metric = "text_delay"'),
            "text must be a non-empty string",
        ),
        (
            lambda s: s.replace("max = 0", "max = 0\nthruster = 2"),
            "thruster applies to the thruster_dropped and thruster_flagged metrics only",
        ),
        (
            lambda s: s.replace("max = 0", "max = 0\nfrom_s = 3.0"),
            "from_s does not apply to true_funnel_violations",
        ),
        (
            lambda s: s.replace('metric = "true_funnel_violations"', 'metric = "rearms"').replace(
                "max = 0", "max = 0\nfrom_s = 1.0"
            ),
            "from_s does not apply to rearms",
        ),
        (lambda s: s + "[funnel]\nrho_infinity = 0.1\n", "[funnel] unknown key 'rho_infinity'"),
        (lambda s: s + "[funnel]\nrho_inf = [0.1, 0.1]\n", "funnel.rho_inf must be one number or six"),
        (
            lambda s: s + "[funnel]\nrho_inf = 0.1\n",
            "[funnel] declared funnel: rho0 must be at least rho_inf",
        ),
        (lambda s: s + "[funnel]\ndelta = 0.0\n", "[funnel] declared funnel: delta must lie in (0, 1]"),
        (lambda s: s + '[funnel]\nk = "fast"\n', "funnel.k must be a number"),
        (
            lambda s: s + "[funnel]\nengaged_at_s = 11.0\n",
            "funnel.engaged_at_s must be finite and within [0, 10]",
        ),
        (
            lambda s: s + '[world_merge.sensors]\nmode = "default"\n',
            "default sensors must declare its funnel",
        ),
    ],
)
def test_bad_files_get_a_clear_error_naming_the_key(edit, message: str) -> None:
    with pytest.raises(ScenarioFileError) as info:
        parse(edit(GOOD))
    assert message in str(info.value), str(info.value)
    assert str(info.value).startswith("bad.toml")


def test_an_inline_world_is_checked_by_the_plants_own_loader() -> None:
    text = GOOD.replace('world = "paper_abrupt.toml"\nworld_without = ["faults"]\n', "")
    text += "\n[world]\nseed = 2\n[world.current]\nmu_per_s = -1.0\n"
    with pytest.raises(ScenarioFileError, match=r"bad.toml \[world\].*mu_per_s must be positive"):
        parse(text)


def test_an_esc_offline_action_and_its_metrics_load() -> None:
    sc = load_suite_scenario(ROOT / "scenarios" / "suite" / "esc_offline.toml")
    (a,) = sc.actions
    assert a.kind is ActionKind.ESC_OFFLINE and a.thruster == 5 and a.expect is Outcome.ACCEPTED
    assert "SYS_FAILURE_EN" not in sc.params  # no MAVLink injection: the ESC node dies on the bus
    by_metric = {x.metric: x for x in sc.expectations}
    assert by_metric[Metric.THRUSTER_DROPPED].thruster == 5
    assert by_metric[Metric.TEXT_DELAY].text == "ESC 5 offline"
    # the detection bound brackets the DroneCAN 3 s NodeStatus timeout the autopilot applies
    assert by_metric[Metric.TEXT_DELAY].minimum < OFFLINE_TIMEOUT_S < by_metric[Metric.TEXT_DELAY].maximum


def test_world_without_and_world_merge_edit_the_world_file() -> None:
    text = GOOD.replace(
        "[run]",
        "[world_merge]\nseed = 5\ninitial.nu = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n"
        '[[world_merge.sensors.outage]]\nsensor = "usbl"\nstart_s = 1.0\nend_s = 2.0\n[run]',
    )
    sc = parse(text)
    assert sc.world.plant.seed == 5 and sc.world.plant.nu0 == (0.0,) * 6
    assert sc.world.plant.eta0[1] == 3.98  # the file's, kept
    assert [(o.start_s, o.end_s) for o in sc.world.outages] == [(1.0, 2.0)]


@pytest.mark.parametrize("world", ["paper_abrupt.toml", "default_usbl_outage.toml"])
def test_the_world_written_for_the_plant_reads_back_the_same(world: str) -> None:
    doc = tomllib.loads((SCENARIOS / world).read_text())
    assert tomllib.loads(to_toml(doc)) == doc


def test_the_bad_item_is_refused_by_the_vehicles_own_rule_and_the_spiral_accepted() -> None:
    sc = load_suite_scenario(ROOT / "scenarios" / "suite" / "mission_refused.toml")
    bad = next(a.mission for a in sc.actions if a.kind is ActionKind.UPLOAD and a.expect is Outcome.REFUSED)
    results = [validate(it) for it in mission_items(bad)]
    assert mavlink.MAV_MISSION_INVALID_PARAM1 in results
    assert all(validate(it) == mavlink.MAV_MISSION_ACCEPTED for it in mission_items(sc.mission))


@pytest.mark.parametrize("path", SUITE, ids=lambda p: p.stem)
def test_every_suite_file_loads(path: Path) -> None:
    sc = load_suite_scenario(path)
    assert sc.expectations and sc.run.duration_s <= 60.0  # short in simulated time: CI stays fast
    assert all(math.isfinite(x.minimum) or math.isfinite(x.maximum) for x in sc.expectations)


# -- the suite over the full SIL ----------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("path", SUITE, ids=lambda p: p.stem)
def test_suite_scenario_passes_over_the_full_sil_in_lockstep(path: Path, tmp_path: Path) -> None:
    sc = load_suite_scenario(path)
    result = run_scenario(sc, tmp_path / sc.name)
    text = format_result(result)
    assert len(result.checks) == len(sc.expectations) + len(sc.actions), text
    assert result.t_end >= result.t0 + sc.run.duration_s, text
    assert result.passed, text


# -- the measurements, on known series --------------------------------------------------------------
def _known_run():
    """10 Hz for 10 s: surge error 1 mm (the tlog's), then 5 mm from t = 6 s; truth drifting 1 cm/s north from t = 5 s; the
    logged estimate 1 mm off in heave for t in [4, 4.15); T-2 out of the allocation from 6.7 s."""
    t = np.arange(0.0, 10.0, 0.1)
    e = np.zeros((t.size, 6))
    e[:, 0] = np.where(t >= 6.0, 0.005, 0.001)
    half = np.where(t >= 7.0, 0.02, 0.004)[:, None] * np.ones(6)
    eta_d = np.zeros((t.size, 6))
    rec = RunRecord(
        "known",
        t,
        e.copy(),
        eta_d,
        half,
        -half,
        np.full((t.size, 6), np.nan),
        np.full((t.size, 8), np.nan),
        np.zeros((t.size, 8)),
        np.full(6, 0.004),
        0.0,
    )
    tlog = TlogRun(rec, True, "narrowest funnel", True, 1, {})
    truth = np.zeros(t.size, dtype=[("t", "f8"), ("eta", "f8", (6,))])
    truth["t"] = t
    truth["eta"][:, 0] = np.where(t >= 5.0, 0.01 * (t - 5.0), 0.0)
    log = np.zeros(
        t.size,
        dtype=[
            ("t", "f8"),
            ("eta", "f8", (6,)),
            ("eta_d", "f8", (6,)),
            ("weights", "f8", (8,)),
            ("commands", "f8", (8,)),
        ],
    )
    log["t"] = t
    log["eta"] = truth["eta"]
    log["eta"][(t >= 4.0) & (t < 4.15), 2] += 1e-3  # the estimate one frame behind in heave, briefly
    log["weights"] = np.where(t >= 6.5, 0.0, 1.0)[:, None] * (np.arange(8) == 1) + (np.arange(8) != 1)
    log["commands"] = 0.3
    log["commands"][t >= 6.7, 1] = 0.0  # T-2's health weight is 0 from 6.5 s, its column out from 6.7 s
    watch = LinkWatch(None)  # type: ignore[arg-type]
    watch.modes = [(0.0, True, int(FlightMode.AUTO)), (8.0, True, int(FlightMode.SURFACE))]
    watch.texts = [(8.0, "Failsafe: GCS heartbeat lost for 2 s: surface")]
    return tlog, truth, log, watch


@pytest.mark.parametrize(
    ("metric", "lo", "hi", "value"),
    [
        (Metric.MAX_ERROR, 0.0, 5.0, 0.001),
        (Metric.MAX_ERROR, 0.0, 9.9, 0.005),
        (Metric.TRUE_DRIFT, 5.0, 9.0, 0.04),
        (Metric.TRUE_ERROR, 0.0, 9.0, 0.04),
        (Metric.TRUE_DEPTH_END, 0.0, 9.0, 0.0),
        (Metric.STATUSTEXT, 7.0, 9.0, 1.0),
        (Metric.STATUSTEXT, 0.0, 7.9, 0.0),
        (Metric.TEXT_DELAY, 5.0, 9.0, 3.0),
        (Metric.TEXT_DELAY, 0.0, 7.9, math.nan),
        (Metric.THRUSTER_DROPPED, 5.0, 9.0, 1.7),
        (Metric.THRUSTER_DROPPED, 0.0, 6.6, math.nan),  # weight 0 alone is not out of the allocation
        (Metric.THRUSTER_FLAGGED, 5.0, 9.0, 1.5),  # weight below 1 from 6.5 s, commanded or not
        (Metric.THRUSTER_FLAGGED, 0.0, 6.4, math.nan),
        (Metric.ESTIMATE_ERROR, 0.0, 9.0, 1e-3),
        (Metric.ESTIMATE_ERROR, 4.2, 9.0, 0.0),
    ],
)
def test_each_metric_measures_what_it_says(metric: Metric, lo: float, hi: float, value: float) -> None:
    tlog, truth, log, watch = _known_run()
    x = Expectation(metric, "x", dofs=(0, 2), text="GCS heartbeat lost", thruster=2)
    measured, _ = measure(x, tlog, truth, log, watch, lo, hi)
    assert measured == pytest.approx(value, abs=1e-9, nan_ok=True)


def test_the_mode_metric_is_the_mode_at_the_windows_end() -> None:
    tlog, truth, log, watch = _known_run()
    surface = Expectation(Metric.MODE, "x", minimum=1.0, mode=FlightMode.SURFACE)
    assert measure(surface, tlog, truth, log, watch, 0.0, 7.9)[0] == 0.0
    assert measure(surface, tlog, truth, log, watch, 0.0, 9.0) == (1.0, "SURFACE")


# -- an ESC node dying on the bus (what the esc_offline action does), in process ----------------------
DT = 0.0025  # one 400 Hz frame


def test_an_esc_killed_over_getset_goes_silent_stops_its_thruster_and_is_flagged_offline(request) -> None:
    """The plant's bank behind its ESC nodes, the autopilot's commander and a tool node on one virtual
    bus, on one simulated clock: FAULT_OFFLINE = 1 is answered, then the node is never heard again,
    its thruster delivers nothing whatever it is commanded, the others still follow their commands,
    and the autopilot's health drops it at the Status timeout and flags it OFFLINE at the 3 s one."""
    clock = {"t": 0.0}
    now = lambda: clock["t"]
    channel = request.node.name
    bank = ThrusterBank(DEFAULT_VEHICLE.thruster, 8, time_constant_s=0.0)
    escs = plant_escs(can.Bus(interface="virtual", channel=channel), bank, clock=now)
    ap = ThrusterCommander(can.Bus(interface="virtual", channel=channel), clock=now)
    tool = ThrusterCommander(can.Bus(interface="virtual", channel=channel), node_id=TOOL_NODE_ID, clock=now)
    spy = Transport(can.Bus(interface="virtual", channel=channel), [], now)
    heard: list[tuple[float, RxTransfer]] = []
    spy.on_any(lambda rx: heard.append((clock["t"], rx)))
    u = np.full(8, 0.4)
    dead = 4  # T-5

    def step() -> None:
        clock["t"] += DT
        ap.send(u)
        escs.poll()
        bank.step(DT, bank.t)
        for node in (ap, tool):
            node.poll()
        spy.poll()

    try:
        for _ in range(int(1.0 / DT)):
            step()
        assert ap.state(dead).health == ThrusterHealth.OK and bank.thrust_N[dead] > 0
        job = tool.start_param_writes(dead, [(OFFLINE_PARAM, 1)], timeout_s=1.0)
        while not job.done:
            step()
        died = clock["t"]
        assert job.state is InjectionState.CONFIRMED
        flagged: dict[ThrusterHealth, float] = {}
        while clock["t"] < died + OFFLINE_TIMEOUT_S + 2 * NODE_STATUS_PERIOD_S:
            step()
            for flag in (ThrusterHealth.NO_TELEMETRY, ThrusterHealth.OFFLINE):
                if ap.state(dead).health & flag and flag not in flagged:
                    flagged[flag] = clock["t"] - died
        late = tool.start_param_writes(
            dead, [(OFFLINE_PARAM, 1)], timeout_s=0.5
        )  # a dead node answers nothing
        while not late.done:
            step()
    finally:
        for x in (escs, ap, tool, spy):
            x.close()
    assert late.state is InjectionState.TIMED_OUT
    assert not [rx for t, rx in heard if t > died and rx.source == ESC_NODE_IDS[dead]]
    assert bank.thrust_N[dead] == 0.0 and bank.commands[dead] == 0.0  # commanded 0.4 all along
    others = np.arange(8) != dead
    np.testing.assert_allclose(bank.commands[others], 0.4, atol=1e-3)  # int14 on the wire
    assert all(ap.state(k).health == ThrusterHealth.OK for k in np.flatnonzero(others))
    # Status (20 Hz) flowed until the death; its 0.5 s time-out, then 3 s of silence: OFFLINE
    last = max(t for t, rx in heard if rx.source == ESC_NODE_IDS[dead] and rx.spec.dtid == ESC_STATUS.dtid)
    assert died - last <= 1 / 20 + DT
    assert 0.5 <= flagged[ThrusterHealth.NO_TELEMETRY] + died - last <= 0.5 + 2 * DT
    assert OFFLINE_TIMEOUT_S <= flagged[ThrusterHealth.OFFLINE] + died - last <= OFFLINE_TIMEOUT_S + 2 * DT
    assert ap.weights[dead] == 0.0 and ap.weights[others].min() == 1.0


def test_truth_goes_onto_the_vehicle_clock_by_the_logged_offset() -> None:
    truth = np.zeros(3, dtype=[("t", "f8")])
    truth["t"] = (1.0, 2.0, 3.0)
    log = np.zeros(2, dtype=[("t", "f8"), ("clock_offset", "f8")])
    log["clock_offset"] = (np.inf, 0.75)  # before the first frame, then measured
    assert on_vehicle_clock(truth, log)["t"].tolist() == [1.75, 2.75, 3.75]
    log["clock_offset"] = 0.0  # lockstep: one clock
    assert on_vehicle_clock(truth, log) is truth


def test_a_scenario_in_real_time_is_judged_on_one_clock(tmp_path: Path) -> None:
    """`obfn-sil run --realtime`: both processes on their own clocks, each loop under SCHED_FIFO;
    the true error against the reference at the same instant holds the paper's declared funnel
    through the abrupt fault (tests/data/realtime_spiral.toml)."""
    sc = load_suite_scenario(ROOT / "tests" / "data" / "realtime_spiral.toml")
    result = run_scenario(sc, tmp_path / sc.name, TimingMode.REALTIME)
    text = format_result(result)
    assert result.passed, text
    for console, priority in ((result.paths.autopilot_console, 12), (result.paths.plant_console, 11)):
        said = console.read_text(encoding="utf-8")
        assert f"loop under SCHED_FIFO {priority}" in said or "refused" in said, said
    log = read_record_log(result.paths.autopilot_log)[0]
    offset = log["clock_offset"][-1]
    assert math.isfinite(offset) and offset != 0.0, offset  # two clocks, and the link measured them


# -- the yardstick in a scenario: true error against the declared funnel, re-arms counted ----------------
LOG_COLUMNS = [
    ("t", "f8"),
    ("armed", "u1"),
    ("mode", "u1"),
    ("leg", "i2"),
    ("eta", "f8", (6,)),
    ("eta_d", "f8", (6,)),
    ("lower", "f8", (6,)),
    ("upper", "f8", (6,)),
    ("funnel_events", "i4"),
    ("weights", "f8", (8,)),
    ("commands", "f8", (8,)),
    ("clock_offset", "f8"),
]
PAPER_FUNNEL = DeclaredFunnel(0.05, 0.15, 0.0035, 0.1, 0.0)


def _flight(scale: float = 0.45, rate_hz: float = 100.0, duration_s: float = 40.0):
    """A flight on mission time (t0 = 0): armed in AUTO from t = 0 on leg 1, the true error `scale`
    of the paper's declared funnel in every DOF (inside for scale < 1), the reference a slow ramp;
    the vehicle's funnel shrinking from 0.05 m as eq. (5), never re-armed."""
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    rho = PAPER_FUNNEL.rho(t)
    log = np.zeros(t.size, dtype=LOG_COLUMNS)
    log["t"], log["armed"], log["mode"], log["leg"] = t, 1, int(FlightMode.AUTO), 1
    log["eta_d"] = 0.1 * t[:, None] * np.ones(6)
    log["upper"], log["lower"] = rho, -0.1 * rho
    truth = np.zeros(t.size, dtype=[("t", "f8"), ("eta", "f8", (6,))])
    truth["t"] = t
    truth["eta"] = log["eta_d"] + scale * rho
    log["eta"] = truth["eta"]
    return truth, log


def _expect(metric: Metric, dofs: tuple[int, ...] = tuple(range(6))) -> Expectation:
    return Expectation(metric, "x", maximum=0.0, dofs=dofs)


def _measure(
    metric: Metric,
    truth,
    log,
    funnel: DeclaredFunnel = PAPER_FUNNEL,
    hi: float = 39.0,
    dofs: tuple[int, ...] = tuple(range(6)),
) -> float:
    return measure(_expect(metric, dofs), "no tlog", truth, log, LinkWatch(None), 0.0, hi, 0.0, funnel)[0]  # type: ignore[arg-type]


def test_true_funnel_violations_hold_inside_the_declared_funnel_and_fail_it_tightened() -> None:
    truth, log = _flight(0.45)
    assert _measure(Metric.TRUE_FUNNEL_VIOLATIONS, truth, log) == 0.0
    assert _measure(Metric.REARMS, truth, log) == 0.0
    tight = DeclaredFunnel(0.05, 0.15, 0.0035 * 0.4, 0.1, 0.0)  # ρ∞ below the 0.45 ρ∞ flown
    assert _measure(Metric.TRUE_FUNNEL_VIOLATIONS, truth, log, tight) > 0
    # outside in one DOF (1.1 ρ from 20 s): counted there only, and only when that DOF is judged
    truth["eta"][truth["t"] >= 20.0, 4] = (
        log["eta_d"][truth["t"] >= 20.0, 4] + 1.1 * PAPER_FUNNEL.rho(truth["t"][truth["t"] >= 20.0])[:, 4]
    )
    n = int(np.count_nonzero((truth["t"] >= 20.0) & (truth["t"] <= 39.0)))
    assert _measure(Metric.TRUE_FUNNEL_VIOLATIONS, truth, log) == n
    assert _measure(Metric.TRUE_FUNNEL_VIOLATIONS, truth, log, dofs=(0, 1, 2, 3, 5)) == 0.0
    # the window ends at hi (e.g. a failsafe's mode change)
    assert _measure(Metric.TRUE_FUNNEL_VIOLATIONS, truth, log, hi=19.9) == 0.0


def test_the_declared_funnel_never_moves_whatever_the_vehicle_does_with_its_own() -> None:
    """An error far outside the declared funnel fails even when the vehicle's own bounds (re-armed,
    wide) say inside: only the declared funnel and the truth are read."""
    truth, log = _flight(0.45)
    late = truth["t"] >= 25.0
    truth["eta"][late, 0] = log["eta_d"][late, 0] + 0.02  # 2 cm, against ρ(25 s) ≈ 4.6 mm
    log["upper"][late], log["lower"][late] = 0.1, -0.1  # the vehicle's own funnel, wide open
    assert _measure(Metric.TRUE_FUNNEL_VIOLATIONS, truth, log) > 0
    v = judge_flight(truth, log, 0.0, PAPER_FUNNEL, 39.0)
    assert v.first_violation_s == pytest.approx(25.0) and v.outside > 0 and v.rearms == 0


def test_every_rearm_after_engagement_is_counted_and_fails_the_check_with_the_error_inside() -> None:
    truth, log = _flight(0.45)
    t = log["t"]
    # an edge event at 12 s (one DOF) and two at 15 s (two DOFs): the cumulative count 1, then 3
    log["funnel_events"][t >= 12.0] = 1
    log["funnel_events"][t >= 15.0] = 3
    # a new leg at 20 s: the whole funnel reset (all six grow), the count zeroed; an event at 22 s
    leg = t >= 20.0
    log["leg"][leg] = 2
    log["upper"][leg] = DeclaredFunnel(0.05, 0.15, 0.0035, 0.1, 20.0).rho(t[leg])
    log["funnel_events"][leg] = 0
    log["funnel_events"][t >= 22.0] = 1
    # a mode change at 30 s (HOLD, the controller re-engaged: funnel reset in the next row): no re-arm
    hold = t >= 30.0
    log["mode"][hold] = int(FlightMode.HOLD)
    log["upper"][t >= 30.005] = 0.05  # reset in the row after the one that logged HOLD
    log["funnel_events"][hold] = 0
    times = rearm_times(log)
    assert times.tolist() == pytest.approx([12.0, 15.0, 15.0] + [20.0] * 6 + [22.0])
    assert _measure(Metric.REARMS, truth, log) == 10.0
    assert _measure(Metric.TRUE_FUNNEL_VIOLATIONS, truth, log) == 10.0  # all inside: the re-arms alone
    assert _measure(Metric.REARMS, truth, log, hi=14.0) == 1.0
    # re-arms before the declared engagement are not judged
    assert _measure(Metric.REARMS, truth, log, DeclaredFunnel(0.05, 0.15, 0.0035, 0.1, 16.0)) == 7.0


def test_a_controller_without_a_funnel_has_no_rearms_and_is_judged_on_the_same_declared_funnel() -> None:
    truth, log = _flight(0.45)
    log["upper"], log["lower"], log["funnel_events"] = 0.0, 0.0, 0  # ATC, PID: no funnel streamed
    assert rearm_times(log).size == 0
    assert _measure(Metric.TRUE_FUNNEL_VIOLATIONS, truth, log) == 0.0
    truth2, log2 = _flight(1.2)
    assert _measure(Metric.TRUE_FUNNEL_VIOLATIONS, truth2, log2) > 0


def test_a_log_with_per_dof_rearms_says_which_dof_rearmed() -> None:
    """The vehicle's per-DOF `rearms` column (re-arms since arming, new legs included): each increment
    is a re-arm of that DOF, so a check on some DOFs counts theirs only."""
    truth, log = _flight(0.45)
    columns = log.dtype.descr + [("rearms", "<i4", (6,))]
    full = np.zeros(log.size, dtype=columns)
    for name in log.dtype.names:
        full[name] = log[name]
    t = full["t"]
    full["rearms"][t >= 11.0, 0] = 1  # surge at 11 s
    full["rearms"][t >= 13.0, 0] = 2  # and again at 13 s
    full["rearms"][t >= 13.0, 5] = 1  # yaw at 13 s
    assert rearm_times(full).tolist() == pytest.approx([11.0, 13.0, 13.0])
    assert _measure(Metric.REARMS, truth, full, dofs=(1, 2, 3, 4)) == 0.0
    assert _measure(Metric.REARMS, truth, full, dofs=(5,)) == 1.0
    assert _measure(Metric.TRUE_FUNNEL_VIOLATIONS, truth, full) == 3.0
    assert _measure(Metric.TRUE_FUNNEL_VIOLATIONS, truth, full, dofs=(1, 2, 3, 4)) == 0.0


def test_real_time_judging_starts_when_the_vehicle_itself_began_the_mission():
    """In real time the ground station's t0 (the vehicle time it had heard when MISSION_START was
    accepted) can precede the vehicle's switch to AUTO: the first armed AUTO row at or after t0 is
    where the mission, its reference and its funnel began (t0 itself when there is none)."""
    rows = [
        (0.60, 1, int(FlightMode.HOLD)),
        (0.68, 1, int(FlightMode.HOLD)),
        (0.69, 1, int(FlightMode.AUTO)),
        (0.71, 1, int(FlightMode.AUTO)),
        (0.40, 1, int(FlightMode.AUTO)),
    ]
    log = np.array(rows, dtype=[("t", float), ("armed", np.int8), ("mode", np.int8)])
    assert vehicle_mission_start(log, 0.676) == 0.69  # not 0.676, nor the AUTO row before t0
    assert vehicle_mission_start(log, 0.70) == 0.71
    assert vehicle_mission_start(log, 0.72) == 0.72  # none after: the ground station's
    assert vehicle_mission_start(log[:2], 0.5) == 0.5  # never in AUTO (a hold scenario)
    assert vehicle_mission_start(log[:0], 0.5) == 0.5
