"""Fuzz inputs for every input the vehicle has, drawn from a `random.Random`.

Tests run them from seeds hypothesis draws, the benchmark from seeded RNGs: one generator, so the
CI run and the long run try the same kinds of input.

MAVLink (`MavlinkInputs.datagrams`): random bytes; valid frames of every message the vehicle
handles (and any other `common` message) with extreme fields (NaN, ±inf, float32 and integer
limits, the magic numbers the handlers test for) and right or wrong target ids; random payloads
under a correct CRC (they reach pymavlink's unpacker); mutated frames (bit flips, inserted,
deleted and repeated bytes, a changed length or flag byte, with and without the CRC repaired);
several frames and junk in one datagram; scripted mission uploads. With a signing key, some frames
are genuine (signed with the key, fresh), the rest are hostile: unsigned, signed with another key,
replays of genuine frames the vehicle accepted, or genuine frames edited after signing.

CAN (`CanInputs.frames`): random classic/FD/remote/error/11-bit frames, and DroneCAN transfers
(RawCommand, esc.Status, NodeStatus, param.GetSet, unknown types) with structural faults: frames
lost, repeated, reordered, truncated; tail byte, toggle or transfer id edited; payload bytes
edited (the multi-frame CRC must catch those).

Files (`param_text`, `mission_text`): MAVProxy parameter files and QGC WPL 110 missions with good
and hostile lines (NaN, ±inf, huge numbers, wrong types, wrong column counts, too many items).
"""

from __future__ import annotations

import math
import random
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import can

from obfn_protocol import params as P
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.mission import COMMAND_RULES, MAX_MISSION_ITEMS, WPL_HEADER
from obfn_protocol.signing import signing_timestamp
from thruster_bus.messages import (
    COMMAND_SCALE,
    ESC_STATUS,
    NODE_STATUS,
    PARAM_GETSET,
    RAW_COMMAND,
    DataTypeSpec,
    EscStatus,
    GetSetRequest,
    GetSetResponse,
    encode_raw_command,
)
from thruster_bus.nodes import AUTOPILOT_NODE_ID, ESC_NODE_IDS
from thruster_bus.transport import transfer_frames

KEY = bytes(range(1, 33))  # the vehicle's signing key in signed runs
WRONG_KEY = bytes(range(101, 133))
VEHICLE_ID = (1, 1)
GCS_ID = (255, mavlink.MAV_COMP_ID_MISSIONPLANNER)

