"""The thruster bus over a real SocketCAN vcan0 (kernel CAN, not python-can's emulations): the bus
code selects it from python-can's environment, the kernel delivers bursts whole, bad frames are
counted, the ESCs' 200 ms stop, and a plant process's ESCs round trip with a recorded log that
dronecan's own decoder reads. Run by `make test-vcan` (tests/vcan/conftest.py)."""

from __future__ import annotations

import multiprocessing
import socket
import struct
import time
from pathlib import Path

import can
import numpy as np
from dronecan.transport import Frame, Transfer
from test_bus_esc import DT, FakeBackend
from test_bus_roundtrip import U, expected_rpm, rpms
from test_bus_transport import CMD, frames

from sil_plant.io.escs import run_realtime
from thruster_bus import decode
from thruster_bus.bus import BusKind, default_kind, open_bus
from thruster_bus.commander import ThrusterCommander
from thruster_bus.esc_node import SimulatedEscs
from thruster_bus.health import ThrusterHealth
from thruster_bus.messages import (
    COMMAND_SCALE,
    ESC_STATUS,
    RAW_COMMAND,
    decode_raw_command,
    encode_raw_command,
)
from thruster_bus.nodes import AUTOPILOT_NODE_ID, ESC_COMMAND_TIMEOUT_S, ESC_NODE_IDS
from thruster_bus.recorder import BusRecorder
from thruster_bus.transport import RxError, RxTransfer, Transport

SPAWN_TIMEOUT_S = 120.0  # a child interpreter importing numpy/scipy/dronecan under emulation
# Real time on one emulated CPU: one RawCommand sent and handled by the eight ESC nodes costs about
# 6.5 ms of guest CPU (0.2 ms on the host), so the 400 Hz of tests/test_bus_roundtrip.py would
# take more than the whole CPU, and the stand-in plant (sil_plant.io.escs.run_realtime services the
# bus only while it is ahead of the wall clock) would starve. Here commands go at 50 Hz (ten per
# ESC time-out) and the plant steps every 5 ms; its thruster response is stepped exactly, so the
# values checked are the same.
COMMAND_PERIOD_S = 0.02
PLANT_STEP_S = 0.005


def drive(ap: ThrusterCommander, u: np.ndarray, until, timeout_s: float) -> bool:
    """Send u every COMMAND_PERIOD_S (waiting on the bus between ticks) until `until()` or the timeout."""
    deadline = time.monotonic() + timeout_s
    next_tick = time.monotonic()
    while time.monotonic() < deadline:
        if time.monotonic() >= next_tick:
            ap.send(u)
            next_tick += COMMAND_PERIOD_S
        ap.poll(timeout=max(0.0, next_tick - time.monotonic()))
        if until():
            return True
    return False


def rmem_max() -> int:
    return int(Path("/proc/sys/net/core/rmem_max").read_text())


