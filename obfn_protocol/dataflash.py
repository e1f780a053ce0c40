"""The onboard logs as ArduPilot DataFlash `.bin` files: written here, read by pymavlink's DFReader.

DataFlash is self-describing: every message is `0xA3 0x95 <type>` and a little-endian packed body
whose layout a FMT message (type 128) gave earlier in the file (name, struct format characters,
column labels); FMTU/UNIT/MULT give each column's unit, multiplier and the instance column (unit
'#'). No library writes it, so the tables below (message name → columns) ARE the format: defined
once as data, the writer packs them and DFReader, mavlogdump.py, MAVExplorer and UAV Log Viewer
read them without this module.

How a log is written (`DataFlashLog`, the same contract as `autopilot.loop.RecordLog`): the loop
fills a row of a preallocated numpy block (the record's own dtype, nothing packed per tick) and
advances; a full block goes to a background thread that turns it into DataFlash messages column by
column (vectorised: one numpy copy per column per block), with the derived viewer columns (ATT in
degrees, RCOU in PWM, PM per block) computed there, off the loop. Rare messages (MODE, EV, ERR,
MSG, FEV, ESC) are packed with pre-compiled `struct.Struct`s into the block's preallocated event
buffer and written in place between the ticks they followed. A kill -9 loses the block in memory,
at most one block.

How a log is read (`read_messages`): `pymavlink.DFReader.DFReader_binary` indexes the file and
parses the FMT/FMTU messages; its offsets and formats are turned into one numpy array per message
type (a gather, no per-message Python). `read_record` turns the tick messages back into the rows
the record's dtype had, so every consumer of the record reads through DFReader.
"""

from __future__ import annotations

import json
import math
import queue
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from obfn_protocol.block_writer import BlockWriter
from obfn_protocol.thrusters import PWM_MAX_US, PWM_MIN_US, PWM_NEUTRAL_US, PWM_NONE, PWM_SPAN_US

HEAD = b"\xa3\x95"
FMT_TYPE = 128
MAX_FIELDS = 16  # FMT's Format is 16 characters
MAX_LABELS = 64  # FMT's Columns is 64 characters

# the struct character of each DataFlash format character (pymavlink DFReader.FORMAT_TO_STRUCT)
STRUCT = {
    "a": "64s",
    "b": "b",
    "B": "B",
    "h": "h",
    "H": "H",
    "i": "i",
    "I": "I",
    "f": "f",
    "d": "d",
    "n": "4s",
    "N": "16s",
    "Z": "64s",
    "c": "h",
    "C": "H",
    "e": "i",
    "E": "I",
    "L": "i",
    "M": "b",
    "q": "q",
    "Q": "Q",
}

# UNIT ids (ArduPilot's characters where it has one)
UNITS = {
    "-": "",
    "#": "instance",
    "s": "s",
    "m": "m",
    "n": "m/s",
    "r": "rad",
    "E": "rad/s",
    "d": "deg",
    "Y": "PWM",
    "N": "N",
    "j": "N.m",
    "q": "rpm",
    "v": "V",
    "A": "A",
    "O": "degC",
}
MULTS = {"-": 0.0, "?": 1.0, "0": 1.0, "F": 1e-6}


@dataclass(frozen=True)
class Column:
    label: str
    fmt: str  # DataFlash format character
    unit: str = "-"
    mult: str = "-"
    src: tuple[str, tuple] | None = None  # (record field, index) it comes from; None: derived


@dataclass(frozen=True)
class Message:
    name: str
    type: int
    columns: tuple[Column, ...]
    per_tick: bool = True  # one per record row (else an event, packed by `DataFlashLog.event`)
    instance: int | None = None  # the value of the instance column ('#') of this tick message

    def __post_init__(self) -> None:
        if len(self.name) > 4 or len(self.columns) > MAX_FIELDS:
            raise ValueError(f"{self.name}: name over 4 or more than {MAX_FIELDS} columns")
        if len(",".join(c.label for c in self.columns)) > MAX_LABELS:
            raise ValueError(f"{self.name}: column labels over {MAX_LABELS} characters")

    @property
    def format(self) -> str:
        return "".join(c.fmt for c in self.columns)

    @property
    def labels(self) -> str:
        return ",".join(c.label for c in self.columns)

    @property
    def struct(self) -> struct.Struct:
        return struct.Struct("<2sB" + "".join(STRUCT[c.fmt] for c in self.columns))

    @property
    def length(self) -> int:
        return self.struct.size


