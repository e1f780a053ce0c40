"""COMMAND_LONG / COMMAND_INT dispatch: one COMMAND_ACK per command, retries, async completion.

- A command with no handler is answered MAV_RESULT_UNSUPPORTED.
- A retry (COMMAND_LONG with confirmation > 0) of the same command with the same parameters from
  the same sender within RETRY_WINDOW_S is not executed again; it gets the first result again
  (MAV_RESULT_IN_PROGRESS while that is still pending). COMMAND_INT has no confirmation field,
  so each one is executed.
- A handler may answer `Outcome.later(timeout)`: the vehicle sends COMMAND_ACK(IN_PROGRESS) at once
  and the final ACCEPTED or FAILED when `complete` is called (from any thread) or FAILED when the
  timeout passes, as the command protocol describes for long-running commands.
- Such an outcome may name a telemetry stream to `mark` the event with: the stream's message goes
  out at once, stamped with the vehicle's present time, just before the final ACCEPTED, so that a
  log places the event on the vehicle's clock (a fault's onset) and not at the stream's next sample.
"""

from __future__ import annotations

import itertools
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from autopilot.mavlink.links import Partner
from obfn_protocol.dialect import obfn as mavlink

RETRY_WINDOW_S = 3.0
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS
FAILED = mavlink.MAV_RESULT_FAILED


@dataclass(frozen=True)
class CommandArgs:
    """A COMMAND_LONG or COMMAND_INT reduced to what handlers need (x, y as float for INT)."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    frame: int | None  # COMMAND_INT's frame; None for COMMAND_LONG
    confirmation: int

    @classmethod
    def from_message(cls, msg: mavlink.MAVLink_message) -> CommandArgs:
        if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_COMMAND_LONG:
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            return cls(msg.command, p, None, msg.confirmation)
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        return cls(msg.command, p, msg.frame, 0)


@dataclass(frozen=True)
class Outcome:
    result: int
    reason: str = ""  # sent as STATUSTEXT when the result is not ACCEPTED
    timeout_s: float = 0.0  # > 0: pending, completed later through `CommandService.complete`
    token: int = 0
    mark: int | None = None  # pending: message id of the stream sent just before the final ACCEPTED

    @classmethod
    def done(cls, result: int, reason: str = "") -> Outcome:
        return cls(result, reason)


@dataclass
class _Record:
    params: tuple[float, ...]
    result: int  # IN_PROGRESS while pending
    at: float


@dataclass
class _Pending:
    partner: Partner
    command: int
    key: tuple[int, int, int]
    deadline: float
    what: str
    mark: int | None


Handler = Callable[[CommandArgs, Partner, float], Outcome]


class CommandService:
    def __init__(
        self,
        send_ack: Callable[[Partner, int, int], None],
        announce: Callable[[int, str], None],
        send_stream: Callable[[int], None] = lambda msg_id: None,
    ) -> None:
        self._send_ack = send_ack
        self._send_stream = send_stream
        self._announce = announce
        self.handlers: dict[int, Handler] = {}
        self._records: dict[tuple[int, int, int], _Record] = {}
        self._pending: dict[int, _Pending] = {}
        self._completions: deque[tuple[int, bool, str]] = deque()  # appended from any thread
        self._tokens = itertools.count(1)
        self.executed = 0

    def new_token(self) -> int:
        return next(self._tokens)

    def complete(self, token: int, ok: bool, reason: str = "") -> None:
        """Finish a pending command; safe from any thread (the ACK goes out at the next poll)."""
        self._completions.append((token, ok, reason))

    def handle(self, msg: mavlink.MAVLink_message, partner: Partner, now: float) -> None:
        args = CommandArgs.from_message(msg)
        key = (partner.system, partner.component, args.command)
        record = self._records.get(key)
        if (
            args.confirmation > 0
            and record is not None
            and now - record.at < RETRY_WINDOW_S
            and record.params == args.params
        ):
            self._send_ack(partner, args.command, record.result)
            return
        handler = self.handlers.get(args.command)
        if handler is None:
            outcome = Outcome.done(mavlink.MAV_RESULT_UNSUPPORTED)
        else:
            self.executed += 1
            outcome = handler(args, partner, now)
        if outcome.timeout_s > 0:
            name = (
                mavlink.enums["MAV_CMD"][args.command].name
                if args.command in mavlink.enums["MAV_CMD"]
                else str(args.command)
            )
            self._pending[outcome.token] = _Pending(
                partner, args.command, key, now + outcome.timeout_s, name, outcome.mark
            )
            result = IN_PROGRESS
        else:
            result = outcome.result
            if result != ACCEPTED and outcome.reason:
                self._announce(mavlink.MAV_SEVERITY_WARNING, outcome.reason)
        self._records[key] = _Record(args.params, result, now)
        self._send_ack(partner, args.command, result)

    def _finish(self, token: int, result: int, reason: str) -> None:
        p = self._pending.pop(token)
        record = self._records.get(p.key)
        if record is not None and record.result == IN_PROGRESS:
            record.result = result
        if reason:
            self._announce(
                mavlink.MAV_SEVERITY_INFO if result == ACCEPTED else mavlink.MAV_SEVERITY_WARNING, reason
            )
        if result == ACCEPTED and p.mark is not None:
            self._send_stream(p.mark)
        self._send_ack(p.partner, p.command, result)

    def poll(self, now: float) -> None:
        while self._completions:
            token, ok, reason = self._completions.popleft()
            if token in self._pending:
                self._finish(token, ACCEPTED if ok else FAILED, reason)
        if self._pending:
            for token in [t for t, p in self._pending.items() if now >= p.deadline]:
                p = self._pending[token]
                self._finish(token, FAILED, f"{p.what}: no confirmation within the timeout")
        if len(self._records) > 64:  # keep the retry table small
            for key in [k for k, r in self._records.items() if now - r.at >= RETRY_WINDOW_S]:
                del self._records[key]
