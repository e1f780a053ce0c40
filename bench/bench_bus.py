"""Thruster bus (issue 4): command-to-ESC latency across processes, sustained command rate,
encode/decode cost of one RawCommand, and the health detector's detection time and false alarms.

The cross-process figures run the plant's ESC nodes (thruster_bus.esc_node.SimulatedEscs) in a
child process on udp_multicast with this run's own port; the parent is the autopilot's
ThrusterCommander. Each command carries a sequence number in cmd[0..1]; the child stamps the
monotonic clock (one clock for every process on Linux) when the last of its eight ESC nodes has
passed the command to its backend, and the parent when it called `send`.
"""

from __future__ import annotations

import gc
import math
import multiprocessing
import os
import statistics
import time
from dataclasses import dataclass

import can
import numpy as np

from autopilot.loop import set_realtime_priority
from bench.harness import Figure
from thruster_bus.bus import MULTICAST_GROUP, BusConfig, BusKind, free_udp_port, open_bus
from thruster_bus.commander import ThrusterCommander
from thruster_bus.esc_node import SimulatedEscs
from thruster_bus.messages import COMMAND_SCALE, RAW_COMMAND, decode_raw_command, encode_raw_command
from thruster_bus.nodes import AUTOPILOT_NODE_ID, PRIORITY_COMMAND
from thruster_bus.transport import Reassembler, Transport

TITLE = "Thruster bus: DroneCAN over python-can (issue 4)"

LATENCY_RATE_HZ = 400.0
LATENCY_SECONDS = 5.0
RATE_TRIALS_HZ = (1000.0, 2000.0, 4000.0, 8000.0)
RATE_TRIAL_SECONDS = 1.0
RT_PRIORITY = 50  # obfn-autopilot / obfn-plant --rt-priority, as bench_runtime measures the loop
MAX_LAG_S = 0.05  # a rate is sustained if nothing is lost and the receiver is this close behind
_BASE = 2 * COMMAND_SCALE + 1  # 16383 codes per int14 slot


