"""Figures of the analysis (matplotlib, Agg: files only, no display needed).

tracking_figure: one row per joint; columns: reference q_d and measured q (rad), error
e = q_d - q (rad), commanded torque (N m); the task's phases shaded and named, like the
paper's Fig. 7. rmse_bar_figure: mean RMSE per joint for each method, bars from min to max of
the trials, the sample variance (rad^2) printed above each bar, like Fig. 8.

Uses matplotlib's object API (Figure + savefig) and never pyplot, so no global state and no
GUI backend is touched.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

PHASE_COLOURS = ("#e8eef7", "#f7efe3", "#e9f5e9", "#f5e6ef", "#eeeeee", "#fff7d6", "#e3f2f7", "#f1e8f7")


def _shade_phases(ax, segments, t0: float, label: bool) -> None:
    for i, seg in enumerate(segments):
        ax.axvspan(seg.t_start - t0, seg.t_end - t0, color=PHASE_COLOURS[i % len(PHASE_COLOURS)], zorder=0, lw=0)
        if label:
            ax.text(
                0.5 * (seg.t_start + seg.t_end) - t0,
                1.02,
                seg.name,
                transform=ax.get_xaxis_transform(),
                ha="center",
                va="bottom",
                fontsize=6,
                rotation=30,
            )


def tracking_figure(series, path) -> Path:
    """Reference vs actual, error and torque per joint over time, phases shaded; the PNG path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    states = series.states
    joints = list(states.joint_names)
    t0 = series.window[0] if series.segments else float(states.t[0])
    t = states.t - t0
    fig = Figure(figsize=(13, 2.6 * len(joints) + 0.8), dpi=100)
    axes = fig.subplots(len(joints), 3, sharex=True, squeeze=False)
    for j, name in enumerate(joints):
        ax_q, ax_e, ax_u = axes[j]
        for ax in (ax_q, ax_e, ax_u):
            _shade_phases(ax, series.segments, t0, label=j == 0)
            ax.grid(True, lw=0.3)
        ax_q.plot(t, states.fields["reference_position"][:, j], "k--", lw=1.0, label="reference $q_d$")
        ax_q.plot(t, states.fields["position"][:, j], "C0", lw=1.0, label="actual $q$")
        ax_q.set_ylabel(f"{name}\nangle (rad)")
        ax_e.plot(t, series.error[:, j], "C3", lw=0.8)
        ax_e.set_ylabel("error $q_d - q$ (rad)")
        ax_u.plot(t, states.fields["effort"][:, j], "C2", lw=0.8)
        ax_u.set_ylabel("torque (N m)")
        if j == 0:
            ax_q.legend(loc="best", fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    controller = str(states.controller[0]) if len(states) else ""
    gravity = str(states.gravity[0]) if len(states) else ""
    fig.suptitle(f"{Path(series.bag).name}: {controller} / gravity {gravity}", fontsize=10)
    # fixed margins: tight_layout would measure every artist first (about half the drawing time)
    fig.subplots_adjust(left=0.08, right=0.99, bottom=0.07, top=0.9, wspace=0.32, hspace=0.12)
    fig.savefig(path)
    return path


def rmse_bar_figure(table: dict, path) -> Path:
    """Grouped bars of mean RMSE per joint and method (min-max whiskers, variance printed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    methods = list(table.values())
    if not methods:
        raise ValueError("rmse_bar_figure: no method to plot")
    joints = list(methods[0]["joints"])
    width = 0.8 / len(methods)
    x = np.arange(len(joints))
    fig = Figure(figsize=(2.2 + 1.6 * len(joints) * max(1, len(methods)) / 2, 4.2), dpi=100)
    ax = fig.subplots()
    for i, method in enumerate(methods):
        stats = [method["joints"][j] for j in joints]
        mean = np.array([s["mean"] for s in stats])
        low = mean - np.array([s["min"] for s in stats])
        high = np.array([s["max"] for s in stats]) - mean
        pos = x - 0.4 + width * (i + 0.5)
        ax.bar(pos, mean, width * 0.9, label=f"{method['label']} (n = {method['n']})", color=f"C{i}")
        ax.errorbar(pos, mean, yerr=[low, high], fmt="none", ecolor="k", capsize=3, lw=0.8)
        for p, m, h, s in zip(pos, mean, high, stats, strict=True):
            ax.annotate(
                f"{s['variance']:.1e}",
                (p, m + h),
                xytext=(0, 3),
                textcoords="offset points",
                ha="center",
                va="bottom",
                fontsize=6,
                rotation=90,
            )
    ax.set_ylim(0.0, ax.get_ylim()[1] * 1.18)  # room for the variance labels
    ax.set_xticks(x, joints)
    ax.set_ylabel("RMSE (rad)")
    ax.set_title("RMSE per method: mean, min-max bars, variance (rad$^2$) above", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, axis="y", lw=0.3)
    fig.tight_layout()
    fig.savefig(path)
    return path