def _us(label: str = "TimeUS") -> Column:
    return Column(label, "Q", "s", "F")


def _vec(field: str, labels: str, fmt: str, units: str) -> list[Column]:
    """One column per element of a record field (row-major for matrices)."""
    names = labels.split(",")
    if len(units) == 1:
        units = units * len(names)
    shape = {9: (3, 3)}.get(len(names), (len(names),))
    idx = list(np.ndindex(shape))
    return [Column(n, fmt, u, "-", (field, i)) for n, u, i in zip(names, units, idx, strict=True)]


def _msg(name: str, type_: int, *cols, per_tick: bool = True, instance: int | None = None) -> Message:
    flat: list[Column] = [_us()]
    for c in cols:
        flat.extend(c if isinstance(c, list) else [c])
    return Message(name, type_, tuple(flat), per_tick, instance)


POSE = "N,E,D,Roll,Pitch,Yaw"
RATE = "VN,VE,VD,RollR,PitchR,YawR"
ATT_LABELS = "DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw"
DOF_NAMES = ("X", "Y", "Z", "K", "M", "N")


def _fnl(dof: int) -> Message:
    """The funnel of one DOF (instance = DOF 0..5: x y z φ θ ψ)."""
    return _msg(
        "FNL",
        140,
        Column("I", "B", "#"),
        Column("E", "d", "-", "-", ("e", (dof,))),
        Column("Lo", "d", "-", "-", ("lower", (dof,))),
        Column("Up", "d", "-", "-", ("upper", (dof,))),
        Column("RhoI", "d", "-", "-", ("rho_inf", (dof,))),
        Column("Rearm", "i", "-", "-", ("rearms", (dof,))),
        instance=dof,
    )


def _c(label: str, fmt: str, unit: str, field: str) -> Column:
    return Column(label, fmt, unit, "-", (field, ()))


# ArduPilot's GPS (a subset): one at the start, the surface fix before the dive (no fix in SIL:
# Status 0, lat/lon 0) whose week and ms give DFReader the log's time base; without a GPS message
# DFReader's clock set-up reads the whole file
GPS = _msg(
    "GPS",
    151,
    Column("I", "B", "#"),
    Column("Status", "B"),
    Column("GMS", "I"),
    Column("GWk", "H"),
    Column("Lat", "L"),
    Column("Lng", "L"),
    per_tick=False,
)
GPS_EPOCH_UNIX_S = 315964800.0  # 1980-01-06, GPS week 0 (leap seconds ignored)

