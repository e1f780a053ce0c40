"""obfn_protocol: the dialect is what mavgen makes of its XML, the table's defaults are the vehicle's,
both sides read files by one rule, and the ground station loads nothing of the vehicle program."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from obfn_protocol import mission, params, thrusters
from obfn_protocol.dialect import generate
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mavconn import open_connection

VEHICLE_SIDE = ("autopilot", "sil_plant", "thruster_bus", "scipy", "filterpy", "dronecan", "can")


# --- the dialect ------------------------------------------------------------------------------------
def test_the_committed_dialect_is_what_mavgen_generates_from_the_xml(tmp_path: Path) -> None:
    out = generate.generate(tmp_path / "obfn.py")
    assert out.read_bytes() == generate.OUTPUT.read_bytes(), (
        "obfn_protocol/dialect/obfn.py is stale: run `python -m obfn_protocol.dialect.generate` and commit it"
    )


def test_the_dialect_is_common_plus_the_obfn_messages() -> None:
    from pymavlink.dialects.v20 import common

    ours = {mid: cls.msgname for mid, cls in mavlink.mavlink_map.items()}
    theirs = {mid: cls.msgname for mid, cls in common.mavlink_map.items()}
    assert {k: v for k, v in ours.items() if k in theirs} == theirs  # all of common, unchanged
    assert {k: v for k, v in ours.items() if k not in theirs} == {
        290: "ESC_INFO",
        291: "ESC_STATUS",
        410: "EVENT",
        411: "CURRENT_EVENT_SEQUENCE",
        412: "REQUEST_EVENT",
        413: "RESPONSE_EVENT_ERROR",
        50500: "FUNNEL",
    }
    # the events interface as MAVLink's own generated C headers have it: (CRC extra, payload length)
    for mid, (crc, length) in {410: (160, 53), 411: (106, 3), 412: (33, 6), 413: (77, 7)}.items():
        cls = mavlink.mavlink_map[mid]
        assert (cls.crc_extra, cls.unpacker.size) == (crc, length), cls.msgname
    for mid, cls in common.mavlink_map.items():
        assert mavlink.mavlink_map[mid].crc_extra == cls.crc_extra, cls.msgname
    assert "ESC_INFO" not in {
        c.msgname for c in common.mavlink_map.values()
    }  # not a copy of something pymavlink has
    funnel = mavlink.MAVLink_funnel_message
    assert funnel.fieldnames == ["time_usec", "error", "lower", "upper", "rho_inf", "rearms"]
    assert funnel.array_lengths[1:] == [6] * 5 and funnel.unpacker.size == 8 + 4 * 6 * 5


def _tlog(path: Path) -> None:
    """A vehicle's HEARTBEAT, an ESC_INFO, an ESC_STATUS and two FUNNELs, as a pymavlink tlog."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [
        mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 3, 3
        ),
        mavlink.MAVLink_esc_info_message(
            4, 1_000, 7, 8, mavlink.ESC_CONNECTION_TYPE_CAN, 0b1011, [0, 64, 0, 0], [0, 3, 0, 0], [3000] * 4
        ),
        mavlink.MAVLink_esc_status_message(0, 1_000, [1200, -900, 0, 5], [16.0] * 4, [1.5] * 4),
        mavlink.MAVLink_funnel_message(
            2_000, [0.001] * 6, [-0.01] * 6, [0.02] * 6, [0.0035] * 6, [0, 1, 0, 0, 0, 2]
        ),
        mavlink.MAVLink_funnel_message(
            3_000, [0.002] * 6, [-0.01] * 6, [0.02] * 6, [0.0035] * 6, [0, 1, 0, 0, 0, 2]
        ),
    ]
    with open(path, "wb") as f:
        for k, m in enumerate(frames):
            f.write(struct.pack(">Q", 1_700_000_000_000_000 + 1000 * k) + m.pack(mav))


