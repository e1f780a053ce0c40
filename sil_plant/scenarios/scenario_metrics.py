"""The metrics a scenario's `[[expect]]` can name: one table, name → (function, unit, source, doc).

`METRICS` is the registry `obfn-sil run` measures through and the scenario loader checks against
(`sil_plant.scenarios.scenario_file`): which keys apply to a metric (dof, text, thruster, mode), whether it
is judged from the declared funnel's engagement, and where its data comes from:
- tlog: the FUNNEL stream (the error the vehicle reported, 10 Hz) through `ground_tools.tlog`;
  its bounds are the vehicle's own, moved at every re-arm, and judge nothing;
- truth: the plant's ground-truth record of every frame, against the reference (and for
  ESTIMATE_ERROR the estimate) the autopilot logged, frame by frame;
- log: the autopilot's log alone (the allocator's health weights; the funnel's re-arms);
- link: HEARTBEAT modes and STATUSTEXTs as the ground station received them, on the vehicle clock.

A metric function takes the expectation, the flight's records (`Flight`) and the window [lo, hi]
in vehicle time, and returns (value, shown): NaN with the reason when there is nothing to measure.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING, Protocol

import numpy as np

from ground_tools.yardstick import N_DOF, DeclaredFunnel, Verdict, judge, wrap_angles
from obfn_protocol.modes import FlightMode

if TYPE_CHECKING:
    from ground_tools.tlog import TlogRun
    from sil_plant.scenarios.scenario_file import Expectation


class Metric(Enum):
    """The names a scenario file may give `metric`; each has one entry in METRICS."""

    MAX_ERROR = "max_error"
    TRUE_FUNNEL_VIOLATIONS = "true_funnel_violations"
    REARMS = "rearms"
    TRUE_ERROR = "true_error"
    TRUE_DRIFT = "true_drift"
    TRUE_DEPTH_END = "true_depth_end"
    MODE = "mode"
    STATUSTEXT = "statustext"
    TEXT_DELAY = "text_delay"
    THRUSTER_DROPPED = "thruster_dropped"
    THRUSTER_FLAGGED = "thruster_flagged"
    ESTIMATE_ERROR = "estimate_error"

    @property
    def source(self) -> str:
        return METRICS[self].source

    @property
    def spec(self) -> MetricDef:
        return METRICS[self]


class LinkRecord(Protocol):
    """What the link metrics read of the ground station's watch (scenario_runner.LinkWatch)."""

    texts: list[tuple[float, str]]

    def mode_at(self, t: float) -> tuple[bool, int] | None: ...


@dataclass(frozen=True)
class Flight:
    """One vehicle's records of a flown scenario, on the vehicle's clock."""

    tlog: TlogRun | str  # the tlog's run, or why it has none
    truth: np.ndarray  # the plant's truth record
    log: np.ndarray  # the autopilot's log
    watch: LinkRecord
    t0: float = 0.0  # the mission start
    funnel: DeclaredFunnel | None = None  # the declared funnel (None: the paper's, at t0)


MetricFn = Callable[["Expectation", Flight, float, float], tuple[float, str]]


@dataclass(frozen=True)
class MetricDef:
    fn: MetricFn
    unit: str
    source: str  # tlog, truth, log or link
    doc: str
    dofs: bool = False  # `dof` applies
    funnel: bool = False  # judged from the declared engagement to the window's end (no from_s)
    counted: bool = False  # no bound given: at least once (statustext) / is the mode (mode)
    text: bool = False  # needs `text`
    thruster: bool = False  # needs `thruster` (1..8)
    mode: bool = False  # needs `mode`, takes no bound


# -- helpers the metrics and the runner share ------------------------------------------------------
def frame_keys(t: np.ndarray) -> np.ndarray:
    """Frame times as integer µs, to join the plant's and the autopilot's records frame by frame."""
    return np.round(np.asarray(t) * 1e6).astype(np.int64)