def test_the_bus_code_selects_socketcan_on_vcan0(vcan_config):
    assert default_kind() is BusKind.SOCKETCAN  # vcan0 exists: the default without any configuration
    bus = open_bus(vcan_config)
    try:
        assert isinstance(bus, can.interfaces.socketcan.SocketcanBus) and bus.channel == "vcan0"
        with socket.fromfd(bus.fileno(), socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:  # a dup
            got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        assert got >= min(vcan_config.receive_buffer_bytes, rmem_max())  # Linux reports twice what was set
    finally:
        bus.shutdown()


def test_a_burst_arrives_whole_and_in_order_and_never_back_at_its_sender(vcan_config):
    """1000 frames written while nobody reads: the receive buffer open_bus asks for holds them."""
    tx, rx = open_bus(vcan_config), open_bus(vcan_config)
    n = 1000
    try:
        for k in range(n):
            tx.send(
                can.Message(
                    arbitration_id=0x100000 + k, data=struct.pack("<HB", k, 0xC0), is_extended_id=True
                )
            )
        got = np.full(n + 1, -1)
        count = 0
        while count <= n and (msg := rx.recv(timeout=1.0)) is not None:
            got[count] = struct.unpack("<H", bytes(msg.data[:2]))[0]
            count += 1
        assert count == n and np.array_equal(got[:n], np.arange(n))
        assert tx.recv(timeout=0.05) is None  # socketcan does not echo a socket's own frames to it
    finally:
        tx.shutdown()
        rx.shutdown()


def _classic(can_id: int, data: bytes) -> bytes:
    return struct.pack("=IB3x8s", can_id, len(data), data)  # struct can_frame


def _fd(can_id: int, data: bytes) -> bytes:
    return struct.pack("=IBB2x64s", can_id, len(data), 0, data)  # struct canfd_frame


def test_frames_the_kernel_carries_that_are_not_dronecan_are_counted_and_dropped(vcan_config):
    rx = Transport(open_bus(vcan_config), [20])
    got: list[RxTransfer] = []
    rx.on_message(RAW_COMMAND, got.append)
    eff = socket.CAN_EFF_FLAG
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as raw:
            raw.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FD_FRAMES, 1)
            raw.bind(("vcan0",))
            raw.send(_classic(0x123, b"\x01\xc0"))  # 11-bit identifier
            raw.send(_classic(eff | socket.CAN_RTR_FLAG | 0x100A0A, b""))  # remote frame
            raw.send(_classic(eff | 0x100A0A, b""))  # no tail byte
            raw.send(_fd(eff | 0x100A0A, bytes(range(12)) + b"\xc0"))  # FD: never given to a classic socket
            for m in frames(RAW_COMMAND, encode_raw_command(CMD), 3):
                raw.send(_classic(eff | m.arbitration_id, bytes(m.data)))
        deadline = time.monotonic() + 10.0
        while not got:
            rx.poll(timeout=0.5)
            assert time.monotonic() < deadline, "the good transfer never arrived"
        assert decode_raw_command(got[0].payload) == CMD and len(got) == 1
        assert rx.errors[RxError.GARBAGE_FRAME] == 3 and rx.errors.total == 3, rx.errors.as_dict()
        assert rx.frames_received == 3 + 3  # three garbage, three of the transfer: the FD frame never came
    finally:
        rx.close()


def test_escs_stop_200_ms_after_the_last_command_on_vcan0(vcan_config):
    """The ESC side on the plant's clock, every command through the kernel (waited for, not assumed)."""
    t = [0.0]
    clock = lambda: t[0]
    backend = FakeBackend()
    escs = SimulatedEscs(open_bus(vcan_config), backend, clock=clock)
    ap = ThrusterCommander(open_bus(vcan_config), clock=clock)
    u = np.full(8, 0.6)
    try:
        for _ in range(100):
            t[0] += DT
            before = escs.commands_received
            ap.send(u)
            deadline = time.monotonic() + 5.0
            while escs.commands_received == before:
                escs.poll(timeout=0.5)
                assert time.monotonic() < deadline, "a command did not come through vcan0"
            ap.poll()
        last_command = t[0]
        np.testing.assert_array_equal(backend.u, np.rint(u * COMMAND_SCALE) / COMMAND_SCALE)
        while backend.u.any():
            t[0] += DT
            escs.poll()
            ap.poll()
            assert t[0] - last_command <= ESC_COMMAND_TIMEOUT_S + DT + 1e-9, "still running"
        assert t[0] - last_command >= ESC_COMMAND_TIMEOUT_S - 1e-9  # and not early
        assert all(n.timeouts == 1 for n in escs.nodes)
        for _ in range(100):  # 0.25 s more: a Status from each stopped ESC (20 Hz) is on the wire
            t[0] += DT
            escs.poll()
        deadline = time.monotonic() + 10.0
        while not all(s.status is not None and s.status.error_count == 1 for s in map(ap.state, range(8))):
            ap.poll(timeout=0.1)
            assert time.monotonic() < deadline, [ap.state(k).status for k in range(8)]
    finally:
        escs.close()
        ap.close()


