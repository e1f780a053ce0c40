"""A fast DroneCAN v0 payload codec compiled from the `dronecan` package's parsed DSDL.

pydronecan serialises through strings of '0'/'1' characters: about 100 µs to encode and decode one
RawCommand here (before framing), twice the issue's 50 µs budget for an autopilot tick. `CompiledCodec` walks the
same parsed DSDL type (`dronecan.TYPENAMES[...]`) once, and then packs the bit stream with integer
arithmetic. Nothing about a message's layout is written here: field order, bit lengths, signedness,
cast modes (through `dronecan.transport.cast`) and the tail-array optimisation come from dronecan;
the float16 conversion is dronecan's (`f16_from_f32`/`f32_from_f16`) written again over
`struct.Struct` (its union class costs most of an ESC Status encode), held equal to it bit for bit
by tests/test_bus_float16.py. tests/test_bus_codec.py checks it against
dronecan's own serialiser bit for bit.

The DroneCAN v0 bit order: each primitive of n bits goes into the stream lowest byte first (the
last chunk holds the top n mod 8 bits), and the stream fills each byte from its most significant
bit. Supported: primitive fields, void padding, and arrays of primitives (static, or dynamic with a
length prefix or, as the last field, the tail-array optimisation). Unions and nested compounds
(param.GetSet) use dronecan's own serialiser instead (see `messages.py`).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from dronecan.dsdl import ArrayType, CompoundType, PrimitiveType, VoidType
from dronecan.transport import cast

_F32 = struct.Struct("=f")
_U32 = struct.Struct("=I")
_F16_MAGIC = _F32.unpack(_U32.pack(15 << 23))[0]  # 2**-112
_F32_MAGIC = _F32.unpack(_U32.pack((254 - 15) << 23))[0]  # 2**112
_F16_WAS_INF_NAN = _F32.unpack(_U32.pack((127 + 16) << 23))[0]


def f16_from_f32(value: float) -> int:
    """The float16 bits of a float (rounded to float32 first): dronecan's `f16_from_f32` (libuavcan's
    conversion, its rounding included) step for step, with two `struct.Struct`s for its union."""
    u = _U32.unpack(_F32.pack(value))[0]
    sign = u & 0x80000000
    u ^= sign
    if u >= 0x7F800000:  # Inf or NaN
        out = 0x7FFF if u > 0x7F800000 else 0x7C00
    else:
        f = _F32.unpack(_U32.pack(u & ~0xFFF))[0] * _F16_MAGIC
        u = _U32.unpack(_F32.pack(f))[0] + 0x1000  # minus the round mask 0xFFFFF000, mod 2**32
        out = (min(u, 31 << 23) >> 13) & 0xFFFF  # clamped to infinity if it overflowed
    return out | (sign >> 16) & 0xFFFF


def f32_from_f16(bits: int) -> float:
    """The float of float16 bits: dronecan's `f32_from_f16` step for step (see f16_from_f32)."""
    f = _F32.unpack(_U32.pack((bits & 0x7FFF) << 13))[0] * _F32_MAGIC
    u = _U32.unpack(_F32.pack(f))[0]
    if _F32.unpack(_U32.pack(u))[0] >= _F16_WAS_INF_NAN:  # Inf and NaN survive
        u |= 255 << 23
    return _F32.unpack(_U32.pack(u | (bits & 0x8000) << 16))[0]


class PayloadError(ValueError):
    """A payload that does not decode as its data type (too short, a truncated item)."""


@dataclass(frozen=True)
class _Field:
    name: str
    type: PrimitiveType | VoidType  # the item type for arrays
    bitlen: int
    array_max: int  # 0: a scalar
    static: bool  # a static array (always array_max items)
    tail: bool  # dynamic array with the tail-array optimisation: no length prefix


def _len_bits(max_size: int) -> int:
    return math.ceil(math.log(max_size + 1, 2))


