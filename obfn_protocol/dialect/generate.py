"""Generate `obfn.py` from `obfn.xml` with pymavlink's mavgen (wire protocol 2.0, Python 3).

    python -m obfn_protocol.dialect.generate            # rewrites obfn_protocol/dialect/obfn.py

`obfn.xml` includes `common.xml`, and mavgen resolves an include next to the including file. The
common set (common.xml → standard.xml → minimal.xml) is taken from the pymavlink installation,
which ships those XML files in `pymavlink/dialects/v20/`; they are copied with `obfn.xml` into a
temporary directory and mavgen runs there. The project keeps no copy of MAVLink's XML, and the
generated file names only file names, never a path, so it is the same on every machine for the same
pymavlink. A test regenerates into a temporary directory and compares byte for byte: after a
pymavlink upgrade that changes common.xml or the generator, run this module and commit the result.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
XML = HERE / "obfn.xml"
OUTPUT = HERE / "obfn.py"
INCLUDED = ("common.xml", "standard.xml", "minimal.xml")


def pymavlink_xml_dir() -> Path:
    import pymavlink.dialects.v20 as v20

    return Path(v20.__file__).resolve().parent


def generate(output: Path = OUTPUT, xml: Path = XML) -> Path:
    """Write the Python module for `xml` to `output`; RuntimeError if mavgen fails."""
    from pymavlink.generator import mavgen, mavparse

    output = Path(output).resolve()
    with tempfile.TemporaryDirectory(prefix="obfn-mavgen-") as tmp:
        work = Path(tmp)
        for name in INCLUDED:
            shutil.copyfile(pymavlink_xml_dir() / name, work / name)
        shutil.copyfile(xml, work / xml.name)
        opts = mavgen.Opts(
            str(work / output.name), wire_protocol=mavparse.PROTOCOL_2_0, language="Python3", validate=True
        )
        said = io.StringIO()
        cwd = os.getcwd()
        try:
            os.chdir(work)  # mavgen records the file names it was given: relative, so no path leaks in
            with contextlib.redirect_stdout(said):
                ok = mavgen.mavgen(opts, [xml.name])
        finally:
            os.chdir(cwd)
        if not ok:
            raise RuntimeError(f"mavgen failed on {xml}:\n{said.getvalue()}")
        shutil.copyfile(work / output.name, output)
    return output


if __name__ == "__main__":
    print(generate(Path(sys.argv[1]) if len(sys.argv) > 1 else OUTPUT))
