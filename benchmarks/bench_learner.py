"""The SAC learner at the paper's shape, SB3 (torch) against SBX (JAX) side by side (issue 29).

The learner shape is configs/paper21_gs4.toml's (tab:sac_hyperparams): 21-dim observation,
7-dim action, 8 environments, MLP 256x256, batch 256, train_freq 1, 4 gradient steps per
update. Each candidate runs in its own process (JAX reads its thread flags once), pinned with
``taskset`` to one core (one torch / XLA thread) and to both cores (two threads), on:

* ``dummy``: an environment that returns random observations at no cost, so only the learner
  (action selection, replay sampling, the gradient steps) is timed: ms per gradient step;
* ``real``: the paper's kinematic environment (``training.vec_env.ReachVecEnv``): env steps/s.

Each timed ``learn`` starts after a filled buffer and one untimed warm-up ``learn`` (SBX's JIT
compilation, torch.compile's tracing). Run from the repository root:

    nice -n 10 python benchmarks/bench_learner.py [--steps 2000] [--out results/training/]

``--learners`` picks among ``sb3``, ``sb3_compile`` (SB3 with ``torch.compile`` on its actor
and critic networks) and ``sbx``; a candidate whose library is missing is reported, not run.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "paper21_gs4.toml"
#: random environment steps that fill the replay buffer before any timing [env steps]
FILL_STEPS = 1024
#: untimed warm-up after the fill (JIT compilation, allocator warm-up) [env steps]
WARMUP_STEPS = 256
#: the paper-shaped dummy episode length [vector steps]; the real one is PAPER_MDP's horizon
DUMMY_EPISODE_STEPS = 200
CANDIDATES = ("sb3", "sb3_compile", "sbx")
#: taskset core lists and the matching thread counts
CORE_LAYOUTS = {"1core": ("0", 1), "2cores": ("0,1", 2)}


def _dummy_env(n_envs: int, obs_dim: int, act_dim: int, seed: int):
    """A VecEnv of the paper's spaces whose step costs nothing (random observations)."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv

    class DummyReachVecEnv(VecEnv):
        def __init__(self) -> None:
            super().__init__(n_envs, gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
                             gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32))
            self.rng = np.random.default_rng(seed)
            self.t = 0

        def reset(self):
            return self.rng.standard_normal((n_envs, obs_dim)).astype(np.float32)

        def step_async(self, actions) -> None:
            self.t += 1

        def step_wait(self):
            obs = self.rng.standard_normal((n_envs, obs_dim)).astype(np.float32)
            done = np.full(n_envs, self.t % DUMMY_EPISODE_STEPS == 0)
            infos = [{"terminal_observation": obs[i], "TimeLimit.truncated": True} if done[i] else {}
                     for i in range(n_envs)]
            return obs, self.rng.standard_normal(n_envs).astype(np.float32), done, infos

        def close(self) -> None:
            pass

        def get_attr(self, attr_name, indices=None):
            return [None] * n_envs

        def set_attr(self, attr_name, value, indices=None) -> None:
            pass

        def env_method(self, method_name, *args, indices=None, **kwargs):
            return [None] * n_envs

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * n_envs

        def seed(self, seed=None):
            return [seed] * n_envs

    return DummyReachVecEnv()


def worker(candidate: str, env_kind: str, threads: int, steps: int) -> dict:
    """One timed measurement in this process (the caller pinned it with taskset)."""
    import torch

    from training.config import load_config
    from training.learners import build_sac
    from training.vec_env import ReachVecEnv

    torch.set_num_threads(threads)
    learner = "sbx" if candidate == "sbx" else "sb3"
    cfg = load_config(CONFIG, learner=learner, learning_starts=FILL_STEPS, torch_threads=threads)
    if env_kind == "dummy":
        env = _dummy_env(cfg.n_envs, 21, 7, seed=0)
    else:
        env = ReachVecEnv(cfg.n_envs, cfg.env, seed=0)
    model = build_sac(cfg, env, seed=0)
    if candidate == "sb3_compile":
        pol = model.policy
        pol.actor.latent_pi = torch.compile(pol.actor.latent_pi)
        pol.critic.q_networks = torch.nn.ModuleList(torch.compile(q) for q in pol.critic.q_networks)
        pol.critic_target.q_networks = torch.nn.ModuleList(
            torch.compile(q) for q in pol.critic_target.q_networks)
    t0 = time.perf_counter()
    model.learn(FILL_STEPS + WARMUP_STEPS)
    warmup_s = time.perf_counter() - t0
    n0 = model.num_timesteps
    t0 = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    wall_s = time.perf_counter() - t0
    env_steps = model.num_timesteps - n0
    grad_steps = env_steps // cfg.n_envs // cfg.train_freq * cfg.gradient_steps
    return {"candidate": candidate, "env": env_kind, "threads": threads, "env_steps": env_steps,
            "gradient_steps": grad_steps, "wall_s": round(wall_s, 3), "fill_and_warmup_s": round(warmup_s, 2),
            "ms_per_gradient_step": round(1e3 * wall_s / grad_steps, 3),
            "env_steps_per_s": round(env_steps / wall_s, 1)}


def _versions() -> dict:
    out = {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count()}
    for name in ("numpy", "torch", "stable_baselines3", "sbx", "jax", "jaxlib", "flax", "optax"):
        try:
            mod = __import__(name)
            out[name] = getattr(mod, "__version__", "?")
        except ImportError:
            out[name] = None
    try:
        out["cpu_model"] = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo")
                                if line.startswith("model name"))
    except (OSError, StopIteration):
        out["cpu_model"] = None
    return out