def _seq_command(seq: int, out: np.ndarray) -> np.ndarray:
    """A command whose first two entries carry `seq` exactly (cmd = round(u * 8191))."""
    out[0] = (seq // _BASE - COMMAND_SCALE) / COMMAND_SCALE
    out[1] = (seq % _BASE - COMMAND_SCALE) / COMMAND_SCALE
    return out


class _Stamp:
    """ESC backend that records when each sequence number reached the last ESC."""

    def __init__(self, capacity: int) -> None:
        self.seq = np.full(capacity, -1, dtype=np.int64)
        self.t_ns = np.zeros(capacity, dtype=np.int64)
        self.n = 0
        self._c0 = self._c1 = 0

    def set_command(self, index: int, value: float) -> None:
        if index == 0:
            self._c0 = round(value * COMMAND_SCALE) + COMMAND_SCALE
        elif index == 1:
            self._c1 = round(value * COMMAND_SCALE) + COMMAND_SCALE
        elif index == 7 and self.n < self.seq.size:
            self.t_ns[self.n] = time.monotonic_ns()
            self.seq[self.n] = self._c0 * _BASE + self._c1
            self.n += 1

    def telemetry(self, index: int):
        return IDLE_TELEMETRY

    def set_fault(self, index, kind, loss, tau_s, period_s, duty) -> None:
        raise ValueError("no faults in the benchmark")


class IdleTelemetry:
    rpm = 0.0
    current_A = 0.1
    voltage_V = 16.0
    temperature_C = 10.0
    power_pct = 0.0


IDLE_TELEMETRY = IdleTelemetry()


def _esc_process(config: BusConfig, capacity: int, ready, stop, conn, rt_priority: int = 0) -> None:
    if rt_priority:
        set_realtime_priority(rt_priority)  # as obfn-plant --rt-priority runs it
    stamp = _Stamp(capacity)
    escs = SimulatedEscs(open_bus(config), stamp)
    gc.freeze()  # start-up objects (dronecan's DSDL tables) out of the collector's way, as a plant does
    ready.set()
    while not stop.is_set():
        escs.poll(timeout=0.05)  # waits on the socket
    escs.close()
    conn.send((stamp.seq[: stamp.n].copy(), stamp.t_ns[: stamp.n].copy()))


def _send_paced(
    ap: ThrusterCommander, first_seq: int, count: int, rate_hz: float | None, t_send: np.ndarray, spin: bool
) -> None:
    """Send `count` commands at `rate_hz` (None: as fast as possible), stamping each send.

    Without `spin` the gaps are slept (an autopilot loop sleeps to its deadline and leaves the CPU
    to the plant); with it the last 300 µs of each gap are spun, for rates sleep cannot hold.
    """
    u = np.zeros(8)
    period_ns = 0 if rate_hz is None else int(1e9 / rate_hz)
    next_ns = time.monotonic_ns()
    for k in range(count):
        if period_ns:
            while True:
                left = next_ns - time.monotonic_ns()
                if left <= 0:
                    break
                if not spin:
                    time.sleep(left * 1e-9)
                elif left > 400_000:
                    time.sleep((left - 300_000) * 1e-9)
            next_ns += period_ns
        if k % 8 == 0 or not spin:
            ap.poll()  # the autopilot's loop takes in Status first, then computes and sends
        seq = first_seq + k
        t_send[seq] = time.monotonic_ns()
        ap.send(_seq_command(seq, u))


def _cross_process(
    rt_priority: int = 0, rate_trials: bool = True
) -> tuple[list[float], list[tuple[float, int, float]], int]:
    """Latencies (ms) at LATENCY_RATE_HZ, then the rate trials; both sides under SCHED_FIFO at
    `rt_priority` if it is not 0 (and the host allows it)."""
    n_lat = int(LATENCY_RATE_HZ * LATENCY_SECONDS)
    trials = (
        ([(r, int(r * RATE_TRIAL_SECONDS)) for r in RATE_TRIALS_HZ] + [(None, 20000)]) if rate_trials else []
    )
    total = n_lat + sum(c for _, c in trials)
    capacity = total + 1000  # the warm-up commands are stamped too
    config = BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, free_udp_port())
    ctx = multiprocessing.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    parent_end, child_end = ctx.Pipe()
    child = ctx.Process(
        target=_esc_process, args=(config, capacity, ready, stop, child_end, rt_priority), daemon=True
    )
    child.start()
    ap = ThrusterCommander(open_bus(config))
    refused = set_realtime_priority(rt_priority) if rt_priority else "normal scheduling"
    t_send = np.zeros(total, dtype=np.int64)
    gc.freeze()  # as the autopilot does after start-up
    try:
        if not ready.wait(60):
            raise RuntimeError("ESC process did not start")
        warm = np.zeros(8)
        for _ in range(200):  # warm up both sides (not counted: seq codes below are all >= 0)
            ap.send(warm)
            ap.poll(timeout=0.001)
        _send_paced(ap, 0, n_lat, LATENCY_RATE_HZ, t_send, spin=False)
        spans = []
        seq = n_lat
        for rate, count in trials:
            ap.poll(timeout=0.2)
            t0 = time.monotonic_ns()
            _send_paced(ap, seq, count, rate, t_send, spin=True)
            spans.append((rate, seq, count, (time.monotonic_ns() - t0) * 1e-9))
            seq += count
        ap.poll(timeout=0.3)
    finally:
        if refused is None:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        stop.set()
        got = parent_end.recv() if parent_end.poll(30) else (np.zeros(0, np.int64), np.zeros(0, np.int64))
        child.join(10)
        ap.close()
    seq_rx, t_rx = got
    warm_code = COMMAND_SCALE * _BASE + COMMAND_SCALE  # u = 0 decodes to this sequence number
    keep = (seq_rx != warm_code) & (seq_rx < total)
    seq_rx, t_rx = seq_rx[keep], t_rx[keep]
    first_rx = np.full(total, -1, dtype=np.int64)
    first_rx[seq_rx[::-1]] = t_rx[::-1]
    lat = first_rx[:n_lat]
    latencies_ms = list((lat[lat >= 0] - t_send[:n_lat][lat >= 0]) * 1e-6)
    lat_lost = int(np.count_nonzero(lat < 0))
    results = []
    for rate, s0, count, wall in spans:
        rx = first_rx[s0 : s0 + count]
        lost = int(np.count_nonzero(rx < 0))
        lag = (rx[rx >= 0].max() - t_send[s0 + count - 1]) * 1e-9 if lost < count else math.inf
        achieved = count / wall
        results.append((achieved if rate is None else rate, lost, lag))
    return latencies_ms, results, lat_lost


