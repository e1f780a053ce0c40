"""The ESC health monitor's judgement of one ESC Status, compiled (numba, `cache=True`): the one
statement of `HealthMonitor.on_status` (thruster_bus/health.py's module docstring: the expected
thrust over the sample window, the delivered share from rpm and current, the deficit and good
evidence runs, the effectiveness estimate ê and its published steps). The monitor calls it for each
Status it hears; the fleet's batched detection (sil_plant/fleet/health_compiled.status_round) calls
it for every thruster of a batch on the same state arrays. Compiled once per machine and cached
beside this file (`warm()`, the Makefile's $(WARM)).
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
def decay(dt: float, tc: float) -> float:
    """e^(−dt/τ) of a first-order lag τ (0 for an instantaneous one)."""
    return math.exp(-dt / tc) if tc > 0 else 0.0


@_jit
def segment_at(seg_t, head, count, t) -> int:
    """The ring row of the command segments whose segment holds time t (the latest starting at or
    before t), −1 if none does."""
    H = seg_t.shape[0]
    j = head
    for _ in range(count):
        if seg_t[j] <= t:
            return j
        j = (j - 1) % H
    return -1


@_jit
def expected_thrust(seg_t, seg_y, seg_h, lags, j, i, t, model) -> float:
    """y_i(t) of lag model `model` (0: τ, 1: τ_min) in segment j: y* + (y(t_j) − y*) e^{−(t − t_j)/τ}."""
    h = seg_h[j, i]
    return h + (seg_y[model, j, i] - h) * decay(t - seg_t[j], lags[model])


@_jit
def window(seg_t, seg_y, seg_h, head, count, lags, window_s, i, now, out) -> bool:
    """Over [now − window_s, now] (the history's part of it), into out: the mean y_i of each lag
    model (τ, τ_min) and the lowest and highest y_i of either; False before any command. A
    segment's y is monotone, so its extremes are at its ends; its integral over
    [t_j + a, t_j + b] is h (b − a) + (y_j − h) τ (e^{−a/τ} − e^{−b/τ})."""
    H = seg_t.shape[0]
    j = segment_at(seg_t, head, count, now)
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
            y_end = expected_thrust(seg_t, seg_y, seg_h, lags, j, i, end, model)
            lo, hi = _pmin(lo, y_end), _pmax(hi, y_end)
            if end > a:
                y_a = expected_thrust(seg_t, seg_y, seg_h, lags, j, i, a, model)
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
        j = segment_at(seg_t, head, count, now)
        out[0] = expected_thrust(seg_t, seg_y, seg_h, lags, j, i, now, 0)
        out[1] = expected_thrust(seg_t, seg_y, seg_h, lags, j, i, now, 1)
    else:
        out[0] = area0 / span
        out[1] = area1 / span
    out[2] = lo
    out[3] = hi
    return True


@_jit
def _extend(since, last, count, i, now, duration_s, gap_s, min_evidence) -> bool:
    """One more Status in thruster i's evidence run (a new run if it had none, or its last Status is
    older than gap_s); True once it has lasted duration_s with min_evidence Status."""
    if math.isnan(since[i]) or now - last[i] > gap_s:
        since[i] = now
        count[i] = 0
    last[i] = now
    count[i] += 1
    return now - since[i] >= duration_s and count[i] >= min_evidence


@_jit
def _step(estimate, step, floor) -> float:
    """ê to the nearest effectiveness step, within [floor, 1] (round half to even, as Python's round)."""
    stepped = np.rint(estimate / step) * step
    return _pmin(_pmax(stepped, floor), 1.0)


@_jit
def judge_status(i, rpm, current, now, head, count, state, cfg, w) -> None:
    """`HealthMonitor.on_status` for thruster i's Status (rpm, current) heard at `now` (module
    docstring), on the monitor's own arrays: state = `HealthMonitor.kernel_state` (the command
    segments its `on_command` keeps, with the ring's head and count; what it has heard; ê and the
    published steps; the two evidence runs; the counters), cfg = `HealthMonitor.kernel_config`.
    w: a (4,) scratch."""
    (
        seg_t,
        seg_y,
        seg_h,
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
        first_flagged,
    ) = state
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
        lag_slow,
        lag_fast,
        min_evidence,
    ) = cfg
    lags = (lag_slow, lag_fast)
    fresh = now - seg_t[head] <= command_timeout_s
    since_last = now - last_status[i]
    last_heard[i] = now
    last_status[i] = now
    evidence = 0  # 0 none (not judged, or between the lines), 1 deficit, 2 good
    if fresh and window(seg_t, seg_y, seg_h, head, count, lags, window_s, i, now, w):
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
    """Compile (or load from the cache) `judge_status` for the types the monitor passes."""
    from thruster_bus.health import HealthMonitor
    from thruster_bus.messages import EscStatus

    m = HealthMonitor(8, 0.0)
    m.on_command(np.zeros(8), 0.0)
    m.on_status(EscStatus(0, 0.0, 0.0, 0.0, 0, 0, 0), 0.01)
