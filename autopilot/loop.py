"""The autopilot's fixed-rate loop: deadline scheduling on the monotonic clock, its self-measurement,
and an append-only record log written off the hot path.

Scheduling. Tick k is due at t_k = t_0 + k T (no drift: deadlines are computed, never accumulated).
The loop sleeps until `spin_s` before the deadline, then polls the clock until it is reached
(`time.sleep` alone wakes 50-100 µs late on Linux; a short spin removes that at the price of that
many µs of CPU per tick). Most of that lateness is the kernel's timer slack (50 µs by default for a
normal thread, which the kernel may add to any sleep or select() timeout to batch wake-ups):
`run` sets the loop thread's slack to 1 ns (`prctl(PR_SET_TIMERSLACK)`, Linux), so the wake-up is
late by the scheduler's latency alone and a 50 µs spin covers it (200 µs before: 8 % of a core at
400 Hz spent spinning). A tick that ends after the next deadline is an overrun: it is counted and
the loop resumes at the next grid point still in the future (the missed ticks are counted too), so
the schedule keeps its phase and never runs a burst of late ticks.

Waiting on input (`between`, a `SocketWait` over the MAVLink server). Instead of sleeping, the loop
can wait in select() on the server's sockets until `spin_s` before the deadline and service what
arrives at once: the mission protocol is stop-and-wait, so an upload answered only at ticks takes
a tick per item (1000 items: over 2.5 s at 400 Hz); answered on arrival, it takes the round trip.
The work is bounded so that input cannot starve the tick: each wake-up services a bounded amount
(the server reads at most `max_datagrams` per link), the clock is read before every wait, and
after `max_wakeups` wake-ups in one period the loop sleeps the rest of it. A tick is therefore late
by at most one wake-up's work, and a flood costs at most `max_wakeups` services per period.

Measurement (`TickTimer`). Each tick records its start lateness against the deadline (jitter) and
the compute time of every `Stage` in preallocated ring buffers (no allocation per tick);
`TickTimer.summary()` makes the p50/p99/max figures from the last `capacity` ticks, off the hot path.

Lockstep (`run_lockstep`): the tick is driven by the plant's sensor frames instead of the clock;
the simulated time of each frame is the tick's time. Compute times are measured the same way;
jitter and overruns have no meaning there and stay zero. With `between` (a `SocketWait` that also
watches the frame socket) it waits for a frame or input alike: input alone is serviced (on the last
frame's time) and the wait resumes; a frame is ticked at once, its input left to the tick's poll.

`set_realtime_priority` puts the loop's thread under SCHED_FIFO (PX4 and ArduPilot do so on Linux):
on a machine shared with other work the scheduler's time slices (~4 ms) otherwise show up as
jitter, and in the two-process SIL as lost funnels (a flight of the paper's abrupt case on this
two-core host: 45 071 violations under normal scheduling, 0 under SCHED_FIFO 12).

`RecordLog`: fixed-dtype rows into a preallocated block; a full block is swapped for a spare and
handed to a writer thread (`obfn_protocol.block_writer.BlockWriter`, shared with the DataFlash
log) that appends it to the file, so the loop never waits for the disk and a
killed process loses at most one block (`block_rows` rows). `read_record_log` reads a file back.
"""

from __future__ import annotations

import json
import math
import os
import queue
import select
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from pathlib import Path
from typing import Protocol

import numpy as np

from obfn_protocol.block_writer import BlockWriter
from obfn_protocol.dataflash import RowColumns
from obfn_protocol.record_log import HEADER_END

DEFAULT_SPIN_S = 5e-5  # busy-wait this long before each deadline (the sleep's timer slack made 1 ns)
_PR_SET_TIMERSLACK = 29  # prctl(2)
DEFAULT_MAX_WAKEUPS = 64  # input services per period at most (then sleep): ~25 k/s at 400 Hz
DEFAULT_TIMING_CAPACITY = 24_000  # ticks kept for the percentiles (60 s at 400 Hz)


