"""End to end on the real SIL: `obfn-plant` and `obfn-autopilot` as processes in lockstep, the ground
tool over MAVLink, one flight for the whole module (one SIL start-up), driven as a user would:

1. `fault inject` while SYS_FAILURE_EN is 0: refused with its MAV_RESULT and the reason.
2. `mission spiral` (a spiral of its own, not the paper's), then `mission download FILE`.
3. the library station (recording the tlog) sets the mode to AUTO and arms: the vehicle flies it.
4. SYS_FAILURE_EN = 1; `fault inject` an incipient loss on T-1, the library an abrupt one on T-3.
5. the run ends at DURATION_S; the plant's ground truth (every frame) and the autopilot's tick log
   (the reference it flew) are read back.

The tests then check: the faults against eqs. (32)/(33) in the plant's truth; the spiral item for
item; `report` and `plot` of the tlog against the plant's truth.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from ground_tools import cli
from ground_tools.connection import Connection, ExitCode
from ground_tools.faults import FaultType
from ground_tools.missions import SpiralSpec, read_mission, spiral_items
from ground_tools.report import rearm_times
from ground_tools.run_record import RunRecord
from ground_tools.station import GroundStation
from ground_tools.tlog import TlogRun, read_tlog
from ground_tools.watch import is_funnel
from ground_tools.yardstick import DeclaredFunnel, judge
from obfn_protocol import params as P
from obfn_protocol.modes import FlightMode
from obfn_protocol.record_log import read_record_log
from testkit.lockstep_sil import start_child
from thruster_bus.bus import free_udp_port

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper_abrupt.toml"
RATE_HZ = 400.0
DURATION_S = 12.0
START_TIMEOUT_S = 60.0
RHO_K = 2.0  # PPA_RHO_K: the funnel converges within the flight (ρ0 0.05 → 1.1 ρ∞ in 2.5 s after each re-arm)
LOSS_1, TAU_1 = 0.5, 1.0  # incipient on T-1: k = 0.5 (1 - exp(-(t - t0)/1 s)), eq. (33)
LOSS_3 = 0.3  # abrupt on T-3: k = 0.3 from t0, eq. (32)
# `mission spiral` as typed, and the same spiral built by the library: what must come back
SPIRAL_ARGS = (
    "--centre",
    "0",
    "2",
    "--radius",
    "2",
    "--speed",
    "0.2",
    "--turn",
    "ccw",
    "--descent",
    "0.5",
    "--start-depth",
    "1",
    "--end-depth",
    "30",
    "--entry-bearing",
    "90",
    "--yaw",
    "0",
)
SPIRAL = SpiralSpec(
    0.0,
    2.0,
    2.0,
    0.5,
    30.0,
    speed_m_s=0.2,
    clockwise=False,
    start_depth_m=1.0,
    entry_bearing_deg=90.0,
    yaw_deg=0.0,
)


class Sil:
    def __init__(self, workdir: Path, gcs_port: int, cli_port: int) -> None:
        scenario = workdir / "no_scheduled_fault.toml"  # the paper's case, its fault left to the ground tool
        scenario.write_text(PAPER.read_text().split("[[faults]]")[0])
        params = workdir / "vehicle.parm"
        params.write_text(f"PPA_RHO_K {RHO_K}\n")
        self.truth, self.log = workdir / "truth.bin", workdir / "autopilot.bin"
        can, sensor = free_udp_port(), free_udp_port()
        common = [
            "--can-interface",
            "udp_multicast",
            "--can-port",
            str(can),
            "--sensor-port",
            str(sensor),
            "--sensors",
            "perfect",
            "--duration",
            str(DURATION_S),
            "--lockstep",
            "--rate",
            str(RATE_HZ),
        ]
        self.procs = [
            start_child(
                "autopilot.cli",
                [
                    *common,
                    "--no-default-links",
                    "--mavlink",
                    f"udpout:127.0.0.1:{gcs_port}",
                    "--mavlink",
                    f"udpin:127.0.0.1:{cli_port}",
                    "--param-file",
                    str(params),
                    "--log",
                    str(self.log),
                ],
            ),
            start_child(
                "sil_plant.cli",
                [*common, "--scenario", str(scenario), "--truth-port", "0", "--record", str(self.truth)],
            ),
        ]

    def finish(self) -> tuple[np.ndarray, np.ndarray]:
        """(the plant's truth, the autopilot's tick log) once both have ended."""
        for p in reversed(self.procs):  # the plant ends the run, then the autopilot stops
            out, _ = p.communicate(timeout=120.0)
            assert p.returncode == 0, out
        return read_record_log(self.truth)[0], read_record_log(self.log)[0]

    def kill(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.communicate()


@dataclass(frozen=True)
class Flight:
    refused: tuple[int, str]  # `fault inject` with SYS_FAILURE_EN 0: exit code, output
    spiral: tuple[int, str]  # `mission spiral`: exit code, JSON
    download: tuple[int, str]  # `mission download FILE`
    downloaded: Path
    accepted: tuple[int, str]  # `fault inject` on T-1 once enabled
    w1: tuple[float, float]  # vehicle times around the T-1 injection
    w3: tuple[float, float]  # and around the T-3 one (library)
    truth: np.ndarray  # the plant's record, one row per frame (sil_plant.cli.TRUTH_DTYPE)
    log: np.ndarray  # the autopilot's tick log (autopilot.app.LOG_DTYPE)
    tlog: Path  # what the library station recorded


def vehicle_time(gs: GroundStation) -> float:
    """The vehicle's time in its latest LOCAL_POSITION_NED, after reading all that has arrived."""
    gs.conn.drain()
    return gs.watch.latest["LOCAL_POSITION_NED"].time_boot_ms * 1e-3


