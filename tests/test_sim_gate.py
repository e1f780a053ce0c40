"""The lockstep clock gate (`sil_plant.io.sim_gate`): its protocol between the two ends, and what it
is for: a scenario run over the full SIL (two processes, MAVLink, CAN) is the same, frame for
frame, every time it runs on one seed, whatever the host's speed did to the ground station's
round trips.
"""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np
import pytest

from obfn_protocol.record_log import read_record_log
from sil_plant.io.sim_gate import RELEASED, GateError, PlantGate, RunnerGate
from sil_plant.scenarios.scenario_file import load_suite_scenario, parse_suite_scenario
from sil_plant.scenarios.scenario_runner import format_result, run_scenario


@pytest.fixture
def ends():
    a, b = socket.socketpair()
    runner, plant = RunnerGate(a, rate_hz=400.0), PlantGate(b)
    yield runner, plant
    runner.close()
    plant.close()


def test_the_plant_holds_at_frame_0_until_told_and_then_at_the_frame_named(ends) -> None:
    runner, plant = ends
    assert plant.must_hold(0)
    assert runner.poll() and runner.held == 0 and runner.t == 0.0  # "held 0" came back
    runner.request(runner.frame_at(0.5))  # 0.5 s at 400 Hz: frame 200
    assert not any(plant.must_hold(k) for k in range(1, 200))
    assert not runner.poll()  # not there yet
    assert plant.must_hold(200) and plant.must_hold(200)  # it stays, and says so once
    assert runner.poll() and runner.held == 200 and runner.t == pytest.approx(0.5)
    assert plant.must_hold(200)
    assert runner._lines.read() == []  # held at 200 is said once, however often the plant asks


def test_a_time_between_frames_holds_at_the_next_frame_and_never_behind(ends) -> None:
    runner, _ = ends
    assert runner.frame_at(0.0) == 0
    assert runner.frame_at(1.0) == 400  # exact, despite 1.0 * 400 in floating point
    assert runner.frame_at(1.0001) == 401
    assert runner.frame_at(-3.0) == 0
    runner.held = 10
    with pytest.raises(ValueError, match="behind"):
        runner.request(5)


def test_released_never_holds_again_and_a_closed_runner_releases(ends) -> None:
    runner, plant = ends
    runner.request(RELEASED)
    assert not plant.must_hold(0) and not plant.must_hold(10**6)
    a, b = socket.socketpair()
    lone = PlantGate(b)
    assert lone.must_hold(0)
    a.close()  # the runner went away: the plant runs on
    assert not lone.must_hold(0)
    lone.close()


def test_garbage_on_the_gate_is_a_clear_error(ends) -> None:
    runner, plant = ends
    runner._lines.send("walk 3")
    with pytest.raises(GateError, match="expected 'run K'"):
        plant.update()
    runner._lines.send("run three")
    with pytest.raises(GateError, match="not an integer"):
        plant.update()
    runner._lines.sock.sendall(b"x" * 100)
    with pytest.raises(GateError, match="longer than"):
        plant.update()


SHORT_RUN = Path(__file__).resolve().parent / "data" / "short_spiral_fault.toml"


@pytest.mark.slow
def test_a_lockstep_scenario_run_is_the_same_frame_for_frame_every_time(tmp_path: Path) -> None:
    """Two runs of one scenario (spiral, a fault injected and a parameter set over MAVLink at set
    times) over the full SIL: the plant's truth and the autopilot's commands are bit-identical."""
    sc = load_suite_scenario(SHORT_RUN)
    runs = [run_scenario(sc, tmp_path / f"run{i}") for i in (1, 2)]
    for r in runs:
        assert r.passed, format_result(r)
        assert r.t0 == 0.0  # the mission starts on frame 0: set-up took no simulated time
        assert [c.shown for c in r.checks if c.source == "gcs"] == ["accepted", "accepted"], format_result(r)
    truth = [read_record_log(r.paths.truth)[0] for r in runs]
    logs = [read_record_log(r.paths.autopilot_log)[0] for r in runs]
    n = min(len(truth[0]), len(truth[1]))
    assert n >= 4.0 * 400  # every frame of the 4 s
    assert np.array_equal(truth[0][:n], truth[1][:n])
    m = min(len(logs[0]), len(logs[1]))
    assert np.array_equal(logs[0]["commands"][:m], logs[1]["commands"][:m])
    assert np.array_equal(logs[0]["t"][:m], logs[1]["t"][:m])
    # and the fault landed on its frame: T-1's effectiveness leaves 1 at mission time 1.5 s
    t, eff = truth[0]["t"], truth[0]["effectiveness"][:, 0]
    first = t[np.flatnonzero(eff < 1.0)[0]]
    assert first == pytest.approx(1.5, abs=1.5 / 400)


@pytest.mark.slow
def test_behind_the_gate_emulated_command_timing_is_the_same_run_every_time(tmp_path: Path) -> None:
    """The same short run with emulated real-time timing (sil_plant.io.command_timing: commands heard
    0-2 frames late, 5 % lost): the ground station's actions land on their frames, the truth is
    bit-identical run after run, and the plant's stats (plant_stats.json) count the draws."""
    text = SHORT_RUN.read_text(encoding="utf-8") + (
        "\n[world_merge.plant]\ncommand_delay_ticks = [0, 2]\ndropped_command_rate = 0.05\ntiming_seed = 3\n"
    )
    sc = parse_suite_scenario(text, str(SHORT_RUN), SHORT_RUN.parent)
    assert sc.world.command_timing is not None
    runs = [run_scenario(sc, tmp_path / f"run{i}") for i in (1, 2)]
    for r in runs:
        assert r.t0 == 0.0 and [c.shown for c in r.checks if c.source == "gcs"] == ["accepted", "accepted"]
    truth = [read_record_log(r.paths.truth)[0] for r in runs]
    n = min(len(truth[0]), len(truth[1]))
    assert n >= 4.0 * 400 and np.array_equal(truth[0][:n], truth[1][:n])
    stats = [json.loads(r.paths.plant_stats.read_text())["command_timing"] for r in runs]
    assert stats[0] == stats[1]
    assert stats[0]["received"] >= n - 1 and 0 < stats[0]["dropped"] < 0.1 * stats[0]["received"]
    st = stats[0]
    assert st["applied"] + st["superseded"] + st["dropped"] + st["pending"] == st["received"]
