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
