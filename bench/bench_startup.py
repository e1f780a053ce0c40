"""What each program pays to start (issues 17 and 19): the import of its command-line module, in a
fresh interpreter, byte code already compiled (as after `make`).

Each SIL test and `obfn-sil` run starts obfn-plant and obfn-autopilot (`sil_plant.cli`,
`autopilot.cli`), and every ground tool command starts `ground_tools.cli`, so their imports are
paid at every start, before any loop runs. Each is timed inside its own process, from just before
the import to just after it (interpreter start-up left out): wall time and the process's CPU time,
REPEAT processes each after one that writes any missing byte code; median and least. The host is
shared: the CPU time leaves out what other work took from the core, the wall time does not.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys

from bench.harness import Figure

TITLE = "Start-up: what each program's import costs (issues 17 and 19)"
REPEAT = 7
GROUND_TARGET_S = 0.5  # issue 17: `import ground_tools.cli` takes <= 0.5 s
PROGRAMS = (
    ("ground_tools.cli", "obfn-gcs (every ground tool command)"),
    ("sil_plant.cli", "obfn-plant"),
    ("autopilot.cli", "obfn-autopilot"),
)
_CODE = (
    "import json, time\n"
    "w, c = time.perf_counter(), time.process_time()\n"
    "import {module}\n"
    "print(json.dumps([time.perf_counter() - w, time.process_time() - c]))\n"
)


def _import_cost(module: str) -> tuple[list[float], list[float]]:
    """REPEAT timed imports after one untimed one, which writes the byte code of any module that
    has none (as `make test` does; PYTHONDONTWRITEBYTECODE=1 would leave every import compiling)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    walls, cpus = [], []
    for k in range(REPEAT + 1):
        out = subprocess.run(
            [sys.executable, "-c", _CODE.format(module=module)],
            capture_output=True,
            text=True,
            timeout=120,
            check=True,
            env=env,
        )
        if k == 0:
            continue
        wall, cpu = json.loads(out.stdout.strip().splitlines()[-1])
        walls.append(wall)
        cpus.append(cpu)
    return walls, cpus


def run() -> list[Figure]:
    load = os.getloadavg()[0]
    figs: list[Figure] = []
    for module, who in PROGRAMS:
        walls, cpus = _import_cost(module)
        wall = statistics.median(walls)
        target = GROUND_TARGET_S if module == "ground_tools.cli" else None
        figs.append(
            Figure(
                f"import {module}: wall",
                wall,
                "s",
                f"<= {GROUND_TARGET_S} s" if target is not None else "",
                None if target is None else wall <= target,
                f"{who}: median of {REPEAT} fresh processes, least {min(walls):.3f} s; 1-min load {load:.2f} before",
            )
        )
        figs.append(
            Figure(
                f"import {module}: CPU",
                statistics.median(cpus),
                "s",
                meaning=f"the same imports' process CPU time, median (least {min(cpus):.3f} s)",
            )
        )
    return figs
