"""Thruster health from ESC telemetry, like PX4's motor-failure detector (FailureDetector).

PX4 flags a motor whose ESC current is too low for its throttle (FD_ACT_MOT_C2T) while the throttle
is above FD_ACT_MOT_THR, once that has lasted FD_ACT_MOT_TOUT. Here the same test runs on the
thrust a thruster delivers as seen from its rpm and its current, against the thrust a healthy
thruster would deliver for the commands sent:

    y*(u)  = u for u >= 0, ρ u for u < 0   (thrust over full forward thrust; ρ = full reverse /
                                            full forward: the thruster's asymmetric map)
    y(t)   : y* through the thruster's first-order lag τ, stepped exactly between commands:
             y(t) = y* + (y(t_j) − y*) e^{−(t − t_j)/τ}  (the plant lags thrust, not the command:
             a command chattering between +1 and −1 gives the mean thrust of its duty, not of
             its mean, and that mean is biased forward)
    s(y)   = y for y >= 0, −y/ρ for y < 0   (share of that direction's full thrust)
    s_rpm  = (|rpm| / rpm_full)^(1/rpm_exponent)        (rpm ∝ √T: momentum theory)
    s_cur  = ((I − I_idle) / I_full)^(1/current_exponent)   (P ∝ T^{3/2})
    m      = max(s_rpm, s_cur)   (rpm of the wrong sign counts as 0; the larger share so that one
                                  bad sensor alone raises no alarm)

Like with like: a Status' rpm and current describe some instant in the `sample_window_s` before it
arrived (the ESC's sample, the bus delay, a loop tick), not the instant it arrived. The commands
can chatter faster than Status comes (PPATC at ~100 Hz against Status at 20 Hz), so the Status
samples that chatter at a fixed phase and an instantaneous comparison is off by the chatter's
ripple, every time. So the expected share is taken over that window: its mean s̄ for the ratio
m/s̄ (the delivered share, the effectiveness estimate), its lowest s_lo and highest s_hi for the
decisions, which then hold whatever the sample's phase:

Where the lag itself is uncertain (`ThrusterCurve.time_constant_min_s`: anywhere from τ_min to
τ; a SIL world's thrusters are instantaneous while a T200 spins up in ~50 ms), y is computed for
both lags, s_lo and s_hi span both, and ê learns only from Status whose two means agree within
`STEADY_TOLERANCE` (a command steady enough for the ratio to mean one thing):

    judged   while s_lo >= `command_threshold` (the window never near zero, no reversal in it)
             and the last command is fresh
    deficit  m < r_min s_lo     (less than r_min of the least a healthy thruster gave)
    good     m >= r_min s_hi    (at least r_min of the most it gave)
    (between the two, or not judged: no evidence either way)

A run of deficits lasting `trip_time_s` with at least `min_evidence` deficit Status in it sets
UNDERPERFORMING; a run of good ones lasting `clear_time_s` (as many Status) clears it. A good Status
ends a deficit run and a deficit a good run; a Status with no evidence ends neither, unless the
run's last evidence is older than `evidence_gap_s`. (PX4 restarts its timer whenever the throttle
is below FD_ACT_MOT_THR; PPATC's commands cross zero several times a second, so most Status are
not judged, and a restarting timer let a 50 % loss go unflagged for seconds.) Besides:
OFFLINE (node silent for 3 s), ERROR (NodeStatus health ERROR or CRITICAL), NO_TELEMETRY (no Status
for `status_timeout_s`).

The allocator's weight is the thruster's effectiveness, the diagonal of I − K in the paper's eq. (2)
B0 (I − K): 0 for OFFLINE, ERROR or NO_TELEMETRY (nothing known, or nothing delivered: its column
out); for UNDERPERFORMING the estimated delivered ratio ê (an exponential average of m/s̄ over the
judged, steady Status, time constant `effectiveness_time_s`), published in steps of `effectiveness_step`
(it moves only once ê is ¾ of a step away, so the allocator sees a few health vectors, not a drift)
and never below `min_effectiveness`, so a weak thruster is still commanded, still judged and can
clear; 1 otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntFlag

import numpy as np

from thruster_bus.messages import EscStatus, NodeHealth, NodeStatus
from thruster_bus.nodes import ESC_COMMAND_TIMEOUT_S, OFFLINE_TIMEOUT_S

HISTORY = 64  # commands kept for the sample window (16 ms at 4 kHz; 160 ms at the loop's 400 Hz)
_STEP_HYSTERESIS = 0.75  # a published effectiveness moves once the estimate is this many steps away
STEADY_TOLERANCE = 0.1  # ê learns only where the two lag models' mean thrusts agree this closely


class ThrusterHealth(IntFlag):
    OK = 0
    OFFLINE = 1
    ERROR = 2
    NO_TELEMETRY = 4
    UNDERPERFORMING = 8


_DROPPED = ThrusterHealth.OFFLINE | ThrusterHealth.ERROR | ThrusterHealth.NO_TELEMETRY
# update() runs every tick: its flags are added up as ints (IntFlag's operators cost microseconds
# each) and made members through this table, one per combination
_FLAG_OF = tuple(ThrusterHealth(v) for v in range(16))
_OFFLINE, _ERROR, _NO_TELEMETRY, _UNDER, _DROPPED_BITS = (
    int(ThrusterHealth.OFFLINE),
    int(ThrusterHealth.ERROR),
    int(ThrusterHealth.NO_TELEMETRY),
    int(ThrusterHealth.UNDERPERFORMING),
    int(_DROPPED),
)


@dataclass(frozen=True)
class ThrusterCurve:
    """A healthy thruster's steady telemetry against its share of full thrust s ∈ [0, 1].

    Defaults: Blue Robotics T200 from its published performance data (about 3500 rpm and 24 A at
    full throttle either way at 16 V; 6.7 kgf forward and 5.05 kgf reverse at 20 V, the vehicle's
    ThrusterSpec; thrust linear in command). The autopilot holds its own copy of these datasheet
    figures on purpose: it must not read the plant's truth (sil_plant/world/thrusters.py models the
    same published thruster).
    """

    rpm_full: float = 3500.0
    rpm_exponent: float = 0.5
    current_full_A: float = 24.0
    current_idle_A: float = 0.1
    current_exponent: float = 1.5
    time_constant_s: float = 0.05  # the thruster's first-order lag τ (the slowest it may be)
    # The fastest it may be: None, exactly τ; 0 where the thrust may follow the command at once (a
    # plant configured instantaneous, as the paper's τ = B0 u). Decisions then hold for any lag in
    # between, and the effectiveness is estimated only where the two agree (a steady command).
    time_constant_min_s: float | None = None
    reverse_ratio: float = 5.05 / 6.7  # ρ: full reverse thrust over full forward thrust

    def __post_init__(self) -> None:
        if (
            min(
                self.rpm_full,
                self.rpm_exponent,
                self.current_full_A,
                self.current_exponent,
                self.reverse_ratio,
            )
            <= 0
        ):
            raise ValueError("thruster curve figures must be positive")
        if self.current_idle_A < 0 or self.time_constant_s < 0:
            raise ValueError("idle current and time constant must be non-negative")
        if self.time_constant_min_s is not None and not 0 <= self.time_constant_min_s <= self.time_constant_s:
            raise ValueError("time_constant_min_s must be in [0, time_constant_s]")

    @property
    def lags_s(self) -> tuple[float, float]:
        """(slowest, fastest) lag the expected thrust is modelled with."""
        fast = self.time_constant_s if self.time_constant_min_s is None else self.time_constant_min_s
        return self.time_constant_s, fast

    def share_from_rpm(self, rpm: float, direction: float) -> float:
        """s_rpm = (|rpm| / rpm_full)^(1/rpm_exponent); 0 when spinning against `direction`."""
        if rpm * direction < 0:
            return 0.0
        return (abs(rpm) / self.rpm_full) ** (1.0 / self.rpm_exponent)

    def share_from_current(self, current_A: float) -> float:
        """s_cur = ((I − I_idle) / I_full)^(1/current_exponent)."""
        return (max(current_A - self.current_idle_A, 0.0) / self.current_full_A) ** (
            1.0 / self.current_exponent
        )


@dataclass(frozen=True)
class DetectorConfig:
    command_threshold: float = 0.2  # s_lo below this is not judged (PX4 FD_ACT_MOT_THR)
    min_delivered_ratio: float = 0.7  # delivering less than 70 % of the expected thrust is a deficit
    trip_time_s: float = 0.3  # deficit this long flags the thruster (PX4 FD_ACT_MOT_TOUT is 0.1 s)
    clear_time_s: float = 2.0  # good this long clears the flag (longer than an intermittent off-time)
    min_evidence: int = 4  # deficit (good) Status a run needs to flag (clear): one stray one is not enough
    evidence_gap_s: float = 0.5  # a run survives Status without evidence for this long (ten at 20 Hz)
    status_timeout_s: float = 0.5  # ten missed Status at 20 Hz
    offline_timeout_s: float = OFFLINE_TIMEOUT_S
    command_timeout_s: float = ESC_COMMAND_TIMEOUT_S  # older commands: the ESC has stopped, not judged
    # A Status describes some instant this long before its arrival: the simulated ESC's sample,
    # the bus delay (p99 under 1 ms) and the lockstep loop's tick (2.5 ms at 400 Hz); a full
    # 100 Hz chatter period, so that its ripple is inside the window whatever the phase.
    sample_window_s: float = 0.01
    effectiveness_time_s: float = 0.15  # ê's time constant: three Status at 20 Hz
    effectiveness_step: float = 0.1  # the allocator sees ê in these steps
    min_effectiveness: float = 0.2  # a live thruster's floor: still commanded, judged, able to clear

    def __post_init__(self) -> None:
        if not 0 < self.command_threshold <= 1 or not 0 < self.min_delivered_ratio < 1:
            raise ValueError("command_threshold must be in (0, 1] and min_delivered_ratio in (0, 1)")
        if (
            min(
                self.trip_time_s,
                self.clear_time_s,
                self.status_timeout_s,
                self.offline_timeout_s,
                self.command_timeout_s,
                self.effectiveness_time_s,
                self.evidence_gap_s,
            )
            <= 0
        ):
            raise ValueError("detector times must be positive")
        if self.min_evidence < 1:
            raise ValueError("min_evidence must be at least 1")
        if self.sample_window_s < 0:
            raise ValueError("sample_window_s must be non-negative")
        if not 0 < self.effectiveness_step <= 1 or not 0 < self.min_effectiveness <= 1:
            raise ValueError("effectiveness_step and min_effectiveness must be in (0, 1]")


class _EvidenceRun:
    """Per thruster, an unbroken run of one kind of evidence (deficit or good): when it began, its
    last Status and how many it has had. Status without evidence neither extend nor end it."""

    def __init__(self, n: int, config: DetectorConfig) -> None:
        self.config = config
        self._since = np.full(n, math.nan)
        self._last = np.full(n, math.nan)
        self._count = np.zeros(n, dtype=np.int64)

    def end(self, i: int) -> None:
        self._since[i] = math.nan


class HealthMonitor:
    """Per-thruster health flags and allocator weights (effectiveness); fed by commands, Status and
    NodeStatus. `on_command` runs every tick and allocates nothing."""

    def __init__(
        self,
        n: int,
        start_time: float,
        curve: ThrusterCurve = ThrusterCurve(),
        config: DetectorConfig = DetectorConfig(),
    ) -> None:
        self.n, self.curve, self.config = n, curve, config
        rho = curve.reverse_ratio
        self._to_thrust = np.maximum if rho <= 1.0 else np.minimum  # y* = u or ρu, whichever applies
        # The last HISTORY commands as segments: from _seg_t[j] the target _seg_h[j] is held and
        # the expected thrust of lag model m (0: τ, 1: τ_min) starts at _seg_y[m, j] (rows of a
        # ring, _head the latest).
        self._lags = tuple(float(v) for v in curve.lags_s)
        self._seg_t = np.full(HISTORY, -math.inf)
        self._seg_y = np.zeros((2, HISTORY, n))
        self._seg_h = np.zeros((HISTORY, n))
        self._head = 0
        self._count = 0
        self._last_heard = np.full(n, start_time)  # offline clock starts at start-up
        self._last_status = np.full(n, start_time)
        self._node_error = np.zeros(n, dtype=bool)
        self._deficit_run = _EvidenceRun(n, config)
        self._good_run = _EvidenceRun(n, config)
        self._under = np.zeros(n, dtype=bool)
        self._ratio = np.full(n, math.nan)
        self._estimate = np.ones(n)  # ê: the delivered ratio, averaged over judged Status
        self._published = np.ones(n)  # ê in steps, what an UNDERPERFORMING thruster's weight is
        self._flags = [ThrusterHealth.OK] * n
        self._weights = np.ones(n)
        self._weights_view = self._weights.view()  # what `weights` gives: live, read-only
        self._weights_view.flags.writeable = False
        self.judged = np.zeros(n, dtype=np.int64)  # Status judged (deficit, good or between), per thruster
        self.deficits = np.zeros(n, dtype=np.int64)  # of those, judged a deficit
        self._first_flagged = np.full(n, math.nan)  # when UNDERPERFORMING first set (NaN: never)
        from thruster_bus import health_kernel  # numba: loaded by a process that monitors thrusters

        self._kernel = health_kernel
        self._window_out = np.empty(4)  # the kernel's scratch
        cfg = config
        self.kernel_config = tuple(  # what the compiled judgement reads, in its order
            float(v)
            for v in (
                cfg.sample_window_s,
                cfg.command_timeout_s,
                curve.reverse_ratio,
                cfg.command_threshold,
                cfg.min_delivered_ratio,
                STEADY_TOLERANCE,
                cfg.effectiveness_time_s,
                cfg.trip_time_s,
                cfg.clear_time_s,
                cfg.evidence_gap_s,
                cfg.effectiveness_step,
                cfg.min_effectiveness,
                _STEP_HYSTERESIS,
                curve.rpm_full,
                curve.rpm_exponent,
                curve.current_idle_A,
                curve.current_full_A,
                curve.current_exponent,
                *self._lags,
                config.min_evidence,
            )
        )
        d, g = self._deficit_run, self._good_run
        self.kernel_state = (  # the arrays the compiled judgement reads and writes, in its order
            self._seg_t,
            self._seg_y,
            self._seg_h,
            self._last_heard,
            self._last_status,
            self._ratio,
            self._estimate,
            self._published,
            self._under,
            d._since,
            d._last,
            d._count,
            g._since,
            g._last,
            g._count,
            self.judged,
            self.deficits,
            self._first_flagged,
        )

    # --- commands: the expected thrust -----------------------------------------------------
    def on_command(self, u: np.ndarray, now: float) -> None:
        """The command vector just sent (already clipped to [-1, 1]): a new segment of y(t)."""
        prev, new = self._head, (self._head + 1) % HISTORY
        h = self._seg_h[new]
        for model in (0, 1):
            y = self._seg_y[model, new]
            if self._count:  # y(now) = y* + (y(t_j) − y*) e^{−(now − t_j)/τ}
                np.subtract(self._seg_y[model, prev], self._seg_h[prev], out=y)
                y *= self._kernel.decay(now - self._seg_t[prev], self._lags[model])
                y += self._seg_h[prev]
            else:
                y.fill(0.0)
        np.multiply(u, self.curve.reverse_ratio, out=h)
        self._to_thrust(u, h, out=h)  # y*(u)
        self._seg_t[new] = now
        self._head = new
        self._count = min(self._count + 1, HISTORY)

    def expected(self, i: int, now: float) -> float:
        """y_i(now): the thrust a healthy thruster i delivers at `now`, over full forward thrust."""
        k = self._kernel
        j = k.segment_at(self._seg_t, self._head, self._count, now)
        if j < 0:
            return 0.0
        return float(k.expected_thrust(self._seg_t, self._seg_y, self._seg_h, self._lags, j, i, now, 0))

    # --- telemetry: the delivered thrust ---------------------------------------------------
    def heard(self, i: int, now: float) -> None:
        self._last_heard[i] = now

    def on_node_status(self, i: int, status: NodeStatus, now: float) -> None:
        self._last_heard[i] = now
        self._node_error[i] = status.health >= NodeHealth.ERROR

    def on_status(self, status: EscStatus, now: float) -> None:
        """Judge one Status (module docstring; compiled, `health_kernel.judge_status`)."""
        rpm, current = float(status.rpm), float(status.current_A)
        state, cfg = self.kernel_state, self.kernel_config
        self._kernel.judge_status(
            status.esc_index, rpm, current, now, self._head, self._count, state, cfg, self._window_out
        )

    @property
    def first_flagged_at(self) -> list[float | None]:
        """When each thruster was first flagged UNDERPERFORMING (None: never)."""
        return [None if math.isnan(v) else v for v in self._first_flagged.tolist()]

    # --- flags and weights -------------------------------------------------------------------
    def update(self, now: float) -> None:
        """Recompute flags and weights (time-outs) at `now`."""
        cfg = self.config
        heard, status = self._last_heard.tolist(), self._last_status.tolist()
        error, under = self._node_error.tolist(), self._under.tolist()
        for i in range(self.n):
            f = 0
            if now - heard[i] > cfg.offline_timeout_s:
                f |= _OFFLINE
            if now - status[i] > cfg.status_timeout_s:
                f |= _NO_TELEMETRY
            if error[i]:
                f |= _ERROR
            if under[i]:
                f |= _UNDER
            self._flags[i] = _FLAG_OF[f]
            if f & _DROPPED_BITS:
                self._weights[i] = 0.0
            elif f & _UNDER:
                self._weights[i] = self._published[i]
            else:
                self._weights[i] = 1.0

    def flags(self, i: int) -> ThrusterHealth:
        return self._flags[i]

    def weight(self, i: int) -> float:
        """Thruster i's entry of `weights` (without making the read-only view)."""
        return float(self._weights[i])

    def ratio(self, i: int) -> float:
        """The last delivered/expected thrust ratio m/s̄ (NaN when not judged)."""
        return float(self._ratio[i])

    def effectiveness(self, i: int) -> float:
        """ê: thruster i's delivered ratio averaged over its judged Status (1 until judged)."""
        return float(self._estimate[i])

    @property
    def weights(self) -> np.ndarray:
        """The allocator's health: each thruster's effectiveness (module docstring), read-only (a
        view of the monitor's own array, made once: it follows every update)."""
        return self._weights_view