def window(gs: GroundStation, act: Callable[[], object]) -> tuple[float, float]:
    """Vehicle times just before `act()` and just after it returned (a message that came later)."""
    gs.conn.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED", 5.0, "LOCAL_POSITION_NED")
    before = vehicle_time(gs)
    act()
    after = vehicle_time(gs)
    gs.conn.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED", 5.0, "LOCAL_POSITION_NED")
    return before, max(after, vehicle_time(gs))


def ready(gs: GroundStation) -> None:
    """Wait until the plant is running (the vehicle's clock advances: lockstep) and the vehicle
    reports its sensors and all eight thrusters healthy (SYS_STATUS), as its pre-arm checks need."""
    gs.conn.wait(
        lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms > 0,
        START_TIMEOUT_S,
        "the vehicle's clock to start (the plant's first frames)",
    )
    gs.conn.wait(
        lambda m: (
            m.get_type() == "SYS_STATUS"
            and m.onboard_control_sensors_health == m.onboard_control_sensors_present
        ),
        START_TIMEOUT_S,
        "SYS_STATUS with the sensors and every thruster healthy",
    )


def gcs(url: str, *argv: str) -> tuple[int, str]:
    out, err = io.StringIO(), io.StringIO()
    code = cli.main(["--connect", url, "--timeout", "10", *argv], out, err)
    return code, out.getvalue() + err.getvalue()


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Flight:
    workdir = tmp_path_factory.mktemp("sil")
    tlog = workdir / "flight.tlog"
    conn = Connection.open("udpin:127.0.0.1:0", tlog=tlog)
    cli_port = free_udp_port()
    url = f"udpout:127.0.0.1:{cli_port}"  # the CLI speaks first: the vehicle answers at once
    run = Sil(workdir, conn.local_port, cli_port)
    try:
        conn.wait_heartbeat(START_TIMEOUT_S)
        gs = GroundStation(conn)
        refused = gcs(url, "fault", "inject", "--thruster", "1", "--type", "incipient")
        spiral = gcs(url, "--json", "mission", "spiral", *SPIRAL_ARGS)
        downloaded = workdir / "downloaded.waypoints"
        download = gcs(url, "-q", "mission", "download", str(downloaded))
        gs.fetch_run_parameters()  # as `obfn-gcs record` does: the funnel's parameters in the log
        ready(gs)
        gs.commands.set_mode(FlightMode.AUTO)
        gs.commands.arm()
        gs.params.set("SYS_FAILURE_EN", 1)
        results: list[tuple[int, str]] = []
        w1 = window(
            gs,
            lambda: results.append(
                gcs(
                    url,
                    "fault",
                    "inject",
                    "--thruster",
                    "1",
                    "--type",
                    "incipient",
                    "--loss",
                    str(LOSS_1),
                    "--tau",
                    str(TAU_1),
                )
            ),
        )
        w3 = window(gs, lambda: gs.faults.inject(3, FaultType.ABRUPT, loss=LOSS_3))
        last_tick = DURATION_S - 1.0 / RATE_HZ
        gs.conn.wait(
            lambda m: is_funnel(m) and m.time_usec * 1e-6 >= last_tick - 0.1,
            2 * START_TIMEOUT_S,
            "the FUNNEL of the run's last 0.1 s",
        )
        conn.close()  # the tlog is complete
        truth, log = run.finish()
    finally:
        conn.close()
        run.kill()
    return Flight(refused, spiral, download, downloaded, results[0], w1, w3, truth, log, tlog)


