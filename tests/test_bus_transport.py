"""Bad input on the bus: each kind counted and dropped, never a crash, never a wrong command."""

from __future__ import annotations

import random
import socket
from types import SimpleNamespace

import can
import dronecan
import msgpack
import pytest
from dronecan.transport import Transfer

from thruster_bus.bus import MULTICAST_GROUP, BusConfig, BusKind, free_udp_port, open_bus
from thruster_bus.codec import CompiledCodec
from thruster_bus.esc_node import SimulatedEscs
from thruster_bus.messages import (
    COMMAND_SCALE,
    NODE_STATUS,
    RAW_COMMAND,
    DataTypeSpec,
    NodeStatus,
    decode_raw_command,
    encode_raw_command,
)
from thruster_bus.nodes import AUTOPILOT_NODE_ID, TRANSFER_TIMEOUT_S
from thruster_bus.transport import RxError, RxTransfer, Transport

CMD = [100, -200, 8191, -8191, 0, 1, 2, 3]


def frames(
    spec: DataTypeSpec, payload: bytes, tid: int, source: int = AUTOPILOT_NODE_ID
) -> list[can.Message]:
    """A transfer framed by dronecan (tail bytes, toggle, transfer id, CRC)."""
    t = Transfer(transfer_id=tid, source_node_id=source, transfer_priority=8)
    t.payload, t.data_type_id, t.data_type_crc = payload, spec.dtid, spec.base_crc
    return [
        can.Message(arbitration_id=f.message_id, data=f.bytes, is_extended_id=True) for f in t.to_frames()
    ]


def edited(msg: can.Message, index: int, xor: int) -> can.Message:
    data = bytearray(msg.data)
    data[index] ^= xor
    return can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=True)


class Rig:
    """A sender bus and a receiving ESC-side transport on one virtual channel, on a test clock."""

    def __init__(self, channel: str) -> None:
        self.now = 0.0
        self.tx = can.Bus(interface="virtual", channel=channel)
        self.rx = Transport(can.Bus(interface="virtual", channel=channel), [20], clock=lambda: self.now)
        self.commands: list[list[int]] = []
        self.node_status: list[NodeStatus] = []
        self.rx.on_message(RAW_COMMAND, lambda r: self.commands.append(decode_raw_command(r.payload)))
        self.rx.on_message(NODE_STATUS, lambda r: self.node_status.append(NodeStatus.decode(r.payload)))

    def send(self, *msgs: can.Message) -> None:
        for m in msgs:
            self.tx.send(m)
        self.rx.poll()

    def close(self) -> None:
        self.tx.shutdown()
        self.rx.close()

    def only(self, kind: RxError, count: int) -> None:
        counts = self.rx.errors.as_dict()
        assert counts[kind.name] == count, counts
        assert self.rx.errors.total == count, counts


@pytest.fixture
def rig(request):
    r = Rig(request.node.name)
    yield r
    r.close()


def test_a_clean_transfer_arrives(rig):
    rig.send(*frames(RAW_COMMAND, encode_raw_command(CMD), 3))
    assert rig.commands == [CMD]
    rig.only(RxError.GARBAGE_FRAME, 0)


@pytest.mark.parametrize(
    "msg",
    [
        can.Message(arbitration_id=0x123, data=b"\x01\x02\xc0", is_extended_id=False),  # 11-bit id
        can.Message(arbitration_id=0x1F04060A, is_remote_frame=True, dlc=3, is_extended_id=True),
        can.Message(arbitration_id=0x1F04060A, is_error_frame=True, is_extended_id=True),
        can.Message(arbitration_id=0x1F04060A, data=b"", is_extended_id=True),  # no tail byte
        can.Message(arbitration_id=0x1F04060A, data=bytes(12) + b"\xc0", is_fd=True, is_extended_id=True),
        can.Message(arbitration_id=0x1F040680, data=b"\x01\xc0", is_extended_id=True),  # service from node 0
    ],
    ids=["std-id", "remote", "error", "empty", "fd", "anonymous-service"],
)
def test_garbage_frames(rig, msg):
    rig.send(msg)
    rig.only(RxError.GARBAGE_FRAME, 1)
    assert rig.commands == []


def test_unknown_data_type_ids(rig):
    unknown = next(d for d in range(20000, 65536) if (d, 1) not in dronecan.DATATYPES)
    spec = DataTypeSpec("no.such.Type", unknown, False, 0, RAW_COMMAND.dtype)
    rig.send(*frames(spec, b"\x01\x02", 0))  # single frame
    rig.send(*frames(spec, bytes(20), 1))  # three frames, counted once
    rig.only(RxError.UNKNOWN_DATA_TYPE, 2)


def test_truncated_transfers_restart_and_time_out(rig):
    first = frames(RAW_COMMAND, encode_raw_command(CMD), 4)
    rig.send(*first[:2])
    rig.send(*frames(RAW_COMMAND, encode_raw_command(CMD[::-1]), 5))  # a new start abandons tid 4
    assert rig.commands == [CMD[::-1]]
    rig.only(RxError.TRUNCATED_TRANSFER, 1)
    rig.send(*frames(RAW_COMMAND, encode_raw_command(CMD), 6)[:2])
    rig.now += TRANSFER_TIMEOUT_S + 0.2
    rig.rx.poll()
    rig.only(RxError.TRUNCATED_TRANSFER, 2)
    assert rig.commands == [CMD[::-1]]