def wrap_dofs(e: np.ndarray, dofs: tuple[int, ...]) -> np.ndarray:
    """The columns of e that are angles (DOFs 3..5 of `dofs`) wrapped to (−π, π], in place."""
    for j, d in enumerate(dofs):
        if d >= 3:
            e[:, j] = np.angle(np.exp(1j * e[:, j]))
    return e


def rearm_times(log: np.ndarray, dofs: tuple[int, ...] = tuple(range(N_DOF))) -> np.ndarray:
    """Vehicle times of the funnel's re-arms in the autopilot's log, one per DOF re-armed.

    A log with the per-DOF `rearms` column (DOF re-arms since arming: edge events and new-leg
    re-arms, counted by the vehicle) gives each increment of the DOFs in `dofs`. An older log has
    only `funnel_events`, PPATC's cumulative edge-event count since the controller's last reset
    (all DOFs together, so `dofs` cannot select): each increment, and a reset of the whole funnel at
    a new mission leg (the `leg` column changes in a row where the half-width grows and no event was
    counted: one per DOF whose funnel grew). A controller engagement (arming, a mode change: the row
    after the one that logged the new state) resets the funnel too, but is no re-arm: it is where the
    ground station (or a failsafe) asked for a new start. Only armed rows are read; a controller
    without a funnel (ATC, PID) logs no re-arm.
    """
    if not log.size:
        return np.zeros(0)
    rows = log[log["armed"] == 1]
    if rows.size < 2:
        return np.zeros(0)
    t = rows["t"]
    gap = np.concatenate(([True], np.diff(t) > 1.5 * np.median(np.diff(t))))  # a disarmed stretch between
    if "rearms" in (log.dtype.names or ()):
        count = rows["rearms"][:, list(dofs)].astype(np.int64)
        d = np.diff(count, axis=0)
        inc = np.where((d >= 0) & ~gap[1:, None], d, count[1:])  # re-armed: counted from 0 again
        return np.repeat(t[1:], inc.sum(axis=1))
    ev, leg = rows["funnel_events"].astype(np.int64), rows["leg"]
    width = rows["upper"] - rows["lower"]
    state = rows["mode"].astype(np.int64)
    changed = np.concatenate(([True], state[1:] != state[:-1])) | gap
    engaged = changed | np.concatenate(([True], changed[:-1]))  # the new state's row and the next
    d = np.diff(ev)
    inc = np.where(d >= 0, d, ev[1:])  # a reset zeroes the count: what it counts since is new
    grew = (np.diff(width, axis=0) > 1e-9 * np.abs(width[:-1])).sum(axis=1)
    new_leg = (leg[1:] != leg[:-1]) & (inc == 0)
    n = np.where(engaged[1:], 0, inc + np.where(new_leg, grew, 0))
    return np.repeat(t[1:], np.maximum(n, 0))


def true_error_series(
    truth: np.ndarray, log: np.ndarray, lo: float, hi: float
) -> tuple[np.ndarray, np.ndarray]:
    """(t, e): the true error η − η_d (N, 6), angles wrapped, at the truth's instants in [lo, hi]
    where the autopilot was armed, against the reference it flew (its log; the same frames in
    lockstep, interpolated in real time: the truth is on the vehicle's clock, on_vehicle_clock)."""
    armed = log[log["armed"] == 1] if log.size else log
    w = (truth["t"] >= lo) & (truth["t"] <= hi)
    if armed.size:
        w &= (truth["t"] >= armed["t"][0]) & (truth["t"] <= armed["t"][-1])
    else:
        w[:] = False
    t = truth["t"][w]
    if not t.size:
        return t, np.zeros((0, N_DOF))
    eta_d = np.column_stack([np.interp(t, armed["t"], armed["eta_d"][:, d]) for d in range(N_DOF)])
    return t, wrap_angles(truth["eta"][w] - eta_d)


