"""The fleet's ESC Status round, compiled (numba, `cache=True`): one loop over a batch's thrusters.

`status_round` is, for every thruster k of the batch at once, what `detect.FaultWatch` used to do
one Python call at a time: the plant's ESC model turns the thrust delivered into the Status' rpm
and current (`ThrusterBank.telemetry`: rpm = k √|T|, rounded as `EscStatus.rpm`, current = idle +
I_max (|T|/T_max)^{3/2}), and the vehicle's `HealthMonitor.on_status` judges it
(`_window`, `_judge`, `_EvidenceRun.extend`, `_step`: thruster_bus/health.py's module docstring).

A restatement, kept for speed (8·B Python calls per Status round cost ~28 ms a tick at B = 1000):
the monitor's per-thruster Status judgement is written in scalar Python in thruster_bus/health.py,
which this loop cannot call. It reads and writes the `HealthMonitor`'s own state arrays in place
(the command segments its `on_command` keeps, the evidence runs, ê, the flags' inputs), operation
for operation in the same order, so that tests/test_fleet_kernel.py holds it to the monitor fed
one `EscStatus` at a time bit for bit over a flight (and the telemetry to `ThrusterBank.telemetry`).
The single source would be a batched `on_status` in thruster_bus/health.py calling this loop.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_jit = numba.njit(cache=True)


@_jit
def _pmax(a: float, b: float) -> float:
    """Python's max(a, b): a unless b > a (NaN kept as Python keeps it)."""
    return b if b > a else a


@_jit
def _pmin(a: float, b: float) -> float:
    """Python's min(a, b): a unless b < a."""
    return b if b < a else a


@_jit
def _decay(dt: float, tc: float) -> float:
    return math.exp(-dt / tc) if tc > 0 else 0.0


@_jit
def _segment_at(seg_t, head, count, t) -> int:
    """HealthMonitor._segment_at: the ring row holding time t, −1 for None."""
    H = seg_t.shape[0]
    j = head
    for _ in range(count):
        if seg_t[j] <= t:
            return j
        j = (j - 1) % H
    return -1


@_jit
def _value(seg_t, seg_y, seg_h, lags, j, i, t, model) -> float:
    h = seg_h[j, i]
    return h + (seg_y[model, j, i] - h) * _decay(t - seg_t[j], lags[model])


@_jit
def _window(seg_t, seg_y, seg_h, head, count, lags, window_s, i, now, out) -> bool:
    """HealthMonitor._window for thruster i into out = (mean τ, mean τ_min, lo, hi); False for None."""
    H = seg_t.shape[0]
    j = _segment_at(seg_t, head, count, now)
    if j < 0:
        return False
    start = now - window_s
    lo, hi = math.inf, -math.inf
    area0, area1 = 0.0, 0.0
    end = now
    for _ in range(count):
        t_j = seg_t[j]
        a = _pmax(t_j, start)
        h = seg_h[j, i]
        for model in range(2):
            y_end = _value(seg_t, seg_y, seg_h, lags, j, i, end, model)
            lo, hi = _pmin(lo, y_end), _pmax(hi, y_end)
            if end > a:
                y_a = _value(seg_t, seg_y, seg_h, lags, j, i, a, model)
                lo, hi = _pmin(lo, y_a), _pmax(hi, y_a)
                inc = h * (end - a)
                tc = lags[model]
                if model == 0:
                    area0 += inc
                else:
                    area1 += inc
                if tc > 0:
                    y0 = seg_y[model, j, i]
                    inc = (y0 - h) * tc * (math.exp(-(a - t_j) / tc) - math.exp(-(end - t_j) / tc))
                    if model == 0:
                        area0 += inc
                    else:
                        area1 += inc
        end = a
        if t_j <= start:
            break
        j = (j - 1) % H
    span = now - end
    if span <= 0:
        j = _segment_at(seg_t, head, count, now)
        out[0] = _value(seg_t, seg_y, seg_h, lags, j, i, now, 0)
        out[1] = _value(seg_t, seg_y, seg_h, lags, j, i, now, 1)
    else:
        out[0] = area0 / span
        out[1] = area1 / span
    out[2] = lo
    out[3] = hi
    return True


@_jit
def _extend(since, last, count, i, now, duration_s, gap_s, min_evidence) -> bool:
    """_EvidenceRun.extend."""
    if math.isnan(since[i]) or now - last[i] > gap_s:
        since[i] = now
        count[i] = 0
    last[i] = now
    count[i] += 1
    return now - since[i] >= duration_s and count[i] >= min_evidence


@_jit
def _step(estimate, step, floor) -> float:
    """HealthMonitor._step (Python's round: half to even, as np.rint)."""
    stepped = np.rint(estimate / step) * step
    return _pmin(_pmax(stepped, floor), 1.0)