def test_bad_crc(rig):
    f = frames(RAW_COMMAND, encode_raw_command(CMD), 7)
    rig.send(f[0], edited(f[1], 0, 0x04), f[2])  # one payload bit
    rig.send(edited(f[0], 0, 0x01), f[1], f[2])  # the CRC itself
    rig.only(RxError.BAD_CRC, 2)
    assert rig.commands == []


def test_toggle_errors(rig):
    f = frames(RAW_COMMAND, encode_raw_command(CMD), 8)
    rig.send(f[0], edited(f[1], -1, 0x20), f[2])  # frame 2 with the wrong toggle: dropped, transfer lost
    assert rig.commands == [] and rig.rx.errors[RxError.TOGGLE_ERROR] >= 1
    rig.rx.errors.reset()
    f = frames(RAW_COMMAND, encode_raw_command(CMD), 9)
    rig.send(f[0], f[1], f[1], f[2])  # a duplicated frame does no harm
    assert rig.commands == [CMD]
    counts = rig.rx.errors.as_dict()
    assert counts["TOGGLE_ERROR"] == 1 and counts["TRUNCATED_TRANSFER"] == 1  # the tid 8 transfer, abandoned
    assert rig.rx.errors.total == 2


def test_transfer_id_errors(rig):
    f = frames(RAW_COMMAND, encode_raw_command(CMD), 10)
    rig.send(f[0], edited(f[1], -1, 0x01), f[2])  # frame 2 carries transfer id 11: not this transfer's
    assert rig.commands == []
    assert rig.rx.errors[RxError.TRANSFER_ID_ERROR] == 1
    rig.rx.errors.reset()
    rig.send(*frames(RAW_COMMAND, encode_raw_command(CMD), 12)[1:])  # its start was lost
    rig.only(RxError.TRANSFER_ID_ERROR, 2)
    assert rig.commands == []


def test_malformed_payloads(rig):
    too_many = CompiledCodec(RAW_COMMAND.dtype).encode(([1] * 20,)) + bytes(3)  # 21+ commands, CRC fine
    rig.send(*frames(RAW_COMMAND, too_many, 13))
    bad_mode = NodeStatus(1).encode()[:4] + bytes([0b00101000, 0, 0])  # mode 5 is not defined
    rig.send(*frames(NODE_STATUS, bad_mode, 0, source=21))
    rig.send(*frames(NODE_STATUS, b"\x01\x02", 1, source=21))  # 16 of its 56 bits
    rig.only(RxError.MALFORMED_PAYLOAD, 3)
    assert rig.commands == [] and rig.node_status == []


class RecordingBackend:
    """Remembers every command the ESC nodes pass on (the test's stand-in for thrusters)."""

    def __init__(self) -> None:
        self.calls: list[tuple[int, float]] = []

    def set_command(self, index: int, value: float) -> None:
        self.calls.append((index, value))

    def telemetry(self, index: int):
        return SimpleNamespace(rpm=0.0, current_A=0.1, voltage_V=16.0, temperature_C=10.0, power_pct=0.0)

    def set_fault(self, index, kind, loss, tau_s, period_s, duty) -> None:
        raise ValueError("no faults here")


def test_random_corruption_never_delivers_a_wrong_command(request):
    rng = random.Random(2024)
    tx = can.Bus(interface="virtual", channel=request.node.name)
    backend = RecordingBackend()
    escs = SimulatedEscs(can.Bus(interface="virtual", channel=request.node.name), backend, clock=lambda: 0.0)
    sent: set[tuple[float, ...]] = set()
    for tid in range(400):
        cmd = [rng.randrange(-8191, 8192) for _ in range(8)]
        sent.add(tuple(c / COMMAND_SCALE for c in cmd))
        f = frames(RAW_COMMAND, encode_raw_command(cmd), tid % 32)
        roll = rng.random()
        if roll < 0.3:  # flip a random bit anywhere, tail byte included
            i = rng.randrange(len(f))
            f[i] = edited(f[i], rng.randrange(len(f[i].data)), 1 << rng.randrange(8))
        elif roll < 0.45:
            del f[rng.randrange(len(f))]
        elif roll < 0.55:
            i = rng.randrange(len(f))
            f.insert(i, f[i])
        elif roll < 0.65:
            rng.shuffle(f)
        for m in f:
            tx.send(m)
        escs.poll()
    calls = backend.calls
    assert len(calls) % 8 == 0 and escs.commands_received >= 100, "the clean transfers got through"
    delivered = [tuple(v for _, v in calls[k : k + 8]) for k in range(0, len(calls), 8)]
    assert all([i for i, _ in calls[k : k + 8]] == list(range(8)) for k in range(0, len(calls), 8))
    assert all(vector in sent for vector in delivered)
    assert escs.transport.errors.total > 0
    tx.shutdown()
    escs.close()


def test_udp_datagrams_that_are_not_frames():
    port = free_udp_port()
    rx = Transport(open_bus(BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, port)), [20])
    got: list[RxTransfer] = []
    rx.on_message(RAW_COMMAND, got.append)
    tx = open_bus(BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, port))
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            raw.setsockopt(
                socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1")
            )  # the bus is on lo
            raw.sendto(b"\x00garbage\xff", (MULTICAST_GROUP, port))
            raw.sendto(msgpack.packb({"not": "a frame"}), (MULTICAST_GROUP, port))
        for m in frames(RAW_COMMAND, encode_raw_command(CMD), 0):  # then a good transfer
            tx.send(m)
        while not got:
            assert rx.poll(timeout=2.0) > 0, "the good transfer never came"
        assert decode_raw_command(got[0].payload) == CMD
        assert rx.errors[RxError.GARBAGE_FRAME] == 2 and rx.errors.total == 2
    finally:
        rx.close()
        tx.shutdown()