def judge_flight(
    truth: np.ndarray,
    log: np.ndarray,
    t0: float,
    funnel: DeclaredFunnel,
    hi_s: float,
    dofs: tuple[int, ...] = tuple(range(N_DOF)),
) -> Verdict:
    """The yardstick on mission time (s after t0): the true error from the declared engagement to
    hi_s against `funnel` (engaged_at_s after t0), the re-arms counted; DOFs not in `dofs` are
    not judged (their error taken as 0, inside any funnel), nor their re-arms where the log says
    which DOF re-armed (`rearm_times`)."""
    t, e = true_error_series(truth, log, t0 + funnel.engaged_at_s, t0 + hi_s)
    if len(dofs) < N_DOF:
        e = e.copy()
        e[:, [d for d in range(N_DOF) if d not in dofs]] = 0.0
    rearms = rearm_times(log, dofs) - t0
    return judge(t - t0, e, funnel, rearms[rearms <= hi_s + 1e-9])


def describe_verdict(v: Verdict) -> str:
    first = f", first at {v.first_violation_s:.3f} s" if v.first_violation_s is not None else ""
    peak = max(v.max_true_error_after_convergence)
    after = f"; max |e| after conv. {peak:.3g}" if math.isfinite(peak) else ""
    tie = (
        f"; tied start, judged on its better branch in DOF {', '.join(str(d + 1) for d in v.tie_dofs)}"
        if v.tie_dofs
        else ""
    )
    return f"{v.violations} ({v.outside} outside of {v.samples}x6, {v.rearms} re-arms{first}{after}{tie})"


def _declared(f: Flight) -> DeclaredFunnel:
    from sil_plant.scenarios.scenario_file import DEFAULT_FUNNEL

    return f.funnel if f.funnel is not None else DEFAULT_FUNNEL


# -- the metrics ------------------------------------------------------------------------------------
def _true_funnel_violations(x: Expectation, f: Flight, lo: float, hi: float) -> tuple[float, str]:
    v = judge_flight(f.truth, f.log, f.t0, _declared(f), hi - f.t0, x.dofs)
    if not v.samples:
        return math.nan, "no truth samples while armed in the window"
    return float(v.violations), describe_verdict(v)


def _rearms(x: Expectation, f: Flight, lo: float, hi: float) -> tuple[float, str]:
    r = rearm_times(f.log, x.dofs)
    r = r[(r >= f.t0 + _declared(f).engaged_at_s) & (r <= hi)]
    first = f", first at {r[0] - f.t0:.3f} s" if r.size else ""
    return float(r.size), f"{r.size}{first}"


def _max_error(x: Expectation, f: Flight, lo: float, hi: float) -> tuple[float, str]:
    if isinstance(f.tlog, str):
        return math.nan, "no funnel in the tlog"
    rec = f.tlog.record
    w = (rec.t >= lo) & (rec.t <= hi)
    if not w.any():
        return math.nan, "no FUNNEL samples in the window"
    v = float(np.abs(rec.error[w][:, x.dofs]).max())
    return v, f"{v:.4g}"


def _thruster_time(x: Expectation, f: Flight, lo: float, hi: float, dropped: bool) -> tuple[float, str]:
    log = f.log
    w = (log["t"] >= lo) & (log["t"] <= hi) if log.size else np.zeros(0, bool)
    k = x.thruster - 1  # dropped: health weight 0 and the allocator's command exactly 0 (its column out)
    weight = log["weights"][w][:, k]
    if dropped:
        hit = np.flatnonzero((weight == 0.0) & (log["commands"][w][:, k] == 0.0))
    else:
        hit = np.flatnonzero(weight < 1.0)
    if not hit.size:
        what = "never dropped" if dropped else "never flagged"
        return math.nan, what if w.any() else "the autopilot's log does not cover the window"
    v = float(log["t"][w][hit[0]] - lo)
    return v, f"{v:.3f} s"


