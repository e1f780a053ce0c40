"""The transport's own DroneCAN framing and CAN-ID parsing against dronecan's, frame for frame."""

from __future__ import annotations

import random

import pytest
from dronecan.transport import Transfer

from thruster_bus.messages import ESC_STATUS, NODE_STATUS, PARAM_GETSET, RAW_COMMAND, DataTypeSpec
from thruster_bus.transport import frame_transfer, parse_can_id

SPECS = (RAW_COMMAND, ESC_STATUS, NODE_STATUS, PARAM_GETSET)


def dronecan_frames(spec: DataTypeSpec, payload: bytes, source, dest, request, tid, priority):
    t = Transfer(
        transfer_id=tid,
        source_node_id=source,
        dest_node_id=dest,
        transfer_priority=priority,
        request_not_response=request,
        service_not_message=spec.is_service,
    )
    t.payload, t.data_type_id, t.data_type_crc = payload, spec.dtid, spec.base_crc
    return [(f.message_id, bytes(f.bytes)) for f in t.to_frames()]


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.full_name)
def test_frames_equal_dronecans(spec: DataTypeSpec) -> None:
    """Every payload length from empty to 40 bytes (one to seven frames), random ids and bytes."""
    rng = random.Random(7)
    for n in range(41):
        payload = bytes(rng.randrange(256) for _ in range(n))
        source, tid, priority = rng.randrange(1, 128), rng.randrange(64), rng.randrange(32)
        dest = rng.randrange(1, 128) if spec.is_service else None
        request = spec.is_service and rng.random() < 0.5
        ours = frame_transfer(spec, payload, source, dest, request, tid, priority)
        assert ours == dronecan_frames(spec, payload, source, dest, request, tid, priority), n


def test_parse_inverts_dronecans_id() -> None:
    rng = random.Random(3)
    for _ in range(2000):
        service = rng.random() < 0.5
        source = rng.randrange(0 if not service else 1, 128)
        t = Transfer(
            source_node_id=source,
            transfer_priority=rng.randrange(32),
            service_not_message=service,
            request_not_response=service and rng.random() < 0.5,
            dest_node_id=rng.randrange(1, 128) if service else None,
        )
        t.data_type_id = rng.randrange(256) if service else rng.randrange(4 if source == 0 else 65536)
        t.discriminator = rng.randrange(1 << 14) if source == 0 and not service else None
        got = parse_can_id(t.message_id)
        want = (
            t.transfer_priority,
            service,
            source,
            t.data_type_id,
            bool(t.request_not_response) if service else False,
            t.dest_node_id if service else None,
        )
        assert got == want
