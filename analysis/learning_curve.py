"""Learning curves of training runs (issue 29): the held-out success rate and energy of every
evaluation in a run's ``progress.csv``, several runs side by side, beside the paper's result.

    .venv/bin/python -m analysis.learning_curve train_runs/paper21_gs4_sbx --label "SAC gs4 (SBX)" \
        --out results/training/paper21_gs4_curve   # writes .png and .json; refuses to overwrite
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

#: The paper's SAC after 5e6 steps with 4 gradient steps per update (tab:sim_results):
#: success rate [-] and mean energy of the successful episodes [J].
PAPER_SAC_STEPS = 5_000_000
PAPER_SAC_SUCCESS = 0.699
PAPER_SAC_ENERGY_SUCCESS_J = 98.16


class CurveError(ValueError):
    """A run folder without a readable ``progress.csv``. Attributes: ``path``, ``reason``."""

    def __init__(self, path: Path, reason: str) -> None:
        self.path, self.reason = path, reason
        super().__init__(f"{path}: {reason}")


@dataclass(frozen=True)
class Curve:
    """One run's evaluations: ``steps`` [env steps], ``success`` [-], ``energy_success_j`` [J]
    (NaN where nothing succeeded), ``position_error_m`` [m] (final, mean over episodes)."""

    label: str
    steps: list[int]
    success: list[float]
    energy_success_j: list[float]
    position_error_m: list[float]
    #: SAC's temperature alpha_ent [-] against env steps, from the run's TensorBoard events
    #: (``train/ent_coef``); empty where the run has none (a committed CSV)
    ent_coef_steps: list[int] = field(default_factory=list)
    ent_coef: list[float] = field(default_factory=list)


def read_curve(run_dir: Path, label: str | None = None) -> Curve:
    """The evaluations of the run in ``run_dir`` (its ``progress.csv``, written by ``g1reach
    train``), or of such a CSV file itself (a finished run's committed copy, e.g.
    ``results/ablation/paper21_gs1_progress.csv``)."""
    path = Path(run_dir) if Path(run_dir).is_file() else Path(run_dir) / "progress.csv"
    if not path.is_file():
        raise CurveError(path, "no progress.csv (not a training run, or no evaluation yet)")
    with path.open() as f:
        rows = list(csv.DictReader(f))
    need = {"steps", "success_rate", "energy_success_j", "final_position_error_m"}
    if not rows or not need <= set(rows[0]):
        raise CurveError(path, f"needs the columns {sorted(need)}")

    def num(v: str) -> float:
        x = float(v)
        return x if math.isfinite(x) else math.nan

    ent_steps, ent = read_tb_scalar(Path(run_dir) / "tb", "train/ent_coef") if Path(run_dir).is_dir() else ([], [])
    return Curve(label or (path.stem if Path(run_dir).is_file() else Path(run_dir).name), [int(float(r["steps"])) for r in rows],
                 [num(r["success_rate"]) for r in rows], [num(r["energy_success_j"]) for r in rows],
                 [num(r["final_position_error_m"]) for r in rows], ent_steps, ent)


def read_tb_scalar(tb_dir: Path, tag: str) -> tuple[list[int], list[float]]:
    """``tag``'s values against steps over every TensorBoard event file in ``tb_dir`` (one per
    start or resume of the run). A resume starts from its last checkpoint, before the point
    where the previous process was stopped: the later file's values replace the earlier
    ones from its first step on (what the earlier process logged between the resumed
    checkpoint and that first step, a few hundred steps, stays)."""
    files = sorted(Path(tb_dir).glob("events.out.tfevents.*")) if Path(tb_dir).is_dir() else []
    if not files:
        return [], []
    try:  # tensorboard comes with the [train] extra, not with the service
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    except ImportError:
        print(f"warning: {tb_dir} has TensorBoard events but tensorboard is not installed "
              "(pip install -e '.[train]'): no temperature curve", file=sys.stderr)
        return [], []

    series: list[tuple[int, float]] = []
    for f in files:  # the file name's timestamp orders the starts
        ea = EventAccumulator(str(f), size_guidance={"scalars": 0})
        ea.Reload()
        if tag not in ea.Tags()["scalars"]:
            continue
        pts = [(int(e.step), float(e.value)) for e in ea.Scalars(tag)]
        if pts:
            series = [x for x in series if x[0] < pts[0][0]] + pts
    return [x[0] for x in series], [x[1] for x in series]


def plot_curves(curves: list[Curve], png: Path, steps_from: int = 0, title: str | None = None) -> tuple[float, float]:
    """Success, energy on successes and final position error against steps from
    ``steps_from`` [env steps] to past the last evaluation (at least the paper's 5e6), the
    paper's result marked. Returns the step axis' limits [env steps]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with_ent = any(c.ent_coef for c in curves)
    fig, ax = plt.subplots(1, 4 if with_ent else 3, figsize=(20 if with_ent else 15, 4.2))
    for c in curves:
        ax[0].plot(c.steps, [100 * s for s in c.success], marker=".", label=c.label)
        ax[1].plot(c.steps, c.energy_success_j, marker=".", label=c.label)
        ax[2].plot(c.steps, [1e3 * e for e in c.position_error_m], marker=".", label=c.label)
        if with_ent:
            ax[3].plot(c.ent_coef_steps, c.ent_coef, label=c.label)
    if with_ent:
        ax[3].set_ylabel("SAC temperature alpha_ent [-] (train/ent_coef)")
        ax[3].set_yscale("log")
    ax[0].scatter([PAPER_SAC_STEPS], [100 * PAPER_SAC_SUCCESS], marker="*", s=150, color="k", label="paper (tab:sim_results)")
    ax[1].scatter([PAPER_SAC_STEPS], [PAPER_SAC_ENERGY_SUCCESS_J], marker="*", s=150, color="k", label="paper")
    ax[0].set_ylabel("held-out success [%]")
    ax[1].set_ylabel("energy on successes [J]")
    ax[2].set_ylabel("final position error, mean [mm]")
    for a in ax:
        a.set_xlabel("environment steps")
        xlim = a.set_xlim(steps_from, max([PAPER_SAC_STEPS, *(s for c in curves for s in c.steps)]) * 1.02)
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle(title or "Learning curves: held-out evaluations of each run")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return xlim


def _json_safe(d: dict) -> dict:
    """NaN (no success at that evaluation) as null."""
    return {k: [None if isinstance(x, float) and math.isnan(x) else x for x in v] if isinstance(v, list) else v
            for k, v in d.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders (each with progress.csv) or progress CSV files")
    ap.add_argument("--label", action="append", default=[], help="a label per run, in order (default: the folder name)")
    ap.add_argument("--out", type=Path, required=True, help="output stem: writes <out>.png and <out>.json")
    ap.add_argument("--force", action="store_true", help="write over existing outputs")
    ap.add_argument("--steps-from", type=int, default=0, help="left end of the step axis [env steps]")
    ap.add_argument("--title", default=None)
    args = ap.parse_args(argv)
    png, js = args.out.with_suffix(".png"), args.out.with_suffix(".json")
    if not args.force and (png.exists() or js.exists()):
        print(f"error: {png} or {js} exists (committed results are not overwritten; --force)", file=sys.stderr)
        return 2
    labels = args.label + [None] * (len(args.runs) - len(args.label))
    if args.steps_from < 0:
        print(f"error: --steps-from must be >= 0 env steps, got {args.steps_from}", file=sys.stderr)
        return 2
    try:
        curves = [read_curve(r, lab) for r, lab in zip(args.runs, labels)]
    except CurveError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    plot_curves(curves, png, args.steps_from, args.title)
    js.write_text(json.dumps({"paper": {"steps": PAPER_SAC_STEPS, "success": PAPER_SAC_SUCCESS,
                                        "energy_success_j": PAPER_SAC_ENERGY_SUCCESS_J},
                              "runs": [_json_safe(c.__dict__) for c in curves]}, indent=1))
    print(f"wrote {png} and {js}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