# --- fault injection ------------------------------------------------------------------------------
def onset_index(eff: np.ndarray) -> int:
    """The last frame before the effectiveness first drops."""
    below = np.flatnonzero(eff < 1.0)
    assert below.size, "the fault never showed in the plant"
    return int(below[0]) - 1


def test_fault_inject_on_the_running_sil_follows_eqs_32_and_33(flight: Flight) -> None:
    code, text = flight.refused
    assert code == ExitCode.REFUSED and "MAV_RESULT_DENIED" in text and "SYS_FAILURE_EN = 1" in text, text
    code, text = flight.accepted
    assert code == ExitCode.OK and "MAV_RESULT_ACCEPTED" in text, text
    w1, w3 = flight.w1, flight.w3
    assert w3[1] < DURATION_S - 2.0, "the run ended too soon after the faults to see them"

    t, eff = flight.truth["t"], flight.truth["effectiveness"]
    dt = 1.0 / RATE_HZ
    for k in (1, 3, 4, 5, 6, 7):
        assert np.all(eff[:, k] == 1.0), f"thruster {k + 1} was never faulted"

    i1 = onset_index(eff[:, 0])
    t1 = t[i1]
    assert w1[0] - dt <= t1 <= w1[1], (w1, t1)  # from the moment the command was accepted
    assert np.all(eff[: i1 + 1, 0] == 1.0)
    after = t >= t1
    incipient = 1.0 - LOSS_1 * (1.0 - np.exp(-(t[after] - t1) / TAU_1))  # eq. (33)
    assert np.abs(eff[after, 0] - incipient).max() < 1e-12
    assert eff[-1, 0] == pytest.approx(1.0 - LOSS_1, abs=LOSS_1 * math.exp(-(t[-1] - t1) / TAU_1) + 1e-12)

    i3 = onset_index(eff[:, 2])
    assert w3[0] - dt <= t[i3] <= w3[1], (w3, t[i3])
    assert np.all(eff[: i3 + 1, 2] == 1.0)
    assert np.all(
        eff[i3 + 1 :, 2] == 1.0 - float(np.float32(LOSS_3))
    )  # eq. (32): a step, FI_SEVERITY as sent


