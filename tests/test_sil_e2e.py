"""End to end: `obfn-plant` and `obfn-autopilot` as separate processes, in lockstep, over python-can's
udp_multicast (a private port per run) and the MAVLink sensor link; and the pre-arm checks.

Arm, mode and mission go through the app's own API, driven by `obfn-autopilot --mission FILE
--arm auto` (arm in AUTO once the pre-arm checks pass, on the first tick that allows it), not
through MAVLink: the tests here are about the loop, the links and the estimator.
"""

from __future__ import annotations

import math
import os
import selectors
import signal
import socket
import subprocess
import sys
from collections import deque
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binom, chi2

import autopilot.mode_manager as mode_manager
from autopilot.allocation import ThrustAllocator
from autopilot.app import HEALTH_PERIOD_S, VEHICLE_LOOP, AutopilotConfig, EstimatorKind, estimator_funnel
from autopilot.control import ControllerKind, PPATCGains, VehicleState, make_controller
from autopilot.control.types import tracking_error
from autopilot.estimation import SensorProcessing
from autopilot.events import Event, EventCode, Severity
from autopilot.guidance.helix import paper_spiral
from autopilot.guidance.mission import paper_spiral_items
from autopilot.mavlink.vehicle_api import Failsafe
from autopilot.vehicle.model import VehicleModel
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import to_wpl
from obfn_protocol.modes import FlightMode
from obfn_protocol.record_log import read_record_log
from sil_plant.experiments import campaign
from sil_plant.io.sensor_link import LinkSensor, SensorOutage
from sil_plant.scenarios.scenario import load_scenario
from sil_plant.world.plant import Plant, PlantConfig
from testkit.lockstep_sil import LockstepRun, fly_lockstep
from testkit.loopback import Loopback

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
PAPER = SCENARIOS / "paper_abrupt.toml"
DEFAULT_SUITE = SCENARIOS / "default_usbl_outage.toml"
RATE_HZ = 400.0
PAPER_DURATION_S = 32.0  # the abrupt fault of eq. (32) at 30 s, and 2 s of its aftermath
REPEAT_DURATION_S = 4.0
EARLY_S = 15.0
DEFAULT_RATE_HZ = (
    200.0  # the default suite's funnel (ρ∞ = 3σ of the navigation, cm) needs far less than 3.5 mm's 400 Hz
)
DEFAULT_DURATION_S = 50.0
OUTAGE_S = (12.0, 42.0)  # the scenario's USBL outage
WALL_TIMEOUT_S = 240.0


