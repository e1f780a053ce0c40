"""The lockstep clock gate: a scenario runner holds the simulation at exact frames.

In lockstep (`../shared/design.md`) the plant integrates to t_k+1 only when the autopilot's command
for t_k has come, so simulated time is free of wall time, except where a ground station acts: its
MAVLink requests take wall time, and the frames that pass meanwhile depend on the host's speed.
The gate takes that out. The runner names a frame K; the plant publishes and answers frames up to
K, then holds there (its ESC nodes still answer the bus, the autopilot still answers MAVLink
between ticks) and says so; the runner does what is due at t_K (upload, arm, start, inject, each
waiting for its answer) and names the next frame. Every action then lands on the frame it was
scheduled for and a run is the same for a seed, however fast the host is (the plant's truth,
frame by frame, `tests/test_sim_gate.py`).

The two ends share a stream socket pair that `SilProcesses` creates (the plant's end is inherited:
`obfn-plant --hold-fd N`). On it, one ASCII line per message:
    runner → plant   ``run K``    integrate up to frame K and hold there (K = -1: never hold again);
                                 K never goes back, so the plant reads the socket only once there
    plant  → runner  ``held K``   frame K is published and answered; the plant holds
A plant started with the gate holds at frame 0 until it is told more. If the runner's end closes,
the plant runs on (`stop()` of the processes ends it).
"""

from __future__ import annotations

import math
import socket

RELEASED = -1  # "run -1": no more holds
_MAX_LINE = 64


class GateError(RuntimeError):
    """The other end sent something that is not the gate's protocol."""


class _Lines:
    """Whole lines from a non-blocking stream socket."""

    def __init__(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        self.sock = sock
        self._buf = b""
        self.closed = False

    def read(self) -> list[str]:
        while not self.closed:
            try:
                data = self.sock.recv(4096)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                data = b""
            if not data:
                self.closed = True
                break
            self._buf += data
        *complete, self._buf = self._buf.split(b"\n")
        if len(self._buf) > _MAX_LINE:
            raise GateError(f"gate: a line longer than {_MAX_LINE} bytes")
        return [c.decode("ascii", "replace").strip() for c in complete]

    def send(self, line: str) -> None:
        if self.closed:
            return
        try:
            self.sock.sendall(line.encode("ascii") + b"\n")
        except OSError:
            self.closed = True


def _frame(line: str, verb: str) -> int:
    parts = line.split()
    if len(parts) != 2 or parts[0] != verb:
        raise GateError(f"gate: expected '{verb} K', got {line!r}")
    try:
        return int(parts[1])
    except ValueError:
        raise GateError(f"gate: frame {parts[1]!r} is not an integer") from None


class PlantGate:
    """The plant's end: may frame k+1 be integrated to? (`hold_at` is the frame to stop at.)"""

    def __init__(self, sock: socket.socket) -> None:
        self._lines = _Lines(sock)
        self.hold_at = 0  # hold at frame 0 until the runner names one
        self._reported = RELEASED

    @classmethod
    def from_fd(cls, fd: int) -> PlantGate:
        return cls(socket.socket(fileno=fd))

    def fileno(self) -> int:
        return self._lines.sock.fileno()

    def update(self) -> None:
        """Take the runner's latest request (a closed runner end releases the gate)."""
        for line in self._lines.read():
            self.hold_at = _frame(line, "run")
        if self._lines.closed:
            self.hold_at = RELEASED

    def must_hold(self, k: int) -> bool:
        """Frame k is published and answered: stay at it? Says `held k` once when it does. Before
        the frame to hold at (requests only move forward) and once released, no system call."""
        if self.hold_at == RELEASED or k < self.hold_at:
            return False
        self.update()
        if self.hold_at == RELEASED or k < self.hold_at:
            return False
        if self._reported != k:
            self._reported = k
            self._lines.send(f"held {k}")
        return True

    def close(self) -> None:
        self._lines.sock.close()


class RunnerGate:
    """The runner's end: name a frame, then poll until the plant holds at it."""

    def __init__(self, sock: socket.socket, rate_hz: float) -> None:
        self._lines = _Lines(sock)
        self.rate_hz = rate_hz
        self.requested = 0
        self.held = -1  # the last frame the plant said it holds at

    def frame_at(self, t: float) -> int:
        """The first frame at or after simulated time t."""
        return max(0, math.ceil(t * self.rate_hz - 1e-6))

    def time_of(self, k: int) -> float:
        return k / self.rate_hz

    @property
    def t(self) -> float:
        """Simulated time of the frame the plant holds at (NaN before it first holds)."""
        return self.time_of(self.held) if self.held >= 0 else math.nan

    def request(self, k: int) -> None:
        """Run to frame k and hold there (RELEASED: run on). Requests only move forward."""
        if self.requested == RELEASED or (k != RELEASED and k < max(self.requested, self.held)):
            raise ValueError(
                f"gate: frame {k} is behind the requested frame {self.requested} (held at {self.held})"
            )
        self.requested = k
        self._lines.send(f"run {k}")

    def poll(self) -> bool:
        """Read the plant's reports; True when it holds at the requested frame."""
        for line in self._lines.read():
            self.held = _frame(line, "held")
        return self.requested != RELEASED and self.held == self.requested

    @property
    def closed(self) -> bool:
        return self._lines.closed

    def close(self) -> None:
        self._lines.sock.close()
