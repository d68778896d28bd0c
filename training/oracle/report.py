"""The oracle campaign's figure: per-target absolute energy of the actor and min-jerk
against the oracle, the ratio's distribution, and the mean energy by term (what makes
the gap). Reads what :func:`training.oracle.campaign.run_oracle` wrote."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from power import TERM_NAMES


def plot_oracle(result: dict | str | Path, png: Path) -> Path:
    """Write the figure for a campaign result (dict or its JSON path) to ``png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not isinstance(result, dict):
        result = json.loads(Path(result).read_text())
    fig, axes = plt.subplots(2, 3, figsize=(15, 9))
    for row, end in enumerate(("region", "settled")):
        r = [t[end] for t in result["targets"]]
        ora = np.array([x["energy_abs_oracle_j"] for x in r])
        pol = np.array([np.nan if x["energy_abs_policy_j"] is None else x["energy_abs_policy_j"] for x in r])
        mj = np.array([x["energy_abs_minjerk_j"] for x in r])
        ax = axes[row, 0]
        ax.scatter(ora, pol, s=10, label="actor")
        ax.scatter(ora, mj, s=10, marker="x", label="min-jerk")
        hi = np.nanmax(np.concatenate([ora, pol, mj]))
        ax.plot([0, hi], [0, hi], "k-", lw=0.8, label="= oracle")
        ax.plot([0, hi], [0, 1.1 * hi], "k--", lw=0.8, label="1.1 x oracle")
        ax.set_xlabel("oracle absolute energy [J]"); ax.set_ylabel("absolute energy [J]")
        ax.set_title(f"{end}: per target"); ax.legend(fontsize=8)
        ax = axes[row, 1]
        ok = np.isfinite(pol) & (ora > 0)
        ax.hist(pol[ok] / ora[ok], bins=30, alpha=0.7, label=f"actor (median {np.median(pol[ok] / ora[ok]):.2f})")
        ax.hist(mj[ora > 0] / ora[ora > 0], bins=30, alpha=0.5,
                label=f"min-jerk (median {np.median(mj[ora > 0] / ora[ora > 0]):.2f})")
        ax.axvline(1.1, color="k", ls="--", lw=0.8)
        ax.set_xlabel("energy / oracle energy [-]"); ax.set_ylabel("targets"); ax.set_title(f"{end}: ratio to the oracle")
        ax.legend(fontsize=8)
        ax = axes[row, 2]
        names = ("oracle", "actor", "min-jerk")
        keys = ("terms_abs_oracle_j", "terms_abs_policy_j", "terms_abs_minjerk_j")
        bottom = np.zeros(3)
        for term in TERM_NAMES:
            vals = np.array([np.mean([x[k][term] for x in r if x[k] is not None]) for k in keys])
            ax.bar(names, vals, bottom=bottom, label=term)
            bottom += vals
        ax.set_ylabel("mean absolute energy [J]"); ax.set_title(f"{end}: by term"); ax.legend(fontsize=8)
    cfg = result["config"]
    fig.suptitle(f"Minimum-energy oracle vs actor and min-jerk: {cfg['episodes']} targets, seed {cfg['seed']}, "
                 f"metric {cfg['metric']} (kinematic environment, 100 Hz replay)")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def plot_settled_cap(result: dict | str | Path, png: Path) -> Path:
    """The figure of one ``--settled --max-duration S`` result (:mod:`training.oracle.settled_cap`):
    per target min_energy and min-jerk against the oracle, their ratios, and the durations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not isinstance(result, dict):
        result = json.loads(Path(result).read_text())
    r = result["targets"]
    ora = np.array([x["energy_abs_oracle_j"] for x in r])
    me = np.array([x["energy_abs_min_energy_j"] for x in r])
    mj = np.array([x["energy_abs_minjerk_j"] for x in r])
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8))
    ax = axes[0]
    ax.scatter(ora, me, s=10, label="min_energy")
    ax.scatter(ora, mj, s=10, marker="x", label="min-jerk")
    hi = float(np.max(np.concatenate([ora, me, mj])))
    ax.plot([0, hi], [0, hi], "k-", lw=0.8, label="= oracle")
    ax.set_xlabel("oracle absolute energy [J]"); ax.set_ylabel("absolute energy [J]"); ax.set_title("per target")
    ax.legend(fontsize=8)
    ax = axes[1]
    ok = ora > 0
    ax.hist(me[ok] / ora[ok], bins=30, alpha=0.7, label=f"min_energy (mean {np.mean(me[ok] / ora[ok]):.3f})")
    ax.hist(mj[ok] / ora[ok], bins=30, alpha=0.5, label=f"min-jerk (mean {np.mean(mj[ok] / ora[ok]):.3f})")
    ax.set_xlabel("energy / oracle energy [-]"); ax.set_ylabel("targets"); ax.set_title("ratio to the oracle")
    ax.legend(fontsize=8)
    ax = axes[2]
    for key, name in (("duration_oracle_s", "oracle"), ("duration_min_energy_s", "min_energy"),
                      ("duration_minjerk_s", "min-jerk")):
        ax.hist([x[key] for x in r], bins=30, alpha=0.5, label=name)
    ax.axvline(result["config"]["plan_cap_s"], color="k", ls="--", lw=0.8, label="cap")
    ax.set_xlabel("duration of the motion [s]"); ax.set_ylabel("targets"); ax.set_title("durations")
    ax.legend(fontsize=8)
    cfg = result["config"]
    fig.suptitle(f"min_energy vs the oracle, settled within {cfg['max_duration_s']:g} s (cap {cfg['plan_cap_s']:g} s): "
                 f"{cfg['episodes']} targets, seed {cfg['seed']} (kinematic environment, 100 Hz replay)")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png
