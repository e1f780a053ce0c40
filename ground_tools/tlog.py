"""A tlog → `RunRecord`: what `plot` and `report` read, through pymavlink's own tlog reader.

What the vehicle streams (autopilot/mavlink/README.md) and where it goes:
- FUNNEL (the OBFN dialect's message 50500): one sample per message; t = time_usec (vehicle
  time), `error` e = η − η_d, `lower` and `upper` the funnel's bounds. Samples before the funnel
  is engaged (bounds not lower < upper, e.g. disarmed) are left out. `rearms`, the re-arms per DOF
  since arming (cumulative; edge events and new-leg re-arms), and `rho_inf`, the ρ∞ it flies per
  DOF: `TlogRun.rearms` and `TlogRun.rho_inf_flown` at the record's samples. The log is read with
  the OBFN dialect (`obfn_protocol.mavconn`).
- A controller without a funnel (ATC, PID) streams its error with bounds of zero (or NaN): when
  no sample has an engaged funnel, the run starts at the first sample with a nonzero error (the
  loop's error is exactly 0 until the controller first runs) and the funnel is the one PPATC
  would have engaged there (`obfn_protocol.funnel.engaged_bounds`, as PPATC engages: ρ0 and
  branch from that error; ρ∞, k, δ from the
  log's PARAM_VALUEs PPA_RHO_INF, PPA_RHO_K, PPA_DELTA, else the `FunnelSpec` defaults), as the
  campaign judges every controller by the same funnel. `TlogRun.funnel_source` says which.
- LOCAL_POSITION_NED and ATTITUDE → η, interpolated linearly to the FUNNEL times (angles
  unwrapped first) and rounded to float32 as the wire carries it; η_d = η − e, so
  `RunRecord.error` is the error the vehicle reported, exactly. FUNNEL samples before the first
  or after the last pose sample (up to one pose period at either end of a log) get the line
  through the two nearest pose samples, not the end pose held.
- SERVO_OUTPUT_RAW → thruster commands (1500 + 400 u µs), held from the last message.
- Fault onsets: a COMMAND_LONG MAV_CMD_INJECT_FAILURE that the log shows being sent, answered
  COMMAND_ACK ACCEPTED; its onset is the vehicle time of the last FUNNEL before that ACK (the
  vehicle sends one just before it, stamped when the ESC confirmed: autopilot/mavlink/README.md,
  "Commands"; a vehicle that does not is up to one FUNNEL period early), its thruster param3
  (0: all eight). Clearing (FAILURE_TYPE_OK) is not an onset. A FUNNEL repeating the time of
  the one before it is read once.
- ρ∞: PARAM_VALUE PPA_RHO_INF when the log has it and the funnel agrees with it (its narrowest
  half-width within [ρ∞, 1.1 ρ∞]); otherwise the narrowest half-width the funnel reached. For the
  drawn funnel: its own ρ∞ (the parameter, or the default when the log lacks it).
  t_converged: the first sample where every DOF's half-width is within 10 % of ρ∞ (as the campaign
  defines it, `sil_plant.experiments.campaign.convergence_time`).
Delivered thrust and τ are not telemetry: NaN in the record, "n/a" in the report.

The file is scanned once for frame counts (so every array is allocated once), then decoded.
"""

from __future__ import annotations

import math
import os
from collections import Counter
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from ground_tools.connection import FileFormatError
from ground_tools.run_record import RunRecord
from ground_tools.watch import funnel_arrays, funnel_rearms, is_funnel
from obfn_protocol import params as P
from obfn_protocol.dialect import obfn as mavlink
from obfn_protocol.funnel import FunnelSpec, engaged_bounds
from obfn_protocol.mavconn import open_connection
from obfn_protocol.thrusters import N_THRUSTERS, pwm_to_command

N_DOF = 6
CONVERGED_WITHIN = 0.1  # ρ within 10 % of ρ∞
F32_TOLERANCE = 1e-6
RHO_INF_PARAM = P.PPA_RHO_INF.name
LOGGED_PARAMS = (P.PPA_RHO_INF.name, P.PPA_RHO_K.name, P.PPA_DELTA.name)  # `record` asks for these
MIN_DELTA = 1e-3  # δ = 0 has no funnel (Remark 3): the vehicle flies max(PPA_DELTA, 1e-3) too (autopilot.cli)
_STAMP = 8


