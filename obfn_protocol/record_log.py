"""The record logs, read on both sides. The logs are DataFlash `.bin` files now
(`obfn_protocol.dataflash`); this reads them and the legacy record log format: the vehicle's and the plant's logs (one JSON header
line with the rows' numpy dtype and a "meta" object, then fixed-size binary rows), written by
`autopilot.loop.RecordLog`, read by the ground station's `report --truth` and the simulator.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

HEADER_END = b"\n"


def read_record_log(path: Path) -> tuple[np.ndarray, dict]:
    """(rows, meta) of a record: a DataFlash `.bin` log (read by pymavlink's DFReader, see
    `obfn_protocol.dataflash.read_record`) or a legacy RecordLog file; a row cut short by a kill is
    left out."""
    from obfn_protocol.dataflash import is_dataflash, read_record

    if is_dataflash(path):
        return read_record(path)
    data = Path(path).read_bytes()
    end = data.find(HEADER_END)
    if end < 0:
        raise ValueError(f"{path}: not a record log (no header line)")
    try:
        header = json.loads(data[:end])
        dtype = np.dtype(
            [(f[0], f[1]) if len(f) == 2 else (f[0], f[1], tuple(f[2])) for f in header["dtype"]]
        )
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: bad record log header: {exc}") from exc
    body = data[end + 1 :]
    n = len(body) // dtype.itemsize
    return np.frombuffer(body[: n * dtype.itemsize], dtype=dtype).copy(), header.get("meta", {})
