"""The whole bus logged in candump format (rotated), read back by can.LogReader, decoded by the CLI."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import can
import numpy as np
import pytest

from autopilot.vehicle.params import ThrusterSpec
from sil_plant.io.escs import plant_escs
from sil_plant.world.thrusters import ThrusterBank
from thruster_bus import decode
from thruster_bus.bus import MULTICAST_GROUP, BusConfig, BusKind, free_udp_port, open_bus
from thruster_bus.commander import ThrusterCommander
from thruster_bus.messages import COMMAND_SCALE, NODE_STATUS, RAW_COMMAND, NodeStatus, encode_raw_command
from thruster_bus.recorder import BusRecorder
from thruster_bus.transport import Transport


def fly(channel: str, ticks: int) -> tuple[int, list[list[int]]]:
    """An autopilot and the plant's ESCs exchange `ticks` commands; returns frames sent and commands."""
    bank = ThrusterBank(ThrusterSpec(), 8)
    escs = plant_escs(can.Bus(interface="virtual", channel=channel), bank)
    ap = ThrusterCommander(can.Bus(interface="virtual", channel=channel), clock=lambda: bank.t)
    sent = []
    for k in range(ticks):
        u = np.sin(0.01 * k + np.arange(8))
        sent.append([int(c) for c in np.rint(u * COMMAND_SCALE)])
        ap.send(u)
        escs.poll()
        bank.step(0.0025, bank.t)
        ap.poll()
    frames = ap.transport.frames_received + escs.transport.frames_received  # each hears the other's
    escs.close()
    ap.close()
    return frames, sent


def test_recorded_log_reads_back_and_decodes(tmp_path, request, capsys):
    channel = request.node.name
    path = tmp_path / "can.log"
    with BusRecorder(BusConfig(BusKind.VIRTUAL, channel), path):
        frames, sent = fly(channel, 400)
    logged = list(can.LogReader(str(path)))
    assert len(logged) == frames
    assert all(m.is_extended_id and 1 <= len(m.data) <= 8 for m in logged)
    assert decode.main([str(path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    commands = [ln for ln in lines if "uavcan.equipment.esc.RawCommand" in ln]
    assert len(commands) == len(sent)
    assert all(ln.split()[1:4] == ["10", "->", "all"] for ln in commands)
    assert commands[17].endswith("{cmd=[" + ", ".join(map(str, sent[17])) + "]}")
    statuses = [ln for ln in lines if "uavcan.equipment.esc.Status " in ln]
    assert len(statuses) >= 8 * 400 * 0.0025 * 20 * 0.9  # 8 ESCs at 20 Hz over 1 s
    assert any(" 27 -> all  uavcan.protocol.NodeStatus  {uptime_sec=0, health=" in ln for ln in lines)
    assert not any(ln.startswith("bad input") for ln in lines)


def test_rotation_keeps_every_frame(tmp_path, request):
    channel = request.node.name
    with BusRecorder(BusConfig(BusKind.VIRTUAL, channel), tmp_path / "can.log", max_bytes=20_000):
        frames, _ = fly(channel, 300)
    files = sorted(tmp_path.glob("*.log"))
    assert len(files) >= 3
    assert sum(len(list(can.LogReader(str(f)))) for f in files) == frames


def test_decoder_counts_bad_input_in_a_log(tmp_path, capsys):
    path = tmp_path / "bad.log"
    t = Transport(can.Bus(interface="virtual", channel="unused"), [10])
    good = []
    with can.Logger(str(path)) as log:

        class Tap(can.BusABC):  # the transport writes straight into the log
            def __init__(self) -> None:
                super().__init__(channel="tap")

            def send(self, msg, timeout=None):
                msg.timestamp = 1000.0 + len(good) * 0.001
                good.append(msg)
                log.on_message_received(msg)

            def _recv_internal(self, timeout):
                return None, False

        t.bus = Tap()
        t.broadcast(RAW_COMMAND, encode_raw_command([1, 2, 3, 4, 5, 6, 7, 8]), 10, 8)
        log.on_message_received(
            can.Message(timestamp=1001.0, arbitration_id=0x7FF, data=b"\x00", is_extended_id=False)
        )
        first = good[0]
        log.on_message_received(
            can.Message(
                timestamp=1002.0, arbitration_id=first.arbitration_id, data=first.data, is_extended_id=True
            )
        )  # a start never finished
        t.broadcast(NODE_STATUS, NodeStatus(5).encode(), 10, 30)
    assert decode.main([str(path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert any("RawCommand  {cmd=[1, 2, 3, 4, 5, 6, 7, 8]}" in ln for ln in out)
    assert any("NodeStatus  {uptime_sec=5" in ln for ln in out)
    assert out[-1] == "bad input: GARBAGE_FRAME=1"
    assert decode.main([str(tmp_path / "missing.log")]) == 2


def test_live_decoding(request, capsys):
    channel = request.node.name
    tx = Transport(can.Bus(interface="virtual", channel=channel), [10])
    result: list[int] = []
    worker = threading.Thread(
        target=lambda: result.append(
            decode.main(
                [
                    "--live",
                    "--can-interface",
                    "virtual",
                    "--can-channel",
                    channel,
                    "--count",
                    "5",
                    "--timeout",
                    "5",
                ]
            )
        )
    )
    worker.start()
    uptime = 0
    while worker.is_alive():  # keep talking until the decoder has heard five frames
        tx.broadcast(NODE_STATUS, NodeStatus(uptime).encode(), 10, 30)
        uptime += 1
        worker.join(timeout=0.01)
    assert result == [0]
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "NodeStatus" in ln]
    assert len(lines) == 5
    tx.close()


def test_decoder_usage_errors():
    with pytest.raises(SystemExit):
        decode.main([])
    with pytest.raises(SystemExit):
        decode.main(["x.log", "--live"])


def test_a_killed_recorder_keeps_its_frames(tmp_path, capsys):
    """The recorder process is SIGKILLed mid-run: every frame it had logged reads back."""
    port = free_udp_port()
    path = tmp_path / "killed.log"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "thruster_bus.recorder",
            str(path),
            "--can-interface",
            "udp_multicast",
            "--can-port",
            str(port),
        ]
    )
    tx = Transport(open_bus(BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, port)), [10])
    try:
        deadline = time.monotonic() + 30.0
        while not path.exists():  # the log file appears once the recorder is on the bus
            assert proc.poll() is None and time.monotonic() < deadline, "recorder did not start"
            tx.poll(timeout=0.01)
        uptime = 0
        while path.read_text().count("\n") < 300:
            assert time.monotonic() < deadline, "frames are not reaching the file"
            tx.broadcast(NODE_STATUS, NodeStatus(uptime).encode(), 10, 30)
            uptime += 1
            tx.poll(timeout=0.001)
    finally:
        proc.kill()
        proc.wait(10)
        tx.close()
    logged = list(can.LogReader(str(path)))
    assert len(logged) >= 300
    uptimes = [NodeStatus.decode(bytes(m.data[:-1])).uptime_sec for m in logged]
    assert uptimes == list(range(uptimes[0], uptimes[0] + len(uptimes)))  # none lost in between
    with path.open("a") as f:  # the line a kill can cut short
        f.write("(1797151518.359410) vcan0 0804")
    assert decode.main([str(path)]) == 1
    out = capsys.readouterr()
    assert out.out.count("uavcan.protocol.NodeStatus") == len(logged) and "unreadable line" in out.err