class RhoInfSource(StrEnum):
    PARAMETER = f"parameter {RHO_INF_PARAM}"
    NARROWEST = "narrowest funnel"
    DEFAULT = "FunnelSpec default"


class FunnelSource(StrEnum):
    STREAMED = "streamed by the vehicle"
    DRAWN = "drawn around the error (the controller streams none): PPATC's, engaged at the first sample"


@dataclass(frozen=True)
class TlogRun:
    record: RunRecord
    converged: bool  # the funnel came within 10 % of ρ∞ during the log
    rho_inf_source: RhoInfSource
    has_pose: bool  # LOCAL_POSITION_NED and ATTITUDE were in the log
    vehicle_system: int
    messages: dict[str, int]  # frames per message type in the file
    funnel_source: FunnelSource = FunnelSource.STREAMED
    params: dict[str, float] = field(default_factory=dict)  # the last PARAM_VALUE of each of LOGGED_PARAMS
    rearms: np.ndarray | None = None  # (n, 6) re-arms since arming per DOF, cumulative; None: not in the log
    rho_inf_flown: np.ndarray | None = None  # (n, 6) the ρ∞ the vehicle flew per DOF; None: not in the log

    @property
    def rearms_total(self) -> int | None:
        """Re-arms (DOF events) since arming at the end of the log, or None when not logged."""
        return None if self.rearms is None or not len(self.rearms) else int(self.rearms[-1].sum())


def count_frames(data: bytes) -> Counter[int]:
    """Message ids of the frames in a tlog (8-byte stamp, then a MAVLink 1 or 2 frame), by walking
    the headers without decoding; a byte that is not a frame start is skipped."""
    counts: Counter[int] = Counter()
    i, n = 0, len(data)
    while i + _STAMP < n:
        j = i + _STAMP
        marker = data[j]
        if marker == mavlink.PROTOCOL_MARKER_V2 and j + 10 <= n:
            length, incompat = data[j + 1], data[j + 2]
            msg_id = data[j + 7] | (data[j + 8] << 8) | (data[j + 9] << 16)
            size = 10 + length + 2 + (13 if incompat & mavlink.MAVLINK_IFLAG_SIGNED else 0)
        elif marker == mavlink.PROTOCOL_MARKER_V1 and j + 6 <= n:
            length, msg_id, size = data[j + 1], data[j + 5], 6 + data[j + 1] + 2
        else:
            i += 1
            continue
        counts[msg_id] += 1
        i = j + size
    return counts


class _Series:
    """Preallocated columns filled in place."""

    def __init__(self, capacity: int, width: int) -> None:
        self.t = np.full(capacity, np.nan)
        self.v = np.full((capacity, width), np.nan)
        self.n = 0

    def add(self, t: float, values) -> None:
        if self.n < self.t.shape[0]:
            self.t[self.n] = t
            self.v[self.n] = values
            self.n += 1

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return self.t[: self.n], self.v[: self.n]


def _unwrap_u32_us(t: np.ndarray) -> np.ndarray:
    """SERVO_OUTPUT_RAW.time_usec is 32 bits: undo its wrap every 4295 s."""
    if t.size < 2:
        return t
    jumps = np.concatenate(([0.0], np.cumsum(np.diff(t) < -(2.0**31) * 1e-6)))
    return t + jumps * 2.0**32 * 1e-6


