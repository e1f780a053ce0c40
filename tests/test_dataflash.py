"""The onboard logs as ArduPilot DataFlash `.bin` files (issue 20), read back with pymavlink's own
reader (DFReader) and its own tool (mavlogdump.py), not with this project's code."""

from __future__ import annotations

import io
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from pymavlink.DFReader import DFReader_binary

from autopilot.app import LOG_DTYPE
from autopilot.loop import open_log
from obfn_protocol.dataflash import (
    AUTOPILOT_MESSAGES,
    TRUTH_MESSAGES,
    DataFlashLog,
    read_messages,
    read_record,
)
from obfn_protocol.record_log import read_record_log
from obfn_protocol.thrusters import command_to_pwm
from sil_plant.cli import TRUTH_DTYPE

MAVLOGDUMP = Path(sys.executable).with_name("mavlogdump.py")


def _fill(r: np.void, k: int, rate_hz: float, rng: np.random.Generator) -> None:
    """Row k of a synthetic flight: every field of LOG_DTYPE gets a value of its own."""
    for name in LOG_DTYPE.names:
        dt = LOG_DTYPE.fields[name][0]
        shape = dt.shape or ()
        base = dt.base
        if base.kind == "f":
            r[name] = rng.normal(size=shape) if shape else rng.normal()
        else:
            r[name] = rng.integers(0, 100, size=shape) if shape else int(rng.integers(0, 100))
    r["t"] = k / rate_hz
    r["clock_offset"] = 0.0  # lockstep: one clock
    r["commands"] = rng.uniform(-1.2, 1.2, 8)  # some beyond the PWM range: clipped
    r["commands"][7] = math.nan  # no finite command: PWM 0, as SERVO_OUTPUT_RAW


@pytest.mark.parametrize("suffix", [".bin", ".log"])
def test_columns_fill_the_same_rows_as_row(tmp_path: Path, suffix: str) -> None:
    """`columns()` (the tick's cheaper way to fill a row) writes the file `row()` writes, byte for
    byte, across block boundaries and, in a DataFlash log, with event messages between the rows."""
    kwargs = {"start_time": 1.7e9} if suffix == ".bin" else {}
    by_row, by_columns = (
        # a spare block for each of the 6 blocks: a writer thread slowed by a loaded host must not
        # drop a block from one log and not the other (that is the drop test's behaviour, below)
        open_log(
            tmp_path / f"{name}{suffix}",
            LOG_DTYPE,
            AUTOPILOT_MESSAGES,
            block_rows=4,
            spare_blocks=8,
            **kwargs,
        )
        for name in ("row", "columns")
    )
    rng = np.random.default_rng(21)
    staged = np.zeros(1, LOG_DTYPE)[0]
    for k in range(23):
        _fill(staged, k, 400.0, rng)
        r = by_row.row()
        c, i = by_columns.columns()
        for name in LOG_DTYPE.names:
            r[name] = staged[name]
            c[name][i] = staged[name]
        if suffix == ".bin" and k % 5 == 0:
            for log in (by_row, by_columns):
                log.event("MODE", k / 400.0, 3, 3, 0)
    by_row.close()
    by_columns.close()
    assert (tmp_path / f"row{suffix}").read_bytes() == (tmp_path / f"columns{suffix}").read_bytes()
    assert len(read_record_log(tmp_path / f"columns{suffix}")[0]) == 23


def _flight(path: Path, ticks: int, rate_hz: float = 400.0, block_rows: int = 400) -> np.ndarray:
    rng = np.random.default_rng(20)
    spare = ticks // block_rows + 1  # never drops on a loaded host: every row is asserted below
    log = DataFlashLog(
        path,
        LOG_DTYPE,
        AUTOPILOT_MESSAGES,
        block_rows=block_rows,
        meta={"rate_hz": rate_hz},
        spare_blocks=spare,
    )
    rows = np.zeros(ticks, LOG_DTYPE)
    for k in range(ticks):
        r = log.row()
        _fill(r, k, rate_hz, rng)
        rows[k] = r
        if k == ticks // 2:
            log.event("MODE", r["t"], 3, 3, 0)
            log.event("MSG", r["t"], "Mission: item 2 reached")
            log.event("ERR", r["t"], 2, 1)
            log.event("FEV", r["t"], 5, 7, 0b101)
        if k % 40 == 0:
            for esc in range(8):
                log.event("ESC", r["t"], esc, 1000.0 + esc, 20.0, 2.5, 18.0, 0)
    log.close()
    assert log.error is None and log.dropped == 0
    return rows


