"""Thruster fault injection over MAVLink: MAV_CMD_INJECT_FAILURE as the design guide maps it.

    unit  FAILURE_UNIT_SYSTEM_MOTOR, instance = thruster 1..8 (0 = all)
    type  abrupt → FAILURE_TYPE_WRONG (eq. 32), incipient → SLOW (eq. 33), off → OFF,
          stuck → STUCK, intermittent → INTERMITTENT; clear → OK

The loss fraction and the incipient time constant are the vehicle's parameters FI_SEVERITY and
FI_TAU (defaults: the paper's 0.5 and 5 s); `--loss` / `--tau` set them first, so the command
itself stays what a stock client sends. The vehicle refuses (DENIED) unless SYS_FAILURE_EN = 1,
answers IN_PROGRESS and then ACCEPTED once the simulated ESC confirmed the fault.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from ground_tools.commands import CommandClient, CommandResult
from ground_tools.params_client import ParamClient
from obfn_protocol import params as P
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.thrusters import N_THRUSTERS

SEVERITY_PARAM = P.FI_SEVERITY.name
TAU_PARAM = P.FI_TAU.name
ENABLE_PARAM = P.SYS_FAILURE_EN.name


class FaultType(Enum):
    """The command line's words for MAVLink's FAILURE_TYPE."""

    ABRUPT = mavlink.FAILURE_TYPE_WRONG  # eq. (32): k = loss from the onset
    INCIPIENT = mavlink.FAILURE_TYPE_SLOW  # eq. (33): k = loss (1 − exp(−(t − t0)/τ))
    OFF = mavlink.FAILURE_TYPE_OFF
    STUCK = mavlink.FAILURE_TYPE_STUCK
    INTERMITTENT = mavlink.FAILURE_TYPE_INTERMITTENT

    @classmethod
    def parse(cls, word: str) -> FaultType:
        try:
            return cls[word.upper()]
        except KeyError:
            raise ValueError(
                f"fault type {word!r}: use one of {', '.join(t.name.lower() for t in cls)}"
            ) from None


@dataclass(frozen=True)
class FaultResult:
    thruster: int  # 0 = all
    kind: str  # FAILURE_TYPE name
    severity: float | None  # FI_SEVERITY as set, None if left as it was
    tau_s: float | None
    command: CommandResult

    def as_json(self) -> dict:
        return {
            "thruster": self.thruster,
            "type": self.kind,
            "loss": self.severity,
            "tau_s": self.tau_s,
            **self.command.as_json(),
        }


def check_thruster(thruster: int) -> None:
    """ValueError unless `thruster` is 1..N_THRUSTERS, or 0 for all."""
    if not 0 <= thruster <= N_THRUSTERS:
        raise ValueError(f"thruster must be 1..{N_THRUSTERS}, or 0 for all, got {thruster}")


class FaultClient:
    def __init__(self, commands: CommandClient, params: ParamClient) -> None:
        self.commands = commands
        self.params = params

    def inject(
        self, thruster: int, kind: FaultType, loss: float | None = None, tau_s: float | None = None
    ) -> FaultResult:
        """Set FI_SEVERITY / FI_TAU if given, then MAV_CMD_INJECT_FAILURE."""
        check_thruster(thruster)
        if loss is not None and not 0.0 <= loss <= 1.0:
            raise ValueError(f"--loss is the thrust fraction lost, in [0, 1]; got {loss}")
        if tau_s is not None and not tau_s > 0:
            raise ValueError(f"--tau must be a positive time constant in seconds, got {tau_s}")
        severity = self.params.set(SEVERITY_PARAM, loss) if loss is not None else None
        tau = self.params.set(TAU_PARAM, tau_s) if tau_s is not None else None
        result = self.commands.run(
            mavlink.MAV_CMD_INJECT_FAILURE,
            mavlink.FAILURE_UNIT_SYSTEM_MOTOR,
            kind.value,
            float(thruster),
            what=f"fault {kind.name.lower()} on {_which(thruster)}",
        )
        return FaultResult(thruster, mavlink.enums["FAILURE_TYPE"][kind.value].name, severity, tau, result)

    def clear(self, thruster: int = 0) -> FaultResult:
        """FAILURE_TYPE_OK: the thruster (0: all) works again."""
        check_thruster(thruster)
        result = self.commands.run(
            mavlink.MAV_CMD_INJECT_FAILURE,
            mavlink.FAILURE_UNIT_SYSTEM_MOTOR,
            mavlink.FAILURE_TYPE_OK,
            float(thruster),
            what=f"fault clear on {_which(thruster)}",
        )
        return FaultResult(thruster, "FAILURE_TYPE_OK", None, None, result)


def _which(thruster: int) -> str:
    return "all thrusters" if thruster == 0 else f"thruster {thruster}"
