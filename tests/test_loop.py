"""The fixed-rate loop, its timing records and the record log (autopilot/loop.py).

Scheduling is checked on a simulated clock (its sleep advances it, each tick costs what the test
says), so deadlines, overruns and skips are exact; speed is the benchmark's business. Waiting on
input between ticks is checked the same way (scripted arrivals on the simulated clock), then on
real sockets with a real `MavlinkServer`, by the order of events, never by wall-clock time.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import textwrap
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from autopilot.loop import (
    CORE_STAGES,
    FixedRateLoop,
    Ready,
    RecordLog,
    SocketWait,
    Stage,
    TickTimer,
    run_lockstep,
)
from autopilot.mavlink.links import LinkSpec
from autopilot.mavlink.server import MavlinkConfig, MavlinkServer
from obfn_protocol.record_log import read_record_log
from testkit.mavlink_harness import Gcs, StandInVehicle, mavlink

READS = 5e-6  # what a few clock readings of SimClock add to a start time


class SimClock:
    """A monotonic clock that moves when slept on or spent, and by 1 µs per reading (so a spin
    ends); sleep overshoots by `late` s."""

    def __init__(self, late: float = 0.0, read_s: float = 1e-6) -> None:
        self.now = 1000.0
        self.late = late
        self.read_s = read_s
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        self.now += self.read_s
        return self.now

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.now += s + self.late

    def spend(self, s: float) -> None:
        self.now += s


def test_ticks_start_on_their_deadlines_without_drift() -> None:
    clock = SimClock()
    starts: list[float] = []

    def tick(now: float) -> None:
        starts.append(now)
        clock.spend(0.0012)  # well inside the 2.5 ms period

    loop = FixedRateLoop(400.0, TickTimer(400.0, clock=clock), spin_s=2e-4, clock=clock, sleep=clock.sleep)
    loop.run(tick, lambda: False, max_ticks=1000)
    k = np.arange(1000)
    assert np.allclose(np.array(starts) - starts[0], k * 0.0025, atol=READS)  # computed, not accumulated
    assert loop.timer.overruns == 0 and loop.timer.missed == 0
    assert all(s <= 0.0025 - 0.0012 for s in clock.sleeps)  # slept up to spin_s before each deadline


def test_a_late_wake_up_is_spun_away_and_reported_as_jitter() -> None:
    clock = SimClock(late=1e-4)  # the OS wakes us 100 µs late: inside the 200 µs spin
    loop = FixedRateLoop(400.0, TickTimer(400.0, clock=clock), spin_s=2e-4, clock=clock, sleep=clock.sleep)
    loop.run(lambda now: clock.spend(1e-3), lambda: False, max_ticks=200)
    assert loop.timer.summary().jitter.max_s == pytest.approx(0.0, abs=READS)
    late = SimClock(late=5e-4)  # later than the spin: the tick starts 300 µs late, and says so
    loop = FixedRateLoop(400.0, TickTimer(400.0, clock=late), spin_s=2e-4, clock=late, sleep=late.sleep)
    loop.run(lambda now: late.spend(1e-3), lambda: False, max_ticks=200)
    s = loop.timer.summary()
    assert s.jitter.p50_s == pytest.approx(3e-4, abs=READS) and s.overruns == 0


def test_an_overrun_is_counted_and_the_loop_resumes_on_its_grid() -> None:
    clock = SimClock()
    starts: list[float] = []

    def tick(now: float) -> None:
        starts.append(now)
        clock.spend(0.006 if len(starts) == 10 else 0.001)  # tick 10 takes 2.4 periods

    loop = FixedRateLoop(400.0, TickTimer(400.0, clock=clock), spin_s=0.0, clock=clock, sleep=clock.sleep)
    loop.run(tick, lambda: False, max_ticks=20)
    phase = (np.array(starts) - starts[0]) / 0.0025
    assert np.allclose(phase, np.round(phase), atol=READS / 0.0025)  # every start on a deadline
    assert round(phase[10]) == 12  # deadlines 10 and 11 passed during tick 10: skipped
    assert loop.timer.overruns == 1 and loop.timer.missed == 2


def test_stop_is_honoured_before_the_next_tick() -> None:
    clock = SimClock()
    n = 0

    def tick(now: float) -> None:
        nonlocal n
        n += 1
        clock.spend(1e-4)

    FixedRateLoop(100.0, TickTimer(100.0, clock=clock), clock=clock, sleep=clock.sleep).run(
        tick, lambda: n >= 7
    )
    assert n == 7


def test_stage_times_and_percentiles_come_from_fixed_ring_buffers() -> None:
    clock = SimClock(read_s=0.0)
    timer = TickTimer(400.0, capacity=100, clock=clock)
    buffers = (timer._stage, timer._jitter)
    for k in range(250):
        timer.begin(lateness_s=1e-6 * (k % 10))
        for stage in Stage:
            clock.spend(1e-5 * (stage + 1) * (2.0 if k == 249 else 1.0))
            timer.mark(stage)
        timer.end()
    assert timer._stage is buffers[0] and timer._jitter is buffers[1]
    s = timer.summary()
    assert s.ticks == 250 and s.window == 100
    for stage in Stage:
        assert s.stage(stage).p50_s == pytest.approx(1e-5 * (stage + 1), rel=1e-6)
        assert s.stage(stage).max_s == pytest.approx(2e-5 * (stage + 1), rel=1e-6)  # the last tick's
    assert s.core.p50_s == pytest.approx(sum(1e-5 * (st + 1) for st in CORE_STAGES), rel=1e-6)
    assert s.compute.p50_s == pytest.approx(sum(1e-5 * (st + 1) for st in Stage), rel=1e-6)
    assert s.jitter.max_s == pytest.approx(9e-6)


def test_lockstep_ticks_once_per_frame_on_the_frames_time() -> None:
    frames = iter([0.0, None, 0.0025, 0.005, None, 0.0075])
    seen: list[float] = []
    timer = TickTimer(400.0)
    run_lockstep(lambda timeout: next(frames, None), seen.append, lambda: len(seen) >= 4, timer)
    assert seen == [0.0, 0.0025, 0.005, 0.0075] and timer.ticks == 4


def test_bad_rates_are_refused() -> None:
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            FixedRateLoop(bad)
        with pytest.raises(ValueError):
            TickTimer(bad)
    with pytest.raises(ValueError):
        FixedRateLoop(100.0, spin_s=-1.0)
    with pytest.raises(ValueError):
        FixedRateLoop(100.0, max_wakeups=0)


# -- waiting on input between ticks ------------------------------------------------------------------
class ScriptedInput:
    """A `Between` on a SimClock: input arrives at the scripted times; a wait returns at the next
    arrival (or at its timeout), a service takes everything that has arrived and costs `cost_s`."""

    def __init__(self, clock: SimClock, arrivals: list[float], events: list, cost_s: float = 0.0) -> None:
        self.clock, self.pending, self.events, self.cost_s = clock, deque(sorted(arrivals)), events, cost_s

    def wait(self, timeout_s: float) -> Ready:
        if self.pending and self.pending[0] <= self.clock.now + timeout_s:
            self.clock.now = max(self.clock.now, self.pending[0])
            return Ready.INPUT
        self.clock.now += timeout_s
        return Ready.NOTHING

    def service(self, now: float) -> int:
        n = 0
        while self.pending and self.pending[0] <= now:
            self.pending.popleft()
            n += 1
        self.events.append(("service", n, now))
        self.clock.spend(self.cost_s)
        return n


class Flood:
    """A `Between` whose input never stops: every wait returns at once, every service costs `cost_s`."""

    def __init__(self, clock: SimClock, cost_s: float) -> None:
        self.clock, self.cost_s, self.services = clock, cost_s, 0

    def wait(self, timeout_s: float) -> Ready:
        return Ready.INPUT

    def service(self, now: float) -> int:
        self.services += 1
        self.clock.spend(self.cost_s)
        return 32


def test_input_arriving_between_ticks_is_serviced_when_it_arrives_before_the_next_deadline() -> None:
    clock = SimClock()
    t0 = clock.now + clock.read_s  # the loop's first reading
    # ms after t0: in gap 0; two in gap 1; in the spin before tick 5 (12.3-12.5 ms): left to gap 5
    arrivals = [t0 + 1e-3 * a for a in (1.0, 3.7, 3.9, 12.4)]
    events: list = []

    def tick(now: float) -> None:
        events.append(("tick", round((now - t0) / 0.0025)))
        clock.spend(5e-4)

    loop = FixedRateLoop(
        400.0,
        TickTimer(400.0, clock=clock),
        spin_s=2e-4,
        clock=clock,
        sleep=clock.sleep,
        between=ScriptedInput(clock, arrivals, events),
    )
    loop.run(tick, lambda: False, max_ticks=8)
    order = [(e[0], e[1]) for e in events]
    assert order == [
        ("tick", 0),
        ("service", 1),
        ("tick", 1),
        ("service", 1),
        ("service", 1),
        ("tick", 2),
        ("tick", 3),
        ("tick", 4),
        ("tick", 5),
        ("service", 1),
        ("tick", 6),
        ("tick", 7),
    ]
    served_at = [e[2] for e in events if e[0] == "service"]
    assert np.allclose(served_at[:3], arrivals[:3], atol=READS)  # as it arrived, not at the next tick
    s = loop.timer.summary()
    assert s.jitter.max_s == pytest.approx(0.0, abs=READS) and s.overruns == 0  # the tick kept its deadlines
    assert loop.services == 4 and not clock.sleeps  # it waited on the input, never slept


def test_a_flood_makes_a_tick_late_by_at_most_one_service() -> None:
    clock = SimClock()
    flood = Flood(clock, cost_s=3e-4)  # longer than the 200 µs spin: the last service eats into the tick
    loop = FixedRateLoop(
        400.0, TickTimer(400.0, clock=clock), spin_s=2e-4, clock=clock, sleep=clock.sleep, between=flood
    )
    loop.run(lambda now: clock.spend(5e-4), lambda: False, max_ticks=100)
    s = loop.timer.summary()
    assert s.overruns == 0 and s.missed == 0
    assert 0.0 < s.jitter.max_s <= flood.cost_s - loop.spin_s + READS  # one service past the spin, no more
    # 1.8 ms between a tick's end and its successor's spin: 6 or 7 services of 0.3 ms in each of 99 gaps
    assert 6 * 99 <= flood.services <= 7 * 99 and loop.capped == 0


def test_a_flood_is_capped_at_max_wakeups_per_period_then_the_loop_sleeps() -> None:
    clock = SimClock()
    flood = Flood(clock, cost_s=1e-4)
    loop = FixedRateLoop(
        400.0,
        TickTimer(400.0, clock=clock),
        spin_s=2e-4,
        clock=clock,
        sleep=clock.sleep,
        between=flood,
        max_wakeups=3,
    )
    loop.run(lambda now: clock.spend(5e-4), lambda: False, max_ticks=50)
    assert flood.services == loop.services == 3 * 49 and loop.capped == 49  # every gap: 3, then sleep
    assert len(clock.sleeps) == 49
    s = loop.timer.summary()
    assert s.jitter.max_s == pytest.approx(0.0, abs=READS) and s.overruns == 0


def test_lockstep_services_input_between_frames_and_ticks_a_frame_first() -> None:
    waits = iter(
        [
            Ready.INPUT,
            Ready.INPUT,
            Ready.FRAME | Ready.INPUT,
            Ready.NOTHING,
            Ready.FRAME,
            Ready.INPUT,
            Ready.FRAME,
        ]
    )
    frames = iter([0.01, 0.02, 0.03])
    events: list = []
    last_wait = [Ready.NOTHING]

    class Scripted:
        def wait(self, timeout_s: float) -> Ready:
            assert timeout_s == 0.1
            last_wait[0] = next(waits)
            return last_wait[0]

        def service(self, now: float) -> int:
            events.append(("service", now))
            return 1

    def wait_frame(timeout: float) -> float | None:
        assert timeout == 0.0  # with `between`, the frame is only looked for, never waited on
        return next(frames) if last_wait[0] & Ready.FRAME else None

    def tick(t: float) -> None:
        events.append(("tick", t))

    timer = TickTimer(400.0)
    run_lockstep(wait_frame, tick, lambda: timer.ticks >= 3, timer, between=Scripted())
    assert events == [
        ("service", 0.0),
        ("service", 0.0),
        ("tick", 0.01),
        ("tick", 0.02),
        ("service", 0.02),
        ("tick", 0.03),
    ]


def _param_read(gcs: Gcs, name: bytes) -> None:
    gcs.mav.param_request_read_send(1, 1, name, -1)


def test_socket_wait_tells_a_frame_from_input_and_follows_new_tcp_clients() -> None:
    server = MavlinkServer(
        StandInVehicle(),
        MavlinkConfig(links=(LinkSpec.parse("udpin:127.0.0.1:0"), LinkSpec.parse("tcpin:127.0.0.1:0"))),
    )
    frame = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    frame.bind(("127.0.0.1", 0))
    gcs = Gcs(f"udpout:127.0.0.1:{server.link_address(0)[1]}")
    client = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        wait = SocketWait(server, frame_fd=frame.fileno())
        assert wait.wait(0.0) == Ready.NOTHING
        frame.sendto(b"frame", frame.getsockname())
        assert wait.wait(5.0) == Ready.FRAME
        _param_read(gcs, b"MAV_SYSID")
        assert wait.wait(5.0) == Ready.FRAME | Ready.INPUT  # the frame is the caller's to read
        frame.recv(100)
        assert wait.wait(5.0) == Ready.INPUT and wait.service(0.0) == 1
        assert gcs.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=5.0).param_id == "MAV_SYSID"
        generation = server.fds_generation
        client.connect(server.link_address(1))
        assert wait.wait(5.0) == Ready.INPUT  # the listener
        assert wait.service(0.0) == 0 and server.fds_generation != generation  # accepted: a new socket
        hb = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)
        client.sendall(
            hb.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(hb)
        )
        assert wait.wait(5.0) == Ready.INPUT and wait.service(0.0) == 1  # heard on the new connection
        assert wait.wait(0.0) == Ready.NOTHING
    finally:
        client.close()
        gcs.close()
        frame.close()
        server.close()


class RecordingWait(SocketWait):
    """SocketWait that logs each service and how many datagrams it read."""

    def __init__(self, server: MavlinkServer, events: list) -> None:
        super().__init__(server)
        self.server, self.events = server, events

    def service(self, now: float) -> int:
        before = sum(link.received for link in self.server.links)
        handled = super().service(now)
        self.events.append(("service", handled, sum(link.received for link in self.server.links) - before))
        return handled


def test_the_real_loop_answers_mavlink_between_ticks() -> None:
    """obfn-autopilot's real-time configuration: a request sent during tick 1 is answered by the
    wait after it, before tick 2 (the tick here does not poll MAVLink at all)."""
    server = MavlinkServer(StandInVehicle(), MavlinkConfig(links=(LinkSpec.parse("udpin:127.0.0.1:0"),)))
    gcs = Gcs(f"udpout:127.0.0.1:{server.link_address(0)[1]}")
    events: list = []
    try:
        loop = FixedRateLoop(20.0, between=RecordingWait(server, events))

        def tick(now: float) -> None:
            events.append(("tick", loop.timer.ticks))
            if loop.timer.ticks == 1:
                _param_read(gcs, b"LOOP_RATE_HZ")

        loop.run(tick, lambda: False, max_ticks=3)
        assert [e[:2] for e in events] == [("tick", 0), ("tick", 1), ("service", 1), ("tick", 2)]
        m = gcs.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=5.0)
        assert m is not None and m.param_id == "LOOP_RATE_HZ" and m.param_value == 400.0
    finally:
        gcs.close()
        server.close()


def test_a_junk_flood_between_ticks_is_read_in_bounded_batches() -> None:
    server = MavlinkServer(
        StandInVehicle(), MavlinkConfig(links=(LinkSpec.parse("udpin:127.0.0.1:0"),), max_datagrams=16)
    )
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    rng = np.random.default_rng(9)
    events: list = []
    try:
        target = server.link_address(0)
        for _ in range(100):  # queued before the loop starts (well inside the receive buffer)
            junk.sendto(b"\xfd" + rng.bytes(int(rng.integers(8, 200))), target)
        loop = FixedRateLoop(20.0, between=RecordingWait(server, events))
        loop.run(
            lambda now: events.append(("tick", 0, 0)), lambda: server.links[0].received >= 100, max_ticks=40
        )
        reads = [e[2] for e in events if e[0] == "service"]
        assert sum(reads) == 100 and max(reads) == 16  # never more than max_datagrams per wake-up
        assert all(e[1] == 0 for e in events if e[0] == "service")  # junk: nothing handled ...
        assert server.stats.refused.sum() > 0 and not server.links[0].peers  # ... refused, no one a peer
    finally:
        junk.close()
        server.close()


DTYPE = np.dtype([("t", "f8"), ("eta", "f8", (6,)), ("mode", "u1")])


def test_record_log_round_trips_every_row(tmp_path: Path) -> None:
    path = tmp_path / "ticks.log"
    log = RecordLog(path, DTYPE, block_rows=64, meta={"rate_hz": 400.0}, spare_blocks=16)
    for k in range(1000):
        r = log.row()
        r["t"], r["eta"], r["mode"] = k * 0.0025, np.full(6, float(k)), k % 3
    log.close()
    rows, meta = read_record_log(path)
    assert meta == {"rate_hz": 400.0} and len(rows) == 1000 and log.dropped == 0
    assert np.array_equal(rows["t"], np.arange(1000) * 0.0025)
    assert np.array_equal(rows["eta"][:, 3], np.arange(1000.0)) and np.array_equal(
        rows["mode"], np.arange(1000) % 3
    )


def test_record_log_drops_whole_blocks_rather_than_wait_for_the_disk(tmp_path: Path) -> None:
    log = RecordLog(tmp_path / "fast.log", DTYPE, block_rows=8, spare_blocks=1)
    for k in range(5000):  # far faster than any disk: the writer falls behind
        log.row()["t"] = k
    log.close()
    rows, _ = read_record_log(tmp_path / "fast.log")
    assert len(rows) + log.dropped == 5000 and log.dropped % 8 == 0
    assert np.all(np.diff(rows["t"]) > 0)  # what is kept is in order, whole blocks


def test_record_log_survives_a_kill_losing_at_most_the_open_block(tmp_path: Path) -> None:
    path = tmp_path / "killed.log"
    script = textwrap.dedent(f"""
        import os, numpy as np
        from autopilot.loop import RecordLog
        log = RecordLog({str(path)!r}, np.dtype([("k", "i8"), ("x", "f8", (3,))]), block_rows=100)
        for k in range(250):
            r = log.row(); r["k"] = k; r["x"] = k
        assert log.wait_written(200, timeout=10.0)
        os._exit(0)  # no close(): as a kill would leave it
    """)
    subprocess.run([sys.executable, "-c", script], check=True, timeout=60)
    rows, _ = read_record_log(path)
    assert np.array_equal(rows["k"], np.arange(200))  # the two full blocks; the open one is lost
    with path.open("ab") as f:
        f.write(b"\x01\x02\x03")  # a row cut short by the kill mid-write
    assert len(read_record_log(path)[0]) == 200


def test_record_log_refuses_a_file_that_is_not_one(tmp_path: Path) -> None:
    bad = tmp_path / "bad.log"
    bad.write_bytes(b"not json\n\x00\x00")
    with pytest.raises(ValueError, match="bad record log header"):
        read_record_log(bad)
    bad.write_bytes(b"no newline at all")
    with pytest.raises(ValueError, match="not a record log"):
        read_record_log(bad)


def test_recent_covers_only_the_newest_ticks_across_the_ring_wrap():
    """TickTimer.recent(n): the last n ticks' compute and jitter (what telemetry sends each second),
    not the whole ring; correct when the ring has wrapped."""
    clock = iter(np.arange(0.0, 100.0, 0.001)).__next__  # each reading 1 ms after the last
    timer = TickTimer(400.0, capacity=10, clock=clock)
    for k in range(25):  # wraps the 10-row ring twice; tick k lasts 1 ms and is k µs late
        timer.begin(k * 1e-6)
        timer.mark(Stage.CONTROLLER)
        timer.end()
    compute, jitter = timer.recent(4)
    assert jitter.max_s == pytest.approx(24e-6) and jitter.p50_s == pytest.approx(22.5e-6)
    assert compute.p50_s == pytest.approx(1e-3) and compute.max_s == pytest.approx(1e-3)
    assert timer.recent(100)[1].p50_s == pytest.approx(19.5e-6)  # at most the ring: ticks 15..24
