"""The transports' own floor (issue 19): the lockstep frame and the real-time loop with every
computation taken out, measured beside the targets they bound.

Two processes ping-pong over the links the SIL uses, with nothing computed between: the "plant"
sends a sensor datagram to the "autopilot"'s UDP socket; the autopilot reads it and sends one
8-thruster command over CAN (udp_multicast, the host-local python-can bus); the plant waits for
that command before sending the next datagram. Rounds per second is the highest lockstep rate
these links allow, and each side's CPU per round what its I/O alone costs a tick.

The bare traffic (the bytes of the sensor frames one way, three raw python-can frames back) is
bench_runtime's "lockstep transport floor"; this bench adds what the messages cost on top:

* **encoded**: the least any SIL on these libraries does per frame: the plant packs HIL_SENSOR
  and TIMESYNC with pymavlink (the IMU record and the clock, sent every tick) and the autopilot
  reads them (`DatagramReader`); the autopilot encodes one RawCommand and frames it as DroneCAN
  (`thruster_bus.transport.Transport.broadcast`, three frames) and the plant reassembles and
  decodes it once (`Reassembler`, `decode_raw_command`). No ESC telemetry, no health.
* **as built**: what obfn-autopilot and obfn-plant do on their links, still with nothing
  computed: the autopilot's `ThrusterCommander` (the health bookkeeping of every command, ESC
  Status in), the plant's eight `SimulatedEscs` nodes each decoding the command and sending their
  20 Hz Status on the simulated clock.

Both run under normal scheduling, one process per core at most (2 cores).
"""

from __future__ import annotations

import gc
import multiprocessing
import os
import socket
import time

import numpy as np

from bench.bench_bus import IDLE_TELEMETRY
from bench.bench_runtime import lockstep_floor
from bench.harness import Figure
from obfn_protocol.datagram_reader import DatagramReader
from obfn_protocol.dialect import obfn as mavlink
from thruster_bus.bus import MULTICAST_GROUP, BusConfig, BusKind, free_udp_port, open_bus
from thruster_bus.commander import ThrusterCommander
from thruster_bus.esc_node import SimulatedEscs
from thruster_bus.messages import RAW_COMMAND, decode_raw_command, encode_raw_command
from thruster_bus.nodes import AUTOPILOT_NODE_ID, PRIORITY_COMMAND
from thruster_bus.transport import Reassembler, Transport

TITLE = "Transport floor: the lockstep round trip and the loop's I/O with nothing computed (issue 19)"
RATE_HZ = 400.0  # the simulated clock of the ESC nodes' Status (20 Hz), and the CPU figures' tick rate
ROUNDS = 4000
WARM = 200  # rounds before timing starts
_TARGETS = {"lockstep": 2500.0, "cpu_pct": 12.0}  # issue 19's


class _Count:
    """ESC backend that counts the commands the last of the eight nodes took."""

    def __init__(self) -> None:
        self.commands = 0

    def set_command(self, index: int, value: float) -> None:
        if index == 7:
            self.commands += 1

    def telemetry(self, index: int):
        return IDLE_TELEMETRY  # bench_bus's: an idle thruster's Status

    def set_fault(self, index, kind, loss, tau_s, period_s, duty) -> None:
        raise ValueError("no faults here")


def _plant(mode: str, config: BusConfig, port: int, warm: int, rounds: int, ready, conn) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target = ("127.0.0.1", port)
    k_now = [0]
    backend = _Count()
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_IMU)
    if mode == "as built":
        escs = SimulatedEscs(open_bus(config), backend, range(8), clock=lambda: k_now[0] / RATE_HZ)
        bus = None
    else:
        escs, bus = None, open_bus(config)
    rx = Reassembler()
    gc.freeze()
    ready.set()
    cpu0 = wall0 = 0.0
    for k in range(warm + rounds):
        if k == warm:
            cpu0, wall0 = time.process_time(), time.perf_counter()
        k_now[0] = k
        if escs is not None:
            escs.poll()  # the Status due at t_k, then the sensor frame (obfn-plant's order)
        t_us = round(k * 1e6 / RATE_HZ)
        imu = mavlink.MAVLink_hil_sensor_message(
            t_us, 0.01, -0.02, 9.81, 0.001, 0.002, -0.003, 0, 0, 0, 0, 0, 0, 0, 0x3F, 0
        )
        sock.sendto(imu.pack(mav) + mavlink.MAVLink_timesync_message(0, t_us * 1000).pack(mav), target)
        if escs is not None:
            before = backend.commands
            while backend.commands == before:
                escs.transport.poll(timeout=1.0)
        else:
            done = None
            while done is None:
                msg = bus.recv(1.0)
                if msg is not None:
                    done = rx.feed(msg, 0.0)
            decode_raw_command(done.payload)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    conn.send((cpu, wall))
    if escs is not None:
        escs.close()
    if bus is not None:
        bus.shutdown()
    sock.close()