class Sil:
    """Lockstep flights of the two processes (`testkit.lockstep_sil`), each in a run directory of
    its own under workdir."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.n = 0

    def run(
        self,
        scenario: Path,
        duration: float,
        sensors: str,
        rate: float,
        items: tuple,
        autopilot_args: tuple[str, ...] = (),
    ) -> LockstepRun:
        self.n += 1
        d = self.workdir / f"run{self.n}"
        d.mkdir()
        mission = d / "mission.waypoints"
        mission.write_text(to_wpl(items), encoding="ascii")
        return fly_lockstep(d, scenario, mission, duration, rate, sensors, autopilot_args, WALL_TIMEOUT_S)


@pytest.fixture(scope="module")
def sil_module(tmp_path_factory):
    return Sil(tmp_path_factory.mktemp("sil"))


@pytest.fixture(scope="module")
def paper_run(sil_module: Sil) -> LockstepRun:
    return sil_module.run(
        PAPER, PAPER_DURATION_S, "perfect", RATE_HZ, paper_spiral_items(1.0), ("--fault-allocation", "paper")
    )


@pytest.fixture(scope="module")
def default_run(sil_module: Sil) -> LockstepRun:
    return sil_module.run(
        DEFAULT_SUITE,
        DEFAULT_DURATION_S,
        "default",
        DEFAULT_RATE_HZ,
        paper_spiral_items(1.0)[1:],
        ("--surface-calibration", "1.0"),
    )


# -- the in-process reference -------------------------------------------------------------------------
def in_process(duration: float, delay_ticks: int) -> np.ndarray:
    """sil_plant.experiments.campaign.run's loop as the SIL flies it (the plant's 50 ms thruster lag, the
    autopilot's own `VEHICLE_LOOP`, the achieved force handed back), with the thruster commands held
    back `delay_ticks` ticks: 0 is what the SIL should give, 1 is what one tick of latency does.
    Returns η per tick."""
    spec = campaign.RunSpec(campaign.PaperCase.ABRUPT, ControllerKind.PPATC, RATE_HZ, duration)
    helix = paper_spiral()
    eta0, nu0 = campaign.initial_state(helix.reference(0.0))
    fault = campaign.case_fault(spec.case)
    plant = Plant(
        PlantConfig(
            seed=spec.seed,
            eta0=eta0,
            nu0=nu0,
            thruster_time_constant_s=None,
            faults=((campaign.FAULTED_THRUSTER, fault),),
            vehicle=campaign.vehicle_for(spec),
        )
    )
    controller = make_controller(
        spec.controller, VehicleModel(plant.nominal_params), campaign.gains_for(spec), VEHICLE_LOOP
    )
    allocator = ThrustAllocator.for_vehicle(plant.nominal_params)
    dt = 1.0 / RATE_HZ
    n = round(duration * RATE_HZ) + 1
    eta = np.empty((n, 6))
    queue: deque[np.ndarray] = deque([np.zeros(8)] * delay_ticks)
    for i in range(n):
        t = i * dt
        truth = plant.truth()
        eta[i] = truth.eta
        state = VehicleState(t, truth.eta, truth.eta_dot)
        ref = helix.reference(t)
        if i == 0:
            controller.reset(state, ref)
        res = allocator.allocate(controller.update(state, ref, dt).tau)
        controller.actuated(res.achieved_tau)
        queue.append(res.commands)
        plant.set_commands(queue.popleft())
        if i + 1 < n:
            plant.advance_to((i + 1) * dt)
    return eta


def test_the_paper_scenario_file_is_the_campaigns_initial_state() -> None:
    sc = load_scenario(PAPER)
    eta0, nu0 = campaign.initial_state(paper_spiral().reference(0.0))
    assert sc.plant.eta0 == pytest.approx(eta0, abs=1e-15) and sc.plant.nu0 == pytest.approx(nu0, abs=1e-15)
    assert sc.plant.faults == ((campaign.FAULTED_THRUSTER, campaign.case_fault(campaign.PaperCase.ABRUPT)),)


def test_perfect_sensors_give_the_in_process_ppatc_run_to_within_one_tick_of_latency(
    paper_run: LockstepRun,
) -> None:
    """One tick of latency moves the result two ways: it shifts the trajectory in time (by what the
    pose moves in one tick) and it delays the actuation through the closed loop (an in-process run
    with the commands held back one tick). Over the whole run, fault included, the SIL's pose
    differs from the in-process run's by no more than the larger of the two. And over the first
    15 s, before μ̂ reaches its bound and the loop turns sensitive to the wire's rounding (float32
    pose, int14 RawCommand), it is far closer than the delayed run: the SIL adds no tick of its own."""
    sil = paper_run.truth["eta"]
    reference = in_process(PAPER_DURATION_S, 0)
    n = len(reference)
    assert len(sil) == n and np.allclose(paper_run.truth["t"], np.arange(n) / RATE_HZ, atol=1e-9)
    early = int(EARLY_S * RATE_HZ) + 1
    delayed = np.abs(in_process(PAPER_DURATION_S, 1) - reference)
    per_tick = np.abs(np.diff(reference, axis=0)).max(axis=0)
    tolerance = np.maximum(per_tick, delayed.max(axis=0))
    difference = np.abs(sil - reference)
    worst = difference.max(axis=0)
    assert np.all(worst <= tolerance), f"SIL vs in-process {worst}, tolerance {tolerance}"
    early_difference = difference[:early].max(axis=0)
    assert np.all(early_difference < 0.1 * delayed[:early].max(axis=0)), early_difference
    # The same tracking quality: the error's RMS per DOF (after 10 s) within 10 % of the in-process run's.
    eta_d = np.array([paper_spiral().reference(k / RATE_HZ).eta_d for k in range(n)])
    settled = slice(int(10 * RATE_HZ), n)
    assert np.allclose(
        _rms_error(sil[settled], eta_d[settled]), _rms_error(reference[settled], eta_d[settled]), rtol=0.1
    )
    # The fault did happen in the plant, and the autopilot was flying the paper's spiral throughout.
    late = paper_run.truth["t"] >= 30.0
    assert np.all(paper_run.truth["effectiveness"][late, 0] == 0.5)
    log = paper_run.log
    assert log["armed"].all() and (log["mode"] == FlightMode.AUTO).all()
    assert np.abs(log["eta_d"] - eta_d).max() < 1e-6  # float32 mission parameters on the wire


def _rms_error(eta: np.ndarray, eta_d: np.ndarray) -> np.ndarray:
    e = np.array([tracking_error(a, b) for a, b in zip(eta, eta_d)])
    return np.sqrt(np.mean(e**2, axis=0))


def test_same_seed_same_result_run_after_run(sil_module: Sil, paper_run: LockstepRun) -> None:
    again = sil_module.run(
        PAPER, REPEAT_DURATION_S, "perfect", RATE_HZ, paper_spiral_items(1.0), ("--fault-allocation", "paper")
    )
    n = len(again.truth)
    assert n == int(REPEAT_DURATION_S * RATE_HZ) + 1
    assert np.array_equal(again.truth["eta"], paper_run.truth["eta"][:n])
    assert np.array_equal(again.log["commands"], paper_run.log["commands"][:n])


def test_the_plant_reports_its_frames_and_its_own_work_per_frame(paper_run: LockstepRun) -> None:
    stats = paper_run.stats
    assert stats["finished"] and stats["frames"] == int(PAPER_DURATION_S * RATE_HZ)
    work = stats["frame_work"]
    assert 0.0 < work["p50"] <= work["p99"] <= work["max"]
    # its own work is a part of each frame, which the frames per wall second bound from above
    assert work["p50"] < 1.0 / stats["ticks_per_wall_s"]


# -- the default sensor suite ---------------------------------------------------------------------------
def _estimation(run: LockstepRun) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per tick while armed: estimate error (η, η̇), the filter's σ of η, and the truth's tracking error."""
    log, truth = run.log, run.truth
    n = min(len(log), len(truth))
    log, truth = log[:n], truth[:n]
    assert np.allclose(log["t"], truth["t"], rtol=0, atol=1e-9)  # ns on the wire
    armed = log["armed"].astype(bool)
    err = np.array([tracking_error(a, b) for a, b in zip(log["eta"][armed], truth["eta"][armed])])
    true_e = np.array([tracking_error(a, b) for a, b in zip(truth["eta"][armed], log["eta_d"][armed])])
    return log["t"][armed], err, true_e


