"""Parameter, mission and key files: fuzzed and hostile ones are refused whole with a clear
ValueError naming the file and line, and what was loaded stays; good ones load valid."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autopilot.mavlink.links import LinkSpec
from autopilot.mavlink.server import MavlinkConfig, MavlinkServer
from autopilot.params_store import ParamStore
from obfn_protocol.mission import MAX_MISSION_ITEMS, WPL_HEADER
from obfn_protocol.params import ParamFileError
from obfn_protocol.signing import read_key_file
from testkit.mavlink_harness import Gcs, StandInVehicle, mavlink
from testkit.robustness.inputs import mission_text, param_text
from testkit.robustness.targets import check_mission_text, check_param_text

from .fuzzing import SEEDS, ci_settings

CI = ci_settings(300)


@CI
@given(SEEDS)
def test_fuzzed_parameter_files_load_whole_or_not_at_all(rng):
    check_param_text(param_text(rng))


@CI
@given(SEEDS)
def test_fuzzed_mission_files_load_valid_or_are_refused(rng):
    check_mission_text(mission_text(rng))


@settings(CI, max_examples=200)
@given(st.text(max_size=300))
def test_any_text_as_a_parameter_or_mission_file(text):
    check_param_text(text)
    check_mission_text(text)
    check_mission_text(WPL_HEADER + "\n" + text)


def test_the_fuzzed_files_are_not_all_refused():
    rng = random.Random(1)
    params = [check_param_text(param_text(rng)) for _ in range(300)]
    missions = [check_mission_text(mission_text(rng)) for _ in range(300)]
    # enough of each kind load for the accept path to be exercised: 19 of 300 parameter files with
    # the table's 34 parameters (two new integer ones, more values out of their range), so > 10
    assert 10 < sum(params) < 290 and 20 < sum(missions) < 280


def _wpl(*rows: str) -> str:
    return "\n".join((WPL_HEADER,) + rows) + "\n"


GOOD_ROW = "0\t0\t1\t16\t0\t1\t0\tnan\t1.5\t-2.0\t3.0\t1"
HOSTILE_MISSIONS = [
    ("no header", "0\t0\t1\t16\t0\t1\t0\tnan\t1\t2\t3\t1\n", "not a mission file"),
    (
        "too many items",
        _wpl(*[GOOD_ROW.replace("0\t", f"{k}\t", 1) for k in range(MAX_MISSION_ITEMS + 1)]),
        f"more than the {MAX_MISSION_ITEMS}",
    ),
    ("NaN position", _wpl("0\t0\t1\t16\t0\t1\t0\tnan\tnan\t2\t3\t1"), "x and y must be finite"),
    ("infinite depth", _wpl("0\t0\t1\t16\t0\t1\t0\tnan\t1\t2\tinf\t1"), "INVALID_PARAM7"),
    (
        "a position too far to hold",
        _wpl("0\t0\t1\t16\t0\t1\t0\tnan\t1e308\t2\t3\t1"),
        "line 2: x and y must be finite",
    ),
    ("a word for a number", _wpl("0\t0\t1\t16\t0\t1\t0\tnan\tnorth\t2\t3\t1"), "not a number"),
    ("a float for the command", _wpl("0\t0\t1\t16.5\t0\t1\t0\tnan\t1\t2\t3\t1"), "not a number"),
    ("eleven columns", _wpl("0\t0\t1\t16\t0\t1\t0\tnan\t1\t2\t3"), "expected 12 columns"),
    ("sequence gap", _wpl(GOOD_ROW, GOOD_ROW.replace("0\t", "2\t", 1)), "item number 2, expected 1"),
    ("unsupported command", _wpl("0\t0\t1\t183\t0\t1\t0\tnan\t1\t2\t3\t1"), "MAV_MISSION_UNSUPPORTED"),
]


@pytest.mark.parametrize(("what", "text", "why"), HOSTILE_MISSIONS, ids=[h[0] for h in HOSTILE_MISSIONS])
def test_hostile_mission_files_are_refused_with_a_clear_error(what, text, why, tmp_path):
    from obfn_protocol.mission import from_wpl

    with pytest.raises(ValueError, match=why) as refused:
        from_wpl(text, "dive.waypoints")
    assert str(refused.value).startswith("dive.waypoints")


HOSTILE_PARAMS = [
    ("NaN", "PPA_K2 nan\n", "line 2: PPA_K2: nan is not a finite number"),
    ("infinity", "# x\nPPA_K2 1e999\n", "line 3: PPA_K2: inf is not a finite number"),
    ("out of range", "FS_GCS_TIMEOUT 1e30\n", "outside"),
    ("a fraction for an integer", "LOOP_RATE_HZ 400.5\n", "not an integer"),
    ("a word for a number", "PPA_K2 high\n", "'high' is not a number"),
    ("three columns", "PPA_K2 1 2\n", "expected 'NAME VALUE'"),
    ("a huge file, bad at the end", "PPA_K2 1.5\n" * 100_000 + "PPA_K2 x\n", "line 100002"),
]


@pytest.mark.parametrize(("what", "text", "why"), HOSTILE_PARAMS, ids=[h[0] for h in HOSTILE_PARAMS])
def test_hostile_parameter_files_are_refused_whole(what, text, why, tmp_path):
    path = tmp_path / "vehicle.parm"
    path.write_text("PPA_K2 2.5\n" + text)  # a good line first: it must not be applied either
    store = ParamStore()
    before = [store.raw(i) for i in range(len(store))]
    with pytest.raises(ParamFileError, match=why):
        store.load_file(path)
    assert [store.raw(i) for i in range(len(store))] == before


def test_a_binary_parameter_file_is_refused(tmp_path):
    path = tmp_path / "vehicle.parm"
    path.write_bytes(b"PPA_K2 1\n\xff\xfe\x00garbage")
    with pytest.raises(ParamFileError, match="not an ASCII parameter file"):
        ParamStore().load_file(path)


@pytest.mark.parametrize(
    ("content", "why"),
    [
        (b"", "0 bytes"),
        (b"zz" * 32, "not hexadecimal"),
        (b"00" * 31, "31 bytes"),
        (b"\xff" * 64, "not hexadecimal"),
        (b"ab" * 10_000, "10000 bytes"),
    ],
)
def test_hostile_key_files_stop_the_vehicle_from_starting(content, why, tmp_path):
    path = tmp_path / "signing.key"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=why):
        read_key_file(path)
    with pytest.raises(ValueError, match=why):
        MavlinkServer(StandInVehicle(), MavlinkConfig(links=(), key_file=path))


def test_at_start_hostile_files_leave_defaults_and_no_mission_and_say_so(tmp_path):
    params, mission = tmp_path / "vehicle.parm", tmp_path / "mission.waypoints"
    params.write_text("PPA_K2 2.5\nSYS_FAILURE_EN nan\n")
    mission.write_bytes(WPL_HEADER.encode() + b"\n0\t0\t1\t16\t0\t1\t0\tnan\t1e308\t2\t3\t1\n")
    gcs = Gcs("udpin:127.0.0.1:0")
    server = MavlinkServer(
        StandInVehicle(),
        MavlinkConfig(
            links=(LinkSpec.parse(f"udpout:127.0.0.1:{gcs.port}"),), param_file=params, mission_file=mission
        ),
    )
    try:
        store = ParamStore()
        assert [server.params.raw(i) for i in range(len(store))] == [store.raw(i) for i in range(len(store))]
        assert server.mission == ()
        server.poll(0.0)
        texts = []
        while (m := gcs.recv()) is not None:
            if m.get_msgId() == mavlink.MAVLINK_MSG_ID_STATUSTEXT:
                texts.append(m.text)
        assert any("Parameter file refused" in t for t in texts) and any(
            "Mission file refused" in t for t in texts
        )
    finally:
        server.close()
        gcs.close()