def _floor_child(config: BusConfig, capacity: int, ready, conn) -> None:
    bus = open_bus(config)
    seq = np.zeros(capacity, dtype=np.int64)
    t_ns = np.zeros(capacity, dtype=np.int64)
    n = 0
    gc.freeze()
    ready.set()
    while n < capacity:
        msg = bus.recv(10.0)
        if msg is None:
            break
        if msg.arbitration_id == _FLOOR_ID and msg.data[0] == 2:  # the third frame of a tick
            t_ns[n] = time.monotonic_ns()
            seq[n] = int.from_bytes(msg.data[1:5], "little")
            n += 1
    bus.shutdown()
    conn.send((seq[:n], t_ns[:n]))


_FLOOR_ID = 0x1F000001


def _udp_floor() -> list[float]:
    """What python-can's udp_multicast alone gives between two processes (ms): three raw frames
    per tick at the same rate, timed to the third frame's arrival, no DroneCAN and no ESC nodes."""
    n = int(LATENCY_RATE_HZ * LATENCY_SECONDS)
    config = BusConfig(BusKind.UDP_MULTICAST, MULTICAST_GROUP, free_udp_port())
    ctx = multiprocessing.get_context("spawn")
    ready = ctx.Event()
    parent_end, child_end = ctx.Pipe()
    child = ctx.Process(target=_floor_child, args=(config, n, ready, child_end), daemon=True)
    child.start()
    bus = open_bus(config)
    t_send = np.zeros(n, dtype=np.int64)
    try:
        ready.wait(60)
        next_t = time.monotonic()
        for k in range(n):
            next_t += 1.0 / LATENCY_RATE_HZ
            time.sleep(max(0.0, next_t - time.monotonic()))
            while bus.recv(0.0) is not None:  # the loop's receive step (our own frames come back)
                pass
            t_send[k] = time.monotonic_ns()
            for part in range(3):
                bus.send(
                    can.Message(
                        arbitration_id=_FLOOR_ID,
                        data=bytes([part]) + k.to_bytes(4, "little"),
                        is_extended_id=True,
                    ),
                    timeout=0,
                )
        seq, t_rx = (
            parent_end.recv() if parent_end.poll(30) else (np.zeros(0, np.int64), np.zeros(0, np.int64))
        )
    finally:
        bus.shutdown()
        child.join(10)
    return list((t_rx - t_send[seq]) * 1e-6)


def _codec_cost() -> tuple[float, float, float]:
    """Median µs of encode (payload + dronecan framing into CAN frames) and decode (reassembly,
    CRC, payload) of one 8-thruster RawCommand; and pydronecan's own encode + decode for scale."""

    class Null(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="null")
            self.last: list[can.Message] = []

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            self.last.append(msg)

        def _recv_internal(self, timeout):
            return None, False

    bus = Null()
    tx = Transport(bus, [AUTOPILOT_NODE_ID])
    rx = Reassembler([20])
    cmd = [4915, -4915, 8191, -8191, 0, 1200, -3300, 7000]
    batches, per = 100, 100
    enc, dec = [], []
    for _ in range(batches):
        bus.last.clear()
        t0 = time.perf_counter()
        for _ in range(per):
            tx.broadcast(RAW_COMMAND, encode_raw_command(cmd), AUTOPILOT_NODE_ID, PRIORITY_COMMAND)
        enc.append((time.perf_counter() - t0) / per * 1e6)
        frames = bus.last[-3:]
        t0 = time.perf_counter()
        for _ in range(per):
            for f in frames:
                out = rx.feed(f, 0.0)
            assert decode_raw_command(out.payload) == cmd
        dec.append((time.perf_counter() - t0) / per * 1e6)
    bus.shutdown()
    import dronecan
    from dronecan.transport import Frame, Transfer

    ref = []
    for _ in range(20):
        t0 = time.perf_counter()
        for _ in range(50):
            fr = Transfer(
                transfer_id=1, source_node_id=10, payload=dronecan.uavcan.equipment.esc.RawCommand(cmd=cmd)
            ).to_frames()
            t = Transfer()
            t.from_frames([Frame(f.message_id, f.bytes) for f in fr])
        ref.append((time.perf_counter() - t0) / 50 * 1e6)
    return statistics.median(enc), statistics.median(dec), statistics.median(ref)


