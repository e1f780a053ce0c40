"""The parameter protocol, ground side, and MAVProxy's parameter file.

- `fetch_all`: PARAM_REQUEST_LIST, then PARAM_REQUEST_READ by index for any the stream missed.
- `get`: PARAM_REQUEST_READ by name (the vehicle does not answer an unknown name, per the spec).
- `set`: PARAM_SET as MAV_PARAM_TYPE_REAL32 (this vehicle's encoding for every parameter, see
  autopilot/mavlink/README.md); the PARAM_VALUE that answers tells whether it took: a refused set
  echoes the old value and the vehicle says why in a STATUSTEXT, both of which `Refused` carries.
- Files: MAVProxy's format (`param save` / `param load`) through `obfn_protocol.params`' codec, the
  one the vehicle uses: "NAME VALUE" per line, sorted by name, '#' starts a comment, commas count as
  spaces, decimal values only. Values are written as the shortest text that reads back to the same
  float32, so a saved file reloads exactly. A known name's value is checked against the parameter
  table before anything is sent. `load` sets only what differs, as
  MAVProxy does, and skips names the vehicle does not have (reported).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ground_tools.connection import (
    Connection,
    FileFormatError,
    Msg,
    Refused,
    WaitTimeout,
)
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.params import (
    BY_NAME,
    ParamFileError,
    as_float32,
    check,
    format_text,
    parse_file_text,
    to_file_text,
)

REQUEST_TIMEOUT_S = 1.0
TRIES = 3
LIST_IDLE_S = 0.5  # no new PARAM_VALUE for this long: ask for the missing ones by index
LIST_TIMEOUT_S = 30.0
WIRE_TYPE = mavlink.MAV_PARAM_TYPE_REAL32

Progress = Callable[[int, int], None]  # (done, total)


def _name(m: Msg) -> str:
    pid = m.param_id
    return (pid if isinstance(pid, str) else bytes(pid).decode("ascii", "replace")).rstrip("\x00")


def to_text(values: dict[str, float]) -> str:
    """MAVProxy's parameter file: sorted "NAME VALUE" lines."""
    return to_file_text({name: values[name] for name in sorted(values)})


def parse_text(text: str, source: str = "<params>") -> dict[str, float]:
    """{name: value} from a MAVProxy parameter file (`obfn_protocol.params`' codec, the vehicle's
    own), each known name's value checked against the parameter table; FileFormatError naming the
    bad line. Names the table does not have are kept: the vehicle skips them and says so."""
    out: dict[str, float] = {}
    try:
        for entry in parse_file_text(text, source):
            definition = BY_NAME.get(entry.name)
            reason = check(definition, entry.value) if definition is not None else ""
            if reason:
                raise ParamFileError(f"{source} line {entry.line}: {reason}")
            out[entry.name] = entry.value
    except ParamFileError as exc:
        raise FileFormatError(str(exc)) from None
    return out


def read_file(path: Path) -> dict[str, float]:
    try:
        return parse_text(Path(path).read_text(encoding="ascii"), str(path))
    except UnicodeDecodeError:
        raise FileFormatError(f"{path}: not an ASCII parameter file") from None
    except OSError as exc:
        raise FileFormatError(f"{path}: {exc.strerror or exc}") from None


@dataclass(frozen=True)
class LoadReport:
    changed: dict[str, tuple[float, float]] = field(default_factory=dict)  # name: (old, new)
    unchanged: int = 0
    unknown: tuple[str, ...] = ()

    def as_json(self) -> dict:
        return {
            "changed": {k: {"old": o, "new": n} for k, (o, n) in self.changed.items()},
            "unchanged": self.unchanged,
            "unknown": list(self.unknown),
        }