def _round_trip(mode: str) -> dict:
    """Rounds per second and each side's CPU per round."""
    config = BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, free_udp_port())
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    ctx = multiprocessing.get_context("spawn")
    ready = ctx.Event()
    parent_end, child_end = ctx.Pipe()
    child = ctx.Process(
        target=_plant, args=(mode, config, sock.getsockname()[1], WARM, ROUNDS, ready, child_end), daemon=True
    )
    child.start()
    ap = ThrusterCommander(open_bus(config)) if mode == "as built" else None
    bus = None if ap is not None else open_bus(config)
    tx = Transport(bus, [AUTOPILOT_NODE_ID]) if bus is not None else None
    cmd = [0] * 8
    reader = DatagramReader(mavlink, (mavlink.MAVLink_hil_sensor_message, mavlink.MAVLink_timesync_message))
    u = np.zeros(8)
    gc.freeze()
    try:
        if not ready.wait(60):
            raise RuntimeError("the plant side did not start")
        cpu0 = 0.0
        for k in range(WARM + ROUNDS):
            if k == WARM:
                cpu0 = time.process_time()
            data = sock.recv(2048)
            if reader.read(data) is None:
                raise RuntimeError("sensor datagram not read")
            if ap is not None:
                ap.poll()  # ESC Status in
                u[0] = (k % 100) / 100.0
                ap.send(u)
            else:
                cmd[0] = k % 8000
                tx.broadcast(RAW_COMMAND, encode_raw_command(cmd), AUTOPILOT_NODE_ID, PRIORITY_COMMAND)
        cpu = time.process_time() - cpu0
        plant_cpu, wall = parent_end.recv() if parent_end.poll(60) else (float("nan"), float("nan"))
    finally:
        child.join(10)
        if ap is not None:
            ap.close()
        if bus is not None:
            bus.shutdown()
        sock.close()
    return {
        "rate": ROUNDS / wall,
        "frame_us": wall / ROUNDS * 1e6,
        "ap_us": cpu / ROUNDS * 1e6,
        "plant_us": plant_cpu / ROUNDS * 1e6,
    }


def run() -> list[Figure]:
    load = os.getloadavg()[0]
    bare, size = lockstep_floor()  # bench_runtime's: the traffic's bytes alone, measured beside
    out = [
        Figure(
            "lockstep floor, bare traffic: round trips",
            bare,
            "frames/s",
            meaning=f"bench_runtime's lockstep transport floor run here: the plant's sensor datagrams (median "
            f"{size:.0f} bytes) one way, 3 raw udp_multicast frames back, nothing encoded; "
            f"{1e6 / bare:.0f} µs a frame; 1-min load {load:.2f} before",
        )
    ]
    whats = {
        "encoded": "HIL_SENSOR + TIMESYNC packed by pymavlink and read by DatagramReader one way, one "
        "RawCommand framed as DroneCAN (3 frames), reassembled and decoded once, back",
        "as built": "as 'encoded', the command through ThrusterCommander to eight SimulatedEscs nodes, their "
        "20 Hz Status back",
    }
    for mode, what in whats.items():
        r = _round_trip(mode)
        out.append(
            Figure(
                f"lockstep floor, {mode}: round trips",
                r["rate"],
                "frames/s",
                meaning=f"{what}; {ROUNDS} rounds, nothing computed; {r['frame_us']:.0f} µs a frame, against the "
                f"{1e6 / _TARGETS['lockstep']:.0f} µs a frame of the >= {_TARGETS['lockstep']:.0f} ticks/s "
                "lockstep target",
            )
        )
        out.append(
            Figure(
                f"lockstep floor, {mode}: autopilot side CPU per frame",
                r["ap_us"],
                "µs/frame",
                meaning=f"= {r['ap_us'] * RATE_HZ / 1e4:.1f} % of a core at 400 Hz, against the <= "
                f"{_TARGETS['cpu_pct']:.0f} % target for the whole autopilot",
            )
        )
        out.append(
            Figure(
                f"lockstep floor, {mode}: plant side CPU per frame",
                r["plant_us"],
                "µs/frame",
                meaning="the plant's side of the same rounds (process CPU)",
            )
        )
    return out
