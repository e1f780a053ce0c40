"""Ground tool against the vehicle's MAVLink side over real UDP on loopback: a real MavlinkServer
with the stand-in vehicle, polled by a thread; the library API and `obfn-gcs` (main) both."""

from __future__ import annotations

import argparse
import io
import json
import math
import re
import shlex
from pathlib import Path

import numpy as np
import pytest
from gcs_support import ConfirmingVehicle, VehicleThread, station_for

from autopilot.mavlink.links import LinkSpec
from autopilot.mavlink.vehicle_api import FailureType
from ground_tools import cli
from ground_tools.connection import Connection, ExitCode, NoVehicle, Refused
from ground_tools.missions import paper_spiral, read_mission, same_items, spiral_items
from ground_tools.params_client import parse_text
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import MissionItem
from obfn_protocol.modes import FlightMode

LOCAL = mavlink.MAV_FRAME_LOCAL_NED


@pytest.fixture
def station(tmp_path: Path):
    gs, vt = station_for(
        lambda url: VehicleThread(
            ConfirmingVehicle(), [url], param_file=tmp_path / "v.parm", mission_file=tmp_path / "v.waypoints"
        )
    )
    yield gs, vt
    gs.close()
    vt.stop()


@pytest.fixture
def vehicle_url():
    """A vehicle listening on a free loopback port; `obfn-gcs --connect udpout:...` speaks first."""
    vt = VehicleThread(ConfirmingVehicle(), ["udpin:127.0.0.1:0"]).start()
    yield f"udpout:127.0.0.1:{vt.port}", vt
    vt.stop()


def run_cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    code = cli.main(list(argv), out, err)
    return code, out.getvalue(), err.getvalue()


# --- missions -------------------------------------------------------------------------------------
def test_a_spiral_uploaded_and_downloaded_again_is_the_same_item_for_item(station) -> None:
    gs, vt = station
    items = spiral_items(paper_spiral(150.0))
    seen: list[tuple[int, int]] = []
    gs.missions.upload(items, lambda done, total: seen.append((done, total)))
    assert seen[-1] == (len(items), len(items)) and [d for d, _ in seen] == sorted(d for d, _ in seen)
    assert same_items(vt.vehicle.missions[-1], items)  # what the vehicle stored
    assert same_items(gs.missions.download(), items)  # what comes back


def test_a_long_mission_with_nan_yaws_comes_back_exactly(station) -> None:
    gs, _ = station
    rng = np.random.default_rng(7)
    items = tuple(
        MissionItem(
            mavlink.MAV_CMD_NAV_WAYPOINT,
            LOCAL,
            float(np.float32(rng.uniform(0, 10))),
            float(np.float32(0.1)),
            0.0,
            math.nan if k % 3 == 0 else float(np.float32(rng.uniform(-180, 180))),
            int(rng.integers(-(10**6), 10**6)),
            int(rng.integers(-(10**6), 10**6)),
            float(np.float32(rng.uniform(0, 100))),
        )
        for k in range(200)
    )
    gs.missions.upload(items)
    assert same_items(gs.missions.download(), items)


def test_a_bad_item_is_refused_by_name_and_the_old_mission_stays(station) -> None:
    gs, _ = station
    good = spiral_items(paper_spiral(50.0))
    gs.missions.upload(good)
    bad = good[:2] + (MissionItem(mavlink.MAV_CMD_NAV_TAKEOFF, LOCAL),) + good[2:]
    with pytest.raises(Refused) as info:
        gs.missions.upload(bad)
    assert info.value.result_name == "MAV_MISSION_UNSUPPORTED" and info.value.exit_code == ExitCode.REFUSED
    assert any("Mission item 2 refused" in t for t in info.value.statustexts), info.value.statustexts
    assert same_items(gs.missions.download(), good)


