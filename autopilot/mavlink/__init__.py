"""The autopilot's MAVLink vehicle side (issue 6): links, telemetry, parameters, commands,
missions, fault injection, signing and the GCS failsafe. See README.md in this folder.

The loop creates a `MavlinkServer` with an object implementing `VehicleInterface`, calls
`poll(now)` once per tick, and fills `VehicleSnapshot`s on request.
"""

from autopilot.mavlink.links import DEFAULT_LINKS, LinkKind, LinkSpec
from autopilot.mavlink.server import MavlinkConfig, MavlinkServer, MavlinkStats
from autopilot.mavlink.telemetry import GeoOrigin
from autopilot.mavlink.vehicle_api import (
    EscTelemetry,
    Failsafe,
    FailsafeEvent,
    FailureType,
    FaultInjection,
    GcsFailsafeAction,
    LoopStats,
    MissionState,
    MotorTest,
    VehicleInterface,
    VehicleSnapshot,
)

__all__ = [
    "DEFAULT_LINKS",
    "EscTelemetry",
    "Failsafe",
    "FailsafeEvent",
    "FailureType",
    "FaultInjection",
    "GcsFailsafeAction",
    "GeoOrigin",
    "LinkKind",
    "LinkSpec",
    "LoopStats",
    "MavlinkConfig",
    "MavlinkServer",
    "MavlinkStats",
    "MissionState",
    "MotorTest",
    "VehicleInterface",
    "VehicleSnapshot",
]