F32_MAX = 3.4028234663852886e38
FLOATS = (
    math.nan,
    math.inf,
    -math.inf,
    0.0,
    -0.0,
    1.0,
    -1.0,
    0.5,
    2.0,
    F32_MAX,
    -F32_MAX,
    1e-45,
    1.17e-38,
    16777217.0,
    1e12,
    -1e12,
    2.0**31,
    -(2.0**31),
)
# what the handlers compare against: modes, the force-arm magic, units, PWM limits, stream ids, ...
MAGIC = (
    3.0,
    9.0,
    16.0,
    1.0,
    0.0,
    21196.0,
    101.0,
    5.0,
    7.0,
    8.0,
    9.5,
    1100.0,
    1500.0,
    1900.0,
    30.0,
    32.0,
    33.0,
    148.0,
    290.0,
    291.0,
    245.0,
    100.0,
    -100.0,
    -1.0,
    -2.0,
    1e4,
    1e6,
    1e10,
    255.0,
    256.0,
)
SUPPORTED_COMMANDS = (
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
    mavlink.MAV_CMD_DO_SET_MODE,
    mavlink.MAV_CMD_MISSION_START,
    mavlink.MAV_CMD_DO_SET_MISSION_CURRENT,
    mavlink.MAV_CMD_DO_MOTOR_TEST,
    mavlink.MAV_CMD_REQUEST_MESSAGE,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_PREFLIGHT_STORAGE,
    mavlink.MAV_CMD_INJECT_FAILURE,
)
PARAM_NAMES = tuple(d.name for d in P.REGISTRY)
INT_RANGES = {
    "int8_t": (-(2**7), 2**7 - 1),
    "uint8_t": (0, 2**8 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
    "uint64_t": (0, 2**64 - 1),
}
ALL_IDS = tuple(sorted(mavlink.mavlink_map))
V2_HEADER = mavlink.HEADER_LEN_V2


def _float(rng: random.Random) -> float:
    roll = rng.random()
    if roll < 0.35:
        return rng.choice(FLOATS)
    if roll < 0.7:
        return rng.choice(MAGIC)
    return float(struct.unpack("<f", struct.pack("<f", rng.uniform(-1e4, 1e4)))[0])


def _int(rng: random.Random, ftype: str, name: str) -> int:
    lo, hi = INT_RANGES[ftype]
    roll = rng.random()
    if name == "target_system":
        return rng.choice((0, 0, 1, 1, 1, 2, 255, rng.randint(lo, hi)))
    if name == "target_component":
        return rng.choice((0, 1, 1, 1, 2, 190, rng.randint(lo, hi)))
    if name == "command":
        return rng.choice(SUPPORTED_COMMANDS) if roll < 0.8 else rng.randint(lo, hi)
    if name in ("mission_type",):
        return rng.choice((0, 0, 0, 1, 2, 255, rng.randint(lo, hi)))
    if name == "frame":
        return rng.choice((mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_MISSION, 0, rng.randint(lo, hi)))
    if name == "param_type":
        return rng.choice((mavlink.MAV_PARAM_TYPE_REAL32,) * 4 + (rng.randint(lo, hi),))
    if name in ("seq", "count", "start_index", "end_index", "param_index"):
        return max(
            lo, min(hi, rng.choice((0, 0, 1, 2, 3, -1, 1999, 2000, 2001, hi, lo, rng.randint(lo, hi))))
        )
    if name == "type":  # HEARTBEAT: mostly a ground station
        return rng.choice((mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_GCS, rng.randint(lo, hi)))
    if name in ("x", "y"):
        return rng.choice((0, 10_000, -10_000, lo, hi, rng.randint(lo, hi)))
    if roll < 0.3:
        return rng.choice((lo, hi, 0, 1))
    return rng.randint(lo, hi)


def _string(rng: random.Random, length: int, name: str) -> bytes:
    if name == "param_id" and rng.random() < 0.8:
        return rng.choice(PARAM_NAMES).encode()
    n = rng.randint(0, length)
    if rng.random() < 0.5:
        return bytes(b % 95 + 32 for b in rng.randbytes(n))
    return rng.randbytes(n).replace(b"\0", b"\1")


def random_message(rng: random.Random, msg_id: int) -> mavlink.MAVLink_message:
    """A message of type `msg_id` with every field drawn from the extreme/magic pools."""
    cls = mavlink.mavlink_map[msg_id]
    values: list[object] = []
    for i, (name, ftype) in enumerate(zip(cls.fieldnames, cls.fieldtypes)):
        length = cls.array_lengths[cls.orders[i]]
        if ftype == "char":
            values.append(_string(rng, max(length, 1), name))
        elif ftype in ("float", "double"):
            values.append([_float(rng) for _ in range(length)] if length else _float(rng))
        else:
            values.append(
                [_int(rng, ftype, name) for _ in range(length)] if length else _int(rng, ftype, name)
            )
    return cls(*values)


def _near(rng: random.Random, values: Sequence[float]) -> float:
    """Mostly one of the plausible `values`, sometimes an extreme or magic number."""
    return rng.choice(values) if rng.random() < 0.85 else _float(rng)


def near_valid_command(rng: random.Random, stream_ids: Sequence[int]) -> mavlink.MAVLink_message:
    """A COMMAND_LONG or COMMAND_INT a ground station could send, a parameter or two off."""
    streams = [float(i) for i in stream_ids] + [148.0, 9999.0]
    intervals = (-1.0, 0.0, 1e4, 1e5, 1e6, 5e6, 2.0**31 - 1, 2.0**31, 3e9, 1e12, 9e3, math.nan, math.inf)
    table: dict[int, tuple[Sequence[float], ...]] = {
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM: ((0.0, 1.0, 2.0), (0.0, 21196.0)),
        mavlink.MAV_CMD_DO_SET_MODE: ((1.0, 0.0, 129.0, 81.0), (3.0, 9.0, 16.0, 4.0, 0.0)),
        mavlink.MAV_CMD_MISSION_START: ((0.0, 1.0, 2.0, -1.0), (0.0, 1.0, 5.0, -1.0)),
        mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: ((0.0, 1.0, 2.0, 3.0, -1.0),),
        mavlink.MAV_CMD_DO_MOTOR_TEST: (
            (1.0, 4.0, 8.0, 0.0, 9.0),
            (0.0, 1.0, 2.0),
            (50.0, -100.0, 100.0, 1100.0, 1900.0, 1500.0, 101.0),
            (1.0, 30.0, 0.0, 31.0, 0.001),
            (1.0, 2.0, 8.0, 0.0),
        ),
        mavlink.MAV_CMD_REQUEST_MESSAGE: (streams,),
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: ((1.0, 0.0),),
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: (streams, intervals),
        mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: (streams,),
        mavlink.MAV_CMD_PREFLIGHT_STORAGE: ((0.0, 1.0, 2.0, 3.0), (0.0, 1.0, -1.0, 2.0)),
        mavlink.MAV_CMD_INJECT_FAILURE: (
            (101.0, 100.0),
            tuple(float(k) for k in range(8)),
            (0.0, 1.0, 8.0, 9.0),
        ),
    }
    command = rng.choice(list(table))
    p = [_near(rng, values) for values in table[command]]
    p += [0.0 if rng.random() < 0.8 else _float(rng) for _ in range(7 - len(p))]
    if rng.random() < 0.7:
        return mavlink.MAVLink_command_long_message(
            1, rng.choice((0, 1, 1)), command, rng.choice((0, 0, 1)), *p
        )
    x, y = (int(v) if math.isfinite(v) and abs(v) < 2**31 else 0 for v in p[4:6])
    return mavlink.MAVLink_command_int_message(
        1, 1, mavlink.MAV_FRAME_LOCAL_NED, command, 0, 0, *p[:4], x, y, p[6]
    )


def near_valid_param_set(rng: random.Random) -> mavlink.MAVLink_param_set_message:
    """A PARAM_SET of a real parameter, in range or just outside, mostly REAL32."""
    d = rng.choice(P.REGISTRY)
    roll = rng.random()
    if roll < 0.6:
        value = (
            rng.uniform(d.minimum, d.maximum) if d.type is float else float(rng.randint(d.minimum, d.maximum))
        )
    elif roll < 0.8:
        value = rng.choice((d.minimum, d.maximum, d.minimum - 1.0, d.maximum * 2.0 + 1.0, d.default + 0.5))
    else:
        value = _float(rng)
    if d.name == "SYS_FAILURE_EN" and rng.random() < 0.7:
        value = 1.0  # unlock fault injection, so INJECT_FAILURE gets past its first check
    ptype = mavlink.MAV_PARAM_TYPE_REAL32 if rng.random() < 0.9 else rng.choice((1, 2, 5, 6, 10))
    return mavlink.MAVLink_param_set_message(1, 1, d.name.encode(), value, ptype)


def fix_crc(frame: bytearray) -> None:
    """Recompute a MAVLink 2 frame's CRC (with its message's CRC extra) in place, if it has one."""
    if len(frame) < V2_HEADER + 2 or frame[0] != mavlink.PROTOCOL_MARKER_V2:
        return
    n = frame[1]
    msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16)
    cls = mavlink.mavlink_map.get(msg_id)
    if cls is None or len(frame) < V2_HEADER + n + 2:
        return
    crc = mavlink.x25crc(bytes(frame[1 : V2_HEADER + n]))
    crc.accumulate(bytes((cls.crc_extra,)))
    frame[V2_HEADER + n : V2_HEADER + n + 2] = struct.pack("<H", crc.crc)