def _nees(run: LockstepRun, field: str) -> np.ndarray:
    """NEES of the NED position ("eta") or its rate ("eta_dot") with the filter's own covariance,
    at 1 Hz while armed."""
    log, truth = run.log, run.truth
    picks = np.flatnonzero(log["armed"])[:: int(DEFAULT_RATE_HZ)]
    cov = log["cov_pos" if field == "eta" else "cov_vel"]
    nees = np.empty(len(picks))
    for j, k in enumerate(picks):
        e = log[field][k, :3] - truth[field][k, :3]
        nees[j] = e @ np.linalg.solve(cov[k], e)
    assert len(nees) >= 40
    return nees


def test_default_sensors_the_position_estimate_is_consistent(default_run: LockstepRun) -> None:
    """Position NEES, sampled at 1 Hz while armed (the USBL outage included), falls inside the
    two-sided 95 % chi-square interval of 3 degrees of freedom (Bar-Shalom et al. 2001, §5.4) as
    often as 95 % allows for this many samples (its binomial 1 % quantile)."""
    nees = _nees(default_run, "eta")
    lo, hi = chi2.ppf(0.025, 3), chi2.ppf(0.975, 3)
    inside = float(np.mean((nees >= lo) & (nees <= hi)))
    need = binom.ppf(0.01, len(nees), 0.95) / len(nees)
    why = f"{inside:.0%} of the NEES samples inside [{lo:.2f}, {hi:.2f}] (need {need:.0%}); mean {nees.mean():.2f}"
    assert inside >= need, why


def test_default_sensors_the_velocity_estimate_is_not_overconfident(default_run: LockstepRun) -> None:
    """Velocity NEES: no more samples above the 97.5 % point than chance allows. (It is
    conservative: the filter's acceleration noise is one number for all axes, sized for the
    current's push along x, so its y and z velocity variances are larger than their errors.)"""
    nees = _nees(default_run, "eta_dot")
    above = float(np.mean(nees > chi2.ppf(0.975, 3)))
    allowed = binom.ppf(0.99, len(nees), 0.025) / len(nees)
    assert above <= allowed, (
        f"{above:.0%} of the velocity NEES samples above the 97.5 % point (allowed {allowed:.0%})"
    )