def _thruster_dropped(x: Expectation, f: Flight, lo: float, hi: float) -> tuple[float, str]:
    return _thruster_time(x, f, lo, hi, dropped=True)


def _thruster_flagged(x: Expectation, f: Flight, lo: float, hi: float) -> tuple[float, str]:
    return _thruster_time(x, f, lo, hi, dropped=False)


def _estimate_error(x: Expectation, f: Flight, lo: float, hi: float) -> tuple[float, str]:
    w = (f.truth["t"] >= lo) & (f.truth["t"] <= hi)
    tr = f.truth[w]
    common, it, il = np.intersect1d(frame_keys(tr["t"]), frame_keys(f.log["t"]), return_indices=True)
    if not common.size:
        return math.nan, "no frame in both the truth and the autopilot's log"
    e = wrap_dofs(f.log["eta"][il][:, x.dofs] - tr["eta"][it][:, x.dofs], x.dofs)
    v = float(np.abs(e).max())
    return v, f"{v:.3g}"


def _truth_window(f: Flight, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray] | None:
    w = (f.truth["t"] >= lo) & (f.truth["t"] <= hi)
    if not w.any():
        return None
    return f.truth["t"][w], f.truth["eta"][w]


def _true_drift(x: Expectation, f: Flight, lo: float, hi: float) -> tuple[float, str]:
    tw = _truth_window(f, lo, hi)
    if tw is None:
        return math.nan, "no truth samples in the window"
    eta = tw[1]
    v = float(np.linalg.norm(eta[:, :3] - eta[0, :3], axis=1).max())
    return v, f"{v:.4g}"


def _true_depth_end(x: Expectation, f: Flight, lo: float, hi: float) -> tuple[float, str]:
    tw = _truth_window(f, lo, hi)
    if tw is None:
        return math.nan, "no truth samples in the window"
    v = float(tw[1][-1, 2])
    return v, f"{v:.4g}"


def _true_error(x: Expectation, f: Flight, lo: float, hi: float) -> tuple[float, str]:
    tw = _truth_window(f, lo, hi)
    if tw is None:
        return math.nan, "no truth samples in the window"
    t, eta = tw
    log = f.log
    # η_d at the truth's instants: the same frames in lockstep (exact), interpolated in real
    # time (the truth on the vehicle's clock, on_vehicle_clock)
    inside = (t >= log["t"][0]) & (t <= log["t"][-1]) if log.size else np.zeros(t.shape, bool)
    if not inside.any():
        return math.nan, "the autopilot's log does not cover the window"
    eta_d = np.column_stack([np.interp(t[inside], log["t"], log["eta_d"][:, d]) for d in x.dofs])
    v = float(np.abs(wrap_dofs(eta[inside][:, x.dofs] - eta_d, x.dofs)).max())
    return v, f"{v:.4g}"


def _mode(x: Expectation, f: Flight, lo: float, hi: float) -> tuple[float, str]:
    state = f.watch.mode_at(hi)
    if state is None:
        return math.nan, "no HEARTBEAT"
    armed, mode = state
    name = FlightMode(mode).name if mode in FlightMode._value2member_map_ else str(mode)
    return float(armed and mode == x.mode), f"{name}{'' if armed else ' (disarmed)'}"


def _text_hits(x: Expectation, f: Flight, lo: float, hi: float) -> list[float]:
    return [t for t, text in f.watch.texts if lo <= t <= hi and x.text in text]


def _statustext(x: Expectation, f: Flight, lo: float, hi: float) -> tuple[float, str]:
    hits = _text_hits(x, f, lo, hi)
    return float(len(hits)), f"{len(hits)} × {x.text!r}"


def _text_delay(x: Expectation, f: Flight, lo: float, hi: float) -> tuple[float, str]:
    hits = _text_hits(x, f, lo, hi)
    if not hits:
        return math.nan, f"no {x.text!r}"
    return hits[0] - lo, f"{hits[0] - lo:.2f} s"