def raw_frame(rng: random.Random, msg_id: int, system: int, component: int) -> bytes:
    """A MAVLink 2 frame of `msg_id` whose payload is random bytes of random length, under a valid CRC."""
    full = mavlink.mavlink_map[msg_id].unpacker.size
    n = min(rng.choice((0, 1, full, full, rng.randint(0, 255))), 255)
    payload = rng.randbytes(n)
    header = bytes(
        (
            mavlink.PROTOCOL_MARKER_V2,
            len(payload),
            0,
            0,
            rng.randrange(256),
            system,
            component,
            msg_id & 0xFF,
            (msg_id >> 8) & 0xFF,
            msg_id >> 16,
        )
    )
    frame = bytearray(header + payload + b"\0\0")
    fix_crc(frame)
    return bytes(frame)


def mutate(rng: random.Random, frame: bytes, others: Sequence[bytes] = ()) -> bytes:
    """One to three byte-level edits; the CRC is repaired half the time so the edit reaches the decoder."""
    b = bytearray(frame)
    for _ in range(rng.randint(1, 3)):
        op = rng.randrange(9)
        i = rng.randrange(len(b)) if b else 0
        if op == 0 and b:
            b[i] ^= 1 << rng.randrange(8)
        elif op == 1 and b:
            b[i] = rng.randrange(256)
        elif op == 2:
            b[i:i] = rng.randbytes(rng.randint(1, 8))
        elif op == 3 and b:
            del b[i : i + rng.randint(1, 8)]
        elif op == 4 and b:
            del b[rng.randrange(len(b)) :]  # truncated
        elif op == 5 and len(b) > 1:
            b[1] = rng.randrange(256)  # length byte
        elif op == 6 and len(b) > 2:
            b[2] = rng.choice(
                (0, 1, 2, 0x80, rng.randrange(256))
            )  # incompat flags (signed bit, unknown bits)
        elif op == 7 and b:
            j = rng.randrange(len(b))
            b[i:i] = b[j : j + rng.randint(1, 16)]  # repeated bytes
        elif op == 8 and others:
            other = rng.choice(others)
            cut = rng.randrange(len(other) + 1)
            b = b[: rng.randrange(len(b) + 1)] + bytearray(other[cut:])  # spliced with another frame
    if rng.random() < 0.5:
        fix_crc(b)
    return bytes(b)