def _transfers(log: Path, dtid: int, sources: frozenset[int]) -> list[Transfer]:
    """Message transfers of one data type from `sources` in a candump log, framed back together
    and checked (tail bytes, toggle, transfer id, CRC) by dronecan's own Transfer.from_frames."""
    open_frames: dict[int, list[Frame]] = {}
    out: list[Transfer] = []
    for msg in can.LogReader(str(log)):
        cid = msg.arbitration_id
        if cid & 0x80 or (cid >> 8) & 0xFFFF != dtid or cid & 0x7F not in sources:
            continue
        tail = msg.data[-1]
        if tail & 0x80:  # start of transfer
            open_frames[cid & 0x7F] = []
        open_frames[cid & 0x7F].append(Frame(cid, bytes(msg.data)))
        if tail & 0x40:  # end of transfer
            t = Transfer()
            t.from_frames(open_frames.pop(cid & 0x7F))
            out.append(t)
    return out


def test_plant_escs_in_another_process_round_trip_on_vcan0(vcan_config, tmp_path, capsys):
    """The cross-process round trip of tests/test_bus_roundtrip.py over vcan0 (its GetSet fault
    injection left out: see vcan/README.md, "Found on the way"), the whole bus recorded meanwhile;
    the log decodes with dronecan to exactly what was sent."""
    ctx = multiprocessing.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    plant = ctx.Process(target=run_realtime, args=(vcan_config, stop, ready, PLANT_STEP_S), daemon=True)
    plant.start()
    log = tmp_path / "vcan0.log"
    recorder = BusRecorder(vcan_config, log, max_bytes=0)
    ap = ThrusterCommander(open_bus(vcan_config))
    try:
        assert ready.wait(SPAWN_TIMEOUT_S), "the plant process did not come up"
        settled = lambda: np.allclose(rpms(ap), expected_rpm(U), atol=2.0)
        assert drive(ap, U, settled, 30.0), rpms(ap)

        # Healthy thrusters read healthy. (Not "never flagged": on the wall clock of an emulated CPU
        # the plant can lag the first commands by more than the detector's hold time; the strict
        # no-false-alarm check runs on a test clock in tests/test_bus_plant.py.)
        healthy = lambda: all(ap.state(k).health is ThrusterHealth.OK for k in range(8))
        assert drive(ap, U, healthy, 20.0), [ap.state(k).health for k in range(8)]
        assert np.array_equal(ap.weights, np.ones(8))

        stopped = lambda: np.all(np.abs(rpms(ap)) < 1.0)
        assert not stopped()
        t0 = time.monotonic()
        while not stopped():  # no more commands: the ESCs stop by themselves (200 ms), the rpm decays
            ap.poll(timeout=0.05)
            assert time.monotonic() - t0 < 10.0, rpms(ap)

        assert ap.transport.errors.total == 0
        assert ap.transport.reassembler.own_frames == 0  # unlike udp_multicast, the kernel does not echo
        sent = ap.commands_sent
    finally:
        stop.set()
        plant.join(30.0)
        ap.close()
        recorder.stop()
    assert plant.exitcode == 0

    commands = _transfers(log, RAW_COMMAND.dtid, frozenset({AUTOPILOT_NODE_ID}))
    assert len(commands) == sent  # every command the autopilot sent is in the log, none lost
    want = [int(c) for c in np.rint(U * COMMAND_SCALE)]
    assert all(list(t.payload.cmd) == want for t in commands)
    statuses = _transfers(log, ESC_STATUS.dtid, frozenset(ESC_NODE_IDS))
    assert statuses and all(t.payload.esc_index == t.source_node_id - ESC_NODE_IDS[0] for t in statuses)
    assert {t.source_node_id for t in statuses} == set(ESC_NODE_IDS)
    assert decode.main([str(log)]) == 0
    out = capsys.readouterr().out
    assert out.count("uavcan.equipment.esc.RawCommand") == sent and "bad input" not in out