def test_a_log_read_back_with_dfreader_gives_the_values_written(tmp_path: Path) -> None:
    path = tmp_path / "autopilot.bin"
    rows = _flight(path, 1000)
    df = DFReader_binary(str(path))
    assert {m.name for m in AUTOPILOT_MESSAGES} <= set(df.name_to_id)
    est = [df.recv_match(type="EST") for _ in range(3)][-1]  # row 2
    assert est.TimeUS == round(rows["t"][2] * 1e6)
    assert [est.N, est.E, est.D, est.Roll, est.Pitch, est.Yaw] == list(rows["eta"][2])
    assert [est.VN, est.VE, est.VD, est.RollR, est.PitchR, est.YawR] == list(rows["eta_dot"][2])
    df._rewind()
    att = df.recv_match(type="ATT")  # degrees, as ArduPilot's ATT
    assert att.Roll == pytest.approx(math.degrees(rows["eta"][0, 3]), rel=1e-6)
    assert att.DesYaw == pytest.approx(math.degrees(rows["eta_d"][0, 5]), rel=1e-6)
    df._rewind()
    rcou = df.recv_match(type="RCOU")
    assert [getattr(rcou, f"C{k}") for k in range(1, 9)] == [command_to_pwm(u) for u in rows["commands"][0]]
    df._rewind()
    fnl = [df.recv_match(type="FNL") for _ in range(6)]  # one per DOF: the instance column I
    assert [m.I for m in fnl] == list(range(6))
    assert [m.E for m in fnl] == list(rows["e"][0]) and [m.Up for m in fnl] == list(rows["upper"][0])
    assert [m.Rearm for m in fnl] == list(rows["rearms"][0])
    df._rewind()
    mode = df.recv_match(type="MODE")
    assert (mode.Mode, mode.TimeUS) == (3, round(rows["t"][500] * 1e6))
    df._rewind()
    assert df.recv_match(type="MSG").Message == "Mission: item 2 reached"
    df._rewind()
    esc = [df.recv_match(type="ESC") for _ in range(8)]
    assert [m.Instance for m in esc] == list(range(8)) and esc[3].RPM == 1003.0
    df._rewind()
    assert df.recv_match(type="PM").NLoop == 400  # loop timing once per block
    df._rewind()
    assert df.recv_match(type="FMTU") is not None and df.formats[df.name_to_id["EST"]].units[1] == "m"

    back, meta = read_record(path)  # the record rows, through DFReader's index: exactly the same
    assert meta == {"rate_hz": 400.0} and back.size == rows.size
    for name in LOG_DTYPE.names:
        assert np.array_equal(back[name], rows[name], equal_nan=True), name
    assert read_record_log(path)[0].size == rows.size  # every consumer's one reader


def test_events_sit_between_the_ticks_they_followed(tmp_path: Path) -> None:
    path = tmp_path / "autopilot.bin"
    _flight(path, 1000)
    df = DFReader_binary(str(path))
    last, order = -1, []
    while (m := df.recv_match(type=["CTRL", "MODE", "ESC"])) is not None:
        assert m.TimeUS >= last
        last = m.TimeUS
        order.append(m.get_type())
    assert order.count("CTRL") == 1000 and order.count("ESC") == 8 * 25
    k = order.index("MODE")
    assert order[:k].count("CTRL") == 501  # after row 500, before row 501