# the autopilot's tick log (the record of autopilot.app.LOG_DTYPE), one set of messages per tick
AUTOPILOT_MESSAGES: tuple[Message, ...] = (
    _msg(
        "CTRL",
        130,
        _c("T", "d", "s", "t"),
        _c("Arm", "B", "-", "armed"),
        _c("Mode", "B", "-", "mode"),
        _c("Fs", "B", "-", "failsafe"),
        _c("Leg", "h", "-", "leg"),
        _c("MuHat", "d", "-", "mu_hat"),
        _c("FEvt", "i", "-", "funnel_events"),
        _c("ClkOf", "d", "s", "clock_offset"),
    ),
    _msg("ATT", 131, [Column(n, "f", "d") for n in ATT_LABELS.split(",")]),  # derived: degrees
    _msg("EST", 132, _vec("eta", POSE, "d", "mmmrrr"), _vec("eta_dot", RATE, "d", "nnnEEE")),
    _msg("ESIG", 133, _vec("sigma", "SN,SE,SD,SR,SP,SY", "d", "mmmrrr")),
    _msg("COVP", 134, _vec("cov_pos", "XX,XY,XZ,YX,YY,YZ,ZX,ZY,ZZ", "d", "-")),
    _msg("COVV", 135, _vec("cov_vel", "XX,XY,XZ,YX,YY,YZ,ZX,ZY,ZZ", "d", "-")),
    _msg("REF", 136, _vec("eta_d", POSE, "d", "mmmrrr"), _vec("eta_d_dot", RATE, "d", "nnnEEE")),
    _msg(
        "TAU",
        137,
        _vec("tau", "X,Y,Z,K,M,N", "d", "NNNjjj"),
        _vec("achieved_tau", "AX,AY,AZ,AK,AM,AN", "d", "NNNjjj"),
    ),
    _msg("MOT", 138, _vec("commands", "U1,U2,U3,U4,U5,U6,U7,U8", "d", "-")),
    _msg("MOTW", 139, _vec("weights", "W1,W2,W3,W4,W5,W6,W7,W8", "d", "-")),
    *(_fnl(k) for k in range(6)),
    _msg("RCOU", 141, [Column(f"C{k}", "H", "Y") for k in range(1, 9)]),  # derived: PWM
    _msg("STG", 142, _vec("stage_s", "S1,S2,S3,S4,S5,S6,S7,S8", "d", "s")),
    # once per block (derived in the writer): loop timing, ArduPilot's PM
    _msg(
        "PM",
        143,
        Column("NLoop", "H"),
        Column("NOvr", "H"),
        Column("P50", "f", "s"),
        Column("MaxT", "f", "s"),
        Column("Drop", "I"),
        per_tick=False,
    ),
    # events
    _msg("MODE", 144, Column("Mode", "M"), Column("ModeNum", "B"), Column("Rsn", "B"), per_tick=False),
    _msg("EV", 145, Column("Id", "B"), per_tick=False),
    _msg("ERR", 146, Column("Subsys", "B"), Column("ECode", "B"), per_tick=False),
    _msg("MSG", 147, Column("Message", "Z"), per_tick=False),
    _msg("FEV", 148, Column("Code", "B"), Column("Total", "i"), Column("Mask", "B"), per_tick=False),
    _msg(
        "ESC",
        149,
        Column("Instance", "B", "#"),
        Column("RPM", "f", "q"),
        Column("Volt", "f", "v"),
        Column("Curr", "f", "A"),
        Column("Temp", "f", "O"),
        Column("Err", "I"),
        per_tick=False,
    ),
    _msg("META", 150, Column("Seq", "B"), Column("Text", "Z"), per_tick=False),
    GPS,
)

# the plant's truth record (sil_plant.cli.TRUTH_DTYPE): ArduPilot's SITL logs its truth as SIM/SIM2
TRUTH_MESSAGES: tuple[Message, ...] = (
    _msg(
        "SIM",
        160,
        _c("T", "d", "s", "t"),
        _vec("eta", POSE, "d", "mmmrrr"),
        _vec("current", "CN,CE,CD", "d", "n"),
    ),
    _msg("SIM2", 161, _vec("nu", "U,V,W,P,Q,R", "d", "nnnEEE"), _vec("eta_dot", RATE, "d", "nnnEEE")),
    _msg("STAU", 162, _vec("tau", "X,Y,Z,K,M,N", "d", "NNNjjj")),
    _msg("STHR", 163, _vec("thrust", "T1,T2,T3,T4,T5,T6,T7,T8", "d", "N")),
    _msg("SEFF", 164, _vec("effectiveness", "K1,K2,K3,K4,K5,K6,K7,K8", "d", "-")),
    _msg("SCMD", 165, _vec("commands", "U1,U2,U3,U4,U5,U6,U7,U8", "d", "-")),
    _msg("META", 150, Column("Seq", "B"), Column("Text", "Z"), per_tick=False),
    _msg("MSG", 147, Column("Message", "Z"), per_tick=False),
    GPS,
)

