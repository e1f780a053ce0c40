"""The eight simulated thrusters: first-order thrust response, asymmetric saturation and faults.

Response: command c ∈ [-1, 1] → target thrust T* = ThrusterSpec.thrust_N(c) (asymmetric limits);
the thrust follows Ṫ = (T* − T)/τ_T, stepped exactly: T[k+1] = T* + (T[k] − T*) e^{−h/τ_T}
(τ_T = 0: instantaneous, the paper's assumption).

Faults are loss of effectiveness in the paper's eq. (2), B0(I − K): the delivered thrust of
thruster i is (1 − k_i(t)) T_i, with k_i ∈ [0, 1] (design.md: the −0.5 of eqs. 32/33 is a 50 % loss):
    ABRUPT        k = loss for t ≥ onset                                 (eq. 32)
    INCIPIENT     k = loss (1 − exp(−(t − onset)/τ)) for t ≥ onset        (eq. 33)
    OFF           k = 1 for t ≥ onset (total loss)
    INTERMITTENT  k = 1 during the first duty·period of every period after onset, else 0
    STUCK         the delivered thrust stays at its value at the onset instant, whatever the
                  command (its effectiveness, the command's share of the output, is reported 0)
FaultKind's numbers are MAVLink's FAILURE_TYPE values (OK, OFF, STUCK, WRONG, SLOW, INTERMITTENT),
so the MAVLink fault-injection layer maps them 1:1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from autopilot.vehicle.params import DEFAULT_VEHICLE, ThrusterSpec

# ESC telemetry comes from the ThrusterSpec (max_rpm, max_current_A, idle_current_A): T200
# published figures. MAX_RPM names the default vehicle's for tests and tools.
MAX_RPM = DEFAULT_VEHICLE.thruster.max_rpm
WATER_TEMPERATURE_C = 10.0  # assumed ambient of the ESC housing
THERMAL_RESISTANCE_K_PER_W = 0.05  # assumed: +19 K over water at full power, steady state


class FaultKind(IntEnum):
    """Thruster fault kinds; values are MAVLink FAILURE_TYPE (OK/OFF/STUCK/WRONG/SLOW/INTERMITTENT)."""

    NONE = 0
    OFF = 1
    STUCK = 2
    ABRUPT = 4  # eq. (32)
    INCIPIENT = 5  # eq. (33)
    INTERMITTENT = 7


@dataclass(frozen=True)
class ThrusterFault:
    """One thruster fault: kind, onset [s] and its shape (defaults: the paper's 0.5 loss, 5 s)."""

    kind: FaultKind
    onset_s: float
    loss: float = 0.5  # k after onset for ABRUPT, final k for INCIPIENT
    tau_s: float = 5.0  # INCIPIENT time constant
    period_s: float = 2.0  # INTERMITTENT period
    duty: float = 0.5  # INTERMITTENT: fraction of each period spent failed

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "kind", FaultKind(self.kind))
        except ValueError:
            raise ValueError(f"unknown fault kind {self.kind!r}; use FaultKind") from None
        if not math.isfinite(self.onset_s):
            raise ValueError(f"fault onset must be finite, got {self.onset_s!r}")
        if not (0.0 <= self.loss <= 1.0):
            raise ValueError(f"fault loss must be in [0, 1] (1 = total loss), got {self.loss!r}")
        if not (math.isfinite(self.tau_s) and self.tau_s > 0):
            raise ValueError(f"incipient time constant must be positive, got {self.tau_s!r}")
        if not (math.isfinite(self.period_s) and self.period_s > 0):
            raise ValueError(f"intermittent period must be positive, got {self.period_s!r}")
        if not (0.0 <= self.duty <= 1.0):
            raise ValueError(f"intermittent duty must be in [0, 1], got {self.duty!r}")

    def loss_at(self, t: float) -> float:
        """k(t) ∈ [0, 1]: the share of the thruster's response lost at time t."""
        kind = self.kind
        if kind is FaultKind.NONE or t < self.onset_s:
            return 0.0
        if kind is FaultKind.ABRUPT:
            return self.loss  # eq. (32)
        if kind is FaultKind.INCIPIENT:
            return self.loss * (1.0 - math.exp(-(t - self.onset_s) / self.tau_s))  # eq. (33)
        if kind is FaultKind.INTERMITTENT:
            phase = math.fmod(t - self.onset_s, self.period_s)
            return 1.0 if phase < self.duty * self.period_s else 0.0
        return 1.0  # OFF; STUCK: the command no longer has any effect