@dataclass(frozen=True)
class _Detection:
    abrupt_s: float  # 50 % loss (eq. 32) under a steady 0.6 command: onset to UNDERPERFORMING
    abrupt_chatter_s: float  # the same under ±1 chatter at 100 Hz (mean thrust 0.56 of full)
    incipient_s: float  # eq. (33), loss 0.5, τ 5 s, steady 0.6
    abrupt_gaps_s: (
        float  # the abrupt loss under 0.6 for 0.2 s, 0.05 (too small to judge) for 0.1 s, repeating
    )
    effectiveness: float  # the allocator's weight for the abrupt thruster 2 s after onset
    reversal_alarms: int  # UNDERPERFORMING raised on a healthy bank, full reversals
    reversal_deficits: int  # healthy Status judged a deficit there (each one short of an alarm)
    chatter_alarms: int  # the same under ±1 chatter at 80-100 Hz, eight duty patterns
    chatter_deficits: int
    status_judged: int  # healthy Status judged (the denominator of the deficit rate), both runs
    thruster_seconds: float  # of each healthy run


def _detection() -> _Detection:
    """Simulated time (plant's ThrusterBank behind its ESC nodes, virtual bus, 400 Hz ticks):
    detection delays of a 50 % abrupt loss (steady and under chatter) and of the incipient loss,
    and false alarms of a healthy bank over 60 s of full-thrust reversals and 60 s of ±1 chatter."""
    from autopilot.vehicle.params import ThrusterSpec
    from sil_plant.io.escs import plant_escs
    from sil_plant.world.thrusters import ThrusterBank
    from thruster_bus.health import ThrusterHealth

    dt = 0.0025

    def setup(name: str):
        bank = ThrusterBank(ThrusterSpec(), 8)
        escs = plant_escs(can.Bus(interface="virtual", channel=name), bank)
        ap = ThrusterCommander(can.Bus(interface="virtual", channel=name), clock=lambda: bank.t)
        return bank, escs, ap

    def tick(bank, escs, ap, u):
        ap.send(u)
        escs.poll()
        bank.step(dt, bank.t)
        ap.poll()

    def chatter(k: int, patterns: tuple[tuple[int, int], ...]) -> np.ndarray:
        """±1 square waves: reverse for `neg` of every `period` ticks (PPATC-like chatter)."""
        return np.array([-1.0 if k % period < neg else 1.0 for period, neg in patterns])

    steady = lambda k: np.full(8, 0.6)
    forward_chatter = lambda k: chatter(k, ((4, 1),) * 8)
    gaps = lambda k: np.full(8, 0.6 if k % 120 < 80 else 0.05)
    delays, weight = [], math.nan
    for label, kind, shape, command in (
        ("abrupt", 4, {"loss": 0.5}, steady),
        ("abrupt-chatter", 4, {"loss": 0.5}, forward_chatter),
        ("incipient", 5, {"loss": 0.5, "tau_s": 5.0}, steady),
        ("abrupt-gaps", 4, {"loss": 0.5}, gaps),
    ):
        bank, escs, ap = setup(f"bench-detect-{label}")
        k = 0
        while bank.t < 1.0:
            tick(bank, escs, ap, command(k))
            k += 1
        job = ap.start_fault_injection(3, kind, **shape)
        while not job.done:
            tick(bank, escs, ap, command(k))
            k += 1
        onset = bank.fault(3).onset_s
        while ap.monitor.first_flagged_at[3] is None and bank.t < onset + 10.0:
            tick(bank, escs, ap, command(k))
            k += 1
        delays.append((ap.monitor.first_flagged_at[3] or math.inf) - onset)
        if label == "abrupt":
            while bank.t < onset + 2.0:
                tick(bank, escs, ap, command(k))
                k += 1
            weight = float(ap.weights[3])
        escs.close()
        ap.close()

    seconds = 60.0
    rng = np.random.default_rng(11)
    next_change = np.zeros(8)
    reversal_u = np.ones(8)

    def reversals(k: int) -> np.ndarray:
        nonlocal reversal_u, next_change
        t = k * dt
        due = t >= next_change
        if due.any():
            reversal_u = np.where(
                due, -np.sign(reversal_u), reversal_u
            )  # full-thrust reversals every 0.1-0.5 s
            next_change = np.where(due, t + rng.uniform(0.1, 0.5, 8), next_change)
        return reversal_u

    patterns = ((4, 1), (4, 3), (5, 1), (5, 2), (5, 3), (5, 4), (4, 2), (8, 6))
    counts = []
    for label, command in (("reversals", reversals), ("chatter", lambda k: chatter(k, patterns))):
        bank, escs, ap = setup(f"bench-false-alarm-{label}")
        alarms, flagged, k = 0, np.zeros(8, dtype=bool), 0
        while bank.t < seconds:
            tick(bank, escs, ap, command(k))
            k += 1
            now_flagged = np.array(
                [bool(ap.state(i).health & ThrusterHealth.UNDERPERFORMING) for i in range(8)]
            )
            alarms += int(np.count_nonzero(now_flagged & ~flagged))
            flagged = now_flagged
        counts.append((alarms, int(ap.monitor.deficits.sum()), int(ap.monitor.judged.sum())))
        escs.close()
        ap.close()
    (rev_alarms, rev_deficits, rev_judged), (ch_alarms, ch_deficits, ch_judged) = counts
    return _Detection(
        delays[0],
        delays[1],
        delays[2],
        delays[3],
        weight,
        rev_alarms,
        rev_deficits,
        ch_alarms,
        ch_deficits,
        rev_judged + ch_judged,
        seconds * 8,
    )