# the true error per DOF (instance = DOF), where the SIL knows it: the plant's pose against the
# reference the autopilot flew, with the funnel it flew; written by a merge (ground_tools.onboard_log)
TRUE = _msg(
    "TRUE", 166, Column("I", "B", "#"), Column("E", "d"), Column("Lo", "d"), Column("Up", "d"), per_tick=False
)

SCHEMAS = {"autopilot": AUTOPILOT_MESSAGES, "truth": TRUTH_MESSAGES, "merged": (TRUE,)}


def _fmt_struct() -> struct.Struct:
    return struct.Struct("<2sBBB4s16s64s")  # FMT: Type,Length,Name,Format,Columns (89 bytes)


def header_bytes(messages: tuple[Message, ...]) -> bytes:
    """FMT of FMT, UNIT, MULT, FMTU, then a FMT and a FMTU per message type of the schema."""
    fmt = _fmt_struct()
    unit = _msg("UNIT", 177, Column("Id", "b"), Column("Label", "Z"), per_tick=False)
    mult = _msg("MULT", 178, Column("Id", "b"), Column("Mult", "d"), per_tick=False)
    fmtu = _msg(
        "FMTU", 179, Column("FmtType", "B"), Column("UnitIds", "N"), Column("MultIds", "N"), per_tick=False
    )
    out = [fmt.pack(HEAD, FMT_TYPE, FMT_TYPE, 89, b"FMT", b"BBnNZ", b"Type,Length,Name,Format,Columns")]
    seen: dict[int, Message] = {}
    for m in (unit, mult, fmtu, *messages):
        if m.type in seen:
            if seen[m.type].format != m.format or seen[m.type].name != m.name:
                raise ValueError(f"type {m.type} defined twice differently")
            continue
        seen[m.type] = m
        out.append(
            fmt.pack(HEAD, FMT_TYPE, m.type, m.length, m.name.encode(), m.format.encode(), m.labels.encode())
        )
    for k, v in UNITS.items():
        out.append(unit.struct.pack(HEAD, unit.type, 0, ord(k), v.encode()))
    for k, v in MULTS.items():
        out.append(mult.struct.pack(HEAD, mult.type, 0, ord(k), v))
    for m in seen.values():
        units = "".join(c.unit for c in m.columns).encode()
        mults = "".join(c.mult for c in m.columns).encode()
        out.append(fmtu.struct.pack(HEAD, fmtu.type, 0, m.type, units, mults))
    return b"".join(out)


def _frame_dtype(messages: tuple[Message, ...]) -> tuple[np.dtype, list[tuple[str, Message, Column]]]:
    """One record row's tick messages as one packed numpy row: a scalar field per column, named
    `<slot>.<label>` at its DataFlash offset, with each message's 3 header bytes in front."""
    names, formats, offsets, cols = [], [], [], []
    off = 0
    for slot, m in enumerate(x for x in messages if x.per_tick):
        names.append(f"{slot}.head")
        formats.append(("u1", 3))
        offsets.append(off)
        off += 3
        for c in m.columns:
            nm = f"{slot}.{c.label}"
            dt = np.dtype("<" + STRUCT[c.fmt])
            names.append(nm)
            formats.append(dt)
            offsets.append(off)
            cols.append((nm, m, c))
            off += dt.itemsize
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": off}), cols


