"""Flight modes and their MAVLink custom-mode numbers (ArduSub's numbering where a mode exists there).

Disarmed is not a mode: it is the armed bit of HEARTBEAT.base_mode, as on ArduSub and PX4.
"""

from __future__ import annotations

from enum import IntEnum


class FlightMode(IntEnum):
    AUTO = 3  # fly the stored mission (ArduSub AUTO = 3)
    SURFACE = 9  # failsafe: ascend to the surface, level (ArduSub SURFACE = 9)
    HOLD = 16  # station keeping at the pose held when entered (ArduSub POSHOLD = 16)

    @classmethod
    def from_custom_mode(cls, number: int) -> FlightMode:
        try:
            return cls(int(number))
        except ValueError:
            raise ValueError(
                f"unknown custom mode {number}; known: {[f'{m.name}={m.value}' for m in cls]}"
            ) from None
