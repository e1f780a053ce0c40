"""Print a CAN log (candump .log, .asc, .blf, ...) or a live bus as DroneCAN transfers.

    python -m thruster_bus.decode run/can.log
    python -m thruster_bus.decode --live --can-interface udp_multicast --can-port 43201 --count 50

Every transfer of a type dronecan knows is reassembled (CRC checked), decoded with dronecan's own
deserialiser and printed one per line:

    12.345678  10 -> all  uavcan.equipment.esc.RawCommand  {cmd=[4915, 4915, ...]}

Bad input is counted per kind (thruster_bus.transport.RxError) and summarised at the end.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable, Iterator
from typing import TextIO

import can
from dronecan.transport import (
    ArrayValue,
    CompoundValue,
    PrimitiveValue,
    get_active_union_field,
    get_fields,
    is_union,
)

from thruster_bus.bus import add_bus_arguments, config_from_args, open_bus
from thruster_bus.codec import PayloadError
from thruster_bus.messages import dronecan_parse
from thruster_bus.transport import Reassembler, RxError, RxTransfer


def describe(value: object) -> str:
    """A dronecan value as compact text: {field=value, ...}, unions as their active field."""
    if isinstance(value, PrimitiveValue):
        v = value.value
        return f"{v:.6g}" if isinstance(v, float) else str(v)
    if isinstance(value, ArrayValue):
        if value._type.is_string_like:
            try:
                return repr(value.decode())
            except UnicodeDecodeError:
                pass
        return "[" + ", ".join(_item(value, i) for i in range(len(value))) + "]"
    if isinstance(value, CompoundValue):
        fields = get_fields(value)
        if is_union(value):
            name = get_active_union_field(value) or next(iter(fields))
            return f"{{{name}={describe(fields[name])}}}"
        return (
            "{"
            + ", ".join(f"{k}={describe(v)}" for k, v in fields.items() if not k.startswith("_void_"))
            + "}"
        )
    return str(value)


def _item(array: ArrayValue, i: int) -> str:
    v = array[i]  # primitives come back as Python values, compounds as values
    if isinstance(v, float):
        return f"{v:.6g}"
    return describe(v) if isinstance(v, (CompoundValue, ArrayValue)) else str(v)


def format_transfer(rx: RxTransfer) -> str:
    """One line for a transfer; raises PayloadError when its payload does not decode."""
    dest = "all" if rx.dest is None else str(rx.dest)
    kind = (" request" if rx.is_request else " response") if rx.spec.is_service else ""
    body = describe(dronecan_parse(rx.spec, rx.payload, request=rx.is_request))
    return f"{rx.timestamp:.6f} {rx.source:3d} -> {dest:>3}  {rx.spec.full_name}{kind}  {body}"


def decode_frames(
    frames: Iterable[can.Message], out: TextIO, reassembler: Reassembler | None = None
) -> Reassembler:
    """Reassemble and print every transfer in `frames` (timestamps from the frames)."""
    reassembler = reassembler or Reassembler()
    last_expire = None
    for msg in frames:
        now = msg.timestamp
        rx = reassembler.feed(msg, now)
        if rx is not None:
            try:
                out.write(format_transfer(rx) + "\n")
            except PayloadError as exc:
                reassembler.errors.add(RxError.MALFORMED_PAYLOAD)
                out.write(f"{now:.6f} {rx.source:3d}  {rx.spec.full_name}  <malformed: {exc}>\n")
        if last_expire is None or now - last_expire > 0.1:
            reassembler.expire(now)
            last_expire = now
    return reassembler


def _live(bus: can.BusABC, count: int | None, timeout: float | None) -> Iterator[can.Message]:
    seen = 0
    while count is None or seen < count:
        msg = bus.recv(timeout)
        if msg is None:
            return
        seen += 1
        yield msg


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="obfn-can-decode", description=__doc__.split("\n")[0])
    parser.add_argument("log", nargs="?", help="a log python-can reads (.log, .asc, .blf, .csv, ...)")
    parser.add_argument("--live", action="store_true", help="decode the bus instead of a file")
    parser.add_argument("--count", type=int, default=None, help="live: stop after this many frames")
    parser.add_argument(
        "--timeout", type=float, default=None, help="live: stop after this long with no frame"
    )
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    if (args.log is None) == (not args.live):
        parser.error("give a log file or --live (not both)")
    out = sys.stdout
    reassembler = Reassembler()
    status = 0
    if args.live:
        try:
            bus = open_bus(config_from_args(args))
        except (ValueError, can.CanError, OSError) as exc:
            print(f"obfn-can-decode: cannot open the bus: {exc}", file=sys.stderr)
            return 2
        try:
            decode_frames(_live(bus, args.count, args.timeout), out, reassembler)
        except KeyboardInterrupt:
            pass
        finally:
            bus.shutdown()
    else:
        try:
            reader = can.LogReader(args.log)
        except (OSError, ValueError) as exc:
            print(f"obfn-can-decode: cannot read {args.log}: {exc}", file=sys.stderr)
            return 2
        with reader:
            try:
                decode_frames(reader, out, reassembler)
            except BrokenPipeError:  # `| head`
                return 0
            except (ValueError, IndexError) as exc:  # a line cut short, e.g. by a killed recorder
                print(f"obfn-can-decode: stopped at an unreadable line of {args.log}: {exc}", file=sys.stderr)
                status = 1
    errors = {k: v for k, v in reassembler.errors.as_dict().items() if v}
    if errors:
        out.write("bad input: " + ", ".join(f"{k}={v}" for k, v in errors.items()) + "\n")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
