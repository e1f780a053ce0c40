"""Load: ten ground stations at once and a flood of junk at the vehicle's ground-station port while
it streams and polls at 400 Hz. Functional invariants (timing in real time is the benchmark's):
every ground station still gets its heartbeats and its answers, junk earns no one telemetry, and
over the full SIL in lockstep the flight under that load is the quiet flight, frame for frame."""

from __future__ import annotations

import random
import socket
from pathlib import Path

import numpy as np
import pytest

from autopilot.mavlink.codec import Refusal
from autopilot.mavlink.links import MAX_PEERS, LinkSpec
from autopilot.mavlink.server import MavlinkConfig, MavlinkServer
from obfn_protocol.record_log import read_record_log
from sil_plant.scenarios.scenario_file import load_suite_scenario
from sil_plant.scenarios.scenario_runner import format_result, run_scenario
from testkit.mavlink_harness import Gcs, StandInVehicle, mavlink
from testkit.robustness.procs import SPAWN, load_process
from testkit.robustness.targets import count_heartbeats, drain
from thruster_bus.bus import free_udp_port

LOOP_HZ = 400
JUNK_PER_S = 1000
N_GCS = 10


class Loaded:
    """A vehicle with one udpin ground-station link, N pymavlink ground stations talking to it,
    and a junk sender; the clock is explicit (one poll per 2.5 ms tick)."""

    def __init__(self, n_gcs: int) -> None:
        self.vehicle = StandInVehicle()
        self.server = MavlinkServer(self.vehicle, MavlinkConfig(links=(LinkSpec.parse("udpin:127.0.0.1:0"),)))
        self.port = self.server.link_address(0)[1]
        self.gcs = [Gcs(f"udpout:127.0.0.1:{self.port}", system=200 + k) for k in range(n_gcs)]
        self.junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.junk.bind(("127.0.0.1", 0))
        self.junk.setblocking(False)
        self.now = 100.0
        self.ticks = 0

    def tick(self) -> None:
        self.ticks += 1
        self.now += 1.0 / LOOP_HZ
        self.vehicle.time_s = self.now
        self.server.poll(self.now)

    def close(self) -> None:
        for g in self.gcs:
            g.close()
        self.junk.close()
        self.server.close()


def test_ten_ground_stations_and_a_junk_flood_all_get_heartbeats_and_answers():
    rig = Loaded(N_GCS)
    rng = random.Random(7)
    seconds = 5
    asked = [0] * N_GCS
    heartbeats, params, acks = [0] * N_GCS, [0] * N_GCS, [0] * N_GCS
    try:
        junk_sent = 0
        for k in range(seconds * LOOP_HZ):
            while junk_sent < (k + 1) * JUNK_PER_S // LOOP_HZ:  # 2 or 3 per tick: 1000 per simulated second
                rig.junk.sendto(rng.randbytes(rng.randint(1, 300)), ("127.0.0.1", rig.port))
                junk_sent += 1
            if k % LOOP_HZ == N_GCS * 4:  # once a second each station asks for a parameter and a message
                for i, g in enumerate(rig.gcs):
                    g.heartbeat()
                    g.mav.param_request_read_send(1, 1, b"PPA_K2", -1)
                    g.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
                    asked[i] += 1
            rig.tick()
            if k % 40 == 39:
                for i, g in enumerate(rig.gcs):
                    while (m := g.recv()) is not None:
                        heartbeats[i] += m.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT
                        params[i] += m.get_msgId() == mavlink.MAVLINK_MSG_ID_PARAM_VALUE
                        acks[i] += m.get_msgId() == mavlink.MAVLINK_MSG_ID_COMMAND_ACK
        assert junk_sent == seconds * JUNK_PER_S
        assert rig.server.links[0].received >= junk_sent  # every junk datagram was read
        refused = rig.server.stats.refused.sum()
        assert refused >= 0.9 * junk_sent and rig.server.stats.refusals(Refusal.MALFORMED) > 0
        # a station is a peer from its first heartbeat (tick 40): it hears the 1 Hz heartbeat from then on
        assert all(h >= seconds - 1 for h in heartbeats), heartbeats
        assert params == asked and acks == asked, (params, acks, asked)
    finally:
        rig.close()


def test_junk_from_many_addresses_neither_crowds_out_a_ground_station_nor_gets_telemetry():
    """Found here: every datagram's sender became a udpin peer, junk or not, so junk from 32
    addresses filled the peer table for 30 s (a ground station arriving then heard no telemetry),
    and every junk sender was streamed telemetry. A peer is now an address whose datagram held a
    MAVLink message the vehicle accepted."""
    rig = Loaded(1)
    junk = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(MAX_PEERS + 8)]
    try:
        for s in junk:
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            s.sendto(b"\xfd\x09junk", ("127.0.0.1", rig.port))
        rig.tick()
        g = rig.gcs[0]
        g.heartbeat()
        for _ in range(2 * LOOP_HZ):  # two simulated seconds
            rig.tick()
        got = []
        while (m := g.recv()) is not None:
            got.append(m.get_msgId())
        assert got.count(mavlink.MAVLINK_MSG_ID_HEARTBEAT) >= 2
        assert all(count_heartbeats(drain(s)) == 0 for s in junk)
    finally:
        for s in junk:
            s.close()
        rig.close()


SHORT_RUN = Path(__file__).resolve().parents[1] / "data" / "short_spiral_fault.toml"


@pytest.mark.slow
def test_in_lockstep_the_flight_under_load_is_the_quiet_flight_bit_for_bit(tmp_path: Path) -> None:
    """The short spiral with its fault over the full SIL (two processes, MAVLink, CAN), twice on one
    seed with the same links: quiet, then with ten ground stations and 1000 junk datagrams a second
    at the autopilot's second udpin port from a process of their own. MAVLink is served between
    ticks and changes nothing the loop computes: the plant's truth and every command are the same.
    (What the load costs in real time, jitter and tracking, is bench/bench_load.py's.)"""
    sc = load_suite_scenario(SHORT_RUN)
    port = free_udp_port()
    links = (f"udpin:127.0.0.1:{port}",)
    quiet = run_scenario(sc, tmp_path / "quiet", extra_links=links)
    heard, asked, answered = (SPAWN.Array("q", N_GCS) for _ in range(3))
    ready = SPAWN.Event()
    load = SPAWN.Process(
        target=load_process, args=(port, 600.0, N_GCS, JUNK_PER_S, ready, heard, asked, answered), daemon=True
    )
    load.start()
    try:
        assert ready.wait(60.0), "the load process did not start"
        loaded = run_scenario(sc, tmp_path / "loaded", extra_links=links)
    finally:
        load.terminate()
        load.join(10.0)
    for r in (quiet, loaded):
        assert r.passed, format_result(r)
    # the load reached the vehicle: every station heard it and had its parameter reads answered
    assert min(heard) >= 1 and min(answered) >= 1, (list(heard), list(answered))
    truth = [read_record_log(r.paths.truth)[0] for r in (quiet, loaded)]
    logs = [read_record_log(r.paths.autopilot_log)[0] for r in (quiet, loaded)]
    n = min(map(len, truth))
    assert n >= sc.run.duration_s * sc.run.rate_hz
    assert np.array_equal(truth[0][:n], truth[1][:n])
    m = min(map(len, logs))
    assert np.array_equal(logs[0]["commands"][:m], logs[1]["commands"][:m])
