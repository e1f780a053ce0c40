"""Recording a tlog from a vehicle that streams a known series, then `report` and `plot` on it: the
numbers are those of the known series at the instants the vehicle sampled it. Also: the pose past
the last pose sample, a controller that streams no funnel (ATC, PID), and a recorder killed with
SIGKILL (at most the last flush interval lost, the rest readable by pymavlink)."""

from __future__ import annotations

import io
import json
import math
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
from gcs_support import (
    ConfirmingVehicle,
    SeriesVehicle,
    VehicleThread,
    spiral_pose,
    station_for,
)

from ground_tools import cli
from ground_tools.connection import Connection, ExitCode, TlogWriter, json_safe
from ground_tools.faults import FaultType
from ground_tools.report import format_report, plot_run, rearm_times, report
from ground_tools.run_record import RunRecord
from ground_tools.tlog import FunnelSource, RhoInfSource, TlogRun, count_frames, read_tlog
from ground_tools.watch import is_funnel
from ground_tools.yardstick import DeclaredFunnel, judge
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.funnel import FunnelSpec
from obfn_protocol.mavconn import open_connection
from thruster_bus.bus import free_udp_port

RHO0, RHO_INF, K = 0.1, 0.0035, 1.0
ENGAGE_S = 1.0  # before this the funnel is not engaged (bounds zero, as when disarmed)
DELTA = np.array([1.0, 1.0, 0.5, 1.0, 1.0, 1.0])
BREAKOUT = (12.0, 13.0)  # heave leaves its funnel here
FAULT_AT_S, END_S = 10.0, 30.0
SIM_DT = 0.025  # vehicle seconds per tick of the stand-in's loop
f32 = lambda a: np.asarray(a, dtype=np.float32).astype(float)


def rho(t: float) -> float:
    return (RHO0 - RHO_INF) * math.exp(-K * (t - ENGAGE_S)) + RHO_INF  # eq. (5)


def error(t: float) -> np.ndarray:
    r = rho(t)
    e = 0.6 * r * np.sin(0.7 * t + np.arange(6.0))
    e[2] = 1.2 * r if BREAKOUT[0] <= t < BREAKOUT[1] else 0.4 * r * math.sin(0.7 * t + 2.0)
    return e