@dataclass
class MavlinkInputs:
    """Draws MAVLink datagrams; with `signed`, also makes genuine (keyed, fresh) frames.

    `genuine` holds every genuine frame made; `accepted` (filled by the target) the genuine frames
    the vehicle took, from which replays are drawn.
    """

    handled_ids: tuple[int, ...]
    stream_ids: tuple[int, ...] = ()
    signed: bool = False
    genuine_share: float = 0.25  # of frames, in a signed run
    genuine: set[bytes] = field(default_factory=set)
    accepted: list[bytes] = field(default_factory=list)
    _corpus: list[bytes] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._plain = mavlink.MAVLink(None, *GCS_ID)
        self._keyed = self._signer(KEY, link_id=3)
        self._forger = self._signer(WRONG_KEY, link_id=3)

    @staticmethod
    def _signer(key: bytes, link_id: int) -> mavlink.MAVLink:
        m = mavlink.MAVLink(None, *GCS_ID)
        m.signing.secret_key, m.signing.sign_outgoing, m.signing.link_id = key, True, link_id
        m.signing.timestamp = signing_timestamp(time.time())
        return m

    def _pick_id(self, rng: random.Random) -> int:
        return rng.choice(self.handled_ids) if rng.random() < 0.8 else rng.choice(ALL_IDS)

    def _encode(self, rng: random.Random, msg: mavlink.MAVLink_message) -> bytes:
        """Pack as a genuine, hostile or (unsigned run) plain frame from a random sender."""
        if not self.signed:
            enc = self._plain
        elif rng.random() < self.genuine_share:
            enc = self._keyed
        else:
            enc = rng.choice((self._plain, self._forger))
        anyone = (rng.randrange(256), rng.randrange(256))
        enc.srcSystem, enc.srcComponent = rng.choice((GCS_ID, GCS_ID, (254, 1), VEHICLE_ID, anyone))
        try:
            frame = msg.pack(enc, force_mavlink1=rng.random() < 0.05)
        except (struct.error, OverflowError, ValueError, TypeError):
            return b""
        enc.seq = (enc.seq + 1) & 0xFF
        if enc is self._keyed:
            self.genuine.add(frame)
        if len(self._corpus) < 512:
            self._corpus.append(frame)
        else:
            self._corpus[rng.randrange(512)] = frame
        return frame

    def frame(self, rng: random.Random) -> bytes:
        """One frame of any kind (possibly junk)."""
        roll = rng.random()
        if roll < 0.15:
            return self._encode(rng, near_valid_command(rng, self.stream_ids))
        if roll < 0.25:
            return self._encode(rng, near_valid_param_set(rng))
        if roll < 0.45:
            return self._encode(rng, random_message(rng, self._pick_id(rng)))
        if roll < 0.6:
            return raw_frame(rng, self._pick_id(rng), *rng.choice((GCS_ID, VEHICLE_ID)))
        if roll < 0.85 and self._corpus:
            return mutate(rng, rng.choice(self._corpus), self._corpus)
        if self.signed and self.accepted and roll < 0.95:
            return rng.choice(self.accepted)  # replay of a frame the vehicle took
        return rng.randbytes(rng.randint(0, 280))

    def upload(self, rng: random.Random) -> list[bytes]:
        """A scripted mission upload: MISSION_COUNT then its items in order, good and bad."""
        n = rng.randint(0, 4)
        out = [self._encode(rng, mavlink.MAVLink_mission_count_message(1, 1, n, 0))]
        rules = list(COMMAND_RULES)
        for seq in range(n):
            command = rng.choice(rules) if rng.random() < 0.9 else rng.randrange(65536)
            frame = mavlink.MAV_FRAME_LOCAL_NED if rng.random() < 0.9 else rng.randrange(256)
            p = [
                rng.choice((0.0, 1.0, 0.5, 2.0, 3.0, math.nan)) if rng.random() < 0.9 else _float(rng)
                for _ in range(4)
            ]
            z = rng.uniform(0.0, 50.0) if rng.random() < 0.9 else _float(rng)
            item = mavlink.MAVLink_mission_item_int_message(
                1,
                1,
                seq,
                frame,
                command,
                0,
                1,
                *p,
                rng.randint(-(10**6), 10**6),
                rng.randint(-(10**6), 10**6),
                z,
                0,
            )
            out.append(self._encode(rng, item))
        return out

    def datagrams(self, rng: random.Random) -> list[bytes]:
        """The next input: usually one datagram of one to four frames, sometimes a scripted exchange."""
        if rng.random() < 0.05:
            return self.upload(rng)
        parts = [self.frame(rng) for _ in range(rng.choice((1, 1, 1, 2, 3, 4)))]
        if rng.random() < 0.2:
            parts.insert(rng.randrange(len(parts) + 1), rng.randbytes(rng.randint(1, 20)))
        return [b"".join(parts)]


