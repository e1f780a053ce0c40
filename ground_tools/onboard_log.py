"""The onboard DataFlash logs on the ground: the autopilot's `autopilot.bin` (and the plant's
`truth.bin`) as a run to plot, and the two merged into one `.bin` with the true error per DOF
(TRUE), so one viewer (MAVExplorer, UAV Log Viewer) shows estimate, truth and funnel together.

Read with pymavlink's DFReader (`obfn_protocol.dataflash.read_record`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ground_tools.connection import FileFormatError
from ground_tools.run_record import RunRecord
from ground_tools.tlog import RhoInfSource, TlogRun
from ground_tools.yardstick import wrap_angles
from obfn_protocol.dataflash import TRUE, is_dataflash, merge_logs, read_record

N_DOF = 6


def _records(log_path: Path, truth_path: Path | None) -> tuple[np.ndarray, dict, np.ndarray | None]:
    for p in (log_path, truth_path):
        if p is not None and not (Path(p).is_file() and is_dataflash(p)):
            raise FileFormatError(f"{p}: not a DataFlash log")
    log, meta = read_record(log_path)
    if "eta_d" not in (log.dtype.names or ()) or not log.size:
        raise FileFormatError(f"{log_path}: not an autopilot log (no CTRL/REF rows)")
    truth = None
    if truth_path is not None:
        truth = read_record(truth_path)[0]
        if "nu" not in (truth.dtype.names or ()):
            raise FileFormatError(f"{truth_path}: not a plant truth log (no SIM rows)")
        offsets = log["clock_offset"][np.isfinite(log["clock_offset"])]
        if offsets.size and offsets[-1] != 0.0:  # real time: onto the vehicle's clock
            truth = truth.copy()
            truth["t"] += offsets[-1]
    return log, meta, truth


def true_pose_at(truth: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The plant's pose at the log's instants (the same frames in lockstep; interpolated else)."""
    return np.column_stack([np.interp(t, truth["t"], truth["eta"][:, d]) for d in range(N_DOF)])


def run_from_onboard_log(log_path: Path, truth_path: Path | None = None) -> TlogRun:
    """The run an onboard log shows, for `plot`: the pose is the plant's where its truth log is
    given, else the vehicle's estimate; funnel and commands as the vehicle flew them."""
    log, _, truth = _records(Path(log_path), truth_path)
    eta = log["eta"] if truth is None else true_pose_at(truth, log["t"])
    thrust = np.full((log.size, 8), np.nan)
    if truth is not None:
        thrust = np.column_stack([np.interp(log["t"], truth["t"], truth["thrust"][:, k]) for k in range(8)])
    rho = log["rho_inf"][-1] if log.size else np.zeros(N_DOF)
    half = (log["upper"] - log["lower"]) / 2
    within = np.all(np.abs(half - rho) <= 0.1 * np.where(rho > 0, rho, np.inf), axis=1) & np.all(rho > 0)
    t_conv = float(log["t"][np.argmax(within)]) if within.any() else float("inf")
    rec = RunRecord(
        Path(log_path).stem,
        log["t"],
        eta,
        log["eta_d"],
        log["upper"],
        log["lower"],
        log["achieved_tau"],
        thrust,
        log["commands"],
        rho,
        t_conv,
        mu_hat=log["mu_hat"],
    )
    return TlogRun(rec, bool(within.any()), RhoInfSource.PARAMETER, True, 0, {}, rearms=log["rearms"])


def merge(log_path: Path, truth_path: Path, out: Path) -> int:
    """autopilot.bin + truth.bin → one .bin with TRUE (true error per DOF and the funnel flown) at
    every tick; the number of messages written."""
    log, _, truth = _records(Path(log_path), Path(truth_path))
    e = wrap_angles(true_pose_at(truth, log["t"]) - log["eta_d"])
    in_truth = (log["t"] >= truth["t"][0]) & (log["t"] <= truth["t"][-1])
    n = int(in_truth.sum())
    us = np.round(log["t"][in_truth] * 1e6).astype(np.uint64)
    cols = {
        "TimeUS": np.repeat(us, N_DOF),
        "I": np.tile(np.arange(N_DOF), n),
        "E": e[in_truth].reshape(-1),
        "Lo": log["lower"][in_truth].reshape(-1),
        "Up": log["upper"][in_truth].reshape(-1),
    }
    return merge_logs([Path(log_path), Path(truth_path)], Path(out), [(TRUE, cols)])