def series(t: float) -> dict:
    engaged = t >= ENGAGE_S
    r = rho(t) if engaged else 0.0
    return {
        "armed": True,
        "eta": spiral_pose(t),
        "error": error(t) if engaged else np.zeros(6),
        "funnel_upper": np.full(6, r),
        "funnel_lower": -DELTA * r,
        "thruster_command": 0.5 * np.sin(0.2 * t + np.arange(8.0)),
    }


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A tlog of END_S vehicle seconds with a fault injected on thruster 2 at FAULT_AT_S."""
    path = tmp_path_factory.mktemp("tlog") / "run.tlog"
    vehicle = SeriesVehicle(series)
    gs, vt = station_for(lambda url: VehicleThread(vehicle, [url], sim_dt=SIM_DT), tlog=path)
    funnel_times: list[float] = []
    gs.conn.hooks.append(lambda m: funnel_times.append(m.time_usec * 1e-6) if is_funnel(m) else None)
    try:
        gs.params.set("SYS_FAILURE_EN", 1)
        assert gs.params.get("PPA_RHO_INF") == pytest.approx(RHO_INF)  # puts ρ∞ in the log
        gs.conn.wait(lambda m: is_funnel(m) and m.time_usec * 1e-6 >= FAULT_AT_S, 10.0, "FUNNEL at 10 s")
        gs.faults.inject(2, FaultType.ABRUPT)
        gs.conn.wait(lambda m: is_funnel(m) and m.time_usec * 1e-6 >= END_S, 10.0, "FUNNEL at 30 s")
    finally:
        gs.close()
        vt.stop()
    return path, np.array(funnel_times), vehicle


def expected_record(t: np.ndarray) -> RunRecord:
    """The known series at the sampled instants, through float32 as FUNNEL carries it."""
    t = t[t >= ENGAGE_S]
    e = f32([error(s) for s in t])
    upper, lower = f32([series(s)["funnel_upper"] for s in t]), f32([series(s)["funnel_lower"] for s in t])
    n = len(t)
    t_conv = float(t[np.argmax([rho(s) <= 1.1 * RHO_INF for s in t])])
    return RunRecord(
        "expected",
        t,
        e,
        np.zeros((n, 6)),
        upper,
        lower,
        np.full((n, 6), np.nan),
        np.full((n, 8), np.nan),
        np.full((n, 8), np.nan),
        np.full(6, float(np.float32(RHO_INF))),
        t_conv,
    )


def test_the_tlog_is_what_pymavlink_and_mavlogdump_read(recording) -> None:
    path, _, _ = recording
    log = open_connection(str(path))
    kinds: dict[str, int] = {}
    while (m := log.recv_msg()) is not None:
        kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
    log.close()
    assert "BAD_DATA" not in kinds
    assert sum(kinds.values()) == sum(count_frames(path.read_bytes()).values())
    assert kinds["COMMAND_LONG"] >= 1 and kinds["PARAM_SET"] >= 1  # what we sent is in it too
    assert kinds["FUNNEL"] > 0 and "DEBUG_FLOAT_ARRAY" not in kinds
    # pymavlink's mavlogdump.py, given the OBFN dialect by `obfn-gcs mavlogdump`, names every FUNNEL
    dump = subprocess.run(
        [sys.executable, "-m", "ground_tools.cli", "mavlogdump", "--types", "FUNNEL", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    lines = dump.stdout.splitlines()
    assert len(lines) == kinds["FUNNEL"] and all("FUNNEL {" in ln and "rearms" in ln for ln in lines)


def test_the_record_read_back_is_the_streamed_series(recording) -> None:
    path, times, vehicle = recording
    run = read_tlog(path)
    rec = run.record
    times = np.unique(times)  # the fault's mark may repeat a scheduled sample's time: read once
    sampled = times[(times >= ENGAGE_S) & (times <= rec.t[-1])]
    assert np.array_equal(rec.t, sampled)  # every FUNNEL sample, none before the funnel engaged
    # float32 of the series at its instants (RunRecord.error wraps the angles: 1e-17 of rounding)
    assert np.allclose(rec.error, f32([error(s) for s in rec.t]), rtol=0, atol=1e-15)
    assert np.array_equal(rec.upper, f32([series(s)["funnel_upper"] for s in rec.t]))
    inner = (rec.t >= rec.t[0] + 0.1) & (
        rec.t <= rec.t[-1] - 0.1
    )  # pose at 10 Hz interpolates inside its span
    pose = np.array([spiral_pose(s)[:3] for s in rec.t[inner]])
    assert run.has_pose and np.abs(rec.eta[inner, :3] - pose).max() < 1e-4  # chord of the circle over 0.1 s
    commands = np.array([series(s)["thruster_command"] for s in rec.t])
    assert np.abs(rec.commands - commands).max() < 1.0 / 400 + 0.1 * 0.2 * 0.5 * 2  # µs steps, 5 Hz hold
    ((onset, thruster),) = rec.fault_onsets
    # the vehicle's mark: the FUNNEL it sends with the ACK, at the tick the completion is handled in
    injected = vehicle.injected_at[0][0]
    assert thruster == 1 and injected - 1e-6 <= onset <= injected + SIM_DT + 1e-6, (
        onset,
        injected,
    )  # µs stamps
    assert run.rho_inf_source == "parameter PPA_RHO_INF" and run.converged


def test_report_judges_the_error_against_the_funnel_the_parameters_declare(recording) -> None:
    """Not the streamed bounds (ρ0 0.1, k 1, δ up to 1 here): the funnel of the run's parameters as
    the log has them (PPA_RHO_INF; k and δ not logged: FunnelSpec's), ρ0 = ρ0_min, engaged at the
    first FUNNEL sample, never moved, judged by the yardstick; the streamed funnel never grew: no re-arm."""
    path, _, _ = recording
    run = read_tlog(path)
    rec = run.record
    spec = FunnelSpec()
    declared = DeclaredFunnel(spec.rho0_min, spec.k, float(np.float32(RHO_INF)), spec.delta, float(rec.t[0]))
    e = expected_record(rec.t).error
    expected = judge(rec.t, e, declared)
    r = report(run)
    assert r["error"].startswith("estimated error")
    assert (
        r["declared_funnel"] == declared.as_json()
        and ENGAGE_S <= r["declared_funnel"]["engaged_at_s"] <= ENGAGE_S + 0.1
    )
    assert r["rearms"] == 0 and r["rearm_times_s"] == []
    assert (
        r["violations"] == r["outside_samples"] == expected.outside > 0
    )  # δ 0.1 and ρ0 0.05: the series leaves it
    assert r["first_violation_s"] == pytest.approx(expected.first_violation_s)
    assert r["max_true_error_after_convergence"] == json_safe(list(expected.max_true_error_after_convergence))
    assert r["peak_force"] == [None] * 6  # not telemetry
    assert r["t_converged"] == pytest.approx(declared.t_converged)
    assert [o["thruster"] for o in r["fault_onsets"]] == [2]
    # a funnel declared wide enough for the series holds it: the same judge, not the stream's bounds
    wide = DeclaredFunnel(0.1, K, float(np.float32(RHO_INF)), 1.0, float(rec.t[0]))
    lenient = judge(rec.t, e, wide)
    in_breakout = np.count_nonzero((rec.t >= BREAKOUT[0]) & (rec.t < BREAKOUT[1]))
    assert lenient.outside == in_breakout >= 9  # heave at 1.2 ρ: outside the declared funnel too


def test_a_growth_of_the_streamed_funnel_is_a_rearm_and_a_violation() -> None:
    t = np.arange(0.0, 10.0, 0.1)
    half = np.where(t >= 4.0, 0.05, 0.04 - 0.001 * t)[:, None] * np.ones(6)
    half[t >= 4.0, 1:] = (0.04 - 0.001 * t[t >= 4.0])[:, None]  # only surge re-armed, at 4 s
    e = np.zeros((t.size, 6))
    rec = RunRecord(
        "x",
        t,
        e,
        np.zeros((t.size, 6)),
        half,
        -half,
        np.full((t.size, 6), np.nan),
        np.full((t.size, 8), np.nan),
        np.full((t.size, 8), np.nan),
        np.full(6, 0.0035),
        0.0,
    )
    run = TlogRun(rec, False, RhoInfSource.DEFAULT, False, 1, {})
    assert rearm_times(run).tolist() == pytest.approx([4.0])
    r = report(run)
    assert r["rearms"] == 1 and r["violations"] == 1 and r["outside_samples"] == 0
    assert r["first_violation_s"] == pytest.approx(4.0) and "1 re-arms" in format_report(r)


def test_cli_report_and_plot(recording, tmp_path: Path) -> None:
    path, _, _ = recording
    out, err = io.StringIO(), io.StringIO()
    assert cli.main(["--json", "report", str(path)], out, err) == 0, err.getvalue()
    assert json.loads(out.getvalue())["report"] == report(read_tlog(path))
    out = io.StringIO()
    assert cli.main(["report", str(path)], out, err) == 0
    assert "violations:" in out.getvalue() and "estimated error" in out.getvalue()
    assert "fault onset: thruster 2" in out.getvalue()
    assert cli.main(["-q", "plot", str(path), "--out", str(tmp_path / "fig")], io.StringIO(), err) == 0
    names = sorted(p.name for p in (tmp_path / "fig").iterdir())
    assert names == ["commands.png", "errors.png", "trajectory.png"]
    for name in names:
        image = matplotlib.image.imread(tmp_path / "fig" / name)
        assert image.shape[0] > 300 and image.shape[1] > 300 and image.std() > 0.01  # drawn, not blank


def test_plot_of_a_log_without_a_funnel_says_so(tmp_path: Path) -> None:
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    err = io.StringIO()
    assert (
        cli.main(["report", str(empty)], io.StringIO(), err) == 6 and "no vehicle HEARTBEAT" in err.getvalue()
    )


def test_plot_run_figures_exist(recording, tmp_path: Path) -> None:
    path, _, _ = recording
    paths = plot_run(read_tlog(path), tmp_path)
    assert all(p.stat().st_size > 10_000 for p in paths)


# --- the end of a log: the pose is carried on, not held ------------------------------------------
def _pose_times(path: Path) -> np.ndarray:
    log = open_connection(str(path))
    times = []
    while (m := log.recv_match(type="LOCAL_POSITION_NED")) is not None:
        times.append(m.time_boot_ms * 1e-3)
    log.close()
    return np.array(times)


def test_samples_after_the_last_pose_continue_the_trajectory(recording) -> None:
    """The log ends on a FUNNEL after the last LOCAL_POSITION_NED; there the pose is the line through
    the last two pose samples: off the spiral by at most 2 a Δt² (a = 0.02 m/s² centripetal,
    Δt = 0.1 s) plus what time_boot_ms's rounding (0.5 ms at 0.55 m/s) moves. Holding the last pose
    would be off by the distance travelled since, 0.55 m/s × at least one 25 ms tick."""
    path, _, _ = recording
    rec = read_tlog(path).record
    last_pose = _pose_times(path).max()
    after = rec.t > last_pose
    assert after.any() and rec.t[-1] - last_pose >= SIM_DT - 1e-9
    truth = np.array([spiral_pose(s) for s in rec.t[after]])
    tolerance = 2 * 0.02 * 0.1**2 + 0.55 * 0.5e-3 + 1e-5
    assert np.abs(rec.eta[after] - truth).max() < tolerance
    held = np.abs(spiral_pose(last_pose) - truth[-1])[:3].max()
    assert held > 10 * tolerance  # the last pose held would be this far off (0.5144 m/s × the gap)


# --- ATC and PID: no funnel streamed -------------------------------------------------------------
ATC_ENGAGE_S, ATC_END_S = 2.0, 12.0


def atc_error(t: float) -> np.ndarray:
    return 0.02 * np.sin(0.7 * t + np.arange(6.0)) + np.array([0.01, -0.01, 0.005, 0.0, 0.0, 0.002])


def atc_series(bound: float):
    """A controller without a funnel: error 0 until it first runs, bounds always `bound`."""

    def series(t: float) -> dict:
        return {
            "armed": True,
            "eta": spiral_pose(t),
            "error": atc_error(t) if t >= ATC_ENGAGE_S else np.zeros(6),
            "funnel_upper": np.full(6, bound),
            "funnel_lower": np.full(6, bound),
        }

    return series


@pytest.mark.parametrize(
    ("bound", "params"), [(0.0, {"PPA_RHO_INF": 0.01, "PPA_RHO_K": 0.5, "PPA_DELTA": 0.2}), (math.nan, {})]
)
def test_a_run_without_a_streamed_funnel_is_judged_in_ppatcs_funnel(
    tmp_path: Path, bound: float, params: dict
) -> None:
    path = tmp_path / "atc.tlog"
    vehicle = SeriesVehicle(atc_series(bound))
    gs, vt = station_for(lambda url: VehicleThread(vehicle, [url], sim_dt=SIM_DT), tlog=path)
    funnel_times: list[float] = []
    gs.conn.hooks.append(lambda m: funnel_times.append(m.time_usec * 1e-6) if is_funnel(m) else None)
    try:
        for name, value in params.items():
            gs.params.set(name, value)
        gs.conn.wait(lambda m: is_funnel(m) and m.time_usec * 1e-6 >= ATC_END_S, 10.0, "FUNNEL at 12 s")
    finally:
        gs.close()
        vt.stop()
    run = read_tlog(path)
    rec = run.record
    assert run.funnel_source is FunnelSource.DRAWN
    t0 = rec.t[0]
    times = np.array(funnel_times)
    assert t0 == times[times >= ATC_ENGAGE_S].min()  # the first sample with an error
    e0 = f32(atc_error(t0))
    assert np.allclose(rec.error, f32([atc_error(s) for s in rec.t]), rtol=0, atol=1e-15)
    # eqs. (5)-(6), written out: ρ0 = max(|e0|/z, ρ0_min), branch from sign(e0), ρ∞ k δ as logged
    logged = lambda name, default: f32(params[name]) if name in params else default  # PARAM_VALUE is float32
    rho_inf, k, delta = logged("PPA_RHO_INF", 0.0035), logged("PPA_RHO_K", 0.15), logged("PPA_DELTA", 0.1)
    rho0 = np.maximum(np.abs(e0) / 0.5, 0.05)
    rho = (rho0 - rho_inf) * np.exp(-k * (rec.t - t0))[:, None] + rho_inf
    a, b = np.where(e0 >= 0, -delta, -1.0), np.where(e0 >= 0, 1.0, delta)
    assert np.allclose(rec.upper, b * rho, rtol=1e-12) and np.allclose(rec.lower, a * rho, rtol=1e-12)
    assert np.all(rec.rho_inf == rho_inf)
    assert run.rho_inf_source == ("parameter PPA_RHO_INF" if params else "FunnelSpec default")
    r = report(run)
    outside = (rec.error >= b * rho) | (rec.error <= a * rho)
    # the report judges it on the same declared funnel as PPATC: the logged ρ∞ k δ, ρ0 = ρ0_min, at t0
    expected = judge(rec.t, rec.error, DeclaredFunnel(0.05, k, rho_inf, delta, t0))
    assert (
        r["violations"] == expected.violations >= int(outside.sum()) > 0 and r["rearms"] == 0
    )  # ρ0 declared, not |e0|/z
    assert r["funnel_source"] == str(FunnelSource.DRAWN)


def test_a_log_with_neither_funnel_nor_error_says_so(tmp_path: Path) -> None:
    path = tmp_path / "idle.tlog"
    gs, vt = station_for(
        lambda url: VehicleThread(
            SeriesVehicle(
                lambda t: {"error": np.zeros(6), "funnel_upper": np.zeros(6), "funnel_lower": np.zeros(6)}
            ),
            [url],
            sim_dt=SIM_DT,
        ),
        tlog=path,
    )
    try:
        gs.conn.wait(lambda m: is_funnel(m) and m.time_usec * 1e-6 >= 1.0, 10.0, "FUNNEL at 1 s")
    finally:
        gs.close()
        vt.stop()
    err = io.StringIO()
    assert cli.main(["report", str(path)], io.StringIO(), err) == ExitCode.BAD_FILE
    assert "no FUNNEL sample with an engaged funnel or a tracking error" in err.getvalue()


# --- nothing lost: kill -9 while recording -------------------------------------------------------
FLUSH_S = 0.2  # `obfn-gcs --tlog-flush`
WAKE_SLOP_S = 0.5  # the flusher thread's and the recorder's scheduling on a shared machine
RECORD_S = 1.0


def _read_back(path: Path) -> tuple[Counter, list[float], int]:
    """(frames per type, FUNNEL vehicle times, bytes in whole frames) as pymavlink reads the file."""
    log = open_connection(str(path), notimestamps=False)
    kinds: Counter = Counter()
    funnel_times, size = [], 0
    while (m := log.recv_msg()) is not None:
        kinds[m.get_type()] += 1
        size += 8 + len(m.get_msgbuf())
        if is_funnel(m):
            funnel_times.append(m.time_usec * 1e-6)
    log.close()
    return kinds, funnel_times, size


def test_a_recording_killed_with_sigkill_keeps_all_but_the_last_flush_interval(tmp_path: Path) -> None:
    """`obfn-gcs record` in its own process records a vehicle that then falls silent; once one
    flush interval (plus scheduling slop) has passed it is SIGKILLed. Every frame the vehicle sent
    is on disk, whole, and pymavlink (mavutil, mavlogdump.py) reads them all. A writer that only
    buffers would still hold the last few kB (the file's buffer is 4-8 KiB, about a second of
    this stream) and lose them; the silence keeps a full buffer from flushing them by chance.
    A second vehicle, streaming to this test only, is the clock the test waits on."""
    path = tmp_path / "killed.tlog"
    watcher, clock = Connection.open("udpin:127.0.0.1:0"), Connection.open("udpin:127.0.0.1:0")
    recorder_port = free_udp_port()
    recorded = VehicleThread(
        ConfirmingVehicle(), [f"udpout:127.0.0.1:{recorder_port}", f"udpout:127.0.0.1:{watcher.local_port}"]
    ).start()
    ticking = VehicleThread(ConfirmingVehicle(), [f"udpout:127.0.0.1:{clock.local_port}"]).start()
    recorder = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ground_tools.cli",
            "--connect",
            f"udpin:127.0.0.1:{recorder_port}",
            "--timeout",
            "30",
            "--tlog-flush",
            str(FLUSH_S),
            "-q",
            "record",
            "--tlog",
            str(path),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    sent: list[float] = []  # FUNNEL vehicle times, as the recorder was sent them too
    stopped: list[None] = []
    try:
        watcher.wait_heartbeat(10.0)
        watcher.hooks.append(lambda m: sent.append(m.time_usec * 1e-6) if is_funnel(m) else None)
        watcher.wait(lambda m: recorded.server.failsafe.seen, 30.0, "the recorder's first GCS heartbeat")
        started = recorded.server.failsafe.last_heartbeat  # vehicle time
        watcher.wait(
            lambda m: is_funnel(m) and m.time_usec * 1e-6 >= started + RECORD_S,
            10.0,
            f"FUNNEL {RECORD_S} s after the recorder connected",
        )
        stopped.append(recorded.stop())  # silence: nothing more is sent to the recorder
        watcher.drain()
        silent_at = time.time()
        clock.wait_heartbeat(10.0)
        clock.wait(
            lambda m: time.time() >= silent_at + FLUSH_S + WAKE_SLOP_S,
            10.0,
            "one flush interval and its slop",
        )
        assert recorder.poll() is None, recorder.communicate()[0]
        recorder.send_signal(signal.SIGKILL)
        recorder.communicate(timeout=10.0)
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.communicate()
        if not stopped:
            recorded.stop()
        ticking.stop()
        watcher.close()
        clock.close()
    assert recorder.returncode == -signal.SIGKILL

    data = path.read_bytes()
    kinds, on_disk, size = _read_back(path)
    assert "BAD_DATA" not in kinds and size == len(data)  # whole frames only
    assert sum(kinds.values()) == sum(count_frames(data).values())
    expected = [t for t in sent if t >= on_disk[0]]  # what the vehicle sent once the recorder was listening
    assert len(expected) >= 10 and on_disk == expected  # all of it, the last frames too, in order
    dump = subprocess.run(
        [sys.executable, "-m", "ground_tools.cli", "mavlogdump", "--types", "FUNNEL", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert len(dump.stdout.splitlines()) == len(on_disk)


def test_a_tlog_writer_does_not_flush_per_frame_and_close_writes_the_rest(tmp_path: Path) -> None:
    """The flush is time-based, not on the per-frame path: within an interval a frame stays in the
    buffer; close() writes it."""
    path = tmp_path / "t.tlog"
    writer = TlogWriter(path, flush_interval_s=3600.0)
    frame = bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mavlink.MAVLink(None)))
    try:
        writer.write(frame)
        assert path.stat().st_size == 0
    finally:
        writer.close()
    assert path.stat().st_size == 8 + len(frame) and writer.frames == 1
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="positive"):
            TlogWriter(tmp_path / "u.tlog", flush_interval_s=bad)


def _funnel_tlog(path: Path) -> None:
    """A vehicle HEARTBEAT and three FUNNEL samples with growing re-arm counts."""
    import struct

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [
        mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 0, 3
        )
    ]
    for k, rearms in enumerate(([0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0], [2, 0, 0, 0, 1, 0])):
        frames.append(
            mavlink.MAVLink_funnel_message(
                100_000 * (k + 1), [0.001] * 6, [-0.01] * 6, [0.01] * 6, [0.07] * 6, rearms
            )
        )
    with open(path, "wb") as f:
        for k, m in enumerate(frames):
            f.write(struct.pack(">Q", 1_700_000_000_000_000 + k) + m.pack(mav))


def test_the_funnel_streams_rearms(tmp_path: Path) -> None:
    _funnel_tlog(tmp_path / "new.tlog")
    run = read_tlog(tmp_path / "new.tlog")
    assert run.rearms.tolist() == [[0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0], [2, 0, 0, 0, 1, 0]]
    assert run.rearms_total == 3 and np.allclose(run.rho_inf_flown, 0.07) and run.record.t.size == 3
