"""The onboard DataFlash logs (issue 20): a 60 s flight's log with the field's standard reader.

* Lockstep SIL, the paper's abrupt case (scenarios/suite/paper_abrupt.toml) flown to 60 s at
  400 Hz: the autopilot's `autopilot.bin` and the plant's `truth.bin`.
* Open: `pymavlink.DFReader.DFReader_binary(path)` (what MAVExplorer and mavlogdump.py do first).
  Target ≤ 2 s.
* Every message type listed by mavlogdump.py --show-types (it parses every message: its wall time
  is the standard tool's own speed, reported, no target).
* The whole record as numpy (`obfn_protocol.dataflash.read_record`: DFReader's index, one gather
  per type), and the writer's cost: encoding one block of 400 ticks in the writer thread, per tick
  (the loop itself fills the same row as before: nothing packed per tick).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from bench.harness import Figure

TITLE = "Onboard DataFlash logs with the standard reader (issue 20)"
ROOT = Path(__file__).resolve().parents[1]
FLIGHT_S = 60.0


def _fly(out: Path):
    from sil_plant.scenarios.scenario_file import load_suite_scenario
    from sil_plant.scenarios.scenario_runner import run_scenario
    from sil_plant.sil_launch import TimingMode

    sc = load_suite_scenario(ROOT / "scenarios" / "suite" / "paper_abrupt.toml")
    sc = replace(sc, run=replace(sc.run, duration_s=FLIGHT_S), expectations=())
    return run_scenario(sc, out / sc.name, TimingMode.LOCKSTEP)


def _timed(fn, repeat: int = 3) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run() -> list[Figure]:
    import numpy as np
    from pymavlink.DFReader import DFReader_binary

    from autopilot.app import LOG_DTYPE
    from obfn_protocol.dataflash import AUTOPILOT_MESSAGES, _Encoder, read_record

    with tempfile.TemporaryDirectory() as tmp:
        r = _fly(Path(tmp))
        log, truth = r.paths.autopilot_log, r.paths.truth
        size = log.stat().st_size / 1e6
        rows = read_record(log)[0]
        flown = float(rows["t"][-1] - rows["t"][0])
        open_s = _timed(lambda: DFReader_binary(str(log)))
        read_s = _timed(lambda: read_record(log))
        t0 = time.perf_counter()
        dump = subprocess.run(
            [str(Path(sys.executable).with_name("mavlogdump.py")), "--show-types", str(log)],
            capture_output=True,
            text=True,
            check=True,
        )
        dump_s = time.perf_counter() - t0
        listed = set(dump.stdout.split())
        logged = {m.name for m in AUTOPILOT_MESSAGES} - {"EV", "ERR", "FEV"}  # events: what happened
        missing = sorted(logged - listed)
        truth_open_s = _timed(lambda: DFReader_binary(str(truth)))
        truth_mb = truth.stat().st_size / 1e6
    enc = _Encoder(AUTOPILOT_MESSAGES, 400.0)
    block = np.zeros(400, LOG_DTYPE)
    block["t"] = np.arange(400) / 400
    encode_s = _timed(lambda: enc.encode(block).tobytes(), repeat=10)
    return [
        Figure(
            "60 s flight's autopilot.bin: DFReader_binary open",
            open_s,
            "s",
            "<= 2 s",
            open_s <= 2.0,
            f"{flown:.0f} s flown at 400 Hz, {rows.size} ticks, {size:.1f} MB; best of 3",
        ),
        Figure(
            "truth.bin: DFReader_binary open",
            truth_open_s,
            "s",
            "<= 2 s",
            truth_open_s <= 2.0,
            f"the plant's truth of every frame (SIM, SIM2, STAU, STHR, SEFF, SCMD), {truth_mb:.1f} MB",
        ),
        Figure(
            "mavlogdump.py --show-types lists every message type",
            float(len(missing)),
            "types missing",
            "= 0",
            not missing,
            f"{len(listed)} types listed ({' '.join(sorted(listed))}); missing {missing}; "
            f"mavlogdump's own full parse took {dump_s:.1f} s",
        ),
        Figure(
            "mavlogdump.py --show-types wall time", dump_s, "s", "", None, "every message parsed by pymavlink"
        ),
        Figure(
            "read_record (DFReader index → numpy rows)",
            read_s,
            "s",
            "",
            None,
            "the whole 60 s record; best of 3",
        ),
        Figure(
            "writer: encoding per tick (writer thread)",
            encode_s / 400 * 1e6,
            "µs",
            "",
            None,
            "one 400-tick block to DataFlash bytes, vectorised; the loop's own cost is the row fill, as before",
        ),
    ]
