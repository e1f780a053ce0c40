"""The paper's kind of figures from recorded runs (Figures 4-20): each DOF's error with its
funnel, the 3-D trajectory against the reference, the control input; fault onsets marked."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from ground_tools.run_record import RunRecord
from obfn_protocol.dof import DOF_NAMES, DOF_UNITS

ERROR_UNITS = ("m", "m", "m", "rad", "rad", "rad")


def _mark_faults(ax, run: RunRecord) -> None:
    for t, index in run.fault_onsets:
        ax.axvline(t, color="0.5", linestyle=":", linewidth=1)
        ax.text(t, ax.get_ylim()[1], f" T{index + 1} fault", fontsize=7, va="top", color="0.4")


def plot_errors(runs: list[RunRecord], path: Path, title: str, zoom: float | None = 4.0) -> Path:
    """e_i(t) for each run against the first run's funnel (Figures 4-9); `zoom` sets the y-range
    to ±zoom·ρ∞ so the steady band is visible (the transient leaves the frame)."""
    fig, axes = plt.subplots(3, 2, figsize=(11, 9), sharex=True)
    funnel = runs[0]
    for i, ax in enumerate(axes.T.ravel()):
        for run in runs:
            ax.plot(run.t, run.error[:, i], linewidth=1, label=run.label)
        ax.plot(funnel.t, funnel.upper[:, i], "k--", linewidth=0.8, label="ρ bounds")
        ax.plot(funnel.t, funnel.lower[:, i], "k--", linewidth=0.8)
        if zoom is not None:
            lim = zoom * float(funnel.rho_inf[i])
            ax.set_ylim(-lim, lim)
        ax.set_ylabel(f"e{i + 1} {DOF_NAMES[i]} [{ERROR_UNITS[i]}]")
        ax.grid(True, alpha=0.3)
        _mark_faults(ax, funnel)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=7, loc="upper right")
    fig.suptitle(title)
    return _save(fig, path)


def plot_trajectory(runs: list[RunRecord], path: Path, title: str) -> Path:
    """Actual against desired 3-D trajectory, depth down (Figures 10 and 14)."""
    fig = plt.figure(figsize=(7, 7))
    ax = fig.add_subplot(projection="3d")
    ref = runs[0]
    ax.plot(ref.eta_d[:, 0], ref.eta_d[:, 1], ref.eta_d[:, 2], "k--", linewidth=1, label="desired")
    for run in runs:
        ax.plot(run.eta[:, 0], run.eta[:, 1], run.eta[:, 2], linewidth=1, label=run.label)
    ax.set_xlabel("x north [m]")
    ax.set_ylabel("y east [m]")
    ax.set_zlabel("z depth [m]")
    ax.invert_zaxis()
    ax.legend(fontsize=8)
    ax.set_title(title)
    return _save(fig, path)


def _command_axes(ax, run: RunRecord) -> None:
    """The thruster commands against time on ax, one line per thruster, fault onsets marked."""
    for j in range(run.commands.shape[1]):
        ax.plot(run.t, run.commands[:, j], linewidth=0.8, label=f"T{j + 1}")
    ax.set_ylabel("thruster command [-1, 1]")
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=7, ncol=8)
    ax.grid(True, alpha=0.3)
    _mark_faults(ax, run)


def _save(fig, path: Path) -> Path:
    """Lay out, write (110 dpi) and close the figure: every plot here ends so."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_control(run: RunRecord, path: Path, title: str) -> Path:
    """Delivered generalised force per DOF and thruster commands (Figure 11)."""
    fig, (ax_tau, ax_cmd) = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    for i in range(6):
        ax_tau.plot(run.t, run.tau[:, i], linewidth=0.8, label=f"{DOF_NAMES[i]} [{DOF_UNITS[i]}]")
    ax_tau.set_ylabel("τ delivered")
    ax_tau.legend(fontsize=7, ncol=3)
    ax_tau.grid(True, alpha=0.3)
    _command_axes(ax_cmd, run)
    fig.suptitle(title)
    return _save(fig, path)