def test_cli_mission_spiral_download_show_and_clear(vehicle_url, tmp_path: Path) -> None:
    url, vt = vehicle_url
    code, out, _ = run_cli(
        "--connect",
        url,
        "-q",
        "mission",
        "spiral",
        "--centre",
        "0",
        "2",
        "--radius",
        "2",
        "--rate",
        "0.1",
        "--turn",
        "ccw",
        "--descent",
        "0.5144",
        "--end-depth",
        "102.88",
        "--entry-bearing",
        "90",
        "--yaw",
        "0",
    )
    assert code == ExitCode.OK, out
    assert same_items(
        vt.vehicle.missions[-1], spiral_items(paper_spiral(200.0))
    )  # the paper's, by its numbers
    code, out, _ = run_cli("--connect", url, "-q", "mission", "download", str(tmp_path / "back.plan"))
    assert code == ExitCode.OK and same_items(read_mission(tmp_path / "back.plan"), vt.vehicle.missions[-1])
    code, out, _ = run_cli("--connect", url, "--json", "mission", "show")
    shown = json.loads(out)
    assert shown["ok"] and [i["command"] for i in shown["items"]] == [
        "MAV_CMD_NAV_WAYPOINT",
        "MAV_CMD_DO_CHANGE_SPEED",
        "MAV_CMD_DO_CHANGE_SPEED",
        "MAV_CMD_NAV_LOITER_TURNS",
    ]
    assert shown["items"][3]["params"][2] == -2.0 and shown["items"][3]["y"] == 2.0
    assert run_cli("--connect", url, "mission", "clear")[0] == ExitCode.OK
    assert vt.vehicle.missions[-1] == ()


def test_cli_uploads_the_files_mavproxy_and_qgroundcontrol_write(vehicle_url) -> None:
    url, vt = vehicle_url
    data = Path(__file__).parent / "data"
    for name in ("mavproxy_dive.waypoints", "qgc_dive.plan"):
        code, _, err = run_cli("--connect", url, "-q", "mission", "upload", str(data / name))
        assert code == ExitCode.OK, err
        assert same_items(vt.vehicle.missions[-1], read_mission(data / "qgc_dive.waypoints"))
    code, _, err = run_cli("--connect", url, "mission", "upload", str(data / "missing.plan"))
    assert code == ExitCode.BAD_FILE and "missing.plan" in err


# --- commands -------------------------------------------------------------------------------------
def test_arm_refusal_shows_the_result_name_and_the_pre_arm_reason(vehicle_url) -> None:
    url, vt = vehicle_url
    vt.vehicle.prearm_failures = ["Depth sensor not healthy"]
    code, _, err = run_cli("--connect", url, "arm")
    assert code == ExitCode.REFUSED
    assert "MAV_RESULT_FAILED" in err and "PreArm: Depth sensor not healthy" in err
    assert not vt.vehicle.armed
    code, out, _ = run_cli("--connect", url, "--json", "arm", "--force")
    assert code == ExitCode.OK and json.loads(out)["result"] == "MAV_RESULT_ACCEPTED" and vt.vehicle.armed


def test_mode_start_and_disarm_through_the_library(station) -> None:
    gs, vt = station
    with pytest.raises(Refused, match=r"MAV_RESULT_FAILED.*no mission stored"):
        gs.commands.start_mission()
    gs.missions.upload(spiral_items(paper_spiral(20.0)))
    gs.commands.arm()
    gs.commands.set_mode(FlightMode.HOLD)
    assert gs.commands.start_mission().result_name == "MAV_RESULT_ACCEPTED"
    assert vt.vehicle.mode is FlightMode.AUTO
    hb = gs.conn.wait(
        lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == FlightMode.AUTO, 3.0, "AUTO heartbeat"
    )
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    gs.commands.disarm()
    assert not vt.vehicle.armed


def test_fault_inject_is_refused_while_disabled_and_accepted_once_enabled(vehicle_url) -> None:
    url, vt = vehicle_url
    code, _, err = run_cli("--connect", url, "fault", "inject", "--thruster", "1", "--type", "abrupt")
    assert code == ExitCode.REFUSED == 4
    assert "MAV_RESULT_DENIED" in err and "SYS_FAILURE_EN = 1" in err
    code, out, _ = run_cli(
        "--connect", url, "--json", "fault", "inject", "--thruster", "1", "--type", "abrupt"
    )
    refusal = json.loads(out)
    assert code == 4 and refusal["result"] == "MAV_RESULT_DENIED" and refusal["exit"] == "refused"
    assert vt.vehicle.injected_at == []

    assert run_cli("--connect", url, "param", "set", "SYS_FAILURE_EN", "1")[0] == ExitCode.OK
    code, out, err = run_cli(
        "--connect",
        url,
        "--json",
        "fault",
        "inject",
        "--thruster",
        "3",
        "--type",
        "incipient",
        "--loss",
        "0.25",
        "--tau",
        "2",
    )
    assert code == ExitCode.OK, err
    assert json.loads(out)["result"] == "MAV_RESULT_ACCEPTED"
    ((_, request),) = vt.vehicle.injected_at
    assert request.thrusters == (3,) and request.kind is FailureType.SLOW
    assert request.severity == 0.25 and request.time_constant_s == 2.0
    assert run_cli("--connect", url, "fault", "clear")[0] == ExitCode.OK
    assert vt.vehicle.injected_at[-1][1].kind is FailureType.OK and vt.vehicle.injected_at[-1][
        1
    ].thrusters == tuple(range(1, 9))
    code, _, err = run_cli("--connect", url, "fault", "inject", "--thruster", "9", "--type", "off")
    assert code == ExitCode.USAGE and "1..8" in err
    assert (
        run_cli("--connect", url, "fault", "inject", "--thruster", "1", "--type", "melted")[0]
        == ExitCode.USAGE
    )


