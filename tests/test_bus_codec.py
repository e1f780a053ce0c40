"""Serialisation and framing agree with the dronecan package bit for bit, both ways."""

from __future__ import annotations

import binascii
import random

import can
import dronecan
import numpy as np
import pytest
from dronecan.dsdl.common import crc16_from_bytes
from dronecan.transport import Frame, Transfer, bits_from_bytes, bytes_from_bits
from hypothesis import given, settings
from hypothesis import strategies as st

from thruster_bus.codec import CompiledCodec, PayloadError
from thruster_bus.commander import ThrusterCommander
from thruster_bus.messages import (
    COMMAND_SCALE,
    PARAM_GETSET,
    RAW_COMMAND,
    EscStatus,
    GetSetRequest,
    GetSetResponse,
    NodeHealth,
    NodeMode,
    NodeStatus,
    decode_raw_command,
    dronecan_parse,
    encode_raw_command,
)
from thruster_bus.nodes import AUTOPILOT_NODE_ID, ESC_NODE_IDS

esc = dronecan.uavcan.equipment.esc


def reference_bytes(value) -> bytes:
    return bytes(bytes_from_bits(value._pack(True)))


def reference_decode(full_name: str, payload: bytes):
    value = dronecan.TYPENAMES[full_name]()
    value._unpack(bits_from_bytes(payload), True)
    return value


ints14 = st.integers(-9000, 9000)  # beyond int14 on purpose: both must saturate alike


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.lists(ints14, min_size=0, max_size=20))
def test_raw_command_matches_dronecan(cmd):
    ours = encode_raw_command(cmd)
    assert ours == reference_bytes(esc.RawCommand(cmd=cmd))
    saturated = [min(max(c, -8192), 8191) for c in cmd]
    assert decode_raw_command(ours) == saturated
    assert list(reference_decode("uavcan.equipment.esc.RawCommand", ours).cmd) == saturated


finite16 = st.floats(-70000, 70000, allow_nan=False, width=32)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(
    st.integers(0, 2**32 - 1),
    finite16,
    finite16,
    finite16,
    st.integers(-140000, 140000),
    st.integers(0, 127),
    st.integers(0, 31),
)
def test_esc_status_matches_dronecan(errors, volts, amps, kelvin, rpm, power, index):
    ours = EscStatus(index, rpm, amps, volts, kelvin, power, errors).encode()
    ref = esc.Status(
        error_count=errors,
        voltage=volts,
        current=amps,
        temperature=kelvin,
        rpm=rpm,
        power_rating_pct=power,
        esc_index=index,
    )
    assert ours == reference_bytes(ref)
    back = EscStatus.decode(ours)
    theirs = reference_decode("uavcan.equipment.esc.Status", ours)
    assert (back.error_count, back.rpm, back.power_rating_pct, back.esc_index) == (
        theirs.error_count,
        theirs.rpm,
        theirs.power_rating_pct,
        theirs.esc_index,
    )
    assert (back.voltage_V, back.current_A, back.temperature_K) == (
        theirs.voltage,
        theirs.current,
        theirs.temperature,
    )
    assert back.rpm == min(max(rpm, -131072), 131071)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(
    st.integers(0, 2**32 - 1),
    st.sampled_from(list(NodeHealth)),
    st.sampled_from(list(NodeMode)),
    st.integers(0, 7),
    st.integers(0, 65535),
)
def test_node_status_matches_dronecan(uptime, health, mode, sub_mode, vendor):
    ours = NodeStatus(uptime, health, mode, sub_mode, vendor).encode()
    ref = dronecan.uavcan.protocol.NodeStatus(
        uptime_sec=uptime, health=health, mode=mode, sub_mode=sub_mode, vendor_specific_status_code=vendor
    )
    assert ours == reference_bytes(ref)
    assert NodeStatus.decode(ours) == NodeStatus(uptime, health, mode, sub_mode, vendor)


