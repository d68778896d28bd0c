"""Short-run equivalence of two SAC learners on the paper's configuration (issue 29).

SB3 and SBX train configs/paper21_gs4.toml (tab:sac_hyperparams: lr 3e-4, gamma 0.99, tau
0.005, buffer 5e5, batch 256, learning_starts 25k, train_freq 1, 4 gradient steps, MLP
256x256, auto entropy; 8 envs) for a short budget on several seeds, with the held-out
evaluation (200 targets, seed 1,000,003) every ``--eval-every`` steps. ``report`` draws the
curves and compares the final held-out metrics between learners (Welch t, Mann-Whitney U),
with the power such a small sample has.

    nice -n 10 python benchmarks/learner_equivalence.py run --steps 50000 --seeds 1,2,3 --jobs 2
    python benchmarks/learner_equivalence.py report

Run directories: train_runs/learner_equivalence/<learner>_s<seed> (``training.sac`` layout).
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "paper21_gs4.toml"
RUNS = REPO / "train_runs" / "learner_equivalence"
LEARNERS = ("sb3", "sbx")
#: the held-out metrics compared at the last evaluation (``progress.csv`` columns)
METRICS = ("success_rate", "final_position_error_m", "energy_all_j", "final_orientation_error_rad")
#: the training-log series drawn beside them (SB3's logger, ``tb/progress.csv``)
TRAIN_SERIES = ("rollout/ep_rew_mean", "train/ent_coef")
#: significance level and target power of the comparison [-]
ALPHA, POWER = 0.05, 0.8


def _worker(learner: str, seed: int, steps: int, eval_every: int) -> None:
    from training.config import load_config
    from training.sac import train

    cfg = load_config(CONFIG, learner=learner, total_steps=steps, eval_every_steps=eval_every,
                      checkpoint_every_steps=10 * steps)
    train(cfg, RUNS / f"{learner}_s{seed}", seed=seed)


def _run(args) -> int:
    RUNS.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=str(REPO),
               XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    queue = [(learner, int(s)) for s in args.seeds.split(",") for learner in LEARNERS]
    running: list[tuple[subprocess.Popen, str, float]] = []
    while queue or running:
        while queue and len(running) < args.jobs:
            learner, seed = queue.pop(0)
            py = args.python_sbx if learner == "sbx" else sys.executable
            log = (RUNS / f"{learner}_s{seed}.log").open("w")
            cmd = [py, __file__, "worker", learner, str(seed), "--steps", str(args.steps),
                   "--eval-every", str(args.eval_every)]
            running.append((subprocess.Popen(cmd, env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT),
                            f"{learner}_s{seed}", time.time()))
        time.sleep(5)
        for item in list(running):
            proc, name, t0 = item
            if proc.poll() is not None:
                running.remove(item)
                print(f"{name}: rc {proc.returncode} after {time.time() - t0:.0f} s", flush=True)
    return 0


def _read_csv(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _series(rows: list[dict], x: str, y: str) -> tuple[np.ndarray, np.ndarray]:
    pts = [(float(r[x]), float(r[y])) for r in rows if r.get(y) not in (None, "")]
    return (np.array([p[0] for p in pts]), np.array([p[1] for p in pts])) if pts else (np.zeros(0), np.zeros(0))


def min_detectable_effect(n1: int, n2: int, alpha: float = ALPHA, power: float = POWER) -> float:
    """Cohen's d that a two-sided two-sample t test of n1, n2 detects with ``power`` [-]."""
    from scipy import optimize, stats

    df = n1 + n2 - 2
    t_crit = stats.t.ppf(1 - alpha / 2, df)

    def gap(d: float) -> float:
        nc = d * math.sqrt(n1 * n2 / (n1 + n2))
        lower = stats.nct.cdf(-t_crit, df, nc)
        return float(stats.nct.sf(t_crit, df, nc) + (0.0 if np.isnan(lower) else lower)) - power

    hi = 20.0  # beyond it scipy's noncentral t loses precision; such a sample detects nothing useful
    if not gap(hi) > 0:
        return math.inf
    return float(optimize.brentq(gap, 1e-3, hi))


def _compare(a: np.ndarray, b: np.ndarray) -> dict:
    from scipy import stats

    out = {"sb3": a.tolist(), "sbx": b.tolist(), "sb3_mean": float(a.mean()), "sbx_mean": float(b.mean()),
           "sb3_std": float(a.std(ddof=1)) if a.size > 1 else None,
           "sbx_std": float(b.std(ddof=1)) if b.size > 1 else None}
    if np.ptp(np.concatenate([a, b])) == 0:
        out.update(welch_p=1.0, mann_whitney_p=1.0, note="all values equal")
        return out
    out["welch_p"] = float(stats.ttest_ind(a, b, equal_var=False).pvalue)
    out["mann_whitney_p"] = float(stats.mannwhitneyu(a, b, alternative="two-sided").pvalue)
    pooled = math.sqrt(((a.size - 1) * a.var(ddof=1) + (b.size - 1) * b.var(ddof=1)) / (a.size + b.size - 2))
    out["cohens_d"] = float((b.mean() - a.mean()) / pooled) if pooled > 0 else None
    return out