# --- sensor link -----------------------------------------------------------------------------------
SENSOR_IDS = (
    mavlink.MAVLINK_MSG_ID_HIL_SENSOR,
    mavlink.MAVLINK_MSG_ID_ODOMETRY,
    mavlink.MAVLINK_MSG_ID_VISION_POSITION_ESTIMATE,
    mavlink.MAVLINK_MSG_ID_TIMESYNC,
)


def sensor_datagram(rng: random.Random, inputs: MavlinkInputs) -> bytes:
    """What the plant sends (HIL_SENSOR, ODOMETRY, VISION_POSITION_ESTIMATE, TIMESYNC) with extreme
    fields, mutated, mixed with other messages and junk."""
    parts: list[bytes] = []
    for _ in range(rng.randint(1, 6)):
        roll = rng.random()
        if roll < 0.6:
            parts.append(inputs._encode(rng, random_message(rng, rng.choice(SENSOR_IDS))))
        elif roll < 0.75:
            parts.append(raw_frame(rng, rng.choice(SENSOR_IDS), 1, mavlink.MAV_COMP_ID_IMU))
        elif roll < 0.9 and inputs._corpus:
            parts.append(mutate(rng, rng.choice(inputs._corpus), inputs._corpus))
        else:
            parts.append(rng.randbytes(rng.randint(0, 64)))
    return b"".join(parts)


# --- CAN ---------------------------------------------------------------------------------------------
UNKNOWN_DTID = 1999  # no DSDL message type has this id


def random_can_frame(rng: random.Random) -> can.Message:
    roll = rng.random()
    fd = roll < 0.1
    n = rng.choice((0, 1, 2, 7, 8, rng.randint(0, 8))) if not fd else rng.choice((12, 16, 24, 64))
    return can.Message(
        arbitration_id=rng.randrange(2**29) if rng.random() < 0.9 else rng.randrange(2**11),
        is_extended_id=rng.random() < 0.9,
        is_remote_frame=rng.random() < 0.05,
        is_error_frame=rng.random() < 0.05,
        is_fd=fd,
        data=rng.randbytes(n),
        check=False,
    )