# --- missions -------------------------------------------------------------------------------------
def test_a_spiral_uploaded_to_the_running_sil_downloads_again_item_for_item(flight: Flight) -> None:
    """`mission spiral` uploaded it and `mission download FILE` wrote what the autopilot stored:
    command, frame and all seven parameters of each item are the spiral's (the vehicle had no
    mission before, so nothing else could match)."""
    code, out = flight.spiral
    assert code == ExitCode.OK and json.loads(out)["uploaded"] == len(spiral_items(SPIRAL)), out
    code, out = flight.download
    assert code == ExitCode.OK, out
    expected, back = spiral_items(SPIRAL), read_mission(flight.downloaded)
    assert len(back) == len(expected) == 4
    for sent, got in zip(expected, back):
        assert (got.command, got.frame) == (sent.command, sent.frame)
        assert np.array_equal(np.array(got.params), np.array(sent.params), equal_nan=True), (sent, got)
        assert got.autocontinue == sent.autocontinue


# --- report and plot of the recorded tlog against the plant's truth ----------------------------------
F32 = 2.0**-24  # float32's relative rounding


@dataclass(frozen=True)
class Truth:
    """The run's truth at the tlog's sample instants: the plant's pose, the reference the autopilot
    flew (its tick log), and the funnel it flew in."""

    tick: np.ndarray  # frame index of each tlog sample
    record: RunRecord  # truth at those instants, as a RunRecord (tracking_metrics' input)
    e_tolerance: float  # |e from the tlog − e of the truth| may be this much (float32 wire rounding)


def truth_at_samples(flight: Flight, run: TlogRun) -> Truth:
    rec, truth, log = run.record, flight.truth, flight.log
    tick = np.rint(rec.t * RATE_HZ).astype(int)
    assert np.abs(rec.t - tick / RATE_HZ).max() < 1e-6  # FUNNEL time_usec is the tick's time
    assert np.allclose(truth["t"][tick], rec.t, atol=1e-9)
    row = np.searchsorted(log["t"], rec.t - 1e-7)
    assert np.allclose(log["t"][row], rec.t, atol=1e-9) and log["armed"][row].all()
    eta, eta_d = truth["eta"][tick], log["eta_d"][row]
    # the pose reaches the autopilot as float32 (ODOMETRY on the sensor link), e leaves it as float32 (FUNNEL)
    e_tolerance = 2 * F32 * (np.abs(eta).max() + np.abs(log["e"][row]).max())
    record = RunRecord(
        "truth",
        rec.t,
        eta,
        eta_d,
        log["upper"][row],
        log["lower"][row],
        truth["tau"][tick],
        truth["thrust"][tick],
        truth["commands"][tick],
        rec.rho_inf,
        rec.t_converged,
    )
    return Truth(tick, record, float(e_tolerance))


def settles(t: np.ndarray, inside: np.ndarray) -> float:
    """The first time from which `inside` holds to the end (inf if the last sample is outside)."""
    outside = np.flatnonzero(~inside)
    if outside.size == 0:
        return float(t[0])
    return math.inf if outside[-1] == t.size - 1 else float(t[outside[-1] + 1])


def _scheduled_from(t: np.ndarray) -> np.ndarray:
    """The FUNNEL times from the first scheduled one: the first FUNNEL is sent at the engagement,
    and the schedule's own may follow it a tick later (then it is the engagement's, not a mark)."""
    return t[1:] if t.size > 1 and t[1] - t[0] < 0.1 - 1.5 / RATE_HZ else t