class Stage(IntEnum):
    """The parts of one tick, in order (design.md: sensors → estimator → guidance → controller →
    allocator → thruster bus), plus the MAVLink side and the log."""

    SENSORS = 0
    ESTIMATOR = 1
    GUIDANCE = 2
    CONTROLLER = 3
    ALLOCATION = 4
    BUS = 5
    TELEMETRY = 6
    LOG = 7


N_STAGES = len(Stage)
CORE_STAGES = (Stage.ESTIMATOR, Stage.GUIDANCE, Stage.CONTROLLER, Stage.ALLOCATION)  # the 0.3 ms budget


@dataclass(frozen=True)
class Percentiles:
    p50_s: float
    p99_s: float
    max_s: float

    @classmethod
    def of(cls, samples: np.ndarray) -> Percentiles:
        if samples.size == 0:
            return cls(math.nan, math.nan, math.nan)
        p50, p99 = np.percentile(samples, (50.0, 99.0))
        return cls(float(p50), float(p99), float(samples.max()))


@dataclass(frozen=True)
class LoopTiming:
    """The loop's figures over its last `window` ticks (all times in seconds)."""

    rate_hz: float
    ticks: int  # since start
    window: int  # ticks the percentiles cover
    stages: tuple[Percentiles, ...]  # indexed by Stage
    core: Percentiles  # estimator + guidance + controller + allocation, per tick
    compute: Percentiles  # whole tick
    jitter: Percentiles  # start of tick minus its deadline
    overruns: int
    missed: int  # deadlines skipped after overruns

    def stage(self, stage: Stage) -> Percentiles:
        return self.stages[stage]