@dataclass
class CanInputs:
    """Draws CAN frames. `sent_commands` holds every genuine RawCommand (as the ESCs' values)."""

    sent_commands: set[tuple[float, ...]] = field(default_factory=set)
    _tid: int = 0

    def _next_tid(self) -> int:
        self._tid = (self._tid + 1) & 0x1F
        return self._tid

    def genuine_command(self, rng: random.Random, source: int = AUTOPILOT_NODE_ID) -> list[can.Message]:
        cmd = [rng.choice((-8191, 8191, 0, rng.randint(-8191, 8191))) for _ in range(len(ESC_NODE_IDS))]
        self.sent_commands.add(tuple(max(-1.0, c / COMMAND_SCALE) for c in cmd))
        return transfer_frames(RAW_COMMAND, encode_raw_command(cmd), self._next_tid(), source, priority=2)

    def transfer(self, rng: random.Random) -> list[can.Message]:
        """A well-formed transfer of a type the bus carries (or an unknown one)."""
        roll = rng.random()
        if roll < 0.35:
            return self.genuine_command(rng)
        esc = rng.randrange(len(ESC_NODE_IDS))
        node = ESC_NODE_IDS[esc] if rng.random() < 0.9 else rng.randrange(1, 128)
        if roll < 0.5:
            status = EscStatus(
                rng.randrange(32) if rng.random() < 0.2 else esc,
                rng.randint(-(2**17), 2**17 - 1),
                _float(rng),
                _float(rng),
                _float(rng),
                rng.randrange(128),
                rng.randrange(2**32),
            )
            try:
                payload = status.encode()
            except (ValueError, OverflowError):
                return []
            return transfer_frames(ESC_STATUS, payload, self._next_tid(), node)
        if roll < 0.6:
            n = rng.choice((7, 7, 2, 9))  # NodeStatus is 56 bits; any byte pattern is a value
            payload = rng.randbytes(n)
            return transfer_frames(NODE_STATUS, payload, self._next_tid(), node)
        if roll < 0.8:
            name = rng.choice(
                ("FAULT_TYPE", "FAULT_LOSS", "FAULT_TAU", "FAULT_PERIOD", "FAULT_DUTY", "", "NOPE")
            )
            value = rng.choice((None, rng.randint(-10, 10), _float(rng), True))
            try:
                payload = GetSetRequest(name, value).encode()
            except (ValueError, OverflowError, TypeError):
                return []
            return transfer_frames(
                PARAM_GETSET, payload, self._next_tid(), AUTOPILOT_NODE_ID, dest=node, request=True
            )
        if roll < 0.9:
            try:
                name, value = rng.choice(("FAULT_TYPE", "FAULT_LOSS", "")), rng.choice((None, 1, 0.5))
                payload = GetSetResponse(name, value).encode()
            except (ValueError, OverflowError, TypeError):
                return []
            return transfer_frames(PARAM_GETSET, payload, rng.randrange(32), node, dest=AUTOPILOT_NODE_ID)
        spec = DataTypeSpec("unknown", UNKNOWN_DTID, False, 0x1234, RAW_COMMAND.dtype)
        return transfer_frames(spec, rng.randbytes(rng.randint(0, 20)), self._next_tid(), node)

    @staticmethod
    def damage(rng: random.Random, frames: list[can.Message], structural_only: bool) -> list[can.Message]:
        """Lose, repeat, reorder or truncate frames; edit tail bytes; (unless `structural_only`)
        edit payload bytes, which the multi-frame CRC must catch."""
        f = list(frames)
        op = rng.randrange(8 if structural_only else 10)
        if not f:
            return f
        i = rng.randrange(len(f))
        if op == 0:
            del f[i]
        elif op == 1:
            f.insert(i, f[i])
        elif op == 2:
            rng.shuffle(f)
        elif op == 3:
            del f[i:]
        elif op == 4:
            f[i] = _edited(f[i], len(f[i].data) - 1, 1 << rng.randrange(5))  # transfer id bits
        elif op == 5:
            f[i] = _edited(f[i], len(f[i].data) - 1, 0x20)  # toggle
        elif op == 6:
            f[i] = _edited(f[i], len(f[i].data) - 1, rng.choice((0x80, 0x40)))  # start / end of transfer
        elif op == 7:
            pass  # intact
        elif op == 8:
            f[i] = _edited(f[i], rng.randrange(max(len(f[i].data) - 1, 1)), 1 << rng.randrange(8))
        else:
            data = bytearray(f[i].data)
            if len(data) > 1:
                data[rng.randrange(len(data) - 1)] = rng.randrange(256)
            f[i] = can.Message(
                arbitration_id=f[i].arbitration_id, data=bytes(data), is_extended_id=True, check=False
            )
        return f

    def frames(self, rng: random.Random, structural_only: bool = False) -> list[can.Message]:
        """The next input: one random frame, or a transfer (damaged or intact)."""
        if rng.random() < 0.3 and not structural_only:
            return [random_can_frame(rng)]
        frames = self.transfer(rng)
        if rng.random() < 0.6:
            frames = self.damage(rng, frames, structural_only)
        return frames