def test_mavlogdump_lists_every_message_type_of_a_60_s_flight(tmp_path: Path) -> None:
    """60 s of flight at 50 Hz (the 400 Hz log's wall time is a bench figure, bench/bench_logs.py)."""
    path = tmp_path / "autopilot.bin"
    _flight(path, 3000, rate_hz=50.0, block_rows=50)
    out = subprocess.run(
        [sys.executable, str(MAVLOGDUMP), "--show-types", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    listed = set(out.stdout.split())
    written = {m.name for m in AUTOPILOT_MESSAGES if m.name != "EV"}  # this flight logs no EV
    assert written | {"FMT", "FMTU", "UNIT", "MULT"} <= listed, written - listed
    assert read_record(path)[0]["t"][-1] == pytest.approx(59.98)


def test_the_truth_record_reads_back_under_its_sim_names(tmp_path: Path) -> None:
    path = tmp_path / "truth.bin"
    rng = np.random.default_rng(3)
    log = DataFlashLog(path, TRUTH_DTYPE, TRUTH_MESSAGES, meta={"scenario": "s", "rate_hz": 400.0})
    rows = np.zeros(900, TRUTH_DTYPE)
    for k in range(rows.size):
        r = log.row()
        for name in TRUTH_DTYPE.names:
            r[name] = rng.normal(size=TRUTH_DTYPE.fields[name][0].shape)
        r["t"] = k / 400
        rows[k] = r
    log.close()
    df = DFReader_binary(str(path))
    sim = df.recv_match(type="SIM")
    assert (0.0, rows["eta"][0, 0], rows["current"][0, 2]) == (sim.T, sim.N, sim.CD)
    back, meta = read_record_log(path)
    assert meta["scenario"] == "s"
    for name in TRUTH_DTYPE.names:
        assert np.array_equal(back[name], rows[name]), name
    assert set(read_messages(path)) >= {"SIM", "SIM2", "STAU", "STHR", "SEFF", "SCMD"}


def test_a_kill_of_the_writer_loses_at_most_the_open_block(tmp_path: Path) -> None:
    path = tmp_path / "killed.bin"
    # the writer process gets the autopilot's row layout as data: importing autopilot.app costs it
    # 2.7 s of CPU, the log writer 0.3 s
    script = textwrap.dedent(f"""
        import os, signal
        import numpy as np
        from obfn_protocol.dataflash import DataFlashLog
        log = DataFlashLog({str(path)!r}, np.dtype({LOG_DTYPE.descr!r}), block_rows=100)
        for k in range(250):
            r = log.row(); r["t"] = k; r["e"] = k
            if k == 150:
                log.event("MSG", k, "half way")
        assert log.wait_written(200, timeout=10.0)
        os.kill(os.getpid(), signal.SIGKILL)  # no close()
    """)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    done = subprocess.run([sys.executable, "-c", script], timeout=60, env=env)
    assert done.returncode == -9
    rows, _ = read_record_log(path)
    assert np.array_equal(rows["t"], np.arange(200)) and np.array_equal(rows["e"][:, 4], np.arange(200))
    with path.open("ab") as f:
        f.write(b"\xa3\x95\x84\x01\x02")  # a message cut short by the kill mid-write
    assert len(read_record(path)[0]) == 200
    df = DFReader_binary(str(path))
    assert df.recv_match(type="MSG").Message == "half way"


def test_the_writer_drops_whole_blocks_rather_than_wait_for_the_disk(tmp_path: Path) -> None:
    log = DataFlashLog(tmp_path / "fast.bin", LOG_DTYPE, block_rows=8, spare_blocks=1)
    for k in range(5000):  # far faster than the writer's encoding: it falls behind
        log.row()["t"] = k
    log.close()
    rows, _ = read_record(tmp_path / "fast.bin")
    assert len(rows) + log.dropped == 5000 and log.dropped % 8 == 0
    assert np.all(np.diff(rows["t"]) > 0)


def _truth(path: Path, log_rows: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(4)
    log = DataFlashLog(path, TRUTH_DTYPE, TRUTH_MESSAGES, meta={"rate_hz": 400.0})
    rows = np.zeros(log_rows.size, TRUTH_DTYPE)
    for k in range(rows.size):
        r = log.row()
        r["t"] = log_rows["t"][k]
        r["eta"] = log_rows["eta_d"][k] + rng.normal(scale=1e-3, size=6)
        rows[k] = r
    log.close()
    return rows


def test_the_merged_log_shows_estimate_truth_and_true_error_in_one_file(tmp_path: Path) -> None:
    from ground_tools import cli

    rows = _flight(tmp_path / "autopilot.bin", 800)
    truth = _truth(tmp_path / "truth.bin", rows)
    out, err = io.StringIO(), io.StringIO()
    merged = tmp_path / "flight.bin"
    args = ["log-merge", str(tmp_path / "autopilot.bin"), str(tmp_path / "truth.bin"), "--out", str(merged)]
    assert cli.main(args, out, err) == 0, err.getvalue()
    df = DFReader_binary(str(merged))
    assert {"EST", "SIM", "TRUE", "FNL", "MODE"} <= set(df.name_to_id)
    true = [df.recv_match(type="TRUE") for _ in range(6 * 11)][-6:]  # tick 10
    e = truth["eta"][10] - rows["eta_d"][10]
    e[3:] = (e[3:] + math.pi) % (2 * math.pi) - math.pi
    assert [m.I for m in true] == list(range(6)) and [m.E for m in true] == pytest.approx(list(e), abs=1e-12)
    msgs = read_messages(merged)
    assert msgs["SIM"].size == msgs["CTRL"].size == 800 and msgs["TRUE"].size == 6 * 800
    assert np.all(np.diff(np.concatenate([msgs[n]["TimeUS"] for n in ("CTRL",)])) > 0)
    figs = tmp_path / "figs"
    args = [
        "plot",
        str(tmp_path / "autopilot.bin"),
        "--truth",
        str(tmp_path / "truth.bin"),
        "--out",
        str(figs),
    ]
    assert cli.main(args, out, err) == 0, err.getvalue()
    assert (figs / "errors.png").is_file() and (figs / "commands.png").is_file()