class TickTimer:
    """Per-stage compute time and deadline jitter in ring buffers (no allocation per tick).

    begin(deadline) → mark(Stage) after each stage → end(). Stages not marked in a tick count 0."""

    def __init__(
        self,
        rate_hz: float,
        capacity: int = DEFAULT_TIMING_CAPACITY,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be positive and finite, got {rate_hz!r}")
        if capacity < 1:
            raise ValueError("capacity must be at least 1")
        self.rate_hz = float(rate_hz)
        self.clock = clock
        self._stage = np.zeros((capacity, N_STAGES))
        self._jitter = np.zeros(capacity)
        # the tick in progress, as plain floats (indexing a float list costs a third of a numpy
        # element's update); end() copies it into the ring
        self._acc = [0.0] * N_STAGES
        self._zero = (0.0,) * N_STAGES
        self._i = 0
        self._filled = 0
        self._t0 = 0.0
        self._last = 0.0
        self.ticks = 0
        self.overruns = 0
        self.missed = 0

    def begin(self, lateness_s: float = 0.0) -> None:
        self._acc[:] = self._zero
        self._jitter[self._i] = lateness_s
        self._t0 = self._last = self.clock()

    def mark(self, stage: Stage) -> None:
        now = self.clock()
        self._acc[stage] += now - self._last
        self._last = now

    @property
    def current(self) -> list[float]:
        """The stage times of the tick in progress, so far (indexed by Stage; the timer's own list,
        changed by the next mark: copy it to keep it)."""
        return self._acc

    def end(self) -> float:
        """Close the tick (its stage times into the ring); returns its compute time [s]."""
        self._stage[self._i] = self._acc
        self._i = (self._i + 1) % self._jitter.shape[0]
        if self._filled < self._jitter.shape[0]:
            self._filled += 1
        self.ticks += 1
        return self._last - self._t0

    def recent(self, window: int) -> tuple[Percentiles, Percentiles]:
        """(whole-tick compute, jitter) over the last `window` ticks only: cheap enough to call
        from inside the loop at telemetry rate (sorting a full ring takes milliseconds)."""
        cap = self._jitter.shape[0]
        n = min(window, self._filled)
        rows = (self._i - 1 - np.arange(n)) % cap  # newest first
        return Percentiles.of(self._stage[rows].sum(axis=1)), Percentiles.of(self._jitter[rows])

    def summary(self) -> LoopTiming:
        """Percentiles over the filled part of the ring (allocates: call at a low rate)."""
        n = self._filled
        stages = self._stage[:n] if n < self._stage.shape[0] else self._stage
        jitter = self._jitter[:n] if n < self._jitter.shape[0] else self._jitter
        core = stages[:, list(CORE_STAGES)].sum(axis=1)
        return LoopTiming(
            rate_hz=self.rate_hz,
            ticks=self.ticks,
            window=n,
            stages=tuple(Percentiles.of(stages[:, s]) for s in Stage),
            core=Percentiles.of(core),
            compute=Percentiles.of(stages.sum(axis=1)),
            jitter=Percentiles.of(jitter),
            overruns=self.overruns,
            missed=self.missed,
        )


Tick = Callable[[float], None]
StopFlag = Callable[[], bool]


class Ready(IntFlag):
    """What a wait between ticks saw."""

    NOTHING = 0
    INPUT = 1  # the serviced sockets (MAVLink) are readable
    FRAME = 2  # the frame socket (lockstep's sensor link) is readable


class Between(Protocol):
    """What a loop waits on instead of sleeping (`SocketWait`)."""

    def wait(self, timeout_s: float) -> Ready:
        """Block up to timeout_s until something is readable; what was."""
        ...

    def service(self, now: float) -> int:
        """Handle what arrived, a bounded amount of work; messages handled."""
        ...


class PolledInput(Protocol):
    """Input with sockets to wait on and bounded work to service them (`MavlinkServer`)."""

    def fds(self) -> Sequence[int]: ...
    @property
    def fds_generation(self) -> int: ...
    def service(self, now: float) -> int: ...


class SocketWait:
    """`Between` over a `PolledInput`: select() on its sockets (and on `frame_fd`, whose data is
    only reported, never read). select() rather than poll/epoll: their timeouts are whole
    milliseconds, select's microseconds, and the wait must end `spin_s` before a deadline."""

    def __init__(self, source: PolledInput, frame_fd: int | None = None) -> None:
        self.source = source
        self.frame_fd = frame_fd
        self._generation = -1
        self._fds: list[int] = []

    def _refresh(self) -> None:
        self._generation = self.source.fds_generation
        self._fds = [*self.source.fds(), *(() if self.frame_fd is None else (self.frame_fd,))]

    def wait(self, timeout_s: float) -> Ready:
        if self._generation != self.source.fds_generation:
            self._refresh()
        readable = select.select(self._fds, (), (), max(timeout_s, 0.0))[0]
        if not readable:
            return Ready.NOTHING
        if self.frame_fd is None or self.frame_fd not in readable:
            return Ready.INPUT
        return Ready.FRAME | Ready.INPUT if len(readable) > 1 else Ready.FRAME

    def service(self, now: float) -> int:
        return self.source.service(now)


class FixedRateLoop:
    """Calls `tick(now)` every 1/rate_hz seconds of `clock`, deadline-scheduled (see module doc);
    with `between`, waits on its input between ticks and services it instead of sleeping."""

    def __init__(
        self,
        rate_hz: float,
        timer: TickTimer | None = None,
        *,
        spin_s: float = DEFAULT_SPIN_S,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        between: Between | None = None,
        max_wakeups: int = DEFAULT_MAX_WAKEUPS,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be positive and finite, got {rate_hz!r}")
        if not (math.isfinite(spin_s) and spin_s >= 0):
            raise ValueError(f"spin_s must be non-negative, got {spin_s!r}")
        if max_wakeups < 1:
            raise ValueError(f"max_wakeups must be at least 1, got {max_wakeups!r}")
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.timer = timer if timer is not None else TickTimer(rate_hz)
        self.spin_s = spin_s
        self.clock = clock
        self.sleep = sleep
        self.between = between
        self.max_wakeups = max_wakeups
        self.services = 0  # input services between ticks, since start
        self.capped = 0  # periods in which max_wakeups was reached

    def _serve_until(self, until: float) -> None:
        """Wait on `between` until `until`, servicing input as it comes (bounded, see module doc)."""
        between, clock = self.between, self.clock
        assert between is not None
        wakeups = 0
        left = until - clock()
        while left > 0.0:
            if wakeups == self.max_wakeups:
                self.capped += 1
                self.sleep(left)
                return
            if not between.wait(left):
                return
            between.service(clock())
            wakeups += 1
            self.services += 1
            left = until - clock()

    def run(self, tick: Tick, stop: StopFlag, max_ticks: int | None = None) -> None:
        """Run until stop() is true (checked before every tick) or max_ticks ticks have run."""
        clock, sleep, spin, period, timer = self.clock, self.sleep, self.spin_s, self.period_s, self.timer
        fine_timer_slack()
        t0 = clock()
        k = 0
        ran = 0
        while not stop() and (max_ticks is None or ran < max_ticks):
            deadline = t0 + k * period
            remaining = deadline - clock()
            if remaining > spin:
                if self.between is None:
                    sleep(remaining - spin)
                else:
                    self._serve_until(deadline - spin)
            now = clock()
            while now < deadline:
                now = clock()
            timer.begin(now - deadline)
            tick(now)
            timer.end()
            ran += 1
            k += 1
            late = clock() - (t0 + k * period)
            if late > 0.0:  # overran into the next period: resume at the next future deadline
                timer.overruns += 1
                skip = int(late / period) + 1  # deadlines that passed while this tick ran
                timer.missed += skip
                k += skip


def fine_timer_slack() -> bool:
    """Make this thread's timer slack 1 ns (Linux: prctl PR_SET_TIMERSLACK), so a sleep or select()
    timeout ends when asked rather than up to 50 µs later; False where that is not possible."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(1), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def set_realtime_priority(priority: int) -> str | None:
    """Run the calling thread under SCHED_FIFO at `priority` (1..99), as PX4 and ArduPilot do on
    Linux, so that a busy machine cannot preempt the loop; returns why not, or None when it worked.
    With SCHED_RESET_ON_FORK: threads and processes started later (a log writer) run under normal
    scheduling and cannot take the loop's core."""
    if not 1 <= priority <= 99:
        return f"SCHED_FIFO priority must be 1..99, got {priority}"
    try:
        policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
        os.sched_setscheduler(0, policy, os.sched_param(priority))
    except (OSError, AttributeError) as exc:  # no permission (CAP_SYS_NICE), or not Linux
        return f"SCHED_FIFO {priority} refused: {exc}"
    return None


FrameWait = Callable[[float], float | None]


def run_lockstep(
    wait_frame: FrameWait,
    tick: Tick,
    stop: StopFlag,
    timer: TickTimer,
    poll_s: float = 0.1,
    max_ticks: int | None = None,
    between: Between | None = None,
) -> None:
    """Lockstep: each frame's simulated time drives one tick. wait_frame(timeout) returns the
    frame's time, or None when nothing came within timeout (then stop() is checked again).
    With `between` (watching the frame socket too) the wait is `between.wait(poll_s)`; input
    without a frame is serviced on the last frame's time (0 before the first), then
    wait_frame(0) looks for a frame without blocking."""
    ran = 0
    last = 0.0
    while not stop() and (max_ticks is None or ran < max_ticks):
        if between is None:
            t = wait_frame(poll_s)
        else:
            if between.wait(poll_s) == Ready.INPUT:  # input and no frame: answer it now
                between.service(last)
            t = wait_frame(0.0)
        if t is None:
            continue
        timer.begin(0.0)
        tick(t)
        timer.end()
        last = t
        ran += 1


# -- the record log ---------------------------------------------------------------------------------


def open_log(path: Path, dtype: np.dtype, messages, **kwargs):
    """The log a path asks for: a DataFlash log (`obfn_protocol.dataflash.DataFlashLog`, the
    messages given) for `.bin`, else the legacy RecordLog; both read by
    `obfn_protocol.record_log.read_record_log`."""
    if Path(path).suffix == ".bin":
        from obfn_protocol.dataflash import DataFlashLog

        return DataFlashLog(path, dtype, messages, **kwargs)
    return RecordLog(path, dtype, **kwargs)


class RecordLog:
    """Append-only log of fixed-dtype rows; blocks are written by a background thread.

    `row()` gives the next row to fill in place (a numpy structured scalar view) and advances; when
    a block is full it is queued for writing and a spare block takes its place (`spare_blocks`
    are preallocated: 4 s of slack at 400 Hz by default; if the disk falls further behind, whole
    blocks are dropped and counted, never waited for). `close()` writes what is left and joins the writer."""

    def __init__(
        self,
        path: Path,
        dtype: np.dtype,
        block_rows: int = 400,
        meta: dict | None = None,
        spare_blocks: int = 4,
    ) -> None:
        if block_rows < 1 or spare_blocks < 1:
            raise ValueError("block_rows and spare_blocks must be at least 1")
        self.path = Path(path)
        self.dtype = np.dtype(dtype)
        self.block_rows = block_rows
        self.dropped = 0
        header = {"dtype": self.dtype.descr, "meta": meta or {}}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 (open until close(); the writer thread owns it)
        self._file.write(json.dumps(header).encode() + HEADER_END)
        self._file.flush()
        self._free: queue.SimpleQueue[np.ndarray] = queue.SimpleQueue()
        for _ in range(spare_blocks):
            self._free.put(np.zeros(block_rows, dtype=self.dtype))
        self._block = np.zeros(block_rows, dtype=self.dtype)
        self._n = 0
        self._columns = RowColumns()
        self._closed = False
        self._writer: BlockWriter[tuple[np.ndarray, int]] = BlockWriter(
            self._file,
            f"log:{self.path.name}",
            encode=lambda item: item[0][: item[1]].tobytes(),
            rows=lambda item: item[1],
            recycle=self._recycle,
        )

    def _recycle(self, item: tuple[np.ndarray, int]) -> None:
        block = item[0]
        if block.shape[0] == self.block_rows:  # not a flush()'s copy
            self._free.put(block)

    @property
    def written_rows(self) -> int:
        return self._writer.written_rows

    def row(self) -> np.void:
        """The next row (fill its fields in place). Rows of a block that could not be queued are
        dropped (counted) and the same block is reused."""
        if self._n == self.block_rows:
            try:
                spare = self._free.get_nowait()
            except queue.Empty:
                self.dropped += self.block_rows
                self._n = 0
            else:
                self._writer.put((self._block, self.block_rows))
                self._block = spare
                self._n = 0
        r = self._block[self._n]
        self._n += 1
        return r

    def columns(self) -> tuple[dict[str, np.ndarray], int]:
        """The next row as (each field's column of its block, its index): fill it with
        `columns[name][i] = value` (`obfn_protocol.dataflash.RowColumns`); advances as `row()`."""
        self.row()
        return self._columns.of(self._block), self._n - 1

    def flush(self) -> None:
        """Hand the partly filled block to the writer (a copy; not for every tick)."""
        if self._n:
            self._writer.put((self._block[: self._n].copy(), self._n))
            self._n = 0

    def wait_written(self, rows: int, timeout: float) -> bool:
        """Block until at least `rows` rows are in the file (not for the loop: tools and tests)."""
        return self._writer.wait_written(rows, timeout)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.flush()
        self._writer.close()

    @property
    def error(self) -> BaseException | None:
        return self._writer.error
