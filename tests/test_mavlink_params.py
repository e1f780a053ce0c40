"""Parameter registry, its file, and the MAVLink parameter protocol over UDP."""

from __future__ import annotations

import math
import struct
from dataclasses import astuple

import numpy as np
import pytest

from autopilot.params_store import ParamStore, estimator_params
from obfn_protocol import params as P
from obfn_protocol.params import REGISTRY, ParamFileError
from testkit.mavlink_harness import Bench, mavlink

PARAM_VALUE = mavlink.MAVLINK_MSG_ID_PARAM_VALUE
REAL32 = mavlink.MAV_PARAM_TYPE_REAL32


@pytest.fixture
def bench(tmp_path):
    b = Bench.loopback(param_file=tmp_path / "obfn.parm")
    yield b
    b.close()


def value_of(bench, g, name):
    return bench.expect(g, PARAM_VALUE, lambda m: m.param_id == name)


def test_registry_is_consistent_and_integers_exact_as_real32():
    assert all(len(d.name) <= 16 for d in REGISTRY)
    store = ParamStore()
    for d in REGISTRY:
        if d.type is int:
            for v in (d.minimum, d.default, d.maximum):
                # what a C-cast client (pymavlink, MAVProxy) and a byte-wise client (MAVSDK) read
                # from a REAL32 PARAM_VALUE is the same float, and it is the integer exactly
                wire = struct.pack("<f", v)
                assert struct.unpack("<f", wire)[0] == v
    assert store.get(P.FI_SEVERITY) == pytest.approx(0.5) and store.get(P.FI_TAU) == 5.0
    assert isinstance(store.get(P.LOOP_RATE_HZ), int) and isinstance(store.get(P.PPA_K2), float)
    with pytest.raises(ValueError, match="16"):
        P.ParamDef("A_NAME_TOO_LONG_X", float, 0.0, 0.0, 1.0, "", "")


def test_list_and_read_by_name_and_index(bench):
    g = bench.gcs[0]
    g.mav.param_request_list_send(1, 1)
    seen = {}
    while len(seen) < len(REGISTRY):
        m = bench.expect(g, PARAM_VALUE)
        assert m.param_count == len(REGISTRY) and m.param_type == REAL32
        seen[m.param_index] = (m.param_id, m.param_value)
    assert [seen[i][0] for i in range(len(REGISTRY))] == [d.name for d in REGISTRY]
    assert seen[REGISTRY.index(P.PPA_RHO_INF)][1] == pytest.approx(0.0035)
    g.mav.param_request_read_send(1, 1, b"FS_GCS_TIMEOUT", -1)
    assert value_of(bench, g, "FS_GCS_TIMEOUT").param_value == 5.0
    index = REGISTRY.index(P.LOOP_RATE_HZ)
    g.mav.param_request_read_send(1, 1, b"", index)
    m = bench.expect(g, PARAM_VALUE)
    assert (m.param_id, m.param_index, m.param_value) == ("LOOP_RATE_HZ", index, 400.0)


def test_set_accepted_saved_and_typed(bench, tmp_path):
    g = bench.gcs[0]
    g.mav.param_set_send(1, 1, b"FS_GCS_ENABLE", 2.0, REAL32)  # pymavlink's C-cast convention
    assert value_of(bench, g, "FS_GCS_ENABLE").param_value == 2.0
    assert bench.server.params.get(P.FS_GCS_ENABLE) == 2
    g.mav.param_set_send(1, 1, b"PPA_K2", 0.3, REAL32)
    assert value_of(bench, g, "PPA_K2").param_value == pytest.approx(0.3)
    assert bench.server.writer.flush()
    text = (tmp_path / "obfn.parm").read_text()
    assert "\nFS_GCS_ENABLE    2\n" in text and "\nPPA_K2           0.3\n" in text


@pytest.mark.parametrize(
    ("name", "value", "ptype", "why"),
    [
        ("FS_GCS_TIMEOUT", 500.0, REAL32, "outside"),
        ("FS_GCS_TIMEOUT", math.nan, REAL32, "not a finite"),
        ("FS_GCS_ENABLE", 1.5, REAL32, "not an integer"),
        ("FS_GCS_ENABLE", 2.0, mavlink.MAV_PARAM_TYPE_INT32, "REAL32"),
    ],
)
def test_refused_set_echoes_old_value_and_says_why(bench, name, value, ptype, why):
    g = bench.gcs[0]
    store = bench.server.params
    old = store.raw(store.index_of(name))
    g.mav.param_set_send(1, 1, name.encode(), value, ptype)
    assert value_of(bench, g, name).param_value == old
    assert store.raw(store.index_of(name)) == old
    text = bench.expect(bench.gcs[0], mavlink.MAVLINK_MSG_ID_STATUSTEXT).text
    assert name in text and why in text


