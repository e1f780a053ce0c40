"""The codec's float16 conversion against dronecan's, bit for bit."""

from __future__ import annotations

import math
import random
import struct

from dronecan import transport as dt

from thruster_bus.codec import f16_from_f32, f32_from_f16


def _bits(x: float) -> int:
    return struct.unpack("=I", struct.pack("=f", x))[0]


def test_every_float16_reads_as_dronecan_reads_it() -> None:
    for h in range(1 << 16):
        assert _bits(f32_from_f16(h)) == _bits(dt.f32_from_f16(h)), hex(h)


def test_floats_round_to_float16_as_dronecan_rounds_them() -> None:
    rng = random.Random(11)
    values = [
        0.0,
        -0.0,
        math.inf,
        -math.inf,
        math.nan,
        65504.0,
        65519.0,
        65520.0,
        -65520.0,
        1e-8,
        6e-8,
        5.96e-8,
        2.98e-8,
        3.4e38,
        -3.4e38,
    ]
    values += [f32_from_f16(h) for h in range(1 << 16)]  # every float16 exactly
    values += [rng.uniform(-70000, 70000) for _ in range(20000)]
    values += [math.ldexp(rng.uniform(-1, 1), rng.randrange(-30, 20)) for _ in range(20000)]
    for x in values:
        assert f16_from_f32(x) == dt.f16_from_f32(x), x