class ParamClient:
    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self.cache: dict[str, float] = {}  # the last value seen of each name
        self.count: int | None = None

    def _is_value(self, m: Msg) -> bool:
        return self.conn.is_vehicle_message(m, "PARAM_VALUE")

    def _seen(self, m: Msg) -> str:
        name = _name(m)
        self.cache[name] = float(m.param_value)
        self.count = m.param_count
        return name

    def fetch_all(
        self, progress: Progress | None = None, timeout_s: float = LIST_TIMEOUT_S
    ) -> dict[str, float]:
        """Every parameter, in the vehicle's index order."""
        system, component = self.conn.target
        self.conn.send(mavlink.MAVLink_param_request_list_message(system, component))
        by_index: dict[int, tuple[str, float]] = {}
        deadline = time.monotonic() + timeout_s
        total: int | None = None
        while total is None or len(by_index) < total:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                got = f"{len(by_index)} of {total}" if total is not None else "none"
                raise WaitTimeout("the parameter list", timeout_s, f"received {got}")
            m = self.conn.poll(min(LIST_IDLE_S, remaining))
            if m is None:
                if total is None:  # the list request itself may be lost
                    self.conn.send(mavlink.MAVLink_param_request_list_message(system, component))
                    continue
                for index in sorted(set(range(total)) - set(by_index)):
                    self.conn.send(mavlink.MAVLink_param_request_read_message(system, component, b"", index))
                continue
            if not self._is_value(m):
                continue
            name = self._seen(m)
            total = m.param_count
            if 0 <= m.param_index < total and m.param_index not in by_index:
                by_index[m.param_index] = (name, float(m.param_value))
                if progress is not None:
                    progress(len(by_index), total)
        return dict(by_index[i] for i in range(total))

    def get(self, name: str) -> float:
        """The vehicle's value of `name`."""
        _check_name(name)
        system, component = self.conn.target
        for _ in range(TRIES):
            self.conn.send(mavlink.MAVLink_param_request_read_message(system, component, name.encode(), -1))
            try:
                m = self.conn.wait(
                    lambda m: self._is_value(m) and _name(m) == name, REQUEST_TIMEOUT_S, f"PARAM_VALUE {name}"
                )
            except WaitTimeout:
                continue
            self._seen(m)
            return float(m.param_value)
        raise WaitTimeout(
            f"PARAM_VALUE {name}",
            REQUEST_TIMEOUT_S * TRIES,
            "the vehicle does not answer a name it does not have",
        )

    def set(self, name: str, value: float) -> float:
        """Set `name`; returns the value the vehicle now holds. Refused if it kept another."""
        _check_name(name)
        if not math.isfinite(value):
            raise ValueError(f"{name}: {value} is not a finite number")
        wanted = as_float32(value)
        system, component = self.conn.target
        mark = time.monotonic()
        for _ in range(TRIES):
            self.conn.send(
                mavlink.MAVLink_param_set_message(system, component, name.encode(), wanted, WIRE_TYPE)
            )
            try:
                m = self.conn.wait(
                    lambda m: self._is_value(m) and _name(m) == name,
                    REQUEST_TIMEOUT_S,
                    f"PARAM_VALUE {name} after PARAM_SET",
                )
            except WaitTimeout:
                continue
            self._seen(m)
            held = float(m.param_value)
            if held != wanted:
                raise Refused(
                    f"set {name} = {format_text(wanted)}",
                    f"value kept at {format_text(held)}",
                    self.conn.settle_texts(mark),
                )
            return held
        texts = self.conn.settle_texts(mark, 0.0)
        raise WaitTimeout(
            f"PARAM_VALUE {name} after PARAM_SET",
            REQUEST_TIMEOUT_S * TRIES,
            "; ".join(texts) or "the vehicle does not answer a name it does not have",
        )

    def save(self, path: Path, progress: Progress | None = None) -> dict[str, float]:
        """Fetch every parameter and write them in MAVProxy's format."""
        values = self.fetch_all(progress)
        try:
            Path(path).write_text(to_text(values), encoding="ascii")
        except OSError as exc:
            raise FileFormatError(f"{path}: {exc.strerror or exc}") from None
        return values

    def load(
        self, path: Path, progress: Progress | None = None, wanted: dict[str, float] | None = None
    ) -> LoadReport:
        """Set every parameter of the file whose value differs from the vehicle's (`wanted`: the
        file as `read_file` already read it)."""
        wanted = read_file(path) if wanted is None else wanted
        current = self.fetch_all()
        unknown = tuple(n for n in wanted if n not in current)
        todo = {n: v for n, v in wanted.items() if n in current and as_float32(v) != current[n]}
        changed: dict[str, tuple[float, float]] = {}
        refusals: list[str] = []
        for k, (name, value) in enumerate(todo.items(), start=1):
            try:
                changed[name] = (current[name], self.set(name, value))
            except Refused as exc:
                refusals.append(str(exc))
            if progress is not None:
                progress(k, len(todo))
        if refusals:
            raise Refused(f"param load {path}", f"{len(refusals)} of {len(todo)} refused", tuple(refusals))
        return LoadReport(changed, len(wanted) - len(todo) - len(unknown), unknown)


def _check_name(name: str) -> None:
    if not (0 < len(name) <= 16) or not name.isascii():
        raise ValueError(f"parameter name {name!r} must be 1..16 ASCII characters")