@dataclass(frozen=True)
class ThrusterTelemetry:
    """What a simulated ESC reports, derived from the thrust actually delivered."""

    rpm: float  # signed: positive = forward thrust
    current_A: float
    voltage_V: float
    temperature_C: float
    power_pct: float  # electrical power as % of full-throttle power


class ThrusterBank:
    """n thrusters of one ThrusterSpec. `step(dt, t)` advances the response from t to t + dt."""

    def __init__(self, spec: ThrusterSpec, n: int = 8, time_constant_s: float | None = None) -> None:
        if n < 1:
            raise ValueError(f"need at least one thruster, got {n}")
        tc = spec.time_constant_s if time_constant_s is None else time_constant_s
        if not (math.isfinite(tc) and tc >= 0):
            raise ValueError(f"thruster time constant must be non-negative and finite, got {tc!r}")
        self.spec = spec
        self.n = n
        self.time_constant_s = float(tc)
        self.rejected_commands = 0  # non-finite command entries replaced by 0
        self._t = 0.0
        self._command = np.zeros(n)
        self._target = np.zeros(n)  # T* [N]
        self._response = np.zeros(n)  # T, before faults [N]
        self._delivered = np.zeros(n)  # after faults, at time self._t [N]
        self._step_mean = np.zeros(n)  # delivered, averaged over the last step [N]
        self._faults: dict[int, ThrusterFault] = {}
        self._stuck_value: dict[int, float] = {}
        self._h = -1.0
        self._alpha = 0.0  # e^{−h/τ_T}
        self._mean_gain = 0.0  # (τ_T/h)(1 − e^{−h/τ_T}): the step mean of the decaying part
        # Telemetry constants: rpm = k √|T| and current ∝ |T|^{3/2} (momentum theory, P ∝ T^{3/2}).
        self._rpm_k = (
            spec.max_rpm / math.sqrt(spec.max_forward_N),
            spec.max_rpm / math.sqrt(spec.max_reverse_N),
        )
        self._limits = (spec.max_forward_N, spec.max_reverse_N)

    # -- commands and faults ---------------------------------------------------------------------
    def set_commands(self, u: np.ndarray) -> None:
        """Commands in [-1, 1] (clipped); NaN/inf entries count as rejected and command 0."""
        u = np.asarray(u, dtype=float)
        if u.shape != (self.n,):
            raise ValueError(f"expected {self.n} thruster commands, got shape {u.shape}")
        bad = ~np.isfinite(u)
        if bad.any():
            self.rejected_commands += int(bad.sum())
            u = np.where(bad, 0.0, u)
        np.clip(u, -1.0, 1.0, out=self._command)
        self._target[:] = self.spec.thrust_N(self._command)
        if self.time_constant_s == 0.0:
            self._response[:] = self._target
            self._update_delivered(self._t)

    @property
    def commands(self) -> np.ndarray:
        return self._command.copy()

    def _check_index(self, index: int) -> int:
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < self.n:
            raise ValueError(f"thruster index must be an integer in 0..{self.n - 1}, got {index!r}")
        return int(index)

    def set_fault(self, index: int, fault: ThrusterFault) -> None:
        """Give thruster `index` (0-based) a fault; FaultKind.NONE clears it."""
        i = self._check_index(index)
        if not isinstance(fault, ThrusterFault):
            raise ValueError(f"expected a ThrusterFault, got {fault!r}")
        self._stuck_value.pop(i, None)
        if fault.kind is FaultKind.NONE:
            self._faults.pop(i, None)
        else:
            self._faults[i] = fault
            if fault.kind is FaultKind.STUCK and fault.onset_s <= self._t:
                self._stuck_value[i] = float(self._delivered[i])  # stuck at its last output
        self._update_delivered(self._t)

    def clear_fault(self, index: int) -> None:
        i = self._check_index(index)
        self._faults.pop(i, None)
        self._stuck_value.pop(i, None)
        self._update_delivered(self._t)

    def fault(self, index: int) -> ThrusterFault | None:
        return self._faults.get(self._check_index(index))

    def effectiveness(self, t: float) -> np.ndarray:
        """1 − k_i(t) for each thruster (the diagonal of I − K in eq. 2)."""
        eff = np.ones(self.n)
        for i, f in self._faults.items():
            eff[i] = 1.0 - f.loss_at(t)
        return eff

    # -- time ------------------------------------------------------------------------------------
    def step(self, dt: float, t: float) -> np.ndarray:
        """Advance the response exactly from t to t + dt; returns the delivered thrust averaged
        over the step [N] (read-only; a zero-order hold of it gives the step's exact impulse for a
        healthy thruster)."""
        if dt != self._h:
            if not (dt > 0 and math.isfinite(dt)):
                raise ValueError(f"thruster step must be positive and finite, got {dt!r}")
            self._h = dt
            tc = self.time_constant_s
            self._alpha = math.exp(-dt / tc) if tc > 0 else 0.0
            self._mean_gain = tc / dt * (1.0 - self._alpha) if tc > 0 else 0.0
        faults = self._faults
        if faults:
            for i, f in faults.items():  # capture a STUCK value at its onset instant, exactly
                if f.kind is FaultKind.STUCK and i not in self._stuck_value and f.onset_s <= t + dt:
                    self._stuck_value[i] = self._response_at(i, max(f.onset_s - t, 0.0))
        if self.time_constant_s > 0:
            decay = self._response - self._target
            np.multiply(decay, self._mean_gain, out=self._step_mean)
            self._step_mean += self._target
            decay *= self._alpha
            np.add(self._target, decay, out=self._response)
        else:
            self._response[:] = self._target
            self._step_mean[:] = self._target
        if faults:
            t_mid = t + 0.5 * dt
            for i, f in faults.items():
                if i in self._stuck_value and f.onset_s <= t_mid:
                    self._step_mean[i] = self._stuck_value[i]
                else:
                    self._step_mean[i] *= 1.0 - f.loss_at(t_mid)
        self._t = t + dt
        self._update_delivered(self._t)
        view = self._step_mean.view()
        view.flags.writeable = False
        return view

    def _response_at(self, i: int, s: float) -> float:
        """T_i a time s into the current step (before faults)."""
        tc = self.time_constant_s
        if tc == 0.0:
            return float(self._target[i])
        return float(self._target[i] + (self._response[i] - self._target[i]) * math.exp(-s / tc))

    def _update_delivered(self, t: float) -> None:
        self._delivered[:] = self._response
        for i, f in self._faults.items():
            if i in self._stuck_value and f.onset_s <= t:
                self._delivered[i] = self._stuck_value[i]
            else:
                self._delivered[i] *= 1.0 - f.loss_at(t)

    @property
    def t(self) -> float:
        return self._t

    @property
    def thrust_N(self) -> np.ndarray:
        """Delivered thrust per thruster at the bank's time, faults applied [N] (a copy)."""
        return self._delivered.copy()

    @property
    def response_N(self) -> np.ndarray:
        """The thrust response before faults [N] (a copy)."""
        return self._response.copy()

    # -- ESC telemetry ---------------------------------------------------------------------------
    def telemetry(self, index: int) -> ThrusterTelemetry:
        """ESC readings for thruster `index`, from its delivered thrust: rpm = k √|T| (k set so
        full thrust, either way, is spec.max_rpm), current = idle + I_max (|T|/T_max)^{3/2}."""
        i = self._check_index(index)
        thrust = float(self._delivered[i])
        forward = thrust >= 0.0
        limit = self._limits[0] if forward else self._limits[1]
        share = min(abs(thrust) / limit, 1.0)
        rpm = self._rpm_k[0 if forward else 1] * math.sqrt(abs(thrust))
        load = share**1.5
        current = self.spec.idle_current_A + self.spec.max_current_A * load
        power = self.spec.supply_voltage_V * self.spec.max_current_A * load
        return ThrusterTelemetry(
            rpm=rpm if forward else -rpm,
            current_A=current,
            voltage_V=self.spec.supply_voltage_V,
            temperature_C=WATER_TEMPERATURE_C + THERMAL_RESISTANCE_K_PER_W * power,
            power_pct=100.0 * load,
        )
