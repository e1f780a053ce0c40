"""The fleet's ESC Status round, compiled (numba, `cache=True`): one loop over a batch's thrusters.

`status_round` is, for every thruster of the batch at once, what the vehicle does with one ESC
Status: the plant's ESC model turns the thrust delivered into the Status' rpm and current
(`ThrusterBank.telemetry`: rpm = k √|T|, rounded as `EscStatus.rpm`, current = idle +
I_max (|T|/T_max)^{3/2}), and the vehicle's own judgement (`thruster_bus.health_kernel.judge_status`,
what `HealthMonitor.on_status` calls) judges it on the monitor's state arrays. The telemetry model
is `ThrusterBank.telemetry`'s restated on floats for the loop (tests/test_fleet_kernel.py holds the
round to the monitor fed one `EscStatus` from `ThrusterBank.telemetry` at a time, bit for bit).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from thruster_bus.health_kernel import judge_status

_jit = numba.njit(cache=True)


@_jit
def status_round(delivered, esc, now, head, count, state, cfg) -> None:
    """One Status per thruster at `now` (ThrusterBank.telemetry → EscStatus → HealthMonitor.on_status):
    delivered (n,) N, the bank's delivered thrust, faults applied; esc = (rpm_k forward, rpm_k
    reverse, T_max forward, T_max reverse, idle A, I_max A); head, count, state, cfg: the monitor's
    (`HealthMonitor.kernel_state`, `kernel_config`)."""
    rpm_kf, rpm_kr, t_fwd, t_rev, idle_A, max_A = esc
    w = np.empty(4)
    for i in range(delivered.shape[0]):
        # the ESC's readings (ThrusterBank.telemetry) as the Status carries them
        thrust = delivered[i]
        forward = thrust >= 0.0
        share = min(abs(thrust) / (t_fwd if forward else t_rev), 1.0)
        rpm_f = (rpm_kf if forward else rpm_kr) * math.sqrt(abs(thrust))
        rpm = np.rint(rpm_f if forward else -rpm_f)
        current = idle_A + max_A * share**1.5
        judge_status(i, rpm, current, now, head, count, state, cfg, w)


def warm() -> None:
    """Compile (or load from the cache) `status_round` for the types FaultWatch passes."""
    from sil_plant.fleet.detect import FaultWatch
    from sil_plant.world.thrusters import ThrusterSpec

    watch = FaultWatch(ThrusterSpec(), 0.05, [None], [0])
    watch.tick(0.0, np.zeros((1, 8)), np.zeros((8, 1)), 1e-9)
