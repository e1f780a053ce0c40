"""Load: ten ground stations at once and a flood of junk at the vehicle's ground-station port while
it streams and polls at 400 Hz. Functional invariants only (timing is the benchmark's): every
ground station still gets its heartbeats and its answers, and junk earns no one telemetry."""

from __future__ import annotations

import random
import socket

from autopilot.mavlink.codec import Refusal
from autopilot.mavlink.harness import Gcs, StandInVehicle, mavlink
from autopilot.mavlink.links import MAX_PEERS, LinkSpec
from autopilot.mavlink.server import MavlinkConfig, MavlinkServer

from .targets import count_heartbeats, drain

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
