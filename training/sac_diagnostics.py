"""Why a SAC run succeeds where it does (issue 29): one checkpoint on held-out targets, its
deterministic actor (what the paper's table and our export evaluate) beside its stochastic
one (what training's rollouts ran), and where the deterministic actor's failures end.

    .venv-sbx/bin/python -m training.sac_diagnostics train_runs/paper21_gs4_sbx --checkpoint last \
        --episodes 1000 --seed 2026 --out results/training/paper21_gs4_sbx_diagnostics_50e5.json

Every episode is the kinematic environment of training (``training.env``), the paper's
eq:r_success tolerances (d_p = 4 cm, d_o = 0.15 rad); the stochastic actor samples the
Gaussian of the checkpoint's actor before its tanh with numpy's generator from ``--seed``
(the same draws for SB3 and SBX checkpoints).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from training.config import config_from_dict
from training.env import BatchedReachEnv, StepResult
from training.evaluation import ActorBatchController, run_kinematic_episodes, write_json
from training.learners import load_sac, resolve_checkpoint, sbx_actor_layers

#: a closest approach within this many tolerances (max of e_p/d_p and e_o/d_o) is a near miss [-]
#: (ours: 1.25 = 5 cm / 0.19 rad, a miss a small correction would turn into a success)
NEAR_MISS_TOLERANCES = 1.25
#: target travel bins [m], the start hand position to the target position (ours: 0.1 m
#: wide; the paper's sampling on seed 2026, n = 1000, measured: quartiles 0.33 / 0.43 / 0.52 m,
#: 10 % below 0.23 m, 10 % above 0.60 m, at most 0.74 m)
TRAVEL_BINS_M = (0.0, 0.2, 0.3, 0.4, 0.5, 0.6, 10.0)
#: SAC's log-std clip of both learners (SB3 and SBX ``LOG_STD_MIN/MAX``) [-]
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


class GaussianActor:
    """A SAC checkpoint's actor as numpy: ``mean(obs)`` and ``log_std(obs)`` of the Gaussian
    before the tanh, both (N, 7); ``act(obs)`` is tanh(mean) when ``rng`` is None (the
    deterministic actor) and tanh(mean + exp(log_std) * eps) with eps ~ N(0, 1) from ``rng``
    otherwise (the stochastic actor)."""

    def __init__(self, hidden: list[tuple[np.ndarray, np.ndarray]], mu: tuple[np.ndarray, np.ndarray],
                 log_std: tuple[np.ndarray, np.ndarray], rng: np.random.Generator | None = None) -> None:
        self.hidden, self.mu, self.log_std_head, self.rng = hidden, mu, log_std, rng

    def with_rng(self, rng: np.random.Generator | None) -> "GaussianActor":
        return GaussianActor(self.hidden, self.mu, self.log_std_head, rng)

    def _latent(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float64)
        for w, b in self.hidden:
            x = np.maximum(x @ w + b, 0.0)
        return x

    def mean(self, obs: np.ndarray) -> np.ndarray:
        w, b = self.mu
        return self._latent(obs) @ w + b

    def log_std(self, obs: np.ndarray) -> np.ndarray:
        w, b = self.log_std_head
        return np.clip(self._latent(obs) @ w + b, LOG_STD_MIN, LOG_STD_MAX)

    def act(self, obs: np.ndarray) -> np.ndarray:
        x = self._latent(obs)
        mean = x @ self.mu[0] + self.mu[1]
        if self.rng is None:
            return np.tanh(mean)
        std = np.exp(np.clip(x @ self.log_std_head[0] + self.log_std_head[1], LOG_STD_MIN, LOG_STD_MAX))
        return np.tanh(mean + std * self.rng.standard_normal(mean.shape))


def gaussian_actor(model, learner: str) -> GaussianActor:
    """The actor of an SB3 or SBX SAC ``model`` (its weights as float64 arrays, (in, out))."""
    if learner == "sbx":
        layers = [(k.astype(np.float64), b.astype(np.float64)) for k, b in sbx_actor_layers(model)]
        return GaussianActor(layers[:-2], layers[-2], layers[-1])
    actor = model.policy.actor
    lin = [m for m in actor.latent_pi if hasattr(m, "weight")]

    def wb(m):
        return m.weight.detach().cpu().double().numpy().T.copy(), m.bias.detach().cpu().double().numpy().copy()

    return GaussianActor([wb(m) for m in lin], wb(actor.mu), wb(actor.log_std))


@dataclass
class ApproachRecorder:
    """Wraps a batch controller; per episode, the closest approach to the success region,
    min over its steps of max(e_p / d_p, e_o / d_o) [-] (< 1 inside the tolerance)."""

    inner: ActorBatchController
    closest: np.ndarray | None = None
    done: np.ndarray | None = None
    name: str = field(init=False)

    def __post_init__(self) -> None:
        self.name = self.inner.name

    def reset(self, env: BatchedReachEnv) -> None:
        self.closest, self.done = np.full(env.n, np.inf), np.zeros(env.n, bool)
        self.inner.reset(env)

    def step(self, env: BatchedReachEnv, obs: np.ndarray) -> StepResult:
        res = self.inner.step(env, obs)
        mdp = env.config.mdp
        ratio = np.maximum(res.info["position_error_m"] / mdp.success_position_m,
                           res.info["orientation_error_rad"] / mdp.success_orientation_rad)
        act = ~self.done
        self.closest[act] = np.minimum(self.closest[act], ratio[act])
        self.done |= act & (res.terminated | res.truncated)
        return res


def failure_breakdown(success: np.ndarray, final_pos_m: np.ndarray, final_ori_rad: np.ndarray,
                      closest: np.ndarray, d_p_m: float, d_o_rad: float) -> dict:
    """The failed episodes by what was out of tolerance at the horizon (position only,
    orientation only, both; these partition the failures) and how many came within
    :data:`NEAR_MISS_TOLERANCES` of the region at their closest."""
    fail = ~np.asarray(success, bool)
    pos_bad, ori_bad = final_pos_m >= d_p_m, final_ori_rad >= d_o_rad
    n_fail = int(fail.sum())
    return {
        "failures": n_fail,
        "position_only": int((fail & pos_bad & ~ori_bad).sum()),
        "orientation_only": int((fail & ~pos_bad & ori_bad).sum()),
        "both": int((fail & pos_bad & ori_bad).sum()),
        # ended inside both tolerances yet failed: cannot happen (success terminates the
        # episode); counted so that the categories visibly sum to the failures
        "neither": int((fail & ~pos_bad & ~ori_bad).sum()),
        "near_miss": int((fail & (closest < NEAR_MISS_TOLERANCES)).sum()),
        "near_miss_tolerances": NEAR_MISS_TOLERANCES,
        "final_position_error_m_median": float(np.median(final_pos_m[fail])) if n_fail else None,
        "final_orientation_error_rad_median": float(np.median(final_ori_rad[fail])) if n_fail else None,
    }


def success_by_travel(success: np.ndarray, travel_m: np.ndarray) -> list[dict]:
    """Success rate per bin of :data:`TRAVEL_BINS_M` (hand travel start -> target [m])."""
    rows = []
    for lo, hi in zip(TRAVEL_BINS_M[:-1], TRAVEL_BINS_M[1:]):
        m = (travel_m >= lo) & (travel_m < hi)
        rows.append({"travel_m": [lo, hi], "n": int(m.sum()),
                     "success_rate": float(success[m].mean()) if m.any() else None})
    return rows


def diagnose(run_dir: Path, checkpoint: str, episodes: int, seed: int, samples: int, progress: bool = True) -> dict:
    """The diagnostics of ``checkpoint`` ("last", "best" or a path) of the run in ``run_dir``."""
    from arm import load_arm_model
    from training.targets import sample_target_set

    saved = json.loads((run_dir / "config.json").read_text())
    cfg = config_from_dict(saved["config"])
    ck = resolve_checkpoint(run_dir, checkpoint)
    model = load_sac(cfg.learner, ck, env=None)
    actor = gaussian_actor(model, cfg.learner)
    arm = load_arm_model()
    targets = sample_target_set(arm, episodes, seed)
    p_start, _ = arm.fk_batch(targets.q_init_rad)
    travel_m = np.linalg.norm(targets.p_target_m - p_start, axis=1)
    mdp = cfg.env.mdp
    out: dict = {"run": str(run_dir), "checkpoint": str(ck), "checkpoint_steps": int(model.num_timesteps),
                 "learner": cfg.learner, "episodes": episodes, "seed": seed,
                 "tolerances": {"position_m": mdp.success_position_m, "orientation_rad": mdp.success_orientation_rad}}
    rec = ApproachRecorder(ActorBatchController(actor, "deterministic"))
    m, stats = run_kinematic_episodes(rec, targets, cfg.env, arm, progress, seed)
    out["deterministic"] = {
        "success_rate": m["success_rate"], "energy_success_j": m["energy_success_j"]["mean"],
        "duration_s": m["duration_s"]["mean"],
        "failure": failure_breakdown(stats.success, stats.final_pos_m, stats.final_ori_rad, rec.closest,
                                     mdp.success_position_m, mdp.success_orientation_rad),
        "by_travel": success_by_travel(stats.success, travel_m)}
    det_success = stats.success.copy()
    out["stochastic"] = []
    for k in range(samples):
        rng = np.random.default_rng([seed, k])
        ms, ss = run_kinematic_episodes(ActorBatchController(actor.with_rng(rng), f"stochastic {k}"), targets,
                                        cfg.env, arm, progress, seed)
        out["stochastic"].append({"sample": k, "success_rate": ms["success_rate"],
                                  "energy_success_j": ms["energy_success_j"]["mean"],
                                  "success_where_deterministic_failed": int((ss.success & ~det_success).sum()),
                                  "failure_where_deterministic_succeeded": int((~ss.success & det_success).sum()),
                                  "by_travel": success_by_travel(ss.success, travel_m)})
    return out


def _j(energy_j: float | None) -> str:
    return "no success" if energy_j is None else f"{energy_j:.1f} J"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a training run folder (config.json, checkpoints/)")
    ap.add_argument("--checkpoint", default="last", help="last, best or a model .zip path")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=2026, help="targets (and the stochastic actor's draws)")
    ap.add_argument("--samples", type=int, default=3, help="stochastic evaluations (different draws)")
    ap.add_argument("--out", type=Path, required=True, help="JSON file (refuses to overwrite without --force)")
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)
    if args.out.exists() and not args.force:
        print(f"error: {args.out} exists (committed results are not overwritten; --force)", file=sys.stderr)
        return 2
    if args.episodes < 1 or args.samples < 0:
        print("error: --episodes must be >= 1 and --samples >= 0", file=sys.stderr)
        return 2
    try:
        d = diagnose(args.run, args.checkpoint, args.episodes, args.seed, args.samples)
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    write_json(d, args.out)
    det = d["deterministic"]
    print(f"{d['checkpoint_steps']} steps, {args.episodes} targets (seed {args.seed}): deterministic "
          f"{100 * det['success_rate']:.1f} % ({_j(det['energy_success_j'])} on successes); stochastic "
          + ", ".join(f"{100 * s['success_rate']:.1f} %" for s in d["stochastic"]))
    print(f"failures {det['failure']['failures']}: position only {det['failure']['position_only']}, orientation only "
          f"{det['failure']['orientation_only']}, both {det['failure']['both']}; near misses {det['failure']['near_miss']}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