@_jit
def status_round(
    delivered,  # (n,) N, the bank's delivered thrust, faults applied
    esc,  # (rpm_k forward, rpm_k reverse, T_max forward, T_max reverse, idle A, I_max A)
    now,
    seg_t,
    seg_y,
    seg_h,
    head,
    count,
    lags,
    cfg,  # DetectorConfig/ThrusterCurve figures, in `status_config`'s order
    min_evidence,
    last_heard,
    last_status,
    ratio_out,
    estimate,
    published,
    under,
    def_since,
    def_last,
    def_count,
    good_since,
    good_last,
    good_count,
    judged,
    deficits,
    first_flagged,  # NaN until flagged (HealthMonitor.first_flagged_at's None)
) -> None:
    """One Status per thruster at `now` (ThrusterBank.telemetry → EscStatus → HealthMonitor.on_status)."""
    (
        window_s,
        command_timeout_s,
        rho,
        threshold,
        r_min,
        steady_tol,
        eff_time_s,
        trip_s,
        clear_s,
        gap_s,
        eff_step,
        min_eff,
        hysteresis,
        rpm_full,
        rpm_exponent,
        cur_idle,
        cur_full,
        cur_exponent,
    ) = cfg
    rpm_kf, rpm_kr, t_fwd, t_rev, idle_A, max_A = esc
    fresh = now - seg_t[head] <= command_timeout_s
    w = np.empty(4)
    for i in range(delivered.shape[0]):
        # the ESC's readings (ThrusterBank.telemetry) as the Status carries them
        thrust = delivered[i]
        forward = thrust >= 0.0
        share = _pmin(abs(thrust) / (t_fwd if forward else t_rev), 1.0)
        rpm_f = (rpm_kf if forward else rpm_kr) * math.sqrt(abs(thrust))
        rpm = np.rint(rpm_f if forward else -rpm_f)
        current = idle_A + max_A * share**1.5
        # HealthMonitor.on_status
        since_last = now - last_status[i]
        last_heard[i] = now
        last_status[i] = now
        evidence = 0  # 0 none, 1 deficit, 2 good (Evidence)
        if fresh and _window(seg_t, seg_y, seg_h, head, count, lags, window_s, i, now, w):
            mean, mean_fast, lo, hi = w[0], w[1], w[2], w[3]
            if lo * hi <= 0.0:
                ratio_out[i] = math.nan
            else:
                direction = 1.0 if lo > 0.0 else -1.0
                scale = 1.0 if lo > 0.0 else 1.0 / rho
                s_mean = abs(mean) * scale
                s_lo = _pmin(abs(lo), abs(hi)) * scale
                s_hi = _pmax(abs(lo), abs(hi)) * scale
                if s_lo < threshold:
                    ratio_out[i] = math.nan
                else:
                    judged[i] += 1
                    s_rpm = 0.0 if rpm * direction < 0 else (abs(rpm) / rpm_full) ** (1.0 / rpm_exponent)
                    s_cur = (_pmax(current - cur_idle, 0.0) / cur_full) ** (1.0 / cur_exponent)
                    m = _pmax(s_rpm, s_cur)
                    ratio = m / s_mean
                    ratio_out[i] = ratio
                    if abs(mean_fast - mean) <= steady_tol * abs(mean):
                        alpha = 1.0 - math.exp(-_pmax(since_last, 0.0) / eff_time_s)
                        estimate[i] += alpha * (_pmin(ratio, 1.0) - estimate[i])
                    if m < r_min * s_lo:
                        evidence = 1
                    elif m >= r_min * s_hi:
                        evidence = 2
        else:
            ratio_out[i] = math.nan
        if evidence == 1:
            deficits[i] += 1
            good_since[i] = math.nan
            if _extend(def_since, def_last, def_count, i, now, trip_s, gap_s, min_evidence) and not under[i]:
                under[i] = True
                published[i] = _step(estimate[i], eff_step, min_eff)
                if math.isnan(first_flagged[i]):
                    first_flagged[i] = now
        elif evidence == 2:
            def_since[i] = math.nan
            if under[i] and _extend(good_since, good_last, good_count, i, now, clear_s, gap_s, min_evidence):
                under[i] = False
                good_since[i] = math.nan
        if under[i] and abs(estimate[i] - published[i]) >= hysteresis * eff_step:
            published[i] = _step(estimate[i], eff_step, min_eff)


def warm() -> None:
    """Compile (or load from the cache) `status_round` for the types FaultWatch passes."""
    from sil_plant.fleet.detect import FaultWatch
    from sil_plant.world.thrusters import ThrusterSpec

    watch = FaultWatch(ThrusterSpec(), 0.05, [None], [0])
    watch.tick(0.0, np.zeros((1, 8)), np.zeros((8, 1)), 1e-9)