def _table(rows: list[dict]) -> str:
    lines = ["| learner | cores (threads) | dummy env: ms / gradient step | dummy env: env steps/s "
             "| real env: env steps/s | speed-up vs SB3 (real env) |", "|---|---|---|---|---|---|"]
    base = {r["layout"]: r for r in rows if r["candidate"] == "sb3" and r["env"] == "real" and "error" not in r}
    by = {}
    for r in rows:
        by.setdefault((r["candidate"], r["layout"]), {})[r["env"]] = r
    for (cand, layout), d in by.items():
        dm, re_ = d.get("dummy", {}), d.get("real", {})
        if "error" in dm or "error" in re_:
            lines.append(f"| {cand} | {layout} | failed: {(dm.get('error') or re_.get('error'))[:60]} | | | |")
            continue
        b = base.get(layout)
        sp = f"{re_['env_steps_per_s'] / b['env_steps_per_s']:.2f}x" if b and re_ else "-"
        lines.append(f"| {cand} | {layout} ({dm.get('threads', '-')}) | {dm.get('ms_per_gradient_step', '-')} "
                     f"| {dm.get('env_steps_per_s', '-')} | {re_.get('env_steps_per_s', '-')} | {sp} |")
    return "\n".join(lines)


def _run_worker(args, cand: str, env_kind: str, cores: str, threads: int) -> dict:
    py = args.python_sbx if cand == "sbx" else sys.executable
    env = dict(os.environ, PYTHONPATH=str(REPO))
    if threads == 1:
        env["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    cmd = ["taskset", "-c", cores, py, __file__, "--worker", cand, env_kind, str(threads), "--steps", str(args.steps)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO)
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()
        return {"candidate": cand, "env": env_kind, "threads": threads, "error": tail[-1] if tail else "failed"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _median_rows(runs: list[dict]) -> list[dict]:
    """One row per (candidate, layout, env): the median over repetitions, and the spread."""
    groups: dict = {}
    for r in runs:
        groups.setdefault((r["candidate"], r["layout"], r["env"]), []).append(r)
    rows = []
    for (cand, layout, env_kind), rs in groups.items():
        ok = [r for r in rs if "error" not in r]
        if not ok:
            rows.append({**rs[0], "reps": len(rs)})
            continue
        ms = [r["ms_per_gradient_step"] for r in ok]
        sps = [r["env_steps_per_s"] for r in ok]
        rows.append({"candidate": cand, "layout": layout, "env": env_kind, "taskset": ok[0]["taskset"],
                     "threads": ok[0]["threads"], "reps": len(ok),
                     "ms_per_gradient_step": round(float(np.median(ms)), 2),
                     "ms_per_gradient_step_range": [min(ms), max(ms)],
                     "env_steps_per_s": round(float(np.median(sps)), 1),
                     "env_steps_per_s_range": [min(sps), max(sps)]})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", nargs=3, metavar=("CANDIDATE", "ENV", "THREADS"), help=argparse.SUPPRESS)
    ap.add_argument("--steps", type=int, default=2000, help="timed env steps per measurement")
    ap.add_argument("--reps", type=int, default=2, help="repetitions (sb3_compile: one)")
    ap.add_argument("--learners", default="sb3,sb3_compile,sbx", help=f"comma-separated, of {CANDIDATES}")
    sbx_venv = REPO / ".venv-sbx" / "bin" / "python"  # scripts/sbx_venv.sh
    ap.add_argument("--python-sbx", default=str(sbx_venv) if sbx_venv.exists() else sys.executable,
                    help="the interpreter that has sbx-rl (a venv with the [train] extra)")
    ap.add_argument("--out", default=str(REPO / "results" / "training"))
    args = ap.parse_args()
    if args.worker:
        cand, env_kind, threads = args.worker
        print(json.dumps(worker(cand, env_kind, int(threads), args.steps)))
        return 0
    runs = []
    for rep in range(args.reps):  # candidates alternate, so a load change hits them alike
        for layout, (cores, threads) in CORE_LAYOUTS.items():
            for cand in args.learners.split(","):
                if cand not in CANDIDATES:
                    raise SystemExit(f"unknown learner {cand!r}: one of {CANDIDATES}")
                if cand == "sb3_compile" and rep > 0:
                    continue  # its tracing costs about a minute a process: one repetition
                for env_kind in ("dummy", "real"):
                    row = _run_worker(args, cand, env_kind, cores, threads)
                    runs.append({**row, "layout": layout, "taskset": cores, "rep": rep})
                    sys.stderr.write(json.dumps(runs[-1]) + "\n")
    rows = _median_rows(runs)
    py_sbx_versions = subprocess.run([args.python_sbx, "-c", "import json,sys;sys.path.insert(0,%r);"
                                      "from benchmarks.bench_learner import _versions;print(json.dumps(_versions()))"
                                      % str(REPO)], capture_output=True, text=True)
    doc = {"date": dt.date.today().isoformat(), "config": str(CONFIG.relative_to(REPO)),
           "shape": {"obs_dim": 21, "act_dim": 7, "n_envs": 8, "net_arch": [256, 256], "batch_size": 256,
                     "train_freq": 1, "gradient_steps": 4},
           "timed_env_steps": args.steps, "fill_steps": FILL_STEPS, "warmup_steps": WARMUP_STEPS,
           "load_average_at_end": os.getloadavg(),
           "versions": json.loads(py_sbx_versions.stdout) if py_sbx_versions.returncode == 0 else _versions(),
           "rows": rows, "runs": runs, "table_md": _table(rows)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"learner_bench_{doc['date']}.json"
    path.write_text(json.dumps(doc, indent=2))
    print(doc["table_md"])
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
