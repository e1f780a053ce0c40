"""Controllers of issue 3: PPATC (eqs. 5-22, discrete-time-safe and literal forms), ATC (eqs. 35-37)
and an ArduSub-style PID. Each maps (state, reference) to the body force τ; see `types.Controller`."""

from __future__ import annotations

from autopilot.control.actuator import PAPER_LOOP, LoopSpec
from autopilot.control.atc import ATC
from autopilot.control.funnel import Funnel, FunnelSpec
from autopilot.control.pid import PID, PIDGains
from autopilot.control.ppatc import PPATC, PPATCGains, RobustForm
from autopilot.control.rbf import AdaptiveGains, RbfSpec
from autopilot.control.types import (
    Controller,
    ControllerKind,
    ControlOutput,
    Reference,
    VehicleState,
    tracking_error,
)
from autopilot.vehicle.model import VehicleModel

Gains = PPATCGains | AdaptiveGains | PIDGains


def make_controller(
    kind: ControllerKind, model: VehicleModel, gains: Gains | None = None, loop: LoopSpec | None = None
) -> Controller:
    """The controller of that kind on the nominal model, with the given gains or the defaults.

    PPATC and PPATC_PAPER take PPATCGains; ATC takes AdaptiveGains, or PPATCGains whose adaptive
    part it then uses ("the same structure and parameters"); PID takes PIDGains. `loop` is what
    the controller is told of the loop around it (`actuator.LoopSpec`; default: the vehicle's
    thruster lag, no delay); PPATC-paper ignores it (eq. 20 literally).
    """
    if not isinstance(kind, ControllerKind):
        raise ValueError(f"kind must be a ControllerKind, got {kind!r}")
    if kind in (ControllerKind.PPATC, ControllerKind.PPATC_PAPER):
        if gains is not None and not isinstance(gains, PPATCGains):
            raise ValueError(f"{kind.value} needs PPATCGains, got {type(gains).__name__}")
        form = RobustForm.ZOH_SAFE if kind is ControllerKind.PPATC else RobustForm.PAPER
        return PPATC(model, gains, form, loop)
    if kind is ControllerKind.ATC:
        if isinstance(gains, PPATCGains):
            gains = gains.adaptive
        if gains is not None and not isinstance(gains, AdaptiveGains):
            raise ValueError(f"ATC needs AdaptiveGains or PPATCGains, got {type(gains).__name__}")
        return ATC(model, gains, loop)
    if gains is not None and not isinstance(gains, PIDGains):
        raise ValueError(f"PID needs PIDGains, got {type(gains).__name__}")
    return PID(model, gains, loop)


__all__ = [
    "ATC",
    "PAPER_LOOP",
    "PID",
    "PPATC",
    "AdaptiveGains",
    "ControlOutput",
    "Controller",
    "ControllerKind",
    "Funnel",
    "FunnelSpec",
    "Gains",
    "LoopSpec",
    "PIDGains",
    "PPATCGains",
    "RbfSpec",
    "Reference",
    "RobustForm",
    "VehicleState",
    "make_controller",
    "tracking_error",
]