def run() -> list[Figure]:
    enc_us, dec_us, ref_us = _codec_cost()
    load = os.getloadavg()[0]
    floor = _udp_floor()
    latencies, rates, lat_lost = _cross_process()
    rt_latencies, _, rt_lost = _cross_process(RT_PRIORITY, rate_trials=False)
    rt_p99 = float(np.percentile(rt_latencies, 99)) if rt_latencies else math.inf
    det = _detection()
    p50 = float(np.percentile(latencies, 50)) if latencies else math.inf
    p99 = float(np.percentile(latencies, 99)) if latencies else math.inf
    sustained = [r for r, lost, lag in rates if lost == 0 and lag <= MAX_LAG_S]
    best = max(sustained) if sustained else 0.0
    t_cross = 5.0 * math.log(0.5 / 0.2)  # eq. (33): delivered share 1 − k falls below 0.7
    figures = [
        Figure(
            "RawCommand encode + decode",
            enc_us + dec_us,
            "µs",
            "<= 50 µs",
            enc_us + dec_us <= 50.0,
            "payload (DSDL-compiled codec) + dronecan framing into 3 CAN frames, then reassembly, CRC, decode",
        ),
        Figure("RawCommand encode", enc_us, "µs", "", None, "median of 100 batches of 100, no bus I/O"),
        Figure("RawCommand decode", dec_us, "µs", "", None, "median of 100 batches of 100, no bus I/O"),
        Figure(
            "pydronecan encode + decode (reference)",
            ref_us,
            "µs",
            "",
            None,
            "dronecan's own serialiser and Transfer.to_frames/from_frames, for scale",
        ),
        Figure(
            "command-to-ESC latency p50",
            p50,
            "ms",
            "",
            None,
            f"udp_multicast across processes at {LATENCY_RATE_HZ:.0f} Hz for {LATENCY_SECONDS:.0f} s: "
            "send() called to the 8th ESC node's backend",
        ),
        Figure(
            "command-to-ESC latency p99",
            p99,
            "ms",
            "<= 1 ms",
            p99 <= 1.0,
            f"as p50, normal scheduling; {lat_lost} of {int(LATENCY_RATE_HZ * LATENCY_SECONDS)} commands lost",
        ),
        Figure(
            f"command-to-ESC latency p99, SCHED_FIFO {RT_PRIORITY}",
            rt_p99,
            "ms",
            "<= 1 ms",
            rt_p99 <= 1.0,
            f"the same with both processes under SCHED_FIFO {RT_PRIORITY} (--rt-priority, as PX4 and ArduPilot "
            f"run on Linux); p50 {float(np.percentile(rt_latencies, 50)) if rt_latencies else math.inf:.3f} ms; "
            f"{rt_lost} lost",
        ),
        Figure(
            "python-can udp_multicast alone, p50",
            float(np.percentile(floor, 50)),
            "ms",
            "",
            None,
            "floor: 3 raw frames per tick between two processes at the same rate, no DroneCAN, no ESC nodes",
        ),
        Figure(
            "python-can udp_multicast alone, p99",
            float(np.percentile(floor, 99)),
            "ms",
            "",
            None,
            f"as above: the tail the machine and python-can give (2 shared cores, 1-min load {load:.2f})",
        ),
        Figure(
            "command rate sustained without loss",
            best,
            "commands/s",
            ">= 1000/s",
            best >= 1000.0,
            "highest of "
            + ", ".join(f"{r:.0f}/s (lost {lost}, lag {lag * 1e3:.1f} ms)" for r, lost, lag in rates)
            + f"; the last trial unpaced; sustained = no loss and <= {MAX_LAG_S * 1e3:.0f} ms behind",
        ),
        Figure(
            "abrupt 50 % loss detection",
            det.abrupt_s,
            "s",
            "",
            None,
            "simulated: GetSet fault onset to UNDERPERFORMING under a steady 0.6 command (hold time 0.3 s, "
            "Status at 20 Hz: bound 0.3 s + 2 Status periods + a tick)",
        ),
        Figure(
            "abrupt 50 % loss detection, ±1 chatter",
            det.abrupt_chatter_s,
            "s",
            "",
            None,
            "the same under a 100 Hz ±1 square wave, 3/4 forward (0.56 of full thrust on average)",
        ),
        Figure(
            "abrupt 50 % loss detection, a third of the Status unjudged",
            det.abrupt_gaps_s,
            "s",
            "",
            None,
            "the command 0.6 for 0.2 s, then 0.05 (below the judging threshold) for 0.1 s, repeating, as "
            "PPATC's zero crossings leave most Status without evidence: a deficit run holds through them "
            "(evidence_gap_s 0.5 s), so no 0.3 s of deficits need be unbroken (at 3a1f79d, where each unjudged Status "
            "restarted the trip timer, this loss was not flagged within 10 s)",
        ),
        Figure(
            "effectiveness given to the allocator, 50 % loss",
            det.effectiveness,
            "",
            "",
            None,
            "the flagged thruster's weight 2 s after onset: its estimated delivered ratio in 0.1 steps "
            "(B0 (I − K), eq. 2), not 0: still commanded, still judged",
        ),
        Figure(
            "incipient loss detection (eq. 33)",
            det.incipient_s,
            "s",
            "",
            None,
            f"loss 0.5, τ 5 s; the deficit crosses the 70 % line at {t_cross:.2f} s, then the 0.3 s hold",
        ),
        Figure(
            "false alarms, healthy, full reversals",
            det.reversal_alarms / det.thruster_seconds * 3600,
            "per thruster-hour",
            "",
            None,
            f"{det.reversal_alarms} UNDERPERFORMING in {det.thruster_seconds:.0f} thruster-seconds of full-thrust "
            f"reversals every 0.1-0.5 s (simulated); {det.reversal_deficits} Status judged a deficit",
        ),
        Figure(
            "false alarms, healthy, ±1 chatter at 80-100 Hz",
            det.chatter_alarms / det.thruster_seconds * 3600,
            "per thruster-hour",
            "",
            None,
            f"{det.chatter_alarms} UNDERPERFORMING in {det.thruster_seconds:.0f} thruster-seconds of eight ±1 "
            f"duty patterns sampled at a fixed phase by 20 Hz Status; {det.chatter_deficits} deficit Status",
        ),
        Figure(
            "healthy Status judged a deficit",
            (det.reversal_deficits + det.chatter_deficits) / max(det.status_judged, 1) * 1000,
            "per 1000 judged",
            "",
            None,
            f"both healthy runs: {det.reversal_deficits + det.chatter_deficits} of {det.status_judged} judged "
            "Status below r_min of the least expected thrust in the 10 ms sample window",
        ),
    ]
    return figures