ERROR_UNIT = "m or rad"  # per DOF: surge, sway, heave in m; roll, pitch, yaw in rad

METRICS: dict[Metric, MetricDef] = {
    Metric.MAX_ERROR: MetricDef(
        _max_error,
        ERROR_UNIT,
        "tlog",
        "max |e_i| the vehicle reported (FUNNEL), over DOFs and window",
        dofs=True,
    ),
    Metric.TRUE_FUNNEL_VIOLATIONS: MetricDef(
        _true_funnel_violations,
        "count",
        "truth",
        "(sample, DOF) pairs of the true error (true pose against the reference flown, frame by "
        "frame) outside the DECLARED funnel ([funnel]), plus every re-arm after its engagement "
        "(ground_tools.yardstick.judge); from the engagement to the window's end; dof: the DOFs "
        "judged (default all six; re-arms count whatever dof says)",
        dofs=True,
        funnel=True,
    ),
    Metric.REARMS: MetricDef(
        _rearms,
        "count",
        "log",
        "the vehicle's funnel re-arms after the declared engagement (the log's per-DOF rearms "
        "column, or in an older log its funnel_events and whole-funnel resets at a new leg: "
        "rearm_times); dof selects where the log says which",
        dofs=True,
        funnel=True,
    ),
    Metric.TRUE_ERROR: MetricDef(
        _true_error,
        ERROR_UNIT,
        "truth",
        "max |η_i − η_d,i|, true pose against the reference flown",
        dofs=True,
    ),
    Metric.TRUE_DRIFT: MetricDef(
        _true_drift, "m", "truth", "max distance of the true position from where it was at from_s"
    ),
    Metric.TRUE_DEPTH_END: MetricDef(_true_depth_end, "m", "truth", "true z (m, down) at the window's end"),
    Metric.MODE: MetricDef(
        _mode,
        "1 if so",
        "link",
        "the mode the HEARTBEAT reports at the window's end (1: armed and in `mode`)",
        counted=True,
        mode=True,
    ),
    Metric.STATUSTEXT: MetricDef(
        _statustext,
        "count",
        "link",
        "STATUSTEXTs containing `text` within the window",
        counted=True,
        text=True,
    ),
    Metric.TEXT_DELAY: MetricDef(
        _text_delay,
        "s",
        "link",
        "s from from_s to the first STATUSTEXT containing `text` (a detection time)",
        text=True,
    ),
    Metric.THRUSTER_DROPPED: MetricDef(
        _thruster_dropped,
        "s",
        "log",
        "s from from_s until `thruster` is out of the allocation (its health weight 0 and its command exactly 0)",
        thruster=True,
    ),
    Metric.THRUSTER_FLAGGED: MetricDef(
        _thruster_flagged,
        "s",
        "log",
        "s from from_s until `thruster`'s health weight first drops below 1 (the ESC health flagged it)",
        thruster=True,
    ),
    Metric.ESTIMATE_ERROR: MetricDef(
        _estimate_error,
        ERROR_UNIT,
        "truth",
        "max |η̂_i − η_i| of the autopilot's estimate against the truth, frame by frame",
        dofs=True,
    ),
}
assert set(METRICS) == set(Metric), "every metric name has one entry in METRICS"


def measure_flight(x: Expectation, f: Flight, lo: float, hi: float) -> tuple[float, str]:
    """The expectation's value over vehicle times [lo, hi] (NaN with the reason when it has none),
    by its metric's function in METRICS."""
    return METRICS[x.metric].fn(x, f, lo, hi)


def describe_metrics() -> str:
    """The registry as text (name, unit, source, doc), for `obfn-sil run --metrics`."""
    return "\n".join(f"{m.value} [{d.unit}; {d.source}]: {d.doc}" for m, d in METRICS.items())
