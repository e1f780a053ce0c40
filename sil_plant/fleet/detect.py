"""The vehicle's thruster-fault detection over a batch (issue 18: the `fault_detected` column).

Not a second detector: the vehicle's own `thruster_bus.health.HealthMonitor`, with its
`DetectorConfig` defaults and the autopilot's detector curve (`autopilot.cli.ESC_CURVE`), run over
the 8·B thrusters of a batch (thruster i of vehicle b is its index 8 b + i; the monitor's state is
per index, so vehicles do not mix). It sees what the vehicle's commander feeds it:

- every tick, the commands sent (`on_command`, clipped to [−1, 1]), as `ThrusterCommander.send`;
- every 1/ESC_STATUS_RATE_HZ, one ESC Status per thruster (`on_status`), made by the plant's own
  ESC model (`ThrusterBank.telemetry`: rpm = k √|T|, current ∝ |T|^{3/2}) from the thrust each
  thruster delivers at that instant (the kernel's lagged response, the fault's k(t) applied by
  `ThrusterBank`'s own code), read at the tick it is sampled (no bus delay: the lockstep bound
  DETECTION_BOUND_S of tests/test_bus_health.py allows one tick for it).

Each Status round runs compiled (`health_compiled.status_round`: the telemetry and the monitor's
own compiled judgement, `thruster_bus.health_kernel.judge_status`, over all 8·B thrusters in one
loop, on the monitor's state arrays); `compiled=False` feeds the monitor one `EscStatus` at a time
instead (the reference the round is held to, tests/test_fleet_kernel.py). Detection is
still on request (`FleetConfig.detect`).
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.cli import ESC_CURVE
from sil_plant.fleet.health_compiled import status_round
from sil_plant.world.thrusters import ThrusterBank, ThrusterFault, ThrusterSpec
from thruster_bus.health import DetectorConfig, HealthMonitor
from thruster_bus.messages import KELVIN_OFFSET, EscStatus
from thruster_bus.nodes import ESC_STATUS_RATE_HZ


class FaultWatch:
    """HealthMonitor over a batch's 8·B thrusters; `tick(t, response, commands)` once per loop tick.
    faults: each vehicle's fault (None: healthy) on its thruster idx (0-based); compiled: Status
    judged by `status_round` (False: one `HealthMonitor.on_status` call per thruster)."""

    def __init__(
        self,
        spec: ThrusterSpec,
        time_constant_s: float,
        faults: list[ThrusterFault | None],
        idx: list[int],
        compiled: bool = True,
    ) -> None:
        B = len(faults)
        n = 8 * B
        self.B = B
        self.config = DetectorConfig()
        self.monitor = HealthMonitor(n, 0.0, ESC_CURVE, self.config)
        self.bank = ThrusterBank(spec, n=n, time_constant_s=time_constant_s)
        for b, (f, i) in enumerate(zip(faults, idx)):
            if f is not None:
                self.bank.set_fault(8 * b + int(i), f)
        self.period = 1.0 / ESC_STATUS_RATE_HZ
        self.next_status = 0.0
        self.onset = np.array([math.inf if f is None else f.onset_s for f in faults])
        self.idx = np.asarray(idx, dtype=np.int64)
        self.compiled = compiled
        bank = self.bank
        self._esc = tuple(
            float(v) for v in (*bank._rpm_k, *bank._limits, spec.idle_current_A, spec.max_current_A)
        )

    def tick(self, t: float, response: np.ndarray, commands: np.ndarray, eps: float) -> None:
        """At tick time t: the Status due (from `response`, (B, 8) N, before faults), then the
        commands just sent ((8, B), clipped)."""
        if t >= self.next_status - eps:
            bank = self.bank
            bank._response[:] = response.ravel()
            bank._update_delivered(t)
            if self.compiled:
                self._status_round(t)
            else:
                self._status_python(t)
            self.next_status += self.period
        self.monitor.on_command(np.ascontiguousarray(commands.T).ravel(), t)

    def _status_round(self, t: float) -> None:
        """Every thruster's Status at t through `status_round`, on the monitor's state."""
        m = self.monitor
        status_round(self.bank._delivered, self._esc, t, m._head, m._count, m.kernel_state, m.kernel_config)

    def _status_python(self, t: float) -> None:
        """Every thruster's Status at t as an `EscStatus` from `ThrusterBank.telemetry`, one
        `HealthMonitor.on_status` call each (the reference the compiled round is held to)."""
        bank, mon = self.bank, self.monitor
        for k in range(8 * self.B):
            tel = bank.telemetry(k)
            status = EscStatus(
                esc_index=k,
                rpm=round(tel.rpm),
                current_A=tel.current_A,
                voltage_V=tel.voltage_V,
                temperature_K=tel.temperature_C + KELVIN_OFFSET,
                power_rating_pct=min(max(round(tel.power_pct), 0), 100),
            )
            mon.on_status(status, t)

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per vehicle: its faulted thruster flagged after onset (bool), the time from onset to the
        flag (NaN if none), and whether any other thruster (or the faulted one before onset) was."""
        flagged = self.monitor._first_flagged.reshape(self.B, 8)  # NaN: never flagged
        mine = flagged[np.arange(self.B), self.idx] if self.B else np.zeros(0)
        detected = np.isfinite(mine) & (mine >= self.onset)
        delay = np.where(detected, mine - self.onset, math.nan)
        others = np.isfinite(flagged)
        others[np.arange(self.B), self.idx] = np.isfinite(mine) & ~detected
        return detected, delay, others.any(axis=1)