def test_mavlogdump_reads_esc_info_esc_status_and_funnel_by_name(tmp_path: Path) -> None:
    """pymavlink's own mavlogdump.py, run by `obfn-gcs mavlogdump` with the OBFN dialect."""
    path = tmp_path / "run.tlog"
    _tlog(path)
    dump = subprocess.run(
        [
            sys.executable,
            "-m",
            "ground_tools.cli",
            "mavlogdump",
            "--types",
            "ESC_INFO,ESC_STATUS,FUNNEL",
            str(path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    lines = dump.stdout.splitlines()
    assert [ln.split()[2] for ln in lines] == ["ESC_INFO", "ESC_STATUS", "FUNNEL", "FUNNEL"], dump.stdout
    assert "connection_type : 4" in lines[0] and "rpm : [1200, -900, 0, 5]" in lines[1]
    assert "rearms : [0, 1, 0, 0, 0, 2]" in lines[2]
    js = subprocess.run(
        [
            sys.executable,
            "-m",
            "ground_tools.cli",
            "mavlogdump",
            "--format",
            "json",
            "--types",
            "FUNNEL",
            str(path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    first = json.loads(js.stdout.splitlines()[0])
    assert first["meta"]["type"] == "FUNNEL" and first["data"]["time_usec"] == 2000
    # plain mavlogdump.py with pymavlink's common dialect cannot name them: the dialect is what does it
    plain = subprocess.run(
        [
            sys.executable,
            str(Path(sys.executable).with_name("mavlogdump.py")),
            "--dialect",
            "common",
            str(path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert "FUNNEL" not in plain.stdout


def test_a_mavutil_connection_decodes_with_the_dialect() -> None:
    rx = open_connection("udpin:127.0.0.1:0")
    tx = open_connection(f"udpout:127.0.0.1:{rx.port.getsockname()[1]}", source_system=1)
    try:
        assert type(rx.mav) is mavlink.MAVLink and type(tx.mav) is mavlink.MAVLink
        msg = tx.mav.funnel_encode(5, [0.0] * 6, [-1.0] * 6, [1.0] * 6, [0.5] * 6, [1] * 6)
        deadline = time.monotonic() + 5.0
        got = None
        while got is None and time.monotonic() < deadline:
            tx.mav.send(msg)
            got = rx.recv_match(type="FUNNEL", blocking=True, timeout=0.2)
        assert got is not None and isinstance(got, mavlink.MAVLink_funnel_message) and got.rearms == [1] * 6
    finally:
        rx.close()
        tx.close()


# --- the table and the vehicle ------------------------------------------------------------------------
def test_the_parameter_tables_defaults_are_the_vehicles_dataclass_defaults() -> None:
    from autopilot.control import AdaptiveGains, ControllerKind, FunnelSpec, PPATCGains
    from autopilot.estimation.params import DEFAULT_SUITE_ESTIMATOR as est
    from autopilot.pipeline import ESTIMATED_STATE_LOOP, VEHICLE_LOOP
    from thruster_bus.esc_node import ESC_PARAMS

    adapt, funnel, ppatc = AdaptiveGains(), FunnelSpec(), PPATCGains()
    esc = {p.name: p.default for p in ESC_PARAMS}
    vehicle = {
        "CTL_TYPE": tuple(ControllerKind).index(ControllerKind.PPATC),
        "PPA_LAMBDA": adapt.lam[0],
        "PPA_K2": adapt.k2[0],
        "PPA_SIGMA": adapt.sigma,
        "PPA_TAU_W": adapt.tau_w[0],
        "PPA_TAU_MU": adapt.tau_mu,
        "PPA_BETA": adapt.beta,
        "PPA_GAMMA": adapt.gamma,
        "PPA_RBF_B": adapt.rbf.width,
        "PPA_RHO_INF": funnel.rho_inf[0],
        "PPA_RHO_K": funnel.k[0],
        "PPA_DELTA": funnel.delta[0],
        "PPA_MU_MAX": ppatc.mu_max,
        "PPA_ZOH_GAIN": ppatc.zoh_gain_limit,
        "PPA_CMD_DELAY": VEHICLE_LOOP.command_delay_ticks,
        "EKF_ACC_NOISE": est.accel_noise_m_s2,
        "EKF_GYR_NOISE": est.gyro_noise_rad_s,
        "EKF_HDG_NOISE": est.heading_noise_rad,
        "EKF_DPTH_NOISE": est.depth_noise_m,
        "EKF_DVL_NOISE": est.dvl_noise_m_s,
        "EKF_USBL_NOISE": est.usbl_sigma_base_m,
        "EKF_GATE_P": est.gate_probability,
        "FI_SEVERITY": esc["FAULT_LOSS"],
        "FI_TAU": esc["FAULT_TAU"],
    }
    for name, value in vehicle.items():
        assert params.BY_NAME[name].default == value, name
    assert tuple(k.value for k in ControllerKind) == params.CONTROLLER_KINDS
    assert ESTIMATED_STATE_LOOP.command_delay_ticks == VEHICLE_LOOP.command_delay_ticks
    for name in ("lam", "k2", "tau_w"):  # one value for all six DOF, as the table sets them
        assert len(set(getattr(adapt, name))) == 1, name
    for name in ("rho_inf", "k", "delta"):
        assert len(set(getattr(funnel, name))) == 1, name


def test_the_thruster_count_is_the_frame_tables() -> None:
    from autopilot.mavlink.vehicle_api import N_THRUSTERS
    from autopilot.vehicle.frame import VECTORED_6DOF_HEAVY

    assert thrusters.N_THRUSTERS == len(VECTORED_6DOF_HEAVY) == N_THRUSTERS
    assert thrusters.N_THRUSTERS % thrusters.ESCS_PER_MESSAGE == 0


def test_the_pwm_mapping() -> None:
    assert [thrusters.command_to_pwm(u) for u in (-2.0, -1.0, 0.0, 0.25, 1.0, 3.0)] == [
        1100,
        1100,
        1500,
        1600,
        1900,
        1900,
    ]
    assert thrusters.command_to_pwm(float("nan")) == 0 and thrusters.command_to_pwm(float("inf")) == 0
    assert thrusters.pwm_to_command(1600) == 0.25 and np.isnan(thrusters.pwm_to_command(0))
    assert thrusters.pwm_in_range(1100) and thrusters.pwm_in_range(1900) and not thrusters.pwm_in_range(1901)


# --- files: one rule on both sides --------------------------------------------------------------------
@pytest.mark.parametrize(
    "text", ["PPA_K2 0x10\n", "PPA_K2 nan\n", "PPA_K2 inf\n", "PPA_K2 1 2\n", "PPA_K2 two\n"]
)
def test_a_parameter_file_the_vehicle_refuses_the_ground_refuses_too(text: str) -> None:
    from autopilot.params_store import ParamStore
    from ground_tools.connection import FileFormatError
    from ground_tools.params_client import parse_text
    from obfn_protocol.params import ParamFileError

    with pytest.raises(ParamFileError, match="line 1"):
        ParamStore().load_text(text, "p.parm")
    with pytest.raises(FileFormatError, match="line 1"):
        parse_text(text, "p.parm")


def test_a_parameter_file_both_sides_accept_reads_the_same() -> None:
    from autopilot.params_store import ParamStore
    from ground_tools.params_client import parse_text

    text = "# a comment\nPPA_K2 35.5\nFS_GCS_TIMEOUT,7.5\nLOOP_RATE_HZ 200 # integer\n"
    store = ParamStore()
    store.load_text(text)
    ground = parse_text(text)
    assert ground == {"PPA_K2": 35.5, "FS_GCS_TIMEOUT": 7.5, "LOOP_RATE_HZ": 200.0}
    assert all(store.raw(store.index_of(k)) == params.as_float32(v) for k, v in ground.items())
    with pytest.raises(ValueError, match=r"LOOP_RATE_HZ: 400\.5 is not an integer"):
        parse_text("LOOP_RATE_HZ 400.5\n")  # the ground checks the table's type and range too


def test_a_mission_file_reads_the_same_on_both_sides(tmp_path: Path) -> None:
    from ground_tools.missions import paper_spiral, read_mission, spiral_items

    items = spiral_items(paper_spiral())
    text = mission.to_wpl(items)
    (tmp_path / "m.waypoints").write_text(text)
    (tmp_path / "m.plan").write_text(mission.to_plan(items))
    vehicle = mission.from_wpl(text, "m.waypoints")
    for name in ("m.waypoints", "m.plan"):
        ground = read_mission(tmp_path / name)
        assert all(a.same_as(b) for a, b in zip(ground, vehicle)) and len(ground) == len(vehicle) == len(
            items
        )


def test_a_refused_mission_item_names_its_line_and_field() -> None:
    bad = "QGC WPL 110\n0\t0\t1\t16\t0\t1\t-5000\tnan\t1\t2\t3\t1\n"
    with pytest.raises(mission.MissionFileError, match=r"m.waypoints line 2: item refused: param3 = -5000"):
        mission.from_wpl(bad, "m.waypoints")


# --- the ground station alone ---------------------------------------------------------------------------
def test_the_ground_station_imports_nothing_of_the_vehicle_program() -> None:
    code = (
        "import sys, ground_tools.cli\n"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {VEHICLE_SIDE!r})\n"
        "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('matplotlib', 'tqdm'))\n"
        "print(bad, heavy)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[] []", out.stdout


def test_the_plant_and_a_perfect_sensor_autopilot_start_without_the_navigation_filter() -> None:
    """obfn-plant reads only the estimation package's records and obfn-autopilot loads the filter
    when it builds one: neither imports filterpy or scipy.stats at start (they cost about half a
    second of each process's start-up); making the filter does."""
    code = (
        "import sys, sil_plant.cli, autopilot.cli\n"
        "names = ('autopilot.estimation.nav_filter', 'filterpy', 'scipy.stats')\n"
        "def loaded(): return [m for m in names if m in sys.modules]\n"
        "at_start = loaded()\n"
        "from autopilot.estimation import EstimatorKind, make_estimator\n"
        "make_estimator(EstimatorKind.PERFECT)\n"
        "perfect = loaded()\n"
        "make_estimator(EstimatorKind.NAV_FILTER)\n"
        "print(at_start, perfect, loaded())\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.strip() == "[] [] ['autopilot.estimation.nav_filter', 'filterpy', 'scipy.stats']", (
        out.stdout
    )


@pytest.mark.parametrize(
    ("command", "name", "text", "why"),
    [
        (
            "mission",
            "bad.waypoints",
            "QGC WPL 110\n0\t0\t1\t16\t0\t1\t-5000\tnan\t1\t2\t3\t1\n",
            "line 2: item refused: param3",
        ),
        (
            "mission",
            "bad.plan",
            '{"fileType": "Plan", "mission": {"items": [{"type": "SimpleItem"}]}}',
            "mission item 1",
        ),
        ("param", "bad.parm", "PPA_K2 1.5\nFS_GCS_TIMEOUT 1e30\n", "line 2: FS_GCS_TIMEOUT: 1e\\+30 outside"),
        ("param", "hex.parm", "PPA_K2 0x10\n", "line 1: '0x10' is not a number"),
    ],
)
def test_a_bad_file_fails_before_any_wait_for_a_vehicle(tmp_path: Path, command, name, text, why) -> None:
    """`obfn-gcs mission upload` / `param load` with a bad file and a port nobody sends to: the
    file's error at once (BAD_FILE), not a wait for a heartbeat that never comes."""
    import re
    import socket

    from ground_tools import cli
    from ground_tools.connection import ExitCode

    path = tmp_path / name
    path.write_text(text)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    err = __import__("io").StringIO()
    action = "upload" if command == "mission" else "load"
    started = time.monotonic()
    code = cli.main(
        ["--connect", f"udpin:127.0.0.1:{port}", "--timeout", "30", command, action, str(path)], err=err
    )
    assert code == ExitCode.BAD_FILE and re.search(why, err.getvalue()), err.getvalue()
    assert str(path) in err.getvalue() and time.monotonic() - started < 5.0  # no 30 s wait


def test_progress_bars_redraw_on_a_terminal_and_print_lines_in_a_log() -> None:
    import io

    from obfn_protocol.progress import progress_bar

    log = io.StringIO()
    with progress_bar(total=1000, desc="run", file=log, mininterval=0.0) as bar:
        for _ in range(1000):
            bar.update(1)
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue() and lines and all(ln.startswith("run") for ln in lines)
    assert "1000/1000" in lines[-1]
    quiet = io.StringIO()
    with progress_bar(total=1000, desc="run", file=quiet) as bar:  # the default: a line every few seconds
        for _ in range(1000):
            bar.update(1)
    assert len(quiet.getvalue().splitlines()) <= 3  # the start, perhaps one more, the end

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    tty = Terminal()
    with progress_bar(total=10, desc="run", file=tty, mininterval=0.0) as bar:
        for _ in range(10):
            bar.update(1)
    assert tty.getvalue().count("\r") >= 10 and "\n" not in tty.getvalue().rstrip("\n")  # redrawn in place
