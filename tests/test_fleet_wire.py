"""Many vehicles on the wire (issue 20): `obfn-sil up --count 2` in lockstep, seen on one shared
port by `obfn-gcs fleet` and by MAVProxy's `vehicle N`, each vehicle with its own system id, bus
and ports (private ones here: --no-default-links, a shared link to this test's port, --base-port).

Two lockstep vehicles on a loaded two-core host fly slower than real time, and HEARTBEAT is 1 Hz of
vehicle time: every wait is generous (60 s).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_mavproxy_interop import MAVPROXY, Console

from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mavconn import open_connection
from obfn_protocol.modes import FlightMode
from thruster_bus.bus import free_udp_port

START_TIMEOUT_S = 120.0  # four processes importing a lot on a shared two-core host
STEP_TIMEOUT_S = 30.0
TARGETS = "target_x,target_y,target_z\n0.0,2.0,20.0\n10.0,-5.0,30.0\n"


def _gcs(port: int, *args: str) -> dict:
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "ground_tools.cli",
            "--connect",
            f"udpin:127.0.0.1:{port}",
            "--timeout",
            "60",
            "--json",
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)),
    )
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert done.returncode == 0 and out["ok"], (done.stdout, done.stderr)
    return out


def _mission(port: int, system: int) -> list:
    """MISSION_REQUEST_LIST → MISSION_REQUEST_INT per item → MISSION_ACK, to `system` on `port`."""
    conn = open_connection(f"udpin:127.0.0.1:{port}", source_system=253)
    try:
        assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=STEP_TIMEOUT_S) is not None
        conn.mav.mission_request_list_send(system, 1, mavlink.MAV_MISSION_TYPE_MISSION)
        count = conn.recv_match(type="MISSION_COUNT", blocking=True, timeout=STEP_TIMEOUT_S)
        assert count is not None and count.get_srcSystem() == system
        items = []
        for seq in range(count.count):
            conn.mav.mission_request_int_send(system, 1, seq, mavlink.MAV_MISSION_TYPE_MISSION)
            m = conn.recv_match(
                type="MISSION_ITEM_INT",
                condition=f"MISSION_ITEM_INT.seq=={seq}",
                blocking=True,
                timeout=STEP_TIMEOUT_S,
            )
            assert m is not None and m.get_srcSystem() == system
            items.append(m)
        conn.mav.mission_ack_send(system, 1, mavlink.MAV_MISSION_ACCEPTED, mavlink.MAV_MISSION_TYPE_MISSION)
        return items
    finally:
        conn.close()


@contextlib.contextmanager
def _fleet_up(tmp_path: Path, count: int = 2) -> Iterator[tuple[int, int, list[str]]]:
    """`obfn-sil up --count N --lockstep` with private links: (shared port, base port, its console
    lines up to "lockstep"); stopped with SIGTERM on leaving, which must end it with exit code 0."""
    shared, base = free_udp_port(), free_udp_port()
    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sil_plant.sil_cli",
            "up",
            "--count",
            str(count),
            "--lockstep",
            "--speedup",
            "1",
            "--sensors",
            "perfect",
            "--no-default-links",
            "--mavlink",
            f"udpout:127.0.0.1:{shared}",
            "--base-port",
            str(base),
            "--log-dir",
            str(tmp_path / "logs"),
            "--heartbeat-timeout",
            str(START_TIMEOUT_S),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)),
    )
    lines: list[str] = []
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while not any(f"{count} vehicles are up" in ln for ln in lines):
            line = up.stdout.readline()
            assert line and time.monotonic() < deadline, (
                f"obfn-sil up --count {count} did not come up:\n" + "".join(lines)
            )
            lines.append(line)
        while not any("lockstep" in ln and ln.startswith("obfn-sil up: lockstep") for ln in lines):
            lines.append(up.stdout.readline())
        yield shared, base, lines
    finally:
        up.terminate()
        try:
            up.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            up.kill()
            up.communicate()
    assert up.returncode == 0, "".join(lines)


@pytest.mark.sil
@pytest.mark.slow
def test_two_vehicles_up_in_lockstep_are_one_fleet_on_one_port(tmp_path: Path) -> None:
    (tmp_path / "targets.csv").write_text(TARGETS)
    with _fleet_up(tmp_path) as (shared, base, lines):
        text = "".join(lines)
        for k, port in ((1, base), (2, base + 10)):  # the instance offset: 10 per vehicle
            assert re.search(rf"vehicle {k}: MAVLink udpout 127.0.0.1:{port};", text), text
        buses = re.findall(r"thruster bus udp_multicast [\d.]+:(\d+)", text)
        assert len(set(buses)) == 2, text  # a bus of its own each

        status = _gcs(shared, "fleet", "--count", "2", "status")
        assert [v["system"] for v in status["vehicles"]] == [1, 2]
        assert all(v["mode"] == "HOLD" and not v["armed"] for v in status["vehicles"])

        uploaded = _gcs(shared, "fleet", "--count", "2", "upload", str(tmp_path / "targets.csv"))
        assert uploaded["vehicles"] == {"1": {"uploaded": 4}, "2": {"uploaded": 4}}
        for system, port, (x, y, z) in ((1, base, (0.0, 2.0, 20.0)), (2, base + 10, (10.0, -5.0, 30.0))):
            items = _mission(port, system)  # read back on the vehicle's own port
            loiter = items[-1]
            assert loiter.command == mavlink.MAV_CMD_NAV_LOITER_TURNS
            assert (loiter.x / 1e4, loiter.y / 1e4, loiter.z) == (x, y, z)  # its own spiral to its own target
        assert _gcs(shared, "--system", "2", "status")["vehicle"].startswith("system 2 ")

        mavproxy = Console(
            [
                sys.executable,
                str(MAVPROXY),
                "--master",
                f"udpin:127.0.0.1:{shared}",
                "--mav20",
                "--default-modules",
                "wp,param,link",
                "--state-basedir",
                str(tmp_path / "mavproxy"),
            ],
            tmp_path,
        )
        try:
            seen = {mavproxy.expect(r"Detected vehicle (\d+):1", START_TIMEOUT_S).group(1)}
            seen.add(mavproxy.expect(r"Detected vehicle (\d+):1", STEP_TIMEOUT_S).group(1))
            assert seen == {"1", "2"}
            for system in (2, 1):
                mavproxy.send(f"vehicle {system}")
                mavproxy.expect(rf"Set vehicle {system} ")
                mavproxy.send("param fetch MAV_SYSID")  # asked of the vehicle chosen: it answers
                assert float(mavproxy.expect(r"MAV_SYSID = (\S+)$").group(1)) == system
        finally:
            mavproxy.close()
    for k in (1, 2):
        assert (tmp_path / "logs" / f"vehicle{k}" / "autopilot.bin").stat().st_size > 0


def test_a_fleet_plan_gives_each_node_its_own_spiral_to_its_own_target(tmp_path: Path) -> None:
    from ground_tools.connection import FileFormatError
    from ground_tools.fleet import fleet_missions, read_targets
    from ground_tools.missions import paper_spiral, spiral_items

    plan = tmp_path / "targets.csv"
    plan.write_text("node,target_x,target_y,target_z\n0,0.0,2.0,102.88\n1,10.0,-5.0,30.0\n")
    missions = fleet_missions(read_targets(plan), [1, 2])
    assert missions[1] == spiral_items(paper_spiral())  # the paper's own spiral, to its own end depth
    loiter = missions[2][-1]
    assert (loiter.x / 1e4, loiter.y / 1e4, loiter.z) == (10.0, -5.0, 30.0)
    for text, message in (
        ("x,y,z\n1,2,3\n", "no column target_x"),
        ("target_x,target_y,target_z\n1,two,3\n", ":2: target_x"),
        ("target_x,target_y,target_z\n1,2,-3\n", "depth below the surface"),
    ):
        plan.write_text(text)
        with pytest.raises(FileFormatError, match=message):
            read_targets(plan)
    plan.write_text("target_x,target_y,target_z\n1,2,3\n")
    with pytest.raises(ValueError, match="1 targets for 2 vehicles"):
        fleet_missions(read_targets(plan), [1, 2])


def _gcs_fails(port: int, *args: str) -> tuple[int, dict]:
    """An obfn-gcs command expected to be refused: (exit code, its --json answer)."""
    done = subprocess.run(
        [sys.executable, "-m", "ground_tools.cli", "--connect", f"udpin:127.0.0.1:{port}", "--timeout", "60"]
        + ["--json", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)),
    )
    return done.returncode, json.loads(done.stdout.strip().splitlines()[-1])


def _until(port: int, system: int, done, what: str, timeout: float = START_TIMEOUT_S) -> dict:
    """Listen on the vehicle's own port until done(latest) holds, `latest` its last message of each
    type from `system` (a message from another system there would be a wrong instance offset)."""
    conn = open_connection(f"udpin:127.0.0.1:{port}", source_system=253)
    latest: dict = {}
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = conn.recv_match(blocking=True, timeout=1.0)
            if m is None or m.get_type() == "BAD_DATA":
                continue
            assert m.get_srcSystem() == system, m
            latest[m.get_type()] = m
            if done(latest):
                return latest
        raise AssertionError(f"system {system} on {port}: no {what} within {timeout:g} s; last {latest}")
    finally:
        conn.close()


def _auto_armed(latest: dict) -> bool:
    hb = latest.get("HEARTBEAT")
    return (
        hb is not None
        and bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        and hb.custom_mode == FlightMode.AUTO
    )


@pytest.mark.sil
@pytest.mark.slow
def test_fleet_start_arms_and_starts_every_vehicle_and_inject_faults_the_named_one_only(
    tmp_path: Path,
) -> None:
    """`obfn-gcs fleet start --arm` and `fleet --systems 2 inject` against two real vehicles
    (`obfn-sil up --count 2 --lockstep`, real UDP), each seen on its own port: both armed in AUTO
    and on their spiral's loiter item (MISSION_CURRENT); vehicle 2's T-1 off flagged in its
    ESC_INFO, vehicle 1's ESCs all sound; an unknown system id or thruster a clear refusal."""
    targets = tmp_path / "targets.csv"
    targets.write_text("target_x,target_y,target_z\n0.0,2.0,20.0\n0.0,2.0,30.0\n")  # both from (0, 4, 0)
    with _fleet_up(tmp_path) as (shared, base, _):
        ports = {1: base, 2: base + 10}
        _gcs(shared, "fleet", "--count", "2", "upload", str(targets))
        for system in ports:
            _gcs(shared, "--system", str(system), "param", "set", "SYS_FAILURE_EN", "1")
        started = _gcs(shared, "fleet", "--count", "2", "start", "--arm")
        assert sorted(started["vehicles"]) == ["1", "2"]
        assert all(v["result"] == "MAV_RESULT_ACCEPTED" for v in started["vehicles"].values()), started
        for system, port in ports.items():
            seen = _until(
                port,
                system,
                lambda latest: _auto_armed(latest) and getattr(latest.get("MISSION_CURRENT"), "seq", 0) == 3,
                "HEARTBEAT armed in AUTO with MISSION_CURRENT on the loiter (seq 3 of 4)",
            )
            assert seen["MISSION_CURRENT"].total == 4

        code, refused = _gcs_fails(
            shared, "fleet", "--count", "2", "--systems", "9", "inject", "--thruster", "1", "--type", "off"
        )
        assert code != 0 and not refused["ok"] and "systems [9]" in refused["error"], refused
        assert "heard systems [1, 2]" in refused["error"], refused
        code, refused = _gcs_fails(
            shared, "fleet", "--count", "2", "--systems", "2", "inject", "--thruster", "12", "--type", "off"
        )
        assert code != 0 and "thruster must be 1..8" in refused["error"], refused

        injected = _gcs(
            shared, "fleet", "--count", "2", "--systems", "2", "inject", "--thruster", "1", "--type", "off"
        )
        assert list(injected["vehicles"]) == ["2"], injected  # the named vehicle only
        sound = [mavlink.ESC_FAILURE_NONE] * 4  # ESC_INFO: four ESCs each, index 0 (T-1..T-4) and 4
        flagged = _until(
            ports[2],
            2,
            lambda latest: (
                "ESC_INFO" in latest
                and latest["ESC_INFO"].index == 0
                and latest["ESC_INFO"].failure_flags[0] != mavlink.ESC_FAILURE_NONE
            ),
            "ESC_INFO with T-1 flagged",
        )
        assert list(flagged["ESC_INFO"].failure_flags[1:]) == sound[1:]  # its other thrusters sound
        infos: list = []

        def both_groups_twice(latest: dict) -> bool:
            if "ESC_INFO" in latest:
                infos.append(latest.pop("ESC_INFO"))
            return all(sum(m.index == i for m in infos) >= 2 for i in (0, 4))

        # vehicle 1, from the moment vehicle 2's T-1 was flagged: ESC_INFO of all eight ESCs, twice, sound
        _until(ports[1], 1, both_groups_twice, "two ESC_INFO of each group")
        assert all(list(m.failure_flags) == sound for m in infos), [list(m.failure_flags) for m in infos]
        assert _until(ports[1], 1, _auto_armed, "HEARTBEAT armed in AUTO")  # still flying its spiral