def test_default_sensors_the_true_error_stays_inside_the_navigation_sized_funnel(
    default_run: LockstepRun,
) -> None:
    """The funnel is sized from the filter's own σ (autopilot.app: ρ∞ = max(PPA_RHO_INF, 3σ) per
    DOF, δ = 1, declared once the navigation settled, then following its newest 3σ through the
    30 s USBL outage, PPA_RHO_FOLLOW) and the true error stays inside it: the navigation is as good
    as it says (a funnel sized once at 12 s left x outside it at 48.5-49.2 s, 149 samples). The
    vehicle's own bound, so this checks the filter's honesty; prescribed performance is judged on
    funnels declared before the run (the suite's usbl_outage, bench/default_sensors_abrupt.toml)."""
    log, truth = default_run.log, default_run.truth
    _t, _, true_e = _estimation(default_run)
    armed = log["armed"].astype(bool)[: len(truth)]
    lower, upper = log["lower"][: len(truth)][armed], log["upper"][: len(truth)][armed]
    outside = ((true_e <= lower) | (true_e >= upper)).sum(axis=0)
    assert not outside.any(), f"samples outside the flown funnel per DOF (x y z φ θ ψ): {outside.tolist()}"
    rho_inf = log["rho_inf"][-1]
    sigma = log["sigma"][armed]
    assert np.all(rho_inf <= 3.0 * sigma.max(axis=0)) and np.all(
        rho_inf >= 3.0 * sigma.min(axis=0)
    )  # 3σ of its own
    assert np.all(upper[-1] < 1.5 * rho_inf)  # converged towards it, symmetric (δ = 1)
    assert np.allclose(-lower[-1], upper[-1])


def test_default_sensors_the_navigation_sized_funnel_never_rearms(default_run: LockstepRun) -> None:
    assert int(default_run.log["funnel_events"][-1]) == 0


def test_default_sensors_a_30_s_usbl_outage_degrades_gracefully(default_run: LockstepRun) -> None:
    """During the outage the horizontal σ grows (dead reckoning on the DVL) and the error stays
    within 3 σ; once fixes come back σ falls again; no failsafe, the mission goes on. (The fixes
    after it are weaker than before: 20 m down the USBL's σ is 0.05 + 0.5 % of the slant range.)"""
    log, truth = default_run.log, default_run.truth
    t = log["t"]
    sigma = log["sigma"][:, :2].max(axis=1)
    err = np.abs(log["eta"][:, :2] - truth["eta"][: len(log), :2]).max(axis=1)
    start, end = OUTAGE_S
    assert load_scenario(DEFAULT_SUITE).outages == (SensorOutage(LinkSensor.USBL, start, end),)
    during = (t >= start) & (t < end)
    at = lambda s: int(np.searchsorted(t, s))
    assert sigma[at(end)] > 1.5 * sigma[at(start)]  # it noticed, and said so in its covariance
    assert (
        sigma[at(start)] < sigma[at(0.5 * (start + end))] < sigma[at(end)]
    )  # growing all through the window
    assert np.all(err[during] < 3.0 * sigma[during])
    assert sigma[-1] < 0.95 * sigma[at(end + 0.6)]  # fused again (the first fix after arrives 0.5 s late)
    first = np.flatnonzero(log["armed"])[0]
    assert t[first] < 5.0 and log["armed"][first:].all()  # armed once converged, and stayed so
    assert not log["failsafe"].any()
    assert (log["mode"][first:] == FlightMode.AUTO).all()


# -- pre-arm checks (one process: the app on the plant through the real sensor link) ---------------
def _loopback(
    sensors: str,
    outages: tuple[SensorOutage, ...] = (),
    esc_indices: tuple[int, ...] | None = None,
    channel: str = "prearm",
) -> Loopback:
    sc = load_scenario(PAPER if sensors == "perfect" else DEFAULT_SUITE)
    plant = replace(sc.plant, faults=())
    estimator = EstimatorKind.PERFECT if sensors == "perfect" else EstimatorKind.NAV_FILTER
    rate = RATE_HZ if sensors == "perfect" else DEFAULT_RATE_HZ
    funnel = PPATCGains() if sensors == "perfect" else PPATCGains(funnel=estimator_funnel())
    app = AutopilotConfig(
        rate_hz=rate,
        estimator=estimator,
        gains=funnel,
        sensor_processing=SensorProcessing(surface_calibration_s=1.0),
    )
    return Loopback(plant, app, outages, None, esc_indices, channel)


