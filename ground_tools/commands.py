"""COMMAND_LONG with the command protocol's retries, and the commands an operator gives.

`CommandClient.run(command, *params)` sends COMMAND_LONG and waits for its COMMAND_ACK; an
unanswered command is sent again with `confirmation` incremented (the vehicle answers a retry with
the first result rather than executing it twice). MAV_RESULT_IN_PROGRESS extends the wait until
the final ACK. Any final result but ACCEPTED raises `Refused` with its MAV_RESULT name and the
STATUSTEXTs the vehicle sent with it (its reasons: "PreArm: ...", "INJECT_FAILURE: set ...").
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from ground_tools.connection import Connection, Msg, Refused, WaitTimeout, enum_name
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.modes import FlightMode

ACK_TIMEOUT_S = 1.0  # per try
TRIES = 3
IN_PROGRESS_TIMEOUT_S = 10.0  # a long-running command's final answer
ARM_FORCE_MAGIC = 21196  # MAVLink: param2 = 21196 forces arming/disarming


@dataclass(frozen=True)
class CommandResult:
    command: int
    result: int
    statustexts: tuple[str, ...]

    @property
    def command_name(self) -> str:
        return enum_name("MAV_CMD", self.command)

    @property
    def result_name(self) -> str:
        return enum_name("MAV_RESULT", self.result)

    def as_json(self) -> dict:
        return {
            "command": self.command_name,
            "result": self.result_name,
            "statustext": list(self.statustexts),
        }


class CommandClient:
    def __init__(self, conn: Connection, ack_timeout_s: float = ACK_TIMEOUT_S, tries: int = TRIES) -> None:
        if tries < 1 or not ack_timeout_s > 0:
            raise ValueError("tries must be at least 1 and the ACK timeout positive")
        self.conn = conn
        self.ack_timeout_s = ack_timeout_s
        self.tries = tries

    def _is_ack(self, m: Msg, command: int) -> bool:
        if not self.conn.is_vehicle_message(m, "COMMAND_ACK") or m.command != command:
            return False
        mav = self.conn.mav
        # an ACK addressed to someone else (another station's command) is not ours
        return getattr(m, "target_system", 0) in (0, mav.srcSystem)

    def run(
        self,
        command: int,
        *params: float,
        what: str | None = None,
        in_progress_timeout_s: float = IN_PROGRESS_TIMEOUT_S,
    ) -> CommandResult:
        """Send `command` and return its ACCEPTED result; Refused or WaitTimeout otherwise."""
        if len(params) > 7:
            raise ValueError("a command has at most seven parameters")
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        name = what or enum_name("MAV_CMD", command)
        system, component = self.conn.target
        mark = time.monotonic()
        ack: Msg | None = None
        for confirmation in range(self.tries):
            self.conn.send(mavlink.MAVLink_command_long_message(system, component, command, confirmation, *p))
            try:
                ack = self.conn.wait(
                    lambda m: self._is_ack(m, command), self.ack_timeout_s, f"COMMAND_ACK for {name}"
                )
                break
            except WaitTimeout:
                continue
        if ack is None:
            raise WaitTimeout(
                f"COMMAND_ACK for {name}", self.ack_timeout_s * self.tries, f"sent {self.tries} times"
            )
        if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
            ack = self.conn.wait(
                lambda m: self._is_ack(m, command) and m.result != mavlink.MAV_RESULT_IN_PROGRESS,
                in_progress_timeout_s,
                f"the final COMMAND_ACK for {name} (IN_PROGRESS so far)",
            )
        if ack.result != mavlink.MAV_RESULT_ACCEPTED:
            texts = self.conn.settle_texts(mark)
            raise Refused(name, enum_name("MAV_RESULT", ack.result), texts)
        self.conn.drain()
        return CommandResult(command, ack.result, self.conn.texts_since(mark))

    # --- what an operator asks -------------------------------------------------------------------
    def arm(self, force: bool = False) -> CommandResult:
        return self.run(
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, ARM_FORCE_MAGIC if force else 0.0, what="arm"
        )

    def disarm(self, force: bool = False) -> CommandResult:
        return self.run(
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, ARM_FORCE_MAGIC if force else 0.0, what="disarm"
        )

    def set_mode(self, mode: FlightMode) -> CommandResult:
        """DO_SET_MODE with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and the mode's custom number."""
        return self.run(
            mavlink.MAV_CMD_DO_SET_MODE,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            float(mode),
            what=f"mode {mode.name}",
        )

    def start_mission(self, first: int = 0, last: int = -1) -> CommandResult:
        """MISSION_START from item `first` to `last` (-1: to the end)."""
        return self.run(mavlink.MAV_CMD_MISSION_START, float(first), float(last), what="mission start")

    def set_mission_current(self, seq: int) -> CommandResult:
        return self.run(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, float(seq), what=f"set current item {seq}")

    def save_parameters(self) -> CommandResult:
        """PREFLIGHT_STORAGE param1 = 1: the vehicle writes its parameter file."""
        return self.run(mavlink.MAV_CMD_PREFLIGHT_STORAGE, 1.0, what="save parameters on the vehicle")

    def request_message(self, msg_id: int) -> CommandResult:
        return self.run(mavlink.MAV_CMD_REQUEST_MESSAGE, float(msg_id), what=f"request message {msg_id}")

    def set_message_interval(self, msg_id: int, rate_hz: float) -> CommandResult:
        """SET_MESSAGE_INTERVAL; rate 0 restores the default, a negative rate stops the stream."""
        interval = 0.0 if rate_hz == 0 else (-1.0 if rate_hz < 0 else 1e6 / rate_hz)
        return self.run(
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
            float(msg_id),
            interval,
            what=f"message {msg_id} at {rate_hz:g} Hz",
        )