def test_report_of_the_sil_tlog_matches_the_plants_truth(flight: Flight) -> None:
    out, err = io.StringIO(), io.StringIO()
    assert cli.main(["report", str(flight.tlog), "--json"], out, err) == ExitCode.OK, err.getvalue()
    r = json.loads(out.getvalue())["report"]
    run = read_tlog(flight.tlog)
    rec = run.record
    truth = truth_at_samples(flight, run)
    tol = truth.e_tolerance
    assert tol < 1e-6

    # the samples: every FUNNEL from the controller's engagement to the end of the run, on one 10 Hz
    # grid with no gap, and off that grid at most the two marks of the accepted injections (T-1 from
    # the CLI, T-3 from this station; a mark on a scheduled tick is read once), each within the
    # window its command was sent in. (The two marks may fall in neighbouring tenths: the grid is
    # found from the run's last sample, not from the neighbours of each sample.)
    armed = flight.log["t"][np.flatnonzero(flight.log["armed"])[0]]
    assert armed <= rec.t[0] <= armed + 0.1 + 1e-9 and rec.t[-1] >= DURATION_S - 0.1 - 1e-9
    sent = _scheduled_from(rec.t)
    tenths = (sent - sent[-1]) / 0.1
    on_grid = np.abs(tenths - np.round(tenths)) * 0.1 <= 1.5 / RATE_HZ
    assert np.allclose(np.diff(sent[on_grid]), 0.1, atol=1.5 / RATE_HZ), (
        "a scheduled FUNNEL is missing",
        sent[:4],
    )
    marks = sent[~on_grid]
    dt = 1.0 / RATE_HZ
    in_a_window = [any(w[0] - dt <= t <= w[1] for w in (flight.w1, flight.w3)) for t in marks]
    assert marks.size <= 2 and all(in_a_window), (marks, flight.w1, flight.w3)
    assert r["samples"] == len(rec.t)

    # the error the tlog carries is the truth's: plant pose minus the reference flown
    e_truth = truth.record.error
    assert np.abs(rec.error - e_truth).max() <= tol
    assert np.abs(rec.upper - truth.record.upper).max() <= 2 * F32 * np.abs(truth.record.upper).max()

    # the report judges that (estimated) error against the funnel the run's parameters declare (the
    # tlog's PARAM_VALUEs: PPA_RHO_K 2, ρ∞ and δ at their defaults; ρ0 = ρ0_min), engaged at the first
    # sample, never moved, the streamed funnel's growths counted as re-arms: the yardstick's numbers
    # on the truth at the same instants, a count differing only by samples within the rounding of a bound
    assert r["error"].startswith("estimated error")
    declared = DeclaredFunnel(
        0.05,
        float(np.float32(RHO_K)),
        float(np.float32(P.PPA_RHO_INF.default)),
        float(np.float32(P.PPA_DELTA.default)),
        float(rec.t[0]),
    )
    assert r["declared_funnel"] == declared.as_json()
    rearms = rearm_times(run)
    assert r["rearms"] == rearms.size and r["rearm_times_s"] == pytest.approx(rearms.tolist())
    expected = judge(rec.t, e_truth, declared, rearms)
    lo, hi = declared.bounds(rec.t, np.asarray(expected.branch, dtype=float))  # the branches it judged
    e = e_truth
    surely, maybe = (e >= hi + tol) | (e <= lo - tol), (e >= hi - tol) | (e <= lo + tol)
    assert surely.sum() <= r["outside_samples"] <= maybe.sum()
    assert r["violations"] == r["outside_samples"] + r["rearms"]
    assert r["max_true_error_after_convergence"] == pytest.approx(
        list(expected.max_true_error_after_convergence), abs=tol
    )
    for i, got in enumerate(r["time_to_band"]):
        latest = settles(rec.t, np.abs(e[:, i]) < declared.rho_inf[i] - tol)
        earliest = settles(rec.t, np.abs(e[:, i]) < declared.rho_inf[i] + tol)
        assert earliest <= (math.inf if got is None else got) <= latest, (i, got, earliest, latest)
    assert r["funnel_source"] == "streamed by the vehicle"
    assert run.converged and r["rho_inf_source"] == "parameter PPA_RHO_INF"
    assert r["rho_inf"] == pytest.approx([float(np.float32(P.PPA_RHO_INF.default))] * 6)
    assert r["t_converged"] == pytest.approx(declared.t_converged)

    # with --truth, the plant's pose against the reference the tlog shows flown (η − e of its 10 Hz
    # pose telemetry, interpolated: within pose_tol below of the reference the autopilot logged)
    out = io.StringIO()
    path = flight.tlog.parent / "truth.bin"
    assert cli.main(["report", str(flight.tlog), "--truth", str(path), "--json"], out, err) == ExitCode.OK, (
        err.getvalue()
    )
    rt = json.loads(out.getvalue())["report"]
    assert rt["error"].startswith("true error") and rt["declared_funnel"] == declared.as_json()
    assert rt["rearms"] == r["rearms"]
    v = np.abs(flight.truth["eta_dot"]).max(axis=0)
    a = np.abs(np.diff(flight.truth["eta_dot"], axis=0)).max(axis=0) * RATE_HZ
    ref_tol = float((v * 0.5e-3 + 2 * a * 0.1**2).max()) + tol
    surely, maybe = (e >= hi + ref_tol) | (e <= lo - ref_tol), (e >= hi - ref_tol) | (e <= lo + ref_tol)
    assert surely.sum() <= rt["outside_samples"] <= maybe.sum()
    bad = io.StringIO()
    assert (
        cli.main(["report", str(flight.tlog), "--truth", str(flight.tlog)], bad, err) != ExitCode.OK
    )  # not a record

    # the fault on T-3 (sent by the recording station) where the plant's truth has it: the vehicle's
    # mark (the FUNNEL sent with the ACK) is the tick it handled the ESC's confirmation in, within a
    # few frames of the first faulted truth row (the ESC applies it while the plant waits for a command)
    eff3 = flight.truth["effectiveness"][:, 2]
    t3 = flight.truth["t"][onset_index(eff3)]
    (onset,) = r["fault_onsets"]
    assert onset["thruster"] == 3 and abs(onset["t_s"] - t3) <= 3.0 / RATE_HZ, (onset, t3)

    # the pose (for the trajectory): interpolated from 10 Hz samples whose time_boot_ms is rounded to
    # the ms, carried on past the last one: within v·0.5 ms + 2·a·(0.1 s)² of the plant's pose
    v = np.abs(flight.truth["eta_dot"]).max(axis=0)
    a = np.abs(np.diff(flight.truth["eta_dot"], axis=0)).max(axis=0) * RATE_HZ
    pose_tol = v * 0.5e-3 + 2 * a * 0.1**2 + 4 * F32 * np.abs(truth.record.eta).max(axis=0)
    pose_error = np.abs(rec.eta - truth.record.eta).max(axis=0)
    assert np.all(pose_error <= pose_tol), (pose_error, pose_tol)

    # thruster commands: SERVO_OUTPUT_RAW at 5 Hz in whole µs (±1/800 of a unit), held between
    # messages; the plant's record has each tick's command, int14 on the bus (±1/16382), one frame
    # later: each equals one the plant was sent in the 0.2 s (and a frame) before the sample
    sent = flight.truth["commands"]
    for k, tick in enumerate(truth.tick):
        recent = sent[max(tick - int(0.2 * RATE_HZ), 0) : tick + 2]
        assert np.abs(recent - rec.commands[k]).min(axis=0).max() <= 1 / 800 + 1 / 16382 + 1e-12, k


def test_plot_of_the_sil_tlog_draws_the_papers_figures(flight: Flight, tmp_path: Path) -> None:
    out, err = io.StringIO(), io.StringIO()
    assert cli.main(["--json", "plot", str(flight.tlog), "--out", str(tmp_path)], out, err) == ExitCode.OK, (
        err.getvalue()
    )
    figures = [Path(p) for p in json.loads(out.getvalue())["figures"]]
    assert sorted(p.name for p in figures) == ["commands.png", "errors.png", "trajectory.png"]
    for path in figures:
        image = matplotlib.image.imread(path)
        assert image.shape[0] > 300 and image.shape[1] > 300 and image.std() > 0.01  # drawn, not blank