# --- parameters -----------------------------------------------------------------------------------
def test_param_set_get_save_and_load(vehicle_url, tmp_path: Path) -> None:
    url, vt = vehicle_url
    params = vt.server.params
    assert run_cli("--connect", url, "param", "set", "PPA_K2", "40")[0] == ExitCode.OK
    code, out, _ = run_cli("--connect", url, "--json", "param", "get", "PPA_K2")
    assert code == ExitCode.OK and json.loads(out)["value"] == 40.0
    code, _, err = run_cli("--connect", url, "param", "set", "FI_SEVERITY", "1.5")
    assert code == ExitCode.REFUSED and "outside [0, 1]" in err and "kept at 0.5" in err

    saved = tmp_path / "vehicle.parm"
    assert run_cli("--connect", url, "-q", "param", "save", str(saved))[0] == ExitCode.OK
    lines = saved.read_text().splitlines()
    assert lines == sorted(lines) and len(lines) == len(params)  # MAVProxy: sorted NAME VALUE lines
    assert "PPA_K2           40" in lines
    reread = {k: float(np.float32(v)) for k, v in parse_text(saved.read_text()).items()}
    assert reread == {d.name: params.raw(i) for i, d in enumerate(params.registry)}  # exact as float32

    edited = saved.read_text().replace("PPA_K2           40", "PPA_K2           35.5")
    (tmp_path / "edited.parm").write_text(
        edited + "FS_GCS_TIMEOUT,7.5  # MAVProxy accepts commas\nNOT_A_PARAM 1\n"
    )
    code, out, _ = run_cli("--connect", url, "--json", "param", "load", str(tmp_path / "edited.parm"))
    report = json.loads(out)
    assert code == ExitCode.OK and set(report["changed"]) == {"PPA_K2", "FS_GCS_TIMEOUT"}
    assert report["unknown"] == ["NOT_A_PARAM"]
    assert (
        params.raw(params.index_of("PPA_K2")) == 35.5 and params.raw(params.index_of("FS_GCS_TIMEOUT")) == 7.5
    )
    (tmp_path / "broken.parm").write_text("PPA_K2 forty\n")
    code, _, err = run_cli("--connect", url, "param", "load", str(tmp_path / "broken.parm"))
    assert code == ExitCode.BAD_FILE and "line 1" in err


def test_param_list_matches_the_vehicles_registry(station) -> None:
    gs, vt = station
    values = gs.params.fetch_all()
    params = vt.server.params
    assert list(values) == [d.name for d in params.registry]
    assert all(values[d.name] == params.raw(i) for i, d in enumerate(params.registry))


# --- connection -----------------------------------------------------------------------------------
def test_no_vehicle_says_what_was_heard_instead() -> None:
    conn = Connection.open("udpin:127.0.0.1:0")
    port = conn.local_port
    other = Connection.open(f"udpout:127.0.0.1:{port}", source_system=200)  # another ground station
    try:
        for _ in range(3):
            other.send_heartbeat()
        with pytest.raises(NoVehicle) as info:
            conn.wait_heartbeat(0.3)
        assert info.value.exit_code == ExitCode.NO_VEHICLE
        assert "vehicle HEARTBEAT" in str(info.value) and "system 200 component 190: 3 HEARTBEAT" in str(
            info.value
        )
    finally:
        conn.close()
        other.close()
    code, _, err = run_cli("--connect", "udpin:127.0.0.1:0", "--timeout", "0.2", "status")
    assert code == ExitCode.NO_VEHICLE and "nothing at all was received" in err