def _finished(run: Path) -> bool:
    """A run directory whose last held-out evaluation is at its step budget (a run still
    going, or stopped early, is left out of the comparison)."""
    if not (run.is_dir() and (run / "progress.csv").exists() and (run / "config.json").exists()):
        return False
    total = json.loads((run / "config.json").read_text())["config"]["total_steps"]
    rows = _read_csv(run / "progress.csv")
    done = bool(rows) and float(rows[-1]["steps"]) >= total
    if not done:
        print(f"left out (not finished): {run.name}", file=sys.stderr)
    return done


def _report(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = {learner: sorted(RUNS.glob(f"{learner}_s*")) for learner in LEARNERS}
    runs = {k: [p for p in v if _finished(p)] for k, v in runs.items()}
    panels = [("held-out", m) for m in METRICS] + [("train", s) for s in TRAIN_SERIES]
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    colors = {"sb3": "tab:blue", "sbx": "tab:orange"}
    doc: dict = {"date": dt.date.today().isoformat(), "config": str(CONFIG.relative_to(REPO)), "runs": {},
                 "final": {}, "alpha": ALPHA, "power": POWER}
    final: dict = {learner: {m: [] for m in METRICS + TRAIN_SERIES} for learner in LEARNERS}
    for learner, dirs in runs.items():
        for d in dirs:
            prog = _read_csv(d / "progress.csv")
            tb = _read_csv(d / "tb" / "progress.csv") if (d / "tb" / "progress.csv").exists() else []
            state = json.loads((d / "state.json").read_text())
            doc["runs"][d.name] = {"evaluations": prog, "steps": state["steps"],
                                   "wall_clock_s": state["wall_clock_s"]}
            for m in METRICS:
                final[learner][m].append(float(prog[-1][m]))
            for key in TRAIN_SERIES:  # the last logged value of the training series
                _, y = _series(tb, "time/total_timesteps", key)
                if y.size:
                    final[learner][key].append(float(y[-1]))
            for ax, (kind, key) in zip(axes.flat, panels):
                x, y = _series(prog, "steps", key) if kind == "held-out" else _series(tb, "time/total_timesteps", key)
                ax.plot(x, y, color=colors[learner], alpha=0.8, marker="o" if kind == "held-out" else None,
                        label=f"{learner} ({d.name.split('_')[1]})")
    for ax, (kind, key) in zip(axes.flat, panels):
        ax.set_title(f"{kind}: {key}")
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=7)
    fig.suptitle("SB3 vs SBX SAC, configs/paper21_gs4.toml, short run (held-out: 200 targets, seed 1,000,003)")
    fig.tight_layout()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    png = out / f"learner_equivalence_{doc['date']}.png"
    fig.savefig(png, dpi=110)
    n1, n2 = len(runs["sb3"]), len(runs["sbx"])
    for m in METRICS + TRAIN_SERIES:
        if len(final["sb3"][m]) >= 2 and len(final["sbx"][m]) >= 2:
            doc["final"][m] = _compare(np.array(final["sb3"][m]), np.array(final["sbx"][m]))
    if n1 >= 2 and n2 >= 2:
        from scipy import stats

        doc["min_detectable_cohens_d"] = min_detectable_effect(n1, n2)
        # the smallest two-sided Mann-Whitney p with n1, n2 (complete separation)
        doc["mann_whitney_min_p"] = float(stats.mannwhitneyu(np.arange(n1), np.arange(n1, n1 + n2),
                                                             alternative="two-sided").pvalue)
    doc["n_runs"] = {"sb3": n1, "sbx": n2}
    doc["wall_clock_s"] = {k: [doc["runs"][d.name]["wall_clock_s"] for d in v] for k, v in runs.items()}
    path = out / f"learner_equivalence_{doc['date']}.json"
    path.write_text(json.dumps(doc, indent=2, default=float))
    print(json.dumps({"final": doc["final"], "min_detectable_cohens_d": doc.get("min_detectable_cohens_d"),
                      "mann_whitney_min_p": doc.get("mann_whitney_min_p"), "wall_clock_s": doc["wall_clock_s"]},
                     indent=1))
    print(f"wrote {png} and {path}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--steps", type=int, default=50_000, help="environment steps per run")
    r.add_argument("--eval-every", type=int, default=10_000, help="held-out evaluation period [env steps]")
    r.add_argument("--seeds", default="1,2,3")
    r.add_argument("--jobs", type=int, default=2, help="runs at once (one core each)")
    sbx_venv = REPO / ".venv-sbx" / "bin" / "python"  # scripts/sbx_venv.sh
    r.add_argument("--python-sbx", default=str(sbx_venv) if sbx_venv.exists() else sys.executable,
                   help="an interpreter with sbx-rl")
    w = sub.add_parser("worker")
    w.add_argument("learner", choices=LEARNERS)
    w.add_argument("seed", type=int)
    w.add_argument("--steps", type=int, required=True)
    w.add_argument("--eval-every", type=int, required=True)
    rep = sub.add_parser("report")
    rep.add_argument("--out", default=str(REPO / "results" / "training"))
    args = ap.parse_args()
    if args.cmd == "worker":
        _worker(args.learner, args.seed, args.steps, args.eval_every)
        return 0
    return _run(args) if args.cmd == "run" else _report(args)


if __name__ == "__main__":
    sys.exit(main())
