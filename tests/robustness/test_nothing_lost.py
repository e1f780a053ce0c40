"""Nothing lost on kill -9: a real child process writing each log is SIGKILLed mid-run, and what it
had written is on disk and readable, at most the last flush interval missing. Parameters and
missions are written atomically: a crash mid-write leaves the old or the new file, never a torn one.

Flush intervals: the CAN log writes each frame through (line-buffered text); the autopilot's tick
log hands over one block of `block_rows` rows at a time; the ground station's tlog (ground_tools)
is a buffered binary file flushed every `flush_interval_s` (1 s) by a thread of its own, so it
loses at most what its buffer held (io.DEFAULT_BUFFER_SIZE bytes) and nothing older than the last
interval (that bound: tests/test_gcs_tlog.py, a recorder killed after a quiet interval).
"""

from __future__ import annotations

import pytest

from autopilot.mavlink import storage
from autopilot.mavlink.server import MavlinkConfig, MavlinkServer
from autopilot.params_store import ParamStore
from obfn_protocol.mission import to_wpl
from testkit.mavlink_harness import StandInVehicle
from testkit.robustness.procs import mission_versions, param_versions
from testkit.robustness.runs import (
    BLOCK_ROWS,
    TLOG_BUFFER,
    can_log_kill,
    record_log_kill,
    rewrite_kill,
    stalled_rename_kill,
    tlog_kill,
)


def test_the_autopilot_log_keeps_all_but_the_block_being_filled(tmp_path):
    kept = record_log_kill(tmp_path)
    assert kept.in_order  # whole rows, in order, readable
    assert kept.on_disk % BLOCK_ROWS == 0 and 0 <= kept.lost < BLOCK_ROWS, kept


def test_the_can_log_keeps_every_frame_its_writer_handled(tmp_path):
    kept = can_log_kill(tmp_path)
    assert kept.written >= 1000 and kept.lost <= 0 and kept.in_order, kept  # can.LogReader read every line


def test_the_tlog_is_readable_and_loses_at_most_its_buffer(tmp_path):
    kept = tlog_kill(tmp_path)
    assert kept.written >= 3000 and kept.in_order
    assert kept.bytes_written - kept.bytes_on_disk <= TLOG_BUFFER, kept
    assert kept.lost <= TLOG_BUFFER // 20, kept  # every frame is 20 bytes or more


@pytest.mark.parametrize("kill_after", [1, 7, 23])
def test_a_kill_during_rewrites_leaves_the_old_or_the_new_file(tmp_path, kill_after):
    assert rewrite_kill(tmp_path, kill_after)


def test_a_crash_between_write_and_rename_leaves_the_old_file(tmp_path):
    old_params, old_mission = "PPA_K2 2.5\n", to_wpl(mission_versions()[1])
    (tmp_path / "vehicle.parm").write_text(old_params)
    (tmp_path / "mission.waypoints").write_text(old_mission)
    stalled_rename_kill(tmp_path)
    assert (tmp_path / "vehicle.parm").read_text() == old_params
    leftovers = [p.name for p in tmp_path.iterdir() if p.name.startswith(".vehicle.parm.tmp")]
    assert len(leftovers) == 1 and (tmp_path / leftovers[0]).read_text() in param_versions()  # whole, unused
    store = ParamStore()
    store.load_file(tmp_path / "vehicle.parm")
    assert store.raw(store.index_of("PPA_K2")) == 2.5


def test_a_failed_rename_keeps_the_old_file_and_says_so(tmp_path, monkeypatch):
    """The vehicle saving a parameter and a mission when the rename fails (a full or read-only
    directory): the old files stay, no temporary file is left, the error reaches the requester."""
    params, mission = tmp_path / "vehicle.parm", tmp_path / "mission.waypoints"
    params.write_text("PPA_K2 2.5\n")
    mission.write_text(to_wpl(mission_versions()[0]))
    old_params, old_mission = params.read_text(), mission.read_text()
    server = MavlinkServer(StandInVehicle(), MavlinkConfig(links=(), param_file=params, mission_file=mission))
    try:

        def refuse(src, dst):
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(storage.os, "replace", refuse)
        server.params.set("PPA_K2", 3.0)
        errors: list[BaseException | None] = []
        server.save_params(errors.append)
        server._commit_mission(mission_versions()[1])
        assert server.writer.flush(10.0)
        assert len(errors) == 1 and isinstance(errors[0], OSError)
        assert params.read_text() == old_params and mission.read_text() == old_mission
        assert sorted(p.name for p in tmp_path.iterdir()) == ["mission.waypoints", "vehicle.parm"]
        monkeypatch.undo()
        server.save_params()
        assert server.writer.flush(10.0)
        assert "PPA_K2           3" in params.read_text()  # and the next save goes through
    finally:
        server.close()
