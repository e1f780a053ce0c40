"""`obfn-gcs mavlogdump ARGS...`: pymavlink's own `mavlogdump.py`, reading with the OBFN dialect.

pymavlink's `mavlogdump.py --dialect NAME` hands NAME to `mavutil.set_dialect`, which only knows
the dialects inside pymavlink's package (`pymavlink.dialects.v20.NAME`). The ways to make it see
another dialect by name all change pymavlink's package for every program: generating or copying
obfn.py into site-packages, or a `sys.modules["pymavlink.dialects.v20.obfn"]` alias. This wrapper
instead runs the unmodified script in this process, with `mavutil`'s dialect selection taught one
more name: `set_dialect("obfn")` makes `obfn_protocol.dialect.obfn` mavutil's current dialect
module, exactly what `set_dialect` does for its own names, and any other name goes to pymavlink's
`set_dialect` unchanged. `--dialect obfn` is the default here (pymavlink's is ardupilotmega), so

    obfn-gcs mavlogdump --types ESC_INFO,ESC_STATUS,FUNNEL run.tlog

prints those messages by name with their fields. Only this short-lived process is affected;
nothing on disk changes. MAVProxy has the same `--dialect` limit; its `--dialect common` still
reads the project's common messages (HEARTBEAT, parameters, missions, commands).
"""

from __future__ import annotations

import runpy
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

DIALECT = "obfn"


def script_path() -> Path:
    """pymavlink's mavlogdump.py: next to this Python (a venv's bin/) or on PATH."""
    beside = Path(sys.executable).with_name("mavlogdump.py")
    if beside.exists():
        return beside
    found = shutil.which("mavlogdump.py")
    if found is None:
        raise FileNotFoundError("pymavlink's mavlogdump.py is neither next to this Python nor on PATH")
    return Path(found)


def use_obfn_dialect() -> None:
    """Teach this process's `mavutil.set_dialect` the name "obfn" (see the module docstring)."""
    from obfn_protocol.dialect import obfn
    from obfn_protocol.mavconn import mavutil_module

    mavutil = mavutil_module()
    if getattr(mavutil.set_dialect, "obfn", False):
        return
    pymavlink_set_dialect = mavutil.set_dialect

    def set_dialect(dialect: str, with_type_annotations: bool | None = None) -> None:
        if dialect != DIALECT:
            pymavlink_set_dialect(dialect)
            return
        mavutil.mavlink = obfn
        mavutil.current_dialect = DIALECT

    set_dialect.obfn = True  # type: ignore[attr-defined]
    mavutil.set_dialect = set_dialect


def main(argv: Sequence[str]) -> int:
    argv = list(argv)
    if not any(a == "--dialect" or a.startswith("--dialect=") for a in argv):
        argv = ["--dialect", DIALECT, *argv]
    try:
        script = script_path()
    except FileNotFoundError as exc:
        print(f"obfn-gcs mavlogdump: {exc}", file=sys.stderr)
        return 1
    use_obfn_dialect()
    saved = sys.argv
    sys.argv = [str(script), *argv]
    try:
        runpy.run_path(str(script), run_name="__main__")
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        sys.argv = saved
    return 0