def _run(lb: Loopback, seconds: float) -> None:
    for _ in range(int(seconds * lb.app.config.rate_hz)):
        lb.step()


def test_prearm_refuses_to_arm_with_an_esc_offline() -> None:
    lb = _loopback("perfect", esc_indices=tuple(range(7)), channel="prearm-offline")  # ESC 8 never speaks
    try:
        lb.app.mission_changed(paper_spiral_items(1.0))
        lb.app.autostart = FlightMode.AUTO
        _run(lb, 0.5)
        failures = lb.app.prearm_failures()
        assert failures == ["ESC 8 (node 27): offline"]
        assert not lb.app.armed  # autostart waited
        assert list(lb.app.arm()) == failures and not lb.app.armed
        assert lb.bus.transport.errors.total == 0
    finally:
        lb.close()
    full = _loopback("perfect", esc_indices=tuple(range(8)), channel="prearm-online")
    try:
        full.app.mission_changed(paper_spiral_items(1.0))
        _run(full, 0.05)
        assert full.app.prearm_failures() == [] and list(full.app.arm()) == [] and full.app.armed
    finally:
        full.close()


def _events(lb: Loopback, code: EventCode) -> list[Event]:
    """The app's typed events (autopilot.events) of one code, oldest first."""
    return [e for e in lb.app.typed_events if e.code is code]


def test_waiting_to_arm_it_says_why_at_the_prearm_report_period(monkeypatch) -> None:
    monkeypatch.setattr(mode_manager, "PREARM_REPORT_S", 0.5)  # 30 s in flight; the same clock
    lb = _loopback("perfect", esc_indices=tuple(range(7)), channel="prearm-report")  # ESC 8 never speaks
    try:
        lb.app.mission_changed(paper_spiral_items(1.0))
        lb.app.autostart = FlightMode.AUTO
        _run(lb, 0.45)
        assert not _events(lb, EventCode.PREARM_FAILED)  # not at once: it may yet arm
        _run(lb, 0.8)  # to 1.25 s: the reports due at 0.5 s and 1.0 s
        reports = _events(lb, EventCode.PREARM_FAILED)
        assert [e.data for e in reports] == [("ESC 8 (node 27): offline",)] * 2  # the failed check, twice
        assert [e.severity for e in reports] == [Severity.CRITICAL] * 2
        assert not lb.app.armed
    finally:
        lb.close()


@pytest.mark.parametrize(
    ("outage", "expected"),
    [
        (SensorOutage(LinkSensor.DVL, 0.0, 1e3), "Sensor dvl: never received"),
        (SensorOutage(LinkSensor.COMPASS, 4.0, 1e3), "Sensor heading: stale"),
        (SensorOutage(LinkSensor.IMU, 4.5, 1e3), "Sensor imu: stale"),
    ],
    ids=["dvl-never", "heading-stale", "imu-stale"],
)
def test_prearm_refuses_to_arm_with_a_stale_sensor(outage: SensorOutage, expected: str) -> None:
    lb = _loopback("default", (outage,))
    try:
        lb.app.mission_changed(paper_spiral_items(1.0)[1:])
        _run(lb, 5.0)
        failures = lb.app.prearm_failures()
        assert any(f.startswith(expected) for f in failures), failures
        assert all(f.startswith("Sensor") or f.startswith("Estimator") for f in failures), failures
        assert list(lb.app.arm()) == failures and not lb.app.armed
    finally:
        lb.close()


def test_in_flight_a_short_sensor_gap_is_dead_reckoned_and_a_long_one_surfaces() -> None:
    """An IMU gap shorter than AutopilotConfig.sensor_timeout_s (a host's scheduling hiccup) raises
    no failsafe; a longer one raises the SENSORS failsafe once the gap passes the time-out, checked
    at HEALTH_PERIOD_S."""
    short, long_ = SensorOutage(LinkSensor.IMU, 6.0, 6.2), SensorOutage(LinkSensor.IMU, 8.0, 1e3)
    lb = _loopback("default", (short, long_))
    try:
        lb.app.mission_changed(paper_spiral_items(1.0)[1:])
        _run(lb, 5.0)
        assert list(lb.app.arm()) == [] and lb.app.armed
        _run(lb, 2.5)  # through the 0.2 s gap at 6 s
        assert not lb.app.failsafe and lb.app.mode is FlightMode.HOLD, lb.app.events
        raised = math.nan
        while lb.plant.t < 9.0 and math.isnan(raised):
            lb.step()
            if lb.app.failsafe & Failsafe.SENSORS:
                raised = lb.plant.t
        timeout = lb.app.config.sensor_timeout_s
        assert 8.0 + timeout <= raised <= 8.0 + timeout + HEALTH_PERIOD_S + 2 * lb.dt, (raised, lb.app.events)
        assert lb.app.mode is FlightMode.SURFACE
        assert [e.data for e in _events(lb, EventCode.FAILSAFE_RAISED)] == [(Failsafe.SENSORS,)], (
            lb.app.events
        )
    finally:
        lb.close()