def test_preflight_storage_save_and_load_round_trip(bench, tmp_path):
    g = bench.gcs[0]
    store = bench.server.params
    store.set("PPA_RHO_INF", 0.01)
    store.set("SYS_FAILURE_EN", 1)
    g.command_long(mavlink.MAV_CMD_PREFLIGHT_STORAGE, 1)
    ack = bench.expect(g, mavlink.MAVLINK_MSG_ID_COMMAND_ACK)
    assert ack.result == mavlink.MAV_RESULT_IN_PROGRESS
    ack = bench.expect(g, mavlink.MAVLINK_MSG_ID_COMMAND_ACK)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    store.reset_defaults()
    assert store.get(P.SYS_FAILURE_EN) == 0
    g.command_long(mavlink.MAV_CMD_PREFLIGHT_STORAGE, 0)
    assert bench.expect(g, mavlink.MAVLINK_MSG_ID_COMMAND_ACK).result == mavlink.MAV_RESULT_ACCEPTED
    assert store.get(P.SYS_FAILURE_EN) == 1 and store.get(P.PPA_RHO_INF) == pytest.approx(0.01)
    # and a new autopilot loads the same file at start
    fresh = Bench.loopback(param_file=tmp_path / "obfn.parm")
    try:
        assert [fresh.server.params.raw(i) for i in range(len(REGISTRY))] == [
            store.raw(i) for i in range(len(REGISTRY))
        ]
    finally:
        fresh.close()


def test_file_is_mavproxy_format_and_exact():
    store = ParamStore()
    store.set("PPA_SIGMA", 0.0123)
    store.set("MAV_SYSID", 42)
    text = store.to_text()
    for line in text.splitlines()[1:]:
        name, value = line.split()
        assert store.definition(name) is not None and np.isfinite(float(value))
    other = ParamStore()
    assert other.load_text(text) == []
    assert all(other.raw(i) == store.raw(i) for i in range(len(store)))
    assert other.get(P.MAV_SYSID) == 42


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("PPA_K2 abc\n", "line 1: 'abc' is not a number"),
        ("PPA_K2 0.5\nFS_GCS_ENABLE 7\n", "line 2: FS_GCS_ENABLE: 7 outside"),
        ("PPA_K2 0.5 extra\n", "expected 'NAME VALUE'"),
        ("FI_TAU nan\n", "not a finite number"),
    ],
)
def test_corrupt_file_refused_whole(text, match):
    store = ParamStore()
    before = [store.raw(i) for i in range(len(store))]
    with pytest.raises(ParamFileError, match=match):
        store.load_text(text)
    assert [store.raw(i) for i in range(len(store))] == before
    assert ParamStore().load_text("# comment\nNOT_A_PARAM 1\nPPA_K2 0.5\n") == [
        "<text> line 2: unknown parameter 'NOT_A_PARAM' skipped"
    ]


def test_corrupt_file_at_start_keeps_defaults_and_says_so(tmp_path):
    path = tmp_path / "bad.parm"
    path.write_text("PPA_K2 0.5\nLOOP_RATE_HZ fast\n")
    b = Bench.loopback(param_file=path)
    try:
        assert b.server.params.get(P.PPA_K2) == pytest.approx(0.6)  # not even the good line applied
        text = b.expect(b.gcs[0], mavlink.MAVLINK_MSG_ID_STATUSTEXT).text
        assert text.startswith("Parameter file refused")
    finally:
        b.close()


def test_estimator_parameters_default_to_the_suite_tuning_and_a_file_reaches_the_filter():
    """EKF_* defaults are the filter's default-suite tuning (one source), and a loaded file's values
    are what the autopilot builds its navigation filter with (autopilot.cli reads them at start)."""
    from autopilot.estimation import DEFAULT_SUITE_ESTIMATOR

    store = ParamStore()
    as_real32 = [float(np.float32(v)) for v in astuple(DEFAULT_SUITE_ESTIMATOR)]  # what the wire can hold
    assert astuple(estimator_params(store)) == pytest.approx(as_real32, rel=1e-7)
    assert store.load_text("EKF_DVL_NOISE 0.02\nEKF_USBL_NOISE 0.3\nEKF_GATE_P 0.999\n") == []
    got = estimator_params(store)
    assert (got.dvl_noise_m_s, got.usbl_sigma_base_m) == pytest.approx((0.02, 0.3))
    assert got.gate_probability == pytest.approx(0.999)
    assert got.direct_max_lag_s == DEFAULT_SUITE_ESTIMATOR.direct_max_lag_s  # the rest of the tuning kept


def test_a_gain_set_in_flight_says_it_applies_after_restart(bench):
    """Gains and estimator noise are read at start: the vehicle says so instead of silently storing."""
    g = bench.gcs[0]
    g.mav.param_set_send(1, 1, b"PPA_K2", 0.3, REAL32)
    assert value_of(bench, g, "PPA_K2").param_value == pytest.approx(0.3)
    text = bench.expect(g, mavlink.MAVLINK_MSG_ID_STATUSTEXT).text
    assert text == "PPA_K2 = 0.3 takes effect after restart"