def plot_sweep(
    x: np.ndarray,
    y: np.ndarray,
    path: Path,
    xlabel: str,
    ylabel: str,
    title: str,
    threshold: float | None = None,
) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.plot(x, y, "o-")
    if threshold is not None:
        ax.axhline(threshold, color="r", linestyle="--", linewidth=1, label=f"{threshold:g}")
        ax.legend()
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_yscale("symlog", linthresh=1e-3)
    ax.grid(True, alpha=0.3)
    ax.set_title(title)
    return _save(fig, path)


def plot_commands(run: RunRecord, path: Path, title: str) -> Path:
    """Thruster commands with fault onsets marked, for a run whose delivered τ is not known (a
    tlog: the vehicle streams commands, not forces)."""
    fig, ax = plt.subplots(figsize=(11, 4.5))
    _command_axes(ax, run)
    ax.set_title(title)
    return _save(fig, path)


def plot_feasibility(doc: dict, path: Path) -> Path:
    """The feasibility sweep (sil_plant/experiments/feasibility.py): tightest ρ∞ held against each factor, one
    panel per factor varied around the baseline; the ideal loop as a dashed line; a point where no
    rung held is drawn above the ladder's top, marked ×."""
    rows = doc["points"]
    top = max(doc["ladder_mm"]) * 1.6
    ideal = next((r["tightest_held_mm"] for r in rows if r["factor"] == "ideal"), None)
    panels = (
        ("lag", "thruster lag (ms)", lambda r: 1e3 * r["thruster_lag_s"]),
        ("delay", "state delay (ticks)", lambda r: r["state_delay_ticks"]),
        ("rate", "loop rate (Hz)", lambda r: r["loop_rate_hz"]),
        ("sensors", "sensors", None),
    )
    fig, axes = plt.subplots(1, 4, figsize=(15, 4.2), sharey=True)
    for ax, (factor, xlabel, xof) in zip(axes, panels):
        pts = [r for r in rows if r["factor"] == factor]
        xs = list(range(len(pts))) if xof is None else [xof(r) for r in pts]
        for x, r in zip(xs, pts):
            if r["not_run"]:
                ax.annotate("not run", (x, doc["ladder_mm"][0]), ha="center", fontsize=8, color="0.4")
            elif r["tightest_held_mm"] is None:
                ax.plot(x, top, "rx", markersize=9)
            else:
                ax.plot(x, r["tightest_held_mm"], "o", color="C0", markersize=7)
        held = [(x, r["tightest_held_mm"]) for x, r in zip(xs, pts) if r["tightest_held_mm"] is not None]
        if held and xof is not None:
            ax.plot(*zip(*sorted(held)), "-", color="C0", alpha=0.5)
        if xof is None:
            ax.set_xticks(xs, [r["sensors"] for r in pts])
            ax.set_xlim(-0.7, len(pts) - 0.3)
        if ideal is not None:
            ax.axhline(ideal, color="g", linestyle="--", linewidth=1, label=f"ideal loop {ideal:g}")
        ax.axhline(3.5, color="0.5", linestyle=":", linewidth=1, label="paper 3.5")
        ax.set_xlabel(xlabel)
        ax.set_yscale("log")
        ax.set_ylim(min(doc["ladder_mm"]) / 1.5, top * 1.4)
        ax.set_title(f"{factor} varied", fontsize=9)
        ax.grid(True, alpha=0.3, which="both")
    axes[0].set_ylabel("tightest ρ∞ held (mm | mrad)")
    axes[0].legend(fontsize=8)
    b = doc["baseline"]
    fig.suptitle(
        f"PPATC, abrupt case: tightest funnel held with 0 violations and 0 re-arms; around the baseline "
        f"{1e3 * b['thruster_lag_s']:g} ms lag, {b['state_delay_ticks']} tick delay, {b['sensors']}, "
        f"{b['loop_rate_hz']:g} Hz (× none held)",
        fontsize=10,
    )
    return _save(fig, path)