def _interp_extended(t: np.ndarray, tp: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Piecewise-linear through (tp, v); beyond either end, the line through the two end samples
    (np.interp alone would hold the end value)."""
    out = np.interp(t, tp, v)
    if tp.size < 2:
        return out
    for outside, (i, j) in ((t < tp[0], (0, 1)), (t > tp[-1], (-1, -2))):
        span = tp[i] - tp[j]
        if outside.any() and span != 0.0:
            out[outside] = v[i] + (t[outside] - tp[i]) * (v[i] - v[j]) / span
    return out


def _drawn_funnel(
    t: np.ndarray, e: np.ndarray, params: dict[str, float]
) -> tuple[np.ndarray, np.ndarray, FunnelSpec]:
    """(lower, upper, spec): the funnel PPATC would have engaged at t[0] from e[0] (eqs. 5, 6)."""
    default = FunnelSpec()
    try:
        spec = FunnelSpec(
            rho_inf=params.get(P.PPA_RHO_INF.name, default.rho_inf[0]),
            k=params.get(P.PPA_RHO_K.name, default.k[0]),
            delta=max(params.get(P.PPA_DELTA.name, default.delta[0]), MIN_DELTA),
        )
    except ValueError as exc:
        raise FileFormatError(f"the log's funnel parameters {params} give no funnel: {exc}") from None
    lower, upper = engaged_bounds(spec, t - t[0], e[0])
    return lower, upper, spec


def read_tlog(path: Path, label: str | None = None) -> TlogRun:
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FileFormatError(f"{path}: cannot read: {exc.strerror or exc}") from None
    counts = count_frames(data)
    M = mavlink
    funnel = _Series(counts[M.MAVLINK_MSG_ID_FUNNEL], 5 * N_DOF)  # e, lower, upper, re-arms, ρ∞
    position = _Series(counts[M.MAVLINK_MSG_ID_LOCAL_POSITION_NED], 3)
    attitude = _Series(counts[M.MAVLINK_MSG_ID_ATTITUDE], 3)
    servo = _Series(counts[M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW], N_THRUSTERS)
    onsets: list[tuple[float, int]] = []  # a handful per run
    pending: dict[int, tuple[int, int]] = {}  # sender system → (type, instance) of its INJECT_FAILURE
    params: dict[str, float] = {}
    vehicle: int | None = None
    last_t = math.nan
    log = open_connection(str(path), notimestamps=False)
    try:
        while (m := log.recv_msg()) is not None:
            kind = m.get_type()
            if kind == "BAD_DATA":
                continue
            src = m.get_srcSystem()
            if kind == "HEARTBEAT" and vehicle is None and m.type != M.MAV_TYPE_GCS:
                vehicle = src
            if kind == "COMMAND_LONG" and m.command == M.MAV_CMD_INJECT_FAILURE:
                pending[src] = (int(m.param2), int(m.param3))
                continue
            if vehicle is None or src != vehicle:
                continue
            if is_funnel(m):
                t = m.time_usec * 1e-6
                if t != last_t:  # a fault's mark may repeat the tick's scheduled sample
                    e, lo, hi = funnel_arrays(m)
                    extra = funnel_rearms(m)
                    funnel.add(t, np.concatenate((e, lo, hi, *extra)))
                last_t = t
            elif kind == "LOCAL_POSITION_NED":
                position.add(m.time_boot_ms * 1e-3, (m.x, m.y, m.z))
            elif kind == "ATTITUDE":
                attitude.add(m.time_boot_ms * 1e-3, (m.roll, m.pitch, m.yaw))
            elif kind == "SERVO_OUTPUT_RAW":
                servo.add(
                    m.time_usec * 1e-6,
                    [pwm_to_command(getattr(m, f"servo{k}_raw")) for k in range(1, N_THRUSTERS + 1)],
                )
            elif kind == "PARAM_VALUE" and (name := m.param_id.rstrip("\x00")) in LOGGED_PARAMS:
                params[name] = float(m.param_value)
            elif (
                kind == "COMMAND_ACK"
                and m.command == M.MAV_CMD_INJECT_FAILURE
                and m.result == M.MAV_RESULT_ACCEPTED
            ):
                request = pending.pop(m.target_system, None)
                if request is not None and request[0] != M.FAILURE_TYPE_OK and math.isfinite(last_t):
                    thrusters = range(N_THRUSTERS) if request[1] == 0 else (request[1] - 1,)
                    onsets += [(last_t, k) for k in thrusters]
    finally:
        log.close()
    if vehicle is None:
        raise FileFormatError(f"{path}: no vehicle HEARTBEAT in the log")
    names = {mid: (M.mavlink_map[mid].msgname if mid in M.mavlink_map else str(mid)) for mid in counts}
    messages = {names[mid]: n for mid, n in counts.items()}
    return _assemble(
        path, label or path.stem, funnel, position, attitude, servo, tuple(onsets), params, vehicle, messages
    )


def _assemble(
    path: Path,
    label: str,
    funnel: _Series,
    position: _Series,
    attitude: _Series,
    servo: _Series,
    onsets: tuple[tuple[float, int], ...],
    params: dict[str, float],
    vehicle: int,
    messages: dict[str, int],
) -> TlogRun:
    t_all, f = funnel.arrays()
    e_all, lo_all, hi_all = f[:, :N_DOF], f[:, N_DOF : 2 * N_DOF], f[:, 2 * N_DOF : 3 * N_DOF]
    rearms_all, rho_flown_all = f[:, 3 * N_DOF : 4 * N_DOF], f[:, 4 * N_DOF :]
    engaged = np.all((lo_all < hi_all) & np.isfinite(lo_all) & np.isfinite(hi_all), axis=1)
    drawn: FunnelSpec | None = None
    if engaged.any():
        t, e, lower, upper = t_all[engaged], e_all[engaged], lo_all[engaged], hi_all[engaged]
        rearms, rho_flown = rearms_all[engaged], rho_flown_all[engaged]
    else:  # no funnel streamed (ATC, PID): from the controller's first error, in PPATC's funnel
        running = np.flatnonzero(np.any(e_all != 0.0, axis=1) & np.all(np.isfinite(e_all), axis=1))
        if running.size == 0:
            raise FileFormatError(
                f"{path}: no FUNNEL sample with an engaged funnel or a tracking "
                f"error ({funnel.n} FUNNEL messages in the log)"
            )
        t, e = t_all[running[0] :], e_all[running[0] :]
        rearms, rho_flown = rearms_all[running[0] :], rho_flown_all[running[0] :]
        lower, upper, drawn = _drawn_funnel(t, e, params)
    n = t.shape[0]
    tp, xyz = position.arrays()
    ta, rpy = attitude.arrays()
    has_pose = tp.size > 0 and ta.size > 0
    eta = np.empty((n, N_DOF))
    if has_pose:
        for k in range(3):
            eta[:, k] = _interp_extended(t, tp, xyz[:, k])
            eta[:, 3 + k] = _interp_extended(t, ta, np.unwrap(rpy[:, k]))
        eta = eta.astype(np.float32).astype(float)  # the wire's precision; e is float32 too, so η − e is
        eta_d = eta - e  # exact in float64 (for |η| < 2^29 |e|) and RunRecord.error gives back e itself
    else:  # no pose in the log: the record still carries the error exactly
        eta[:] = e
        eta_d = np.zeros((n, N_DOF))
    ts, u = servo.arrays()
    commands = np.full((n, N_THRUSTERS), np.nan)
    if ts.size:
        ts = _unwrap_u32_us(ts)
        idx = np.searchsorted(ts, t, side="right") - 1
        ok = idx >= 0
        commands[ok] = u[idx[ok]]
    half = np.maximum(upper, -lower)  # ρ(t): the bounds are ρ·(−δ, 1) or ρ·(−1, δ) (eq. 6)
    narrowest = half.min(axis=0)
    rho_param = params.get(RHO_INF_PARAM, math.nan)
    if drawn is not None:
        rho_inf = np.asarray(drawn.rho_inf, dtype=float)
        source = RhoInfSource.PARAMETER if RHO_INF_PARAM in params else RhoInfSource.DEFAULT
    elif (
        math.isfinite(rho_param)
        and np.all(narrowest >= rho_param * (1 - F32_TOLERANCE))
        and np.all(narrowest <= (1 + CONVERGED_WITHIN) * rho_param * (1 + F32_TOLERANCE))
    ):
        rho_inf, source = np.full(N_DOF, rho_param), RhoInfSource.PARAMETER
    else:
        rho_inf, source = narrowest, RhoInfSource.NARROWEST
    within = np.all(half <= (1 + CONVERGED_WITHIN) * rho_inf * (1 + F32_TOLERANCE), axis=1)
    converged = bool(within.any())
    t_conv = float(t[np.argmax(within)]) if converged else float(t[-1])
    nan6, nan8 = np.full((n, N_DOF), np.nan), np.full((n, N_THRUSTERS), np.nan)
    record = RunRecord(label, t, eta, eta_d, upper, lower, nan6, nan8, commands, rho_inf, t_conv, onsets)
    funnel_source = FunnelSource.STREAMED if drawn is None else FunnelSource.DRAWN
    logged = rearms.size > 0 and bool(np.isfinite(rearms).all())
    return TlogRun(
        record,
        converged,
        source,
        has_pose,
        vehicle,
        messages,
        funnel_source,
        params,
        rearms.astype(np.int64) if logged else None,
        rho_flown if logged else None,
    )
