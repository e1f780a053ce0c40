"""Opening the thruster bus: flags, python-can's environment configuration, defaults, ports."""

from __future__ import annotations

import argparse
import os
import socket
from pathlib import Path

import can
import pytest

from thruster_bus.bus import (
    FREE_PORT_LOW,
    FREE_PORTS_ENV,
    MULTICAST_GROUP,
    RUN_PORT_RANGE,
    BusConfig,
    BusKind,
    add_bus_arguments,
    config_from_args,
    default_kind,
    free_udp_port,
    open_bus,
    port_for_run,
)


@pytest.fixture(autouse=True)
def clean_can_env(monkeypatch, tmp_path):
    """No CAN_* variables and no ~/.canrc from the machine leak into these tests."""
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_CONFIG", "CAN_BITRATE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setattr(can, "rc", {})


def test_default_is_vcan_when_present_else_multicast():
    cfg = BusConfig.resolve()
    assert cfg.kind is default_kind()
    if cfg.kind is BusKind.UDP_MULTICAST:
        assert cfg.channel == MULTICAST_GROUP


def test_environment_chooses_interface_channel_and_port(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    monkeypatch.setenv("CAN_CONFIG", '{"port": 43999, "receive_buffer_bytes": 65536}')
    cfg = BusConfig.resolve()
    assert (cfg.kind, cfg.channel, cfg.port, cfg.receive_buffer_bytes) == (
        BusKind.UDP_MULTICAST,
        MULTICAST_GROUP,
        43999,
        65536,
    )
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "bench")
    cfg = BusConfig.resolve()
    assert (cfg.kind, cfg.channel) == (BusKind.VIRTUAL, "bench")


def test_explicit_arguments_beat_the_environment(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CONFIG", '{"port": 43999}')
    cfg = BusConfig.resolve("udp_multicast", "239.74.163.9", 44001)
    assert (cfg.kind, cfg.channel, cfg.port) == (BusKind.UDP_MULTICAST, "239.74.163.9", 44001)


def test_command_line_flags():
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    cfg = config_from_args(parser.parse_args(["--can-interface", "udp_multicast", "--can-port", "44002"]))
    assert (cfg.kind, cfg.port) == (BusKind.UDP_MULTICAST, 44002)


@pytest.mark.parametrize(
    "env",
    [
        {"CAN_INTERFACE": "udp_multicast", "CAN_CONFIG": '{"hop_limit": 1}'},  # frames would leave the host
        {"CAN_INTERFACE": "udp_multicast", "CAN_CONFIG": '{"fd": true}'},
        {"CAN_INTERFACE": "pcan"},  # a real python-can interface, not one this bus supports
        {"CAN_INTERFACE": "no-such-interface"},
        {"CAN_INTERFACE": "udp_multicast", "CAN_CHANNEL": "127.0.0.1"},  # not a multicast group
    ],
)
def test_bad_configuration_is_a_value_error(monkeypatch, env):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(ValueError):
        BusConfig.resolve()


def test_run_ports():
    port = free_udp_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))  # it was free
    # and below the kernel's ephemeral range: no socket bound to port 0 can be handed it meanwhile
    low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    assert FREE_PORT_LOW <= port < low
    a, b = port_for_run("sil-2024-01"), port_for_run("sil-2024-02")
    assert a == port_for_run("sil-2024-01") and a != b
    assert all(RUN_PORT_RANGE[0] <= p <= RUN_PORT_RANGE[1] for p in (a, b))
    with pytest.raises(ValueError):
        port_for_run("")


def test_free_ports_come_from_the_slice_the_environment_names(monkeypatch):
    """OBFN_FREE_PORTS (each parallel test worker's own slice) bounds free_udp_port's draws."""
    monkeypatch.setenv(FREE_PORTS_ENV, "21000-21010")
    assert {free_udp_port() for _ in range(40)} <= set(range(21000, 21010))
    monkeypatch.setenv(FREE_PORTS_ENV, "21000")
    with pytest.raises(ValueError, match=FREE_PORTS_ENV):
        free_udp_port()


def test_multicast_bus_gets_a_large_receive_buffer_and_other_ports_are_not_heard():
    want = 1 << 20
    p1, p2 = free_udp_port(), free_udp_port()
    a = open_bus(BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, p1, want))
    b = open_bus(BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, p2, want))
    c = open_bus(BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, p2, want))
    try:
        with socket.socket(fileno=os.dup(b.fileno())) as s:
            assert s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= want  # Linux reports twice the ask
        a.send(can.Message(arbitration_id=0x111, data=b"\x01", is_extended_id=True))  # another run's port
        c.send(can.Message(arbitration_id=0x222, data=b"\x02", is_extended_id=True))
        first = b.recv(2.0)
        assert first is not None and first.arbitration_id == 0x222
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_multicast_bus_drops_its_own_frames_unread_and_others_hear_them():
    """Multicast loops every datagram back to its sender: the bus knows its own by the source
    address of its sending socket and drops them before unpacking; a second bus on the same group
    and port, and stock python-can's udp_multicast, hear them (python-can's receive_own_messages=False)."""
    port = free_udp_port()
    config = BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, port)
    a, b = open_bus(config), open_bus(config)
    stock = can.Bus(interface="udp_multicast", channel=MULTICAST_GROUP, port=port, hop_limit=0, fd=False)
    try:
        frame = can.Message(arbitration_id=0x123, data=b"\x07\x08", is_extended_id=True)
        a.send(frame)
        heard = b.recv(2.0)
        assert heard is not None and heard.arbitration_id == 0x123 and heard.data == frame.data
        also = stock.recv(2.0)
        assert also is not None and also.arbitration_id == 0x123
        b.send(can.Message(arbitration_id=0x456, data=b"\x01", is_extended_id=True))  # something to wait for
        got = a.recv(2.0)
        assert got is not None and got.arbitration_id == 0x456  # a's own 0x123 was passed over
        assert a.own_datagrams == 1
        assert b.recv(0.0) is None and b.own_datagrams == 1  # its own 0x456, waiting, dropped
    finally:
        for bus in (a, b, stock):
            bus.shutdown()
