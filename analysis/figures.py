"""The report figures: matplotlib's object API with the Agg canvas (no pyplot, no global backend switch, safe in threads)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from arm.model import JOINT_NAMES
from telemetry.archive_schemas import POWER_TERMS
from analysis.constants import (
    CM_PER_M,
    DEG_PER_RAD,
    ENERGY_PERCENTILES,
    FIGURE_DPI,
    JITTER_SEED,
    JOINT_LABELS,
    ORIENTATION_TOLERANCE_RAD,
    POSITION_TOLERANCE_M,
)
from analysis.mcap_reader import TrialSeries
from analysis.stats import finite_values


# -------------------------------------------------------------------------- figures
def joint_labels(names: Sequence[str]) -> list[str]:
    if tuple(names) == JOINT_NAMES:
        return list(JOINT_LABELS)
    return [n.replace("left_", "").replace("_joint", "") for n in names]


def save_figure(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=FIGURE_DPI)
    return path


def trajectory_figure(s: TrialSeries, position_tolerance_m: float = POSITION_TOLERANCE_M) -> Figure:
    """fig:hw_trajectory: (a) excursion with +-1, (b) velocities, (c) torques, (d) position error and energy."""
    fig = Figure(figsize=(11, 7.5), layout="constrained")
    axes = fig.subplots(2, 2, sharex=True)
    t = s.t_s
    labels = joint_labels(s.joint_names)
    (a, b), (c, d) = axes
    for j, lab in enumerate(labels):
        a.plot(t, s.excursion[:, j], lw=1.2, label=lab)
        b.plot(t, s.dq_rad_s[:, j], lw=1.2)
        c.plot(t, s.tau_nm[:, j], lw=1.2)
    for y in (-1.0, 1.0):
        a.axhline(y, color="0.3", ls="--", lw=0.9)
    a.set_ylabel(r"excursion $(q-\bar q)/(\Delta q/2)$")
    a.set_title("(a) joint excursion", loc="left", fontsize=10)
    a.legend(fontsize=7, ncol=4, loc="lower left")
    b.set_ylabel(r"$\dot q$ [rad/s]")
    b.set_title("(b) joint velocities", loc="left", fontsize=10)
    c.set_ylabel(r"$\tau$ [N m]")
    c.set_title("(c) measured joint torques", loc="left", fontsize=10)
    d.plot(t, s.position_error_m * CM_PER_M, color="tab:blue", lw=1.5, label="position error")
    d.axhline(position_tolerance_m * CM_PER_M, color="tab:blue", ls=":", lw=0.9, label="tolerance")
    d.set_ylabel("EE position error [cm]", color="tab:blue")
    d2 = d.twinx()
    d2.plot(t, s.energy_j, color="tab:red", lw=1.5, label="energy")
    d2.set_ylabel("cumulative energy [J]", color="tab:red")
    d.set_title("(d) EE position error and cumulative energy (eq:power)", loc="left", fontsize=10)
    for ax in (c, d):
        ax.set_xlabel("trial time [s]")
    for ax in (a, b, c, d):
        ax.grid(alpha=0.3)
    fig.suptitle(f"Trial {s.trial_id}: {s.status}, {s.n_ticks} steps, {s.energy_total_j:.1f} J, final error "
                 f"{s.final_position_error_m * CM_PER_M:.2f} cm / "
                 f"{s.final_orientation_error_rad * DEG_PER_RAD:.1f} deg", fontsize=11)
    return fig


def energy_breakdown_figure(s: TrialSeries) -> Figure:
    """Energy by power term and by joint [J] (bars, share of the total in %)."""
    fig = Figure(figsize=(11, 4), layout="constrained")
    a, b = fig.subplots(1, 2)
    terms = s.energy_terms_j
    total = s.energy_total_j
    names = [k for k in POWER_TERMS if k in terms] + [k for k in terms if k not in POWER_TERMS]
    vals = [terms[k] for k in names]
    bars = a.bar(names, vals, color="tab:orange")
    for r, v in zip(bars, vals):
        a.annotate(f"{v:.1f} J\n{100 * v / total:.0f} %" if total else f"{v:.1f} J",
                   (r.get_x() + r.get_width() / 2, max(v, 0.0)), ha="center", va="bottom", fontsize=8)
    a.set_ylabel("energy [J]")
    a.set_title(f"by term (total {total:.1f} J)", fontsize=10)
    a.axhline(0, color="0.3", lw=0.8)
    pj = s.energy_per_joint_j
    labels = joint_labels(s.joint_names)
    if pj is not None:
        bars = b.bar(labels, pj, color="tab:green")
        for r, v in zip(bars, pj):
            b.annotate(f"{v:.1f}", (r.get_x() + r.get_width() / 2, max(v, 0.0)), ha="center", va="bottom", fontsize=8)
        b.set_title("by joint (pair terms split equally)", fontsize=10)
    else:
        b.text(0.5, 0.5, "per-joint energy not in the archive (no result)", ha="center", va="center",
               transform=b.transAxes)
        b.set_title("by joint", fontsize=10)
    b.axhline(0, color="0.3", lw=0.8)
    b.set_ylabel("energy [J]")
    b.tick_params(axis="x", labelrotation=30)
    fig.suptitle(f"Energy breakdown, trial {s.trial_id}", fontsize=11)
    return fig


def error_boxplot_figure(position_error_m: Sequence[float], orientation_error_rad: Sequence[float],
                         position_tolerance_m: float = POSITION_TOLERANCE_M,
                         orientation_tolerance_rad: float = ORIENTATION_TOLERANCE_RAD) -> Figure:
    """fig:hw_ee_error: final errors / tolerance, boxes (IQR, mean triangle), points, line at 1."""
    pe = finite_values(position_error_m) / position_tolerance_m
    oe = finite_values(orientation_error_rad) / orientation_tolerance_rad
    fig = Figure(figsize=(6, 4.5), layout="constrained")
    ax = fig.subplots()
    labels = [f"position / {position_tolerance_m * CM_PER_M:g} cm",
              f"orientation / {orientation_tolerance_rad * DEG_PER_RAD:.1f} deg"]
    ax.boxplot([pe, oe], tick_labels=labels, showmeans=True, widths=0.5,
               meanprops={"marker": "^", "markerfacecolor": "tab:red", "markeredgecolor": "tab:red"})
    rng = np.random.default_rng(JITTER_SEED)
    for k, v in enumerate((pe, oe), start=1):
        ax.scatter(k + rng.uniform(-0.12, 0.12, v.size), v, s=14, alpha=0.7, color="tab:blue", zorder=3)
    ax.axhline(1.0, color="tab:red", ls="--", lw=1.0, label="tolerance")
    ax.set_ylabel("final error / tolerance [-]")
    ax.set_ylim(bottom=0.0, top=max(1.15, float(max(pe.max(initial=0), oe.max(initial=0))) * 1.1))
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"Final end-effector error, n = {max(pe.size, oe.size)}", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    return fig


def energy_percentile_figure(percentiles_j: Mapping[str, float | None], label: str = "campaign",
                             reference: Mapping[str, Any] | None = None) -> Figure:
    """fig:energy_distribution: episode-energy percentiles as grouped bars (campaign vs. reference)."""
    keys = [f"p{p}" for p in ENERGY_PERCENTILES]
    x = np.arange(len(keys))
    fig = Figure(figsize=(7, 4), layout="constrained")
    ax = fig.subplots()
    series = [(label, percentiles_j, "tab:blue")]
    if reference is not None:
        series.append((str(reference.get("label", "reference")), reference["percentiles_j"], "tab:gray"))
    w = 0.8 / len(series)
    for k, (name, pct, color) in enumerate(series):
        vals = [np.nan if pct.get(key) is None else pct[key] for key in keys]
        ax.bar(x + (k - (len(series) - 1) / 2) * w, vals, w, label=name, color=color)
    ax.set_xticks(x, [f"{p}th" for p in ENERGY_PERCENTILES])
    ax.set_xlabel("percentile")
    ax.set_ylabel("episode energy [J]")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title("Episode-energy percentiles", fontsize=10)
    return fig


def robot_energy_figure(net_j: Mapping[str, Sequence[float]], absolute_j: Mapping[str, Sequence[float]]) -> Figure:
    """Energy per reach by robot [J]: net and absolute side by side (boxes: IQR, mean triangle; points)."""
    robots = list(net_j)
    fig = Figure(figsize=(max(6.0, 1.6 * len(robots) + 2.0), 4.5), layout="constrained")
    ax = fig.subplots()
    rng = np.random.default_rng(JITTER_SEED)
    for offset, data, color, label in ((-0.18, net_j, "tab:blue", "net"), (0.18, absolute_j, "tab:orange",
                                                                           "absolute")):
        vals = [finite_values(data.get(r, [])) for r in robots]
        pos = np.arange(1, len(robots) + 1) + offset
        keep = [k for k, v in enumerate(vals) if v.size]
        if keep:
            ax.boxplot([vals[k] for k in keep], positions=pos[keep], widths=0.3, showmeans=True,
                       manage_ticks=False, meanprops={"marker": "^", "markerfacecolor": color,
                                                      "markeredgecolor": color})
        for k in keep:
            ax.scatter(pos[k] + rng.uniform(-0.06, 0.06, vals[k].size), vals[k], s=12, alpha=0.7, color=color,
                       zorder=3, label=label if k == keep[0] else None)
    ax.set_xticks(np.arange(1, len(robots) + 1), robots)
    ax.set_ylabel("energy per reach [J]")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title("Energy per reach by robot (net, absolute)", fontsize=10)
    return fig
