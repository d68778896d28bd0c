"""Learning curves of training runs side by side (issue 15, deliverable 4).

Reads each run's ``progress.csv`` (:class:`training.sac.TrainCallback`: one row per held-out
evaluation on the selection seed) and draws held-out success [%] and energy on successes
[J] against environment steps, with the paper's reported success as a reference line.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

#: Columns a progress file must have (``TrainCallback.evaluate``).
REQUIRED_COLUMNS = ("steps", "wall_clock_s", "success_rate", "energy_success_j")
#: The paper's RL success rate on its report targets (tab:sim_results) [-].
PAPER_SUCCESS_RATE = 0.699


class ProgressFileError(ValueError):
    """A progress file that cannot be drawn: ``path``, and ``why``."""

    def __init__(self, path: Path, why: str) -> None:
        super().__init__(f"{path}: {why}")
        self.path, self.why = path, why


def read_progress(path: str | Path) -> dict[str, np.ndarray]:
    """The columns of a ``progress.csv`` as float arrays (``inf`` energy: no success yet),
    sorted by steps. Raises :class:`FileNotFoundError` or :class:`ProgressFileError`."""
    path = Path(path)
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ProgressFileError(path, "no evaluation rows")
    missing = [c for c in REQUIRED_COLUMNS if c not in rows[0]]
    if missing:
        raise ProgressFileError(path, f"missing columns {missing}")
    try:
        cols = {c: np.array([float(r[c]) for r in rows if r[c] not in ("", None)]) for c in rows[0]}
    except ValueError as exc:
        raise ProgressFileError(path, f"a value is not a number ({exc})") from exc
    order = np.argsort(cols["steps"], kind="stable")
    return {c: v[order] if len(v) == len(order) else v for c, v in cols.items()}


def plot_learning_curves(runs: Sequence[tuple[str, str | Path]], png: str | Path,
                         paper_success_rate: float | None = PAPER_SUCCESS_RATE) -> Path:
    """Write the figure for ``runs`` ((label, progress.csv path), ...) to ``png``; returns it."""
    if not runs:
        raise ValueError("no runs to draw")
    data = [(label, read_progress(p)) for label, p in runs]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_s, ax_e) = plt.subplots(1, 2, figsize=(13, 4.8))
    for label, d in data:
        steps_m = d["steps"] / 1e6
        best = int(np.argmax(d["success_rate"]))
        line, = ax_s.plot(steps_m, 100 * d["success_rate"], lw=1.2, marker="o", ms=2.5,
                          label=f"{label} (best {100 * d['success_rate'][best]:.1f} % at {d['steps'][best] / 1e6:.2f}M, "
                                f"{d['wall_clock_s'][-1] / 3600:.1f} h)")
        e = np.where(np.isfinite(d["energy_success_j"]), d["energy_success_j"], np.nan)
        ax_e.plot(steps_m, e, lw=1.2, marker="o", ms=2.5, color=line.get_color(), label=label)
    if paper_success_rate is not None and math.isfinite(paper_success_rate):
        ax_s.axhline(100 * paper_success_rate, color="k", ls="--", lw=0.8, label=f"paper ({100 * paper_success_rate:.1f} %)")
    ax_s.set_xlabel("environment steps [millions]"); ax_s.set_ylabel("held-out success [%]")
    ax_s.set_title("success on the selection targets"); ax_s.legend(fontsize=7); ax_s.grid(alpha=0.3)
    ax_e.set_xlabel("environment steps [millions]"); ax_e.set_ylabel("energy on successes [J] (net, eq:power)")
    ax_e.set_title("energy on successes"); ax_e.set_yscale("log"); ax_e.legend(fontsize=7); ax_e.grid(alpha=0.3)
    fig.tight_layout()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png
