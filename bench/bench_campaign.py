"""The paper's campaign wall time (issues 3, 16): three cases x the four controllers of issue 3
(PPATC, PPATC-paper, ATC, PID), 60 s each, 400 Hz, the ideal loop, against issue 3's target; and
the PPATC rows in the realistic loop, judged on the yardstick. (`obfn-sil paper` now flies seven
rows a case: PID-matched and the two ablations too; they are not part of the timed target.)"""

from __future__ import annotations

import time

from autopilot.control import ControllerKind
from bench.harness import Figure
from sil_plant.experiments.campaign import LOOPS, PaperCase, RunSpec, fly_many

TITLE = "Paper campaign wall time (issues 3, 16)"
WORKERS = 2


def run() -> list[Figure]:
    labels = tuple(k.value for k in ControllerKind)  # issue 3's campaign: the four controllers
    specs = [RunSpec.for_label(label, case) for case in PaperCase for label in labels]
    t0 = time.perf_counter()
    flights = fly_many(specs, workers=WORKERS)
    wall = time.perf_counter() - t0
    ticks = sum(f.record.t.shape[0] for f in flights)
    simulated = sum(float(f.record.t[-1]) for f in flights)
    realistic = LOOPS["realistic"]
    real = fly_many(
        [
            RunSpec.for_label("PPATC", case, lag_s=realistic.lag_s, delay_ticks=realistic.delay_ticks)
            for case in PaperCase
        ],
        workers=WORKERS,
    )
    ideal_ppatc = [f for f in flights if f.spec.label == "PPATC"]
    return [
        Figure(
            "campaign wall time",
            wall,
            "s",
            "<= 180 s",
            wall <= 180.0,
            f"{len(specs)} closed-loop runs (3 cases x {len(labels)} rows: "
            f"{', '.join(labels)}) of 60 s simulated at 400 Hz, ideal loop, "
            f"{WORKERS} worker processes, no sweeps",
        ),
        Figure(
            "in-process loop speed",
            ticks / wall,
            "ticks/s",
            "",
            None,
            "controller + allocator + plant ticks per wall second, both workers together",
        ),
        Figure(
            "speed-up over real time",
            simulated / wall,
            "x",
            "",
            None,
            "simulated seconds per wall second, both workers together",
        ),
        Figure(
            "PPATC violations, ideal loop",
            sum(f.verdict.violations for f in ideal_ppatc),
            "samples x DOF",
            "0",
            all(f.verdict.held for f in ideal_ppatc),
            "abrupt + incipient + low-gain, declared funnel rho_inf 3.5 mm, re-arms included",
        ),
        Figure(
            "PPATC violations, realistic loop",
            sum(f.verdict.violations for f in real),
            "samples x DOF",
            "0",
            all(f.verdict.held for f in real),
            "same, with the plant's 50 ms thruster lag and one tick of state delay",
        ),
    ]
