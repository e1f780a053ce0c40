"""Real-time timing, emulated in lockstep: a seeded per-frame command delay and dropped commands.

In lockstep (`sil_plant.cli`) the plant sends frame k (sensors at t_k), waits for the RawCommand
that answers it, and integrates t_k → t_k+1. That loop has no latency beyond the one tick the
frame itself takes, and it never loses a command. A real loop has both: the autopilot's compute
time and the transport jitter, and a CAN frame now and then lost. `CommandTiming` emulates them
deterministically on the plant's side:

- the command that answers frame k is *heard* by the ESC nodes at frame k + d_k (it acts on the
  thrusters over [t_{k+d_k}, t_{k+d_k+1}] onwards), d_k drawn per command from
  {d_min, ..., d_max} ticks;
- with probability p it is dropped: no ESC ever hears it, and the thrusters keep the last command
  they heard (as when a CAN frame is lost).

The handshake is unchanged: the plant still waits for frame k's command before it integrates
(the command has arrived; it only takes effect later), so a run stays bit-for-bit repeatable for
its seeds. Emulation is refused in real time, which has timing of its own.

Order: the bus is a FIFO, so a command never takes effect before the one sent ahead of it. The
frame a command is heard at is max(k + d_k, the frame the previous command is heard at); when
several are heard at one frame, the newest wins (the older ones are counted `superseded`). With
that rule the applied delay stays within [d_min, d_max].

The 200 ms command time-out: the delay models the autopilot's compute and transport latency,
i.e. the time *before* the frame is on the bus, so an ESC hears a command when it is applied
(`SimulatedEscs.hear` at t_{k+d_k}, its time-out counted from then), and never hears a dropped
one (its time-out runs on from the last command heard), as a real ESC would.

Draws: a numpy Generator on its own stream, `SeedSequence(timing_seed, spawn_key=(3,))`, i.e.
the fourth child of the timing seed's SeedSequence (the plant's model error, current and sensors
are the first three children of the scenario seed's: `sil_plant.world.plant`). `timing_seed` defaults
to the scenario's seed, so switching the emulation on leaves every other draw of the run as it
was. For every command received, in order: ``d = rng.integers(d_min, d_max + 1)`` then
``dropped = rng.random() < p`` (both drawn for every command, so the streams line up whatever p).

Pending commands sit in a preallocated ring of d_max + 1 slots (their frames are distinct and
within [k, k + d_max]); nothing grows on the per-frame path.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

TIMING_STREAM = 3  # the child of SeedSequence(timing_seed) the draws come from (0..2: the plant's)
MAX_DELAY_TICKS = 1000  # a bound to catch typos (2.5 s at 400 Hz); the ring is d_max + 1 slots
AGE_BINS_PAST_MAX = 32  # command_age counts up to d_max + 31 frames, older ones in one last bin


@dataclass(frozen=True)
class CommandTiming:
    """The emulated timing: delay range [ticks], drop probability, and the seed of its draws."""

    delay_ticks: tuple[int, int] = (0, 0)  # (min, max) frames between a command's frame and its effect
    dropped_rate: float = 0.0  # probability that a command is lost
    seed: int | None = None  # None: the scenario's seed (an independent stream of it all the same)

    def __post_init__(self) -> None:
        d = self.delay_ticks
        if (
            not isinstance(d, tuple | list)
            or len(d) != 2
            or any(isinstance(v, bool) or not isinstance(v, int | np.integer) for v in d)
        ):
            raise ValueError(f"command_delay_ticks must be two integers [min, max], got {d!r}")
        lo, hi = int(d[0]), int(d[1])
        if not 0 <= lo <= hi <= MAX_DELAY_TICKS:
            raise ValueError(
                f"command_delay_ticks must be [min, max] with 0 <= min <= max <= {MAX_DELAY_TICKS}, "
                f"got {list(d)!r}"
            )
        object.__setattr__(self, "delay_ticks", (lo, hi))
        p = self.dropped_rate
        if isinstance(p, bool) or not isinstance(p, int | float) or not (math.isfinite(p) and 0.0 <= p < 1.0):
            raise ValueError(f"dropped_command_rate must be a probability in [0, 1), got {p!r}")
        object.__setattr__(self, "dropped_rate", float(p))
        s = self.seed
        if s is not None and (isinstance(s, bool) or not isinstance(s, int) or s < 0):
            raise ValueError(f"timing_seed must be a non-negative integer, got {s!r}")

    def rng(self, scenario_seed: int) -> np.random.Generator:
        """The Generator of the draws (see the module docstring)."""
        seed = scenario_seed if self.seed is None else self.seed
        return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(TIMING_STREAM,)))

    def describe(self) -> str:
        lo, hi = self.delay_ticks
        return f"command delay {lo}-{hi} ticks, {100 * self.dropped_rate:g} % dropped"


class DelayedCommands:
    """The ring between the bus and the ESC nodes.

    `receive(cmd)` takes each RawCommand as it arrives (stamped with the plant's frame `frame()`),
    `release(k, now)` hands the ESCs, through `hear(cmd, now)`, the newest command due at or before
    frame k; the plant calls it once per frame, before it integrates from t_k.

    Counts (`stats()`): received, dropped (never heard), superseded (heard at the same frame as a
    newer one, so never in effect), applied; `delay_drawn` the draws d of the commands not
    dropped, `applied_delay` the frames from answered to heard of those applied (FIFO makes this
    shorter than drawn for some and supersedes others), and `command_age` per frame released, how
    many frames old the command in effect is (what the controller's loop really sees; a drop
    makes it older than d_max).
    """

    def __init__(
        self,
        timing: CommandTiming,
        scenario_seed: int,
        hear: Callable[[Sequence[int], float], None],
        frame: Callable[[], int],
    ) -> None:
        self.timing = timing
        self.seed = scenario_seed if timing.seed is None else timing.seed  # the one in effect
        self._rng = timing.rng(scenario_seed)
        self._lo, self._hi = timing.delay_ticks
        self._p = timing.dropped_rate
        self._hear, self._frame = hear, frame
        n = self._hi + 1
        self._cmd: list[Sequence[int] | None] = [None] * n
        self._due = [0] * n  # the frame each pending command is heard at
        self._sent = [0] * n  # the frame each pending command answered
        self._head = 0  # the oldest pending
        self._count = 0
        self._last_due = -1
        self.received = 0
        self.dropped = 0
        self.superseded = 0
        self.applied = 0
        self.drawn = np.zeros(self._hi - self._lo + 1, dtype=np.int64)  # by d - d_min, dropped ones excluded
        self.applied_delay = np.zeros(self._hi + 1, dtype=np.int64)  # frames from answered to heard
        self.age = np.zeros(
            self._hi + AGE_BINS_PAST_MAX, dtype=np.int64
        )  # per frame: k − the in-effect one's
        self._in_effect = -1  # the frame whose command the ESCs heard last (-1: none yet)

    @property
    def pending(self) -> int:
        return self._count

    def receive(self, cmd: Sequence[int], now: float = math.nan) -> None:
        """A RawCommand off the bus (the ESC intercept: `now` is its arrival, unused)."""
        d = int(self._rng.integers(self._lo, self._hi + 1))
        lost = self._rng.random() < self._p
        self.received += 1
        if lost:
            self.dropped += 1
            return
        self.drawn[d - self._lo] += 1
        k = self._frame()
        due = max(k + d, self._last_due)
        self._last_due = due
        n = len(self._cmd)
        if self._count and self._due[(self._head + self._count - 1) % n] == due:
            i = (self._head + self._count - 1) % n  # heard at the same frame: the newer wins
            self.superseded += 1
        else:
            if (
                self._count == n
            ):  # cannot happen with one release per frame (dues distinct, in [k, k + d_max])
                raise RuntimeError("command timing: the ring is full; release() must run every frame")
            i = (self._head + self._count) % n
            self._count += 1
        self._cmd[i], self._due[i], self._sent[i] = cmd, due, k

    def release(self, k: int, now: float) -> bool:
        """Frame k is about to be integrated from: the ESCs hear the newest command due by then.
        True if they heard one."""
        n = len(self._cmd)
        newest = -1
        while self._count and self._due[self._head] <= k:
            if newest >= 0:
                self.superseded += 1
                self._cmd[newest] = None
            newest = self._head
            self._head = (self._head + 1) % n
            self._count -= 1
        if newest >= 0:
            cmd = self._cmd[newest]
            self._cmd[newest] = None
            self.applied += 1
            self._in_effect = self._sent[newest]
            self.applied_delay[k - self._in_effect] += 1
            self._hear(cmd, now)
        if self._in_effect >= 0:
            self.age[min(k - self._in_effect, self.age.size - 1)] += 1
        return newest >= 0

    def stats(self) -> dict:
        """For the plant's --stats-json: the configuration and what the draws did."""
        lo, hi = self.timing.delay_ticks
        return {
            "delay_ticks": [lo, hi],
            "dropped_rate": self.timing.dropped_rate,
            "timing_seed": self.seed,
            "received": self.received,
            "dropped": self.dropped,
            "superseded": self.superseded,
            "applied": self.applied,
            "pending": self._count,
            "delay_drawn": {str(lo + i): int(c) for i, c in enumerate(self.drawn)},
            "applied_delay": {str(i): int(c) for i, c in enumerate(self.applied_delay) if i >= lo},
            "command_age": {
                str(i) + ("+" if i == self.age.size - 1 else ""): int(c) for i, c in enumerate(self.age) if c
            },
        }
