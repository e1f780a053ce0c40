"""CAN fuzzing: random frames and malformed DroneCAN transfers into the simulated ESCs (over the
plant's thruster bank) and the autopilot's commander (`targets.CanTarget` has the invariants)."""

from __future__ import annotations

import itertools
import math
import random

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from testkit.robustness.targets import CanTarget
from thruster_bus.commander import ThrusterCommander
from thruster_bus.messages import COMMAND_SCALE, RAW_COMMAND, decode_raw_command
from thruster_bus.transport import RxError

from .fuzzing import SEEDS, ci_settings

CI = ci_settings(80)
INPUTS_PER_EXAMPLE = 60
CHANNELS = itertools.count()  # a virtual bus of its own per example


def fuzz(target: CanTarget, rng: random.Random, inputs: int, structural_only: bool = False) -> None:
    for _ in range(inputs):
        target.feed(target.inputs.frames(rng, structural_only))
        target.step()


@CI
@given(SEEDS)
def test_random_frames_and_damaged_transfers_never_reach_the_thrusters(rng):
    target = CanTarget(f"can-fuzz-{next(CHANNELS)}")
    try:
        fuzz(target, rng, INPUTS_PER_EXAMPLE)
        assert target.wrong_commands == []
    finally:
        target.close()


def test_a_long_fuzz_is_counted_per_kind_and_delivers_only_sent_commands(request):
    target = CanTarget(request.node.name, seed=3)
    try:
        fuzz(target, random.Random(3), 4000)
        errors = target.escs.transport.errors
        for kind in RxError:
            assert errors[kind] > 0, kind  # every kind of bad input occurred, and was counted
        assert target.wrong_commands == []
        assert target.commands_delivered > 3000  # the genuine commands still got through
        assert target.backend.faults > 0  # and so did genuine fault writes (checked in range)
    finally:
        target.close()


def test_lost_repeated_and_reordered_frames_never_mix_two_commands(request):
    """Only structural damage (no payload edits): every command an ESC applies is one that was sent."""
    target = CanTarget(request.node.name, seed=4)
    try:
        fuzz(target, random.Random(4), 3000, structural_only=True)
        errors = target.escs.transport.errors
        assert errors[RxError.TRUNCATED_TRANSFER] > 0 and errors[RxError.TOGGLE_ERROR] > 0
        assert errors[RxError.TRANSFER_ID_ERROR] > 0
        assert target.wrong_commands == [] and target.commands_delivered > 3000
    finally:
        target.close()


@pytest.mark.parametrize(
    "bad", [np.full(8, math.nan), np.r_[np.zeros(7), math.inf], np.zeros(7), np.zeros((2, 8))]
)
def test_the_commander_refuses_a_command_it_cannot_send(bad, request):
    bus = can.Bus(interface="virtual", channel=request.node.name)
    listener = can.Bus(interface="virtual", channel=request.node.name)
    commander = ThrusterCommander(bus, clock=lambda: 0.0)
    try:
        with pytest.raises(ValueError, match=r"thruster commands|expected 8"):
            commander.send(bad)
        assert listener.recv(0.0) is None  # nothing reached the bus
    finally:
        commander.close()
        listener.shutdown()


@given(st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=8, max_size=8))
@settings(derandomize=True, database=None, max_examples=100)
def test_finite_commands_of_any_size_are_clipped_to_full_scale(values):
    commander = ThrusterCommander(can.Bus(interface="virtual", channel="clip"), clock=lambda: 0.0)
    listener = can.Bus(interface="virtual", channel="clip")
    try:
        commander.send(np.array(values))
        frames = []
        while (m := listener.recv(0.0)) is not None:
            frames.append(m)
        payload = b"".join(bytes(f.data[:-1]) for f in frames)[2:]  # multi-frame: CRC first
        cmd = decode_raw_command(payload)
        expected = np.rint(np.clip(values, -1.0, 1.0) * COMMAND_SCALE)
        assert cmd == [int(c) for c in expected] and max(abs(c) for c in cmd) <= COMMAND_SCALE
        assert all(f.arbitration_id >> 8 & 0xFFFF == RAW_COMMAND.dtid for f in frames)
    finally:
        commander.close()
        listener.shutdown()