class RowColumns:
    """Each field's column of a block of rows, made again when the block changes: a row filled as
    `columns[name][i] = value` costs about a third of a structured row's `row[name] = value`
    (0.5 µs a field against 1.4 here), for a loop that writes some 25 fields a tick."""

    __slots__ = ("_rows", "columns")

    def __init__(self) -> None:
        self._rows: np.ndarray | None = None
        self.columns: dict[str, np.ndarray] = {}

    def of(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        if rows is not self._rows:
            self._rows = rows
            self.columns = {name: rows[name] for name in rows.dtype.names or ()}
        return self.columns


@dataclass
class _Block:
    rows: np.ndarray
    events: bytearray
    marks: np.ndarray  # (row index the event followed, end offset in events)
    n: int = 0
    n_events: int = 0
    ev_used: int = 0


@dataclass
class _Encoder:
    """Record rows → DataFlash bytes (runs in the writer thread)."""

    messages: tuple[Message, ...]
    rate_hz: float = 0.0
    frame: np.dtype = field(init=False)
    cols: list = field(init=False)

    def __post_init__(self) -> None:
        self.frame, self.cols = _frame_dtype(self.messages)
        self.template = np.zeros(1, self.frame)
        for slot, m in enumerate(x for x in self.messages if x.per_tick):
            self.template[f"{slot}.head"] = (0xA3, 0x95, m.type)
            if m.instance is not None:
                inst = next(c for c in m.columns if c.unit == "#")
                self.template[f"{slot}.{inst.label}"] = m.instance
        self.pm = next((m for m in self.messages if m.name == "PM"), None)

    def encode(self, rows: np.ndarray) -> np.ndarray:
        n = rows.shape[0]
        out = np.repeat(self.template, n)
        us = np.round(rows["t"] * 1e6).astype(np.int64).clip(0).astype(np.uint64)
        for nm, m, c in self.cols:
            if c.label == "TimeUS":
                out[nm] = us
            elif c.src is not None:
                fld, idx = c.src
                out[nm] = rows[fld][(slice(None), *idx)]
            elif m.name == "ATT":
                k = ATT_LABELS.split(",").index(c.label)
                src = "eta_d" if c.label.startswith("Des") else "eta"
                out[nm] = np.degrees(rows[src][:, 3 + k // 2])
            elif m.name == "RCOU":
                u = rows["commands"][:, int(c.label[1:]) - 1]
                pwm = np.round(PWM_NEUTRAL_US + PWM_SPAN_US * np.clip(np.nan_to_num(u), -1.0, 1.0))
                out[nm] = np.where(np.isfinite(u), pwm.clip(PWM_MIN_US, PWM_MAX_US), PWM_NONE)
        return out

    def pm_bytes(self, rows: np.ndarray, dropped: int) -> bytes:
        if self.pm is None or not rows.shape[0] or "stage_s" not in (rows.dtype.names or ()):
            return b""
        work = rows["stage_s"].sum(axis=1)
        period = 1.0 / self.rate_hz if self.rate_hz > 0 else math.inf
        return self.pm.struct.pack(
            HEAD,
            self.pm.type,
            round(rows["t"][-1] * 1e6) if rows["t"][-1] > 0 else 0,
            min(rows.shape[0], 65535),
            min(int((work > period).sum()), 65535),
            float(np.median(work)),
            float(work.max()),
            min(dropped, 2**32 - 1),
        )


class DataFlashLog:
    """Append-only DataFlash log of record rows (the API of `autopilot.loop.RecordLog`), plus
    `event(name, t, *values)` for the event messages. Blocks are written by a background thread;
    `spare_blocks` are preallocated and a disk that falls further behind drops whole blocks
    (counted), never waited for."""

    def __init__(
        self,
        path: Path,
        dtype: np.dtype,
        messages: tuple[Message, ...] = AUTOPILOT_MESSAGES,
        block_rows: int = 400,
        meta: dict | None = None,
        spare_blocks: int = 4,
        event_bytes: int = 16384,
        start_time: float | None = None,
    ) -> None:
        if block_rows < 1 or spare_blocks < 1:
            raise ValueError("block_rows and spare_blocks must be at least 1")
        self.path = Path(path)
        self.dtype = np.dtype(dtype)
        self.block_rows = block_rows
        self.dropped = 0
        self.messages = messages
        meta = dict(meta or {})
        self._enc = _Encoder(messages, float(meta.get("rate_hz", 0.0)))
        self._events = {m.name: m for m in messages if not m.per_tick}
        self._structs = {n: m.struct for n, m in self._events.items()}
        self._max_event = max((m.length for m in self._events.values()), default=0)
        self._event_bytes = max(event_bytes, 4 * self._max_event)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 (closed by close())
        self._file.write(header_bytes(messages))
        if "META" in self._events:
            text = json.dumps(meta, separators=(",", ":")).encode()
            meta_s = self._structs["META"]
            for seq, k in enumerate(range(0, max(len(text), 1), 64)):
                self._file.write(meta_s.pack(HEAD, self._events["META"].type, 0, seq, text[k : k + 64]))
        if "GPS" in self._events:
            gps_s = (time.time() if start_time is None else start_time) - GPS_EPOCH_UNIX_S
            week, ms = divmod(int(gps_s * 1000), 7 * 86400 * 1000)
            self._file.write(
                self._structs["GPS"].pack(HEAD, self._events["GPS"].type, 1, 0, 0, ms, week, 0, 0)
            )
        self._file.flush()
        self._free: queue.SimpleQueue[_Block] = queue.SimpleQueue()
        for _ in range(spare_blocks):
            self._free.put(self._new_block())
        self._block = self._new_block()
        self._columns = RowColumns()
        self._closed = False
        self._writer: BlockWriter[tuple[_Block, int]] = BlockWriter(
            self._file,
            f"log:{self.path.name}",
            encode=lambda item: self._encode(*item),
            rows=lambda item: item[0].n,
            recycle=self._recycle,
        )

    def _recycle(self, item: tuple[_Block, int]) -> None:
        b = item[0]
        b.n = b.n_events = b.ev_used = 0
        self._free.put(b)

    @property
    def written_rows(self) -> int:
        return self._writer.written_rows

    def _new_block(self) -> _Block:
        max_events = self._event_bytes // 16 + 1
        return _Block(
            np.zeros(self.block_rows, self.dtype),
            bytearray(self._event_bytes),
            np.zeros((max_events, 2), np.int64),
        )

    def _hand_off(self, wait_s: float = 0.0) -> None:
        b = self._block
        try:
            spare = self._free.get(timeout=wait_s) if wait_s > 0 else self._free.get_nowait()
        except queue.Empty:
            self.dropped += b.n
        else:
            self._writer.put((b, self.dropped))
            self._block = spare
            return
        b.n = b.n_events = b.ev_used = 0

    def row(self) -> np.void:
        """The next row (fill its fields in place)."""
        b = self._block
        if b.n == self.block_rows:
            self._hand_off()
            b = self._block
        r = b.rows[b.n]
        b.n += 1
        return r

    def columns(self) -> tuple[dict[str, np.ndarray], int]:
        """The next row as (each field's column of its block, its index): fill it with
        `columns[name][i] = value` (`RowColumns`); advances as `row()` does."""
        b = self._block
        if b.n == self.block_rows:
            self._hand_off()
            b = self._block
        i = b.n
        b.n += 1
        return self._columns.of(b.rows), i

    def event(self, name: str, t: float, *values) -> None:
        """One event message at time t (s), after the rows so far (no allocation but the call's)."""
        b = self._block
        if b.ev_used + self._max_event > len(b.events) or b.n_events >= b.marks.shape[0]:
            self._hand_off()
            b = self._block
        m = self._events[name]
        us = round(t * 1e6) if math.isfinite(t) and t > 0 else 0
        values = tuple(v.encode()[:64] if isinstance(v, str) else v for v in values)
        self._structs[name].pack_into(b.events, b.ev_used, HEAD, m.type, us, *values)
        b.ev_used += m.length
        b.marks[b.n_events] = (b.n, b.ev_used)
        b.n_events += 1

    def flush(self) -> None:
        """Hand the partly filled block to the writer (not for every tick)."""
        if self._block.n or self._block.n_events:
            self._hand_off()

    def _encode(self, b: _Block, dropped: int) -> bytes:
        rows = b.rows[: b.n]
        frames = self._enc.encode(rows).tobytes()
        size = self._enc.frame.itemsize
        parts, row0, ev0 = [], 0, 0
        for k in range(b.n_events):
            at, end = int(b.marks[k, 0]), int(b.marks[k, 1])
            if at > row0:
                parts.append(frames[row0 * size : at * size])
                row0 = at
            parts.append(bytes(b.events[ev0:end]))
            ev0 = end
        parts.append(frames[row0 * size :])
        parts.append(self._enc.pm_bytes(rows, dropped))
        return b"".join(parts)

    def wait_written(self, rows: int, timeout: float) -> bool:
        """Block until at least `rows` rows are in the file (not for the loop: tools and tests)."""
        return self._writer.wait_written(rows, timeout)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._block.n or self._block.n_events:
            self._hand_off(wait_s=5.0)  # not the loop: wait for the writer rather than drop the last rows
        self._writer.close()

    @property
    def error(self) -> BaseException | None:
        return self._writer.error


# ---- reading: DFReader's index and formats → numpy


def is_dataflash(path: Path) -> bool:
    with open(path, "rb") as f:
        return f.read(2) == HEAD


def _np_dtype(fmt) -> np.dtype:
    names = list(fmt.columns)
    formats = []
    for c in fmt.format:
        s = STRUCT[c]
        formats.append(np.dtype(f"S{s[:-1]}") if s.endswith("s") else np.dtype("<" + s))
    return np.dtype({"names": names, "formats": formats})  # packed, like the struct


def read_messages(path: Path, offsets: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Every message type of a DataFlash log as a numpy structured array (raw stored values; the
    FMT's scaled characters c C e E L are left unscaled), indexed by DFReader_binary; `offsets`, if
    given, gets each type's message offsets in the file."""
    from pymavlink.DFReader import DFReader_binary

    df = DFReader_binary(str(path))
    try:
        return _gather(df, path, offsets)
    finally:
        df.data_map.close()
        df.filehandle.close()


def _gather(df, path: Path, offsets: dict[str, np.ndarray] | None) -> dict[str, np.ndarray]:
    raw = np.frombuffer(df.data_map, dtype=np.uint8)
    out: dict[str, np.ndarray] = {}
    for mtype, fmt in df.formats.items():
        offs = np.asarray(df.offsets[mtype], dtype=np.int64)
        if fmt.name == "FMT":
            continue
        dt = _np_dtype(fmt)
        offs = offs[offs + fmt.len <= raw.size]
        if dt.itemsize != fmt.len - 3:
            raise ValueError(f"{path}: {fmt.name} length {fmt.len} does not match its format")
        body = (
            raw[(offs + 3)[:, None] + np.arange(dt.itemsize)]
            if offs.size
            else np.zeros((0, dt.itemsize), np.uint8)
        )
        out[fmt.name] = np.ascontiguousarray(body).view(dt).reshape(-1)
        if offsets is not None:
            offsets[fmt.name] = offs
    del raw
    return out


def pack_messages(message: Message, columns: dict[str, np.ndarray]) -> np.ndarray:
    """(n, length) bytes: n messages of one type from its columns (arrays of n values)."""
    n = len(next(iter(columns.values())))
    dt = np.dtype(
        {
            "names": ["head"] + [c.label for c in message.columns],
            "formats": [("u1", 3)] + [np.dtype("<" + STRUCT[c.fmt]) for c in message.columns],
        }
    )
    out = np.zeros(n, dt)
    out["head"] = (0xA3, 0x95, message.type)
    for c in message.columns:
        if c.label in columns:
            out[c.label] = columns[c.label]
    return out.view(np.uint8).reshape(n, dt.itemsize)


def merge_logs(paths: list[Path], out: Path, extra: list[tuple[Message, dict[str, np.ndarray]]] = ()) -> int:
    """One DataFlash log of several (the autopilot's and the plant's: one viewer shows estimate
    and truth together) plus `extra` messages, every message in TimeUS order (ties: file order);
    returns the number of messages written. The FMTs are the schemas' (a type defined twice
    differently is refused)."""
    known = {m.name: m for ms in SCHEMAS.values() for m in ms}
    defs: dict[str, Message] = {}
    chunks, keys = [], []
    for src, path in enumerate(paths):
        offsets: dict[str, np.ndarray] = {}
        msgs = read_messages(path, offsets)
        data = np.fromfile(path, dtype=np.uint8)
        for name, arr in msgs.items():
            if name in ("FMT", "FMTU", "UNIT", "MULT") or not arr.size:
                continue
            if name not in known:
                raise ValueError(f"{path}: {name} is not one of this project's messages")
            m = known[name]
            defs[name] = m
            offs = offsets[name][: arr.size]
            chunks.append(data[offs[:, None] + np.arange(m.length)])
            keys.append((arr["TimeUS"].astype(np.uint64), np.full(arr.size, src), offs))
    for m, cols in extra:
        defs[m.name] = m
        packed = pack_messages(m, cols)
        chunks.append(packed)
        n = packed.shape[0]
        keys.append((np.asarray(cols["TimeUS"], np.uint64), np.full(n, len(paths)), np.arange(n)))
    t = np.concatenate([k[0] for k in keys]) if keys else np.zeros(0, np.uint64)
    f = np.concatenate([k[1] for k in keys]) if keys else np.zeros(0)
    o = np.concatenate([k[2] for k in keys]) if keys else np.zeros(0)
    order = np.lexsort((o, f, t))
    lengths = (
        np.concatenate([np.full(c.shape[0], c.shape[1]) for c in chunks]) if chunks else np.zeros(0, int)
    )
    starts = np.zeros(order.size, np.int64)
    starts[order] = np.concatenate(([0], np.cumsum(lengths[order])[:-1])) if order.size else []
    body = np.zeros(int(lengths.sum()), np.uint8)
    k0 = 0
    for c in chunks:
        st = starts[k0 : k0 + c.shape[0]]
        body[st[:, None] + np.arange(c.shape[1])] = c
        k0 += c.shape[0]
    order_defs = sorted(defs.values(), key=lambda m: m.type)
    Path(out).write_bytes(header_bytes(tuple(order_defs)) + body.tobytes())
    return int(order.size)


def read_meta(msgs: dict[str, np.ndarray]) -> dict:
    meta = msgs.get("META")
    if meta is None or not meta.size:
        return {}
    text = b"".join(bytes(x).rstrip(b"\0") for x in meta[np.argsort(meta["Seq"], kind="stable")]["Text"])
    return json.loads(text) if text else {}


def read_record(path: Path, dtype: np.dtype | None = None) -> tuple[np.ndarray, dict]:
    """(rows, meta): the record rows a DataFlash log was written from (its tick messages joined by
    index; a tick cut short by a kill is left out). The dtype is rebuilt from the columns' sources
    unless given."""
    msgs = read_messages(path)
    meta = read_meta(msgs)
    if "CTRL" in msgs and "SIM" in msgs:
        raise ValueError(f"{path}: a merged log holds two records: read its messages (read_messages)")
    messages = SCHEMAS["autopilot" if "CTRL" in msgs else "truth"]
    tick = [m for m in messages if m.per_tick]
    per = {}
    for m in tick:
        a = msgs.get(m.name)
        if a is None:
            return np.zeros(0, dtype if dtype is not None else _record_dtype(tick)), meta
        if m.instance is not None:
            inst = next(c.label for c in m.columns if c.unit == "#")
            a = a[a[inst] == m.instance]
        per[(m.name, m.instance)] = a
    n = min(a.size for a in per.values())
    rows = np.zeros(n, dtype if dtype is not None else _record_dtype(tick))
    for m in tick:
        a = per[(m.name, m.instance)][:n]
        for c in m.columns:
            if c.src is not None:
                fld, idx = c.src
                if fld in rows.dtype.names:
                    rows[fld][(slice(None), *idx)] = a[c.label]
    return rows, meta


def _record_dtype(tick: list[Message]) -> np.dtype:
    shapes: dict[str, tuple[np.dtype, list]] = {}
    for m in tick:
        for c in m.columns:
            if c.src is None:
                continue
            fld, idx = c.src
            dt = np.dtype("<" + STRUCT[c.fmt])
            if fld not in shapes:
                shapes[fld] = (dt, [])
            shapes[fld][1].append(idx)
    out = []
    for fld, (dt, idxs) in shapes.items():
        if idxs == [()]:
            out.append((fld, dt))
        else:
            out.append((fld, dt, tuple(max(i[k] for i in idxs) + 1 for k in range(len(idxs[0])))))
    return np.dtype(out)
