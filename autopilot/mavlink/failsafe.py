"""Ground-station failsafe, after ArduSub's FS_GCS_ENABLE / FS_GCS_TIMEOUT.

It arms itself only once a ground station's HEARTBEAT (type MAV_TYPE_GCS) has been heard, so a
vehicle started with no ground station is not in failsafe. When no GCS heartbeat has arrived for
FS_GCS_TIMEOUT seconds and FS_GCS_ENABLE is not 0, it fires once; it clears when a GCS heartbeat
returns (or the failsafe is disabled). The action (warn, hold, surface) is the vehicle's to carry
out; this only decides when, and says so.
"""

from __future__ import annotations

import math

from autopilot.mavlink.vehicle_api import Failsafe, FailsafeEvent, GcsFailsafeAction


class GcsFailsafe:
    def __init__(self) -> None:
        self.last_heartbeat = -math.inf
        self.seen = False
        self.active = False

    def heartbeat(self, now: float) -> None:
        self.last_heartbeat = now
        self.seen = True

    def check(self, now: float, action: GcsFailsafeAction, timeout_s: float) -> FailsafeEvent | None:
        """The transition at `now`, if any."""
        lost = (
            self.seen and action is not GcsFailsafeAction.DISABLED and now - self.last_heartbeat > timeout_s
        )
        if lost and not self.active:
            self.active = True
            return FailsafeEvent(
                Failsafe.GCS, action, True, f"GCS heartbeat lost for {timeout_s:g} s: {action.name.lower()}"
            )
        if self.active and not lost:
            self.active = False
            return FailsafeEvent(Failsafe.GCS, action, False, "GCS heartbeat regained")
        return None