def test_status_shows_mode_funnel_thrusters_and_loop(vehicle_url) -> None:
    url, _ = vehicle_url
    code, out, _ = run_cli("--connect", url, "status")
    assert code == ExitCode.OK
    assert "HOLD  disarmed" in out and "surge" in out and "T8 +1.00" in out and "loop 400 Hz" in out
    code, out, _ = run_cli("--connect", url, "--json", "status")
    status = json.loads(out)["status"]
    assert status["funnel"]["upper"] == pytest.approx([0.0035] * 6) and status["position_ned_m"] == [
        1.0,
        2.0,
        3.0,
    ]


def _commands(parser, path: tuple[str, ...] = ()):
    """(command path, parser) of every command and action, nested ones too."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*path, name), sub
                yield from _commands(sub, (*path, name))


def test_every_command_shows_an_example_that_parses_and_the_exit_codes() -> None:
    parser = cli.build_parser()
    commands = dict(_commands(parser))
    assert {
        ("mission", "spiral"),
        ("fault", "inject"),
        ("param", "load"),
        ("signing", "setup"),
        ("plot",),
    } <= set(commands)
    for path, p in commands.items():
        if path == ("mavlogdump",):  # passed through to its own parser
            continue
        text = p.format_help()
        example = text.split("example:\n", 1)[1].splitlines()[0].strip()
        words = shlex.split(example)
        assert words[0] == "obfn-gcs" and path[0] in words, (path, example)
        args = cli.build_parser().parse_args(words[1:])  # a usage error would raise SystemExit
        assert args.command == path[0] and (len(path) == 1 or args.action == path[1]), (path, example)
        assert "exit codes: 0 ok" in text and "--json" in text, path
    code, out, _ = run_cli("--help")
    assert code == 0 and "exit codes" in out
    for c in ExitCode:  # each code with its number and name, as the CLI returns them
        assert re.search(rf"^\s+{c.value}\s+{c.name.lower()}$", out, re.MULTILINE), c


def test_json_before_or_after_the_command_and_for_usage_errors(tmp_path: Path) -> None:
    missing = str(tmp_path / "missing.tlog")
    for argv in (("--json", "report", missing), ("report", missing, "--json")):
        code, out, err = run_cli(*argv)
        reply = json.loads(out)
        assert (
            code == ExitCode.BAD_FILE
            and reply
            == {
                "ok": False,
                "error": f"{missing}: cannot read: No such file or directory",
                "exit_code": 6,
                "exit": "bad_file",
            }
            and err == ""
        ), argv
    code, out, _ = run_cli("--json", "fault", "inject", "--thruster", "1", "--type", "melted")
    reply = json.loads(out)
    assert (
        code == ExitCode.USAGE == reply["exit_code"]
        and reply["exit"] == "usage"
        and "melted" in reply["error"]
    )
    code, out, err = run_cli("fault", "inject", "--type", "off")
    assert (
        code == ExitCode.USAGE and out == "" and "--thruster" in err
    )  # without --json: argparse's usage text


def test_signing_setup_on_a_trusted_link(tmp_path: Path) -> None:
    key_file = tmp_path / "obfn.key"
    vt = VehicleThread(
        ConfirmingVehicle(),
        [LinkSpec.parse("udpin:127.0.0.1:0", trusted=True)],
        param_file=tmp_path / "v.parm",
    ).start()
    url = f"udpout:127.0.0.1:{vt.port}"
    try:
        code, _, err = run_cli(
            "--connect", url, "signing", "setup", "--key-file", str(key_file), "--generate"
        )
        assert code == ExitCode.OK, err
        assert vt.server.signing.enabled and len(bytes.fromhex(key_file.read_text())) == 32
        assert (
            run_cli("--connect", url, "--key-file", str(key_file), "param", "get", "MAV_SYSID")[0]
            == ExitCode.OK
        )
        # unsigned: the vehicle refuses every frame, so this station never becomes one of its peers
        # and hears nothing at all (not even a heartbeat): the tool says no vehicle answered
        code, _, err = run_cli("--connect", url, "param", "get", "MAV_SYSID")
        assert code == ExitCode.NO_VEHICLE, err
        assert vt.server.stats.refused.any()  # the vehicle counted the unsigned frames it refused
    finally:
        vt.stop()