def test_prearm_passes_with_every_sensor_fresh_and_the_estimator_converged() -> None:
    lb = _loopback("default")
    try:
        lb.app.mission_changed(paper_spiral_items(1.0)[1:])
        _run(lb, 5.0)
        assert lb.app.prearm_failures() == []
        assert list(lb.app.arm()) == [] and lb.app.armed and lb.app.mode is FlightMode.HOLD
    finally:
        lb.close()


def test_sil_up_starts_both_waits_for_the_heartbeat_and_stops_both_on_sigterm(tmp_path: Path) -> None:
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a ground station on a link of its own
    gcs.bind(("127.0.0.1", 0))
    url = f"udpout:127.0.0.1:{gcs.getsockname()[1]}"
    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sil_plant.sil_cli",
            "up",
            "--lockstep",
            "--speedup",
            "0",
            "--sensors",
            "perfect",
            "--scenario",
            str(PAPER),
            "--no-default-links",
            "--mavlink",
            url,
            "--log-dir",
            str(tmp_path),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    lines: list[str] = []
    try:
        with selectors.DefaultSelector() as sel:
            sel.register(up.stdout, selectors.EVENT_READ)
            while not all(any(w in ln for ln in lines) for w in ("autopilot is up", "obfn-plant: scenario")):
                assert sel.select(timeout=60.0), "not up within 60 s:\n" + "".join(lines)
                line = up.stdout.readline()
                assert line, "obfn-sil up ended early:\n" + "".join(lines)
                lines.append(line)
        gcs.settimeout(20.0)
        msgs: list = []
        while not any(getattr(m, "time_boot_ms", 0) > 0 for m in msgs):  # telemetry of a running lockstep
            msgs += mavlink.MAVLink(None).parse_buffer(gcs.recv(65535)) or []
        up.send_signal(signal.SIGTERM)
        up.wait(timeout=30.0)
        out = up.stdout.read()  # (not communicate(): it would skip what readline() buffered)
    finally:
        gcs.close()
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGKILL)
            up.communicate()
    text = "".join(lines) + out
    assert up.returncode == 0, text
    assert any(m.get_type() == "HEARTBEAT" and m.type == mavlink.MAV_TYPE_SUBMARINE for m in msgs)
    for said in (
        f"MAVLink: {url}",
        "thruster bus udp_multicast 239.74.163.2:",
        "sensor link udp 127.0.0.1:",
        "obfn-plant: stopped at",
        "obfn-autopilot: stopped at",
    ):  # the links; both went down cleanly
        assert said in text, text
    assert (
        read_record_log(tmp_path / "truth.bin")[0].size > 0
        and read_record_log(tmp_path / "autopilot.bin")[0].size > 0
    )


def test_a_broken_estimator_never_stops_the_loop() -> None:
    """A filter that raises (here a singular innovation covariance, as a diverged EKF gives) is
    replaced by a fresh one that aligns again; armed, the estimator failsafe surfaces the vehicle."""
    lb = _loopback("default")
    try:
        lb.app.mission_changed(paper_spiral_items(1.0)[1:])
        lb.app.autostart = FlightMode.AUTO
        _run(lb, 4.0)
        assert lb.app.armed and lb.app.mode is FlightMode.AUTO
        broken = lb.app.estimator

        def feed(measurement):
            raise np.linalg.LinAlgError("Singular matrix")

        broken.feed = feed  # type: ignore[method-assign]
        _run(lb, 0.1)
        assert lb.app.estimator is not broken and lb.app.estimator_failures == 1
        assert lb.app.mode is FlightMode.SURFACE and lb.app.failsafe
        _run(lb, 3.0)  # the fresh filter aligns from the next samples
        assert lb.app.estimator.initialized and lb.app.estimator_failures == 1
    finally:
        lb.close()
