"""A real third-party ground station (issue 6): MAVProxy from PyPI, driven through its stdin against
the real `obfn-autopilot` process (`tests/interop_support.py`), loads a mission file and sets an
integer and a real parameter; this test's own pymavlink link then reads back what the vehicle
holds, and the files it keeps once stopped.

MAVProxy is a console: each command is written only once MAVProxy has printed that it is ready for
it ("Detected vehicle", "Received N parameters", the mission ACK), with a time-out on each, never
a sleep. (`--cmd` runs before the vehicle is detected, and the upload then times out.)

Local missions need `set wp_use_mission_int 0`: MAVProxy's MISSION_ITEM_INT scales x and y by 1e7
for every command with a location (it assumes a global frame), where the MAVLink spec's
MAV_FRAME_LOCAL_NED, which this vehicle uses, is metres × 1e4, so the 4 m of the spiral's first
waypoint would arrive as 4000 m. With the setting MAVProxy sends MISSION_ITEM in metres, which the
vehicle converts exactly.
"""

from __future__ import annotations

import queue
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

from interop_support import (
    START_TIMEOUT_S,
    STEP_TIMEOUT_S,
    download_mission,
    read_param,
    real_autopilot,
    wait_param_value,
)

from autopilot.guidance.mission import paper_spiral_items
from autopilot.params_store import ParamStore
from obfn_protocol import params as P
from obfn_protocol.mission import from_wpl, to_wpl

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")


class Console:
    """A program's merged stdout read line by line on a thread; `expect` waits for a pattern."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.proc = subprocess.Popen(
            args,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            cwd=cwd,
        )
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.transcript: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def send(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.transcript.append(f">>> {command}")
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, pattern: str, timeout_s: float = STEP_TIMEOUT_S) -> re.Match[str]:
        """The first line from now on that matches; AssertionError with the transcript otherwise."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                break
            if line is None:
                raise AssertionError(
                    f"MAVProxy exited waiting for {pattern!r}:\n" + "\n".join(self.transcript)
                )
            self.transcript.append(line)
            if (m := regex.search(line)) is not None:
                return m
        raise AssertionError(f"no {pattern!r} within {timeout_s} s:\n" + "\n".join(self.transcript))

    def close(self) -> None:
        """End of input: MAVProxy's console stops on EOF."""
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=15.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def test_mavproxy_loads_a_mission_file_and_sets_parameters_on_the_real_autopilot(tmp_path: Path) -> None:
    mission_file = tmp_path / "spiral.waypoints"
    mission_file.write_text(to_wpl(paper_spiral_items()))  # the paper's spiral: local NED, y = 4 m and 2 m
    wanted = from_wpl(mission_file.read_text())
    defaults = ParamStore()
    assert defaults.get(P.SYS_FAILURE_EN) == 0 and defaults.get(P.FS_GCS_TIMEOUT) == 5.0
    with real_autopilot(tmp_path) as vehicle:
        mavproxy = Console(
            [
                sys.executable,
                str(MAVPROXY),
                "--master",
                f"udpin:127.0.0.1:{vehicle.client_port}",
                "--mav20",
                "--default-modules",
                "wp,param",
                "--state-basedir",
                str(tmp_path / "mavproxy"),
            ],
            tmp_path,
        )
        try:
            mavproxy.expect(r"Detected vehicle 1:1", START_TIMEOUT_S)
            n_params = int(mavproxy.expect(r"Received (\d+) parameters").group(1))  # its fetch on connecting
            assert n_params == len(defaults)
            mavproxy.send("set wp_use_mission_int 0")  # see the module docstring
            mavproxy.send(f"wp load {mission_file}")
            assert int(mavproxy.expect(r"Loaded (\d+) waypoints from").group(1)) == len(wanted)
            assert int(mavproxy.expect(r"Sent all (\d+) waypoints").group(1)) == len(wanted)
            mavproxy.expect(r"MISSION_ACK: TYPE_MISSION: ACCEPTED")
            for name, value in (("SYS_FAILURE_EN", 1.0), ("FS_GCS_TIMEOUT", 7.5)):  # an integer and a real
                mavproxy.send(f"param set {name} {value:g}")  # queued, sent from MAVProxy's idle task
                assert wait_param_value(vehicle.station, name) == value  # a set's answer goes to every link
                mavproxy.send(f"param fetch {name}")  # and MAVProxy reads the new value as it was meant
                assert float(mavproxy.expect(rf"{name} = (\S+)$").group(1)) == value
        finally:
            mavproxy.close()

        held = download_mission(vehicle.station)
        assert len(held) == len(wanted) and all(a.same_as(b) for a, b in zip(held, wanted)), (held, wanted)
        assert read_param(vehicle.station, "SYS_FAILURE_EN") == 1.0
        assert read_param(vehicle.station, "FS_GCS_TIMEOUT") == 7.5
        vehicle.stop()
    kept = ParamStore()
    kept.load_file(vehicle.param_file)
    assert kept.get(P.SYS_FAILURE_EN) == 1 and kept.get(P.FS_GCS_TIMEOUT) == 7.5
    stored = from_wpl(vehicle.mission_file.read_text())
    assert len(stored) == len(wanted) and all(a.same_as(b) for a, b in zip(stored, wanted))
