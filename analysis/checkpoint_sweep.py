"""Every saved checkpoint of a SAC run evaluated on one fixed target set (issue 29): the
deterministic actor's success and energy at each checkpoint, beside what training saw
(SB3/SBX ``rollout/ep_rew_mean`` and ``rollout/success_rate`` of the stochastic actor, from the
run's TensorBoard events), and the checkpoint each selection rule picks.

Why: a run's own held-out evaluation is 200 targets every 1e5 steps (a binomial standard
error of 3.5 points at 40 %); a sweep on 1000 targets every 5e4 steps (1.5 points) tells how
much of a run's swing is the policy and what a selection rule is worth. Selection on the
sweep's targets, then evaluated on the report targets (seed 2026) with ``training.sac_diagnostics``,
is an honest selection: the sweep's seed must not be the report's (refused).

    .venv-sbx/bin/python -m analysis.checkpoint_sweep train_runs/paper21_gs4_sbx \
        --seed 2027 --episodes 1000 --from-steps 500000 --out results/training/paper21_sac_gs4_sweep_seed2027.csv

Resumable: rows already in ``--out`` (same run, seed and episodes: its ``.json`` sidecar)
are kept and skipped; a sidecar that disagrees is refused, never written over.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import os
import re
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from analysis.learning_curve import read_tb_scalar
from training.config import config_from_dict
from training.evaluation import ActorBatchController, run_kinematic_episodes
from training.learners import load_sac
from training.sac_diagnostics import gaussian_actor

#: the report seed of tab:sim_results (``g1reach eval --seed 2026``, docs/reproduction.md): a
#: sweep that selects on it would select on the test set
REPORT_SEED = 2026
COLUMNS = ("steps", "success_rate", "energy_success_j", "final_position_error_m", "final_orientation_error_rad",
           "return_mean", "ep_rew_mean", "rollout_success_rate")
_STEPS_RE = re.compile(r"steps_(\d+)\.zip$")


class SweepError(ValueError):
    """A sweep that cannot run as asked. Attributes: ``path``, ``reason``."""

    def __init__(self, path: Path, reason: str) -> None:
        self.path, self.reason = path, reason
        super().__init__(f"{path}: {reason}")


@dataclass(frozen=True)
class SweepRow:
    """One checkpoint: ``steps`` [env steps]; on the sweep's targets, deterministic:
    ``success_rate`` [-], ``energy_success_j`` [J] (NaN where none succeeded), final errors,
    means over episodes [m], [rad], ``return_mean`` [-] (the undiscounted episode reward, the
    quantity SB3's ``EvalCallback`` ranks by); from training's log, the last value at or before
    ``steps``: ``ep_rew_mean`` [-] (mean return of the last 100 training episodes) and
    ``rollout_success_rate`` [-] (NaN where the run logged none)."""

    steps: int
    success_rate: float
    energy_success_j: float
    final_position_error_m: float
    final_orientation_error_rad: float
    return_mean: float
    ep_rew_mean: float
    rollout_success_rate: float


def checkpoints(run_dir: Path, from_steps: int = 0, to_steps: int | None = None,
                every_steps: int | None = None) -> list[tuple[int, Path]]:
    """The run's ``checkpoints/steps_<n>.zip`` within [from_steps, to_steps], sorted, those
    at a multiple of ``every_steps`` where given."""
    out = []
    for p in (Path(run_dir) / "checkpoints").glob("steps_*.zip"):
        m = _STEPS_RE.search(p.name)
        if not m:
            continue
        n = int(m.group(1))
        if not _in_range(n, from_steps, to_steps, every_steps):
            continue
        out.append((n, p))
    return sorted(out)


def value_at(steps: list[int], values: list[float], at_steps: int) -> float:
    """The last logged value at or before ``at_steps`` (NaN where there is none)."""
    i = int(np.searchsorted(np.asarray(steps), at_steps, side="right")) - 1
    return float(values[i]) if steps and i >= 0 else math.nan


class ReturnRecorder:
    """Wraps a batch controller; per episode, the sum of its rewards until it ends [-]."""

    def __init__(self, inner) -> None:
        self.inner, self.name = inner, inner.name
        self.returns: np.ndarray | None = None
        self.done: np.ndarray | None = None

    def reset(self, env) -> None:
        self.returns, self.done = np.zeros(env.n), np.zeros(env.n, bool)
        self.inner.reset(env)

    def step(self, env, obs: np.ndarray):
        res = self.inner.step(env, obs)
        act = ~self.done
        self.returns[act] += res.reward[act]
        self.done |= act & (res.terminated | res.truncated)
        return res


def evaluate_checkpoint(path: Path, learner: str, env_config, targets, arm, seed: int) -> dict:
    """The deterministic actor of the checkpoint at ``path`` on ``targets`` (kinematic
    environment ``env_config``, the run's own, seeded with the targets' ``seed`` like
    ``training.sac_diagnostics``): ``run_kinematic_episodes``' metrics, with
    ``return_mean`` (the mean episode return)."""
    model = load_sac(learner, path, env=None)
    rec = ReturnRecorder(ActorBatchController(gaussian_actor(model, learner), "deterministic"))
    metrics, _ = run_kinematic_episodes(rec, targets, env_config, arm, progress=False, seed=seed)
    return {**metrics, "return_mean": float(rec.returns.mean())}


def read_rows(csv_path: Path) -> list[SweepRow]:
    """The rows of a sweep's CSV; a SweepError for another header or a torn last line (a
    sweep killed mid-write: remove that line to resume)."""
    if not csv_path.is_file():
        return []
    text = csv_path.read_text()
    if text and not text.endswith("\n"):
        raise SweepError(csv_path, "its last line is torn (a sweep stopped mid-write): remove it to resume")
    reader = csv.DictReader(text.splitlines())
    if reader.fieldnames is not None and tuple(reader.fieldnames) != COLUMNS:
        raise SweepError(csv_path, f"its columns are {reader.fieldnames}, a sweep's are {list(COLUMNS)}")
    try:
        return [SweepRow(int(r["steps"]), *(float(r[k]) for k in COLUMNS[1:])) for r in reader]
    except (TypeError, ValueError) as exc:
        raise SweepError(csv_path, f"a row that is not a sweep's ({exc})") from exc


def _sidecar(run_dir: Path, seed: int, episodes: int) -> dict:
    """What names a sweep: the run (its path and the sha256 of its ``config.json``: a run made
    again at the same path is another run), the targets, the policy, the columns."""
    return {"run": os.path.normpath(str(run_dir)),
            "run_config_sha256": hashlib.sha256((Path(run_dir) / "config.json").read_bytes()).hexdigest(),
            "seed": seed, "episodes": episodes, "policy": "deterministic",
            "environment": "kinematic (the run's config)", "columns": list(COLUMNS)}


def _in_range(n: int, from_steps: int, to_steps: int | None, every_steps: int | None) -> bool:
    return n >= from_steps and (to_steps is None or n <= to_steps) and not (every_steps and n % every_steps)


def sweep(run_dir: Path, out_csv: Path, seed: int, episodes: int, from_steps: int = 0, to_steps: int | None = None,
          every_steps: int | None = None, progress: bool = True) -> list[SweepRow]:
    """Evaluate every checkpoint of the run not yet in ``out_csv`` and append its row (the
    file is flushed after each, so a stopped sweep resumes where it was)."""
    from arm import load_arm_model
    from training.targets import sample_target_set

    run_dir, out_csv = Path(run_dir), Path(out_csv)
    if out_csv.suffix != ".csv":
        raise SweepError(out_csv, "the sweep's file is a .csv (its sidecar is the same name with .json)")
    if seed == REPORT_SEED:
        raise SweepError(out_csv, f"seed {seed} is the report seed: select on other targets, report on {REPORT_SEED}")
    if episodes < 1:
        raise SweepError(out_csv, f"episodes must be >= 1, got {episodes}")
    cfg_path = run_dir / "config.json"
    if not cfg_path.is_file():
        raise SweepError(run_dir, "no config.json (not a training run)")
    side = out_csv.with_suffix(".json")
    meta = _sidecar(run_dir, seed, episodes)  # after the config.json check above
    if side.is_file():
        old = json.loads(side.read_text())
        if old != meta:
            raise SweepError(side, f"made for {old}, asked {meta}: name another --out")
    elif out_csv.exists():
        raise SweepError(out_csv, "exists without its .json sidecar: not a sweep of this run")
    cfg = config_from_dict(json.loads(cfg_path.read_text())["config"])
    todo = checkpoints(run_dir, from_steps, to_steps, every_steps)
    if not todo:
        raise SweepError(run_dir, f"no checkpoints/steps_*.zip in [{from_steps}, {to_steps}]")
    rows = read_rows(out_csv)
    done = {r.steps for r in rows}
    arm = load_arm_model()
    targets = sample_target_set(arm, episodes, seed)
    tb = run_dir / "tb"
    rew = read_tb_scalar(tb, "rollout/ep_rew_mean")
    succ = read_tb_scalar(tb, "rollout/success_rate")
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    side.write_text(json.dumps(meta, indent=1))
    new_file = not out_csv.exists()
    with out_csv.open("a", newline="") as f:
        w = csv.writer(f)
        if new_file:
            w.writerow(COLUMNS)
        for k, (n, path) in enumerate(todo):
            if n in done:
                continue
            m = evaluate_checkpoint(path, cfg.learner, cfg.env, targets, arm, seed)
            e = m["energy_success_j"]["mean"]
            row = SweepRow(n, m["success_rate"], math.nan if e is None else e, m["final_position_error_m"]["mean"],
                           m["final_orientation_error_rad"]["mean"], m["return_mean"], value_at(*rew, n),
                           value_at(*succ, n))
            w.writerow([getattr(row, c) for c in COLUMNS])
            f.flush()
            rows.append(row)
            if progress:
                print(f"[{k + 1}/{len(todo)}] {n} steps: success {100 * row.success_rate:.1f} %, "
                      f"ep_rew_mean {row.ep_rew_mean:.1f}", file=sys.stderr, flush=True)
    # the asked range only: a file may hold more (another range swept into it before)
    return sorted((r for r in rows if _in_range(r.steps, from_steps, to_steps, every_steps)), key=lambda r: r.steps)


def selections(rows: list[SweepRow]) -> dict:
    """The checkpoint each rule picks: ``max_return`` (the paper's rule, sec:lineage: SB3's
    ``EvalCallback``, the highest mean reward of the deterministic policy on held-out
    episodes, here the sweep's), ``max_sweep_success`` (the most successful on the sweep's
    targets), ``max_ep_rew_mean`` (the highest mean return of training's own stochastic
    episodes); and the spread of success over the rows."""
    if not rows:
        return {}
    by_rew = [r for r in rows if math.isfinite(r.ep_rew_mean)]
    s = np.array([r.success_rate for r in rows])
    out = {"checkpoints": len(rows), "steps": [rows[0].steps, rows[-1].steps],
           "success_mean": float(s.mean()), "success_std": float(s.std()), "success_min": float(s.min()),
           "success_max": float(s.max()),
           "max_sweep_success": asdict(max(rows, key=lambda r: (r.success_rate, -r.steps))),
           "max_return": asdict(max(rows, key=lambda r: (r.return_mean, -r.steps)))}
    if by_rew:
        out["max_ep_rew_mean"] = asdict(max(by_rew, key=lambda r: (r.ep_rew_mean, -r.steps)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a training run folder (config.json, checkpoints/, tb/)")
    ap.add_argument("--seed", type=int, required=True, help=f"targets (not the report seed {REPORT_SEED})")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--from-steps", type=int, default=0)
    ap.add_argument("--to-steps", type=int, default=None)
    ap.add_argument("--every-steps", type=int, default=None, help="only checkpoints at multiples of this [steps]")
    ap.add_argument("--out", type=Path, required=True, help="CSV (resumed; its .json sidecar names the sweep)")
    args = ap.parse_args(argv)
    try:
        rows = sweep(args.run, args.out, args.seed, args.episodes, args.from_steps, args.to_steps, args.every_steps)
    except SweepError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    sel = selections(rows)
    print(json.dumps(sel, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