def test_getset_round_trips_through_dronecan_values():
    for value in (0.25, 7, True, "abc", None):
        req = GetSetRequest("FAULT_LOSS", value)
        assert GetSetRequest.decode(req.encode()) == req
    resp = GetSetResponse("FAULT_TAU", 5.0, 5.0, 0.5, 1000.0)
    assert GetSetResponse.decode(resp.encode()) == resp
    parsed = dronecan_parse(PARAM_GETSET, resp.encode())
    assert bytes(parsed.name).decode() == "FAULT_TAU" and parsed.value.real_value == 5.0


def test_short_payloads_are_payload_errors():
    full = EscStatus(1, 2, 3.0, 4.0, 5.0, 6, 7).encode()
    for n in range(len(full)):  # every cut short of 110 bits
        with pytest.raises(PayloadError):
            EscStatus.decode(full[:n])
    with pytest.raises(PayloadError):
        NodeStatus.decode(bytes(7)[:3])
    with pytest.raises(PayloadError):  # mode 5 is not a defined NodeStatus mode
        NodeStatus.decode(NodeStatus(1).encode()[:4] + bytes([0b00101000, 0, 0]))
    with pytest.raises(PayloadError):  # 21 commands: more than RawCommand's 20
        decode_raw_command(CompiledCodec(RAW_COMMAND.dtype).encode(([0] * 20,)) + bytes(3))
    with pytest.raises(PayloadError):
        GetSetRequest.decode(b"\xff\xff\xff")


def test_transfer_crc_is_dronecans():
    rng = random.Random(4)
    for _ in range(200):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 40)))
        seed = rng.randrange(65536)
        assert binascii.crc_hqx(data, seed) == crc16_from_bytes(data, initial=seed)


class CaptureBus(can.BusABC):
    """A bus that keeps what is sent (a real python-can bus class, not a mock)."""

    def __init__(self) -> None:
        super().__init__(channel="capture")
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def _recv_internal(self, timeout):
        return None, False


def test_what_the_autopilot_sends_decodes_with_dronecan():
    bus = CaptureBus()
    commander = ThrusterCommander(bus)
    u = np.array([-1.0, -0.5, -0.123, 0.0, 0.123, 0.5, 0.999, 1.7])  # 1.7 is clipped to 1
    commander.send(u)
    frames = [Frame(m.arbitration_id, m.data) for m in bus.sent]
    assert len(frames) == 3  # 8 x 14 bits + CRC: a multi-frame transfer
    t = Transfer()
    t.from_frames(frames)  # dronecan checks tail bytes, toggle, transfer id and CRC here
    assert t.source_node_id == AUTOPILOT_NODE_ID and t.data_type_id == RAW_COMMAND.dtid
    assert list(t.payload.cmd) == [round(x * COMMAND_SCALE) for x in np.clip(u, -1, 1)]
    commander.send(u)  # the next transfer id
    t2 = Transfer()
    t2.from_frames([Frame(m.arbitration_id, m.data) for m in bus.sent[3:]])
    assert t2.transfer_id == (t.transfer_id + 1) % 32
    with pytest.raises(ValueError):
        commander.send(np.array([np.nan] + [0.0] * 7))
    with pytest.raises(ValueError):
        commander.send(np.zeros(7))
    commander.close()


def test_a_dronecan_encoded_esc_status_decodes_right():
    ap_bus = can.Bus(interface="virtual", channel="codec-status")
    esc_bus = can.Bus(interface="virtual", channel="codec-status")
    commander = ThrusterCommander(ap_bus)
    status = esc.Status(
        error_count=3,
        voltage=15.5,
        current=-7.25,
        temperature=301.5,
        rpm=-2400,
        power_rating_pct=41,
        esc_index=5,
    )
    for f in Transfer(transfer_id=9, source_node_id=ESC_NODE_IDS[5], payload=status).to_frames():
        esc_bus.send(can.Message(arbitration_id=f.message_id, data=f.bytes, is_extended_id=True))
    commander.poll(timeout=1.0)
    got = commander.state(5).status
    assert got == EscStatus(
        esc_index=5,
        rpm=-2400,
        current_A=-7.25,
        voltage_V=15.5,
        temperature_K=301.5,
        power_rating_pct=41,
        error_count=3,
    )
    assert commander.transport.errors.total == 0
    commander.close()
    esc_bus.shutdown()