def _edited(msg: can.Message, index: int, xor: int) -> can.Message:
    data = bytearray(msg.data)
    if data:
        data[max(index, 0)] ^= xor
    return can.Message(
        arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=msg.is_extended_id, check=False
    )


# --- files ---------------------------------------------------------------------------------------------
_NUMBERS = (
    "nan",
    "NaN",
    "inf",
    "-inf",
    "1e999",
    "-1e999",
    "1e308",
    "0x10",
    "1_000",
    "",
    "--1",
    "1,5",
    "1.5.2",
    "3",
    "0",
    "-0",
    "1",
    "2",
    "0.5",
    "400",
    "1e-9",
    "١",
    "abc",
    "True",
    "None",
)


def _number_text(rng: random.Random) -> str:
    roll = rng.random()
    if roll < 0.4:
        return rng.choice(_NUMBERS)
    if roll < 0.7:
        return repr(rng.choice(FLOATS + MAGIC))
    return repr(rng.uniform(-1e3, 1e3))


def param_text(rng: random.Random) -> str:
    """A MAVProxy parameter file, mostly good lines, some hostile."""
    lines = []
    for _ in range(rng.randint(0, 40)):
        roll = rng.random()
        name = (
            rng.choice(PARAM_NAMES) if rng.random() < 0.85 else rng.choice(("NOPE", "A" * 40, "x y", "#", ""))
        )
        if roll < 0.6:
            d = P.REGISTRY[PARAM_NAMES.index(name)] if name in PARAM_NAMES else None
            value = (
                rng.uniform(d.minimum, d.maximum)
                if d is not None and d.type is float
                else (rng.randint(int(d.minimum), int(d.maximum)) if d is not None else 1)
            )
            lines.append(f"{name} {value!r}{rng.choice(('', '  # comment', ','))}")
        elif roll < 0.85:
            lines.append(name + rng.choice((" ", "\t", ",")) + _number_text(rng))
        elif roll < 0.92:
            lines.append(rng.choice(("# comment", "", "   ", "A B C", "\x00\x01", "ÄÖÜ 1")))
        else:
            lines.append(" ".join(_number_text(rng) for _ in range(rng.randint(1, 4))))
    return "\n".join(lines) + rng.choice(("", "\n", "\r\n"))


def mission_text(rng: random.Random) -> str:
    """A QGC WPL 110 file: good items, hostile columns, or too many lines."""
    lines = [WPL_HEADER if rng.random() < 0.9 else rng.choice(("QGC WPL 100", "", "junk"))]
    n = rng.choice((0, 1, 3, 8, rng.randint(0, 20), MAX_MISSION_ITEMS + 1))
    rules = list(COMMAND_RULES)
    for seq in range(n):
        good = rng.random() < 0.85 or n > MAX_MISSION_ITEMS
        cols = [
            str(seq),
            "0",
            "1",
            str(rng.choice(rules)),
            "0",
            "1",
            "0",
            "nan",
            repr(rng.uniform(-100, 100)),
            repr(rng.uniform(-100, 100)),
            repr(rng.uniform(0, 100)),
            "1",
        ]
        if not good:
            k = rng.randrange(12)
            cols[k] = _number_text(rng)
            if rng.random() < 0.2:
                cols = cols[: rng.randrange(12)] if rng.random() < 0.5 else cols + ["1"]
        lines.append("\t".join(cols))
    return "\n".join(lines) + "\n"