class CompiledCodec:
    """Encode / decode one flat DSDL message type; values are a tuple in DSDL field order."""

    def __init__(self, dtype: CompoundType) -> None:
        if dtype.kind != CompoundType.KIND_MESSAGE or dtype.union:
            raise TypeError(f"{dtype.full_name}: only flat message types compile")
        fields: list[_Field] = []
        for i, f in enumerate(dtype.fields):
            last = i == len(dtype.fields) - 1
            t = f.type
            if isinstance(t, (PrimitiveType, VoidType)):
                fields.append(_Field(f.name or f"_void_{i}", t, t.bitlen, 0, False, False))
            elif isinstance(t, ArrayType) and isinstance(t.value_type, PrimitiveType):
                static = t.mode == ArrayType.MODE_STATIC
                tail = not static and last and t.value_type.get_min_bitlen() >= 8
                fields.append(_Field(f.name, t.value_type, t.value_type.bitlen, t.max_size, static, tail))
            else:
                raise TypeError(f"{dtype.full_name}.{f.name}: nested or union fields do not compile")
        self.dtype = dtype
        self.fields: tuple[_Field, ...] = tuple(fields)
        self.names: tuple[str, ...] = tuple(f.name for f in fields if not f.name.startswith("_void_"))
        # each field with its item's encoder and decoder, chosen once here rather than per item
        self._plan = tuple((f, _raw_of(f.type), _value_of(f.type)) for f in fields)

    # --- stream ---------------------------------------------------------------------------
    def encode(self, values: Sequence) -> bytes:
        """Values in DSDL field order (void fields excluded); arrays as sequences."""
        if len(values) != len(self.names):
            raise ValueError(f"{self.dtype.full_name} takes {len(self.names)} values, got {len(values)}")
        acc = 0
        nbits = 0
        it = iter(values)
        for f, raw_of, _ in self._plan:
            if raw_of is None:  # void padding
                acc <<= f.bitlen
                nbits += f.bitlen
                continue
            value = next(it)
            if f.array_max == 0:
                acc, nbits = _put(acc, nbits, raw_of(value), f.bitlen)
                continue
            items = value
            if len(items) > f.array_max:
                raise ValueError(f"{self.dtype.full_name}.{f.name}: at most {f.array_max} items")
            if f.static and len(items) != f.array_max:
                raise ValueError(f"{self.dtype.full_name}.{f.name}: exactly {f.array_max} items")
            if not f.static and not f.tail:
                acc, nbits = _put(acc, nbits, len(items), _len_bits(f.array_max))
            for item in items:
                acc, nbits = _put(acc, nbits, raw_of(item), f.bitlen)
        pad = -nbits % 8
        return (acc << pad).to_bytes((nbits + pad) // 8, "big")

    def decode(self, payload: bytes | bytearray) -> tuple:
        total = len(payload) * 8
        stream = int.from_bytes(payload, "big")
        pos = 0
        out: list = []
        for f, raw_of, value_of in self._plan:
            if raw_of is None:  # void padding
                pos += f.bitlen
                continue
            if f.array_max == 0:
                raw, pos = _take(stream, total, pos, f.bitlen)
                out.append(raw if value_of is None else value_of(raw))
                continue
            if f.static:
                count = f.array_max
            elif f.tail:
                count = -1
            else:
                count, pos = _take(stream, total, pos, _len_bits(f.array_max))
                if count > f.array_max:
                    raise PayloadError(f"{self.dtype.full_name}.{f.name}: length {count} > {f.array_max}")
            items: list = []
            while (count < 0 and total - pos >= 8) or len(items) < count:
                if count < 0 and len(items) == f.array_max:
                    raise PayloadError(f"{self.dtype.full_name}.{f.name}: more than {f.array_max} items")
                raw, pos = _take(stream, total, pos, f.bitlen)
                items.append(raw if value_of is None else value_of(raw))
            out.append(items)
        return tuple(out)


# --- primitives: one value's n-bit pattern and back, chosen once per field ---------------------
_U32L, _F32L = struct.Struct("<L"), struct.Struct("<f")
_U64L, _F64L = struct.Struct("<Q"), struct.Struct("<d")


def _raw_of(t: PrimitiveType | VoidType) -> Callable[[float | int | bool], int] | None:
    """The function from a value to its n-bit unsigned pattern, after dronecan's cast (saturate or
    truncate); None for void padding."""
    if isinstance(t, VoidType):
        return None
    n = t.bitlen
    if t.kind == PrimitiveType.KIND_BOOLEAN:
        return lambda value: 1 if value else 0
    if t.kind == PrimitiveType.KIND_FLOAT:
        if n == 16:
            return lambda value: f16_from_f32(cast(float(value), t))
        u, f = (_U32L, _F32L) if n == 32 else (_U64L, _F64L)
        return lambda value: u.unpack(f.pack(cast(float(value), t)))[0]
    wrap = 1 << n

    def raw(value: float | int | bool) -> int:
        v = cast(int(value), t)
        return v + wrap if v < 0 else v

    return raw


def _value_of(t: PrimitiveType | VoidType) -> Callable[[int], float | int | bool] | None:
    """The function from an n-bit pattern to its value; None where the pattern is the value
    (unsigned integers, void)."""
    if not isinstance(t, PrimitiveType):
        return None
    n = t.bitlen
    if t.kind == PrimitiveType.KIND_BOOLEAN:
        return bool
    if t.kind == PrimitiveType.KIND_SIGNED_INT:
        half, wrap = 1 << (n - 1), 1 << n
        return lambda raw: raw - wrap if raw >= half else raw
    if t.kind == PrimitiveType.KIND_FLOAT:
        if n == 16:
            return f32_from_f16
        u, f = (_U32L, _F32L) if n == 32 else (_U64L, _F64L)
        return lambda raw: f.unpack(u.pack(raw))[0]
    return None


def _put(acc: int, nbits: int, raw: int, n: int) -> tuple[int, int]:
    """Append an n-bit value lowest byte first (DroneCAN v0 little-endian bit order)."""
    while n > 8:
        acc = (acc << 8) | (raw & 0xFF)
        raw >>= 8
        n -= 8
        nbits += 8
    return (acc << n) | raw, nbits + n


def _take(stream: int, total: int, pos: int, n: int) -> tuple[int, int]:
    """Read an n-bit value written by `_put` at bit `pos` of a `total`-bit stream."""
    if pos + n > total:
        raise PayloadError(f"payload too short: need {pos + n} bits, have {total}")
    raw = 0
    shift = 0
    while n > 8:
        raw |= ((stream >> (total - pos - 8)) & 0xFF) << shift
        pos += 8
        shift += 8
        n -= 8
    raw |= ((stream >> (total - pos - n)) & ((1 << n) - 1)) << shift
    return raw, pos + n
