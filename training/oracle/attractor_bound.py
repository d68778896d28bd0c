"""How low can the shipped actor's action family go? Per target, the best *constant*
action of the attractor-gain actor (per-joint ω_i = ω0 · 2^{a_i}, held for the whole
episode), chosen with the target known: a clairvoyant member of the family the actor
picks its actions from, scored exactly as the actor in the kinematic environment
(absolute energy to the first entry into the success region, the oracle's "region").

Against the oracle (``g1reach oracle``) it splits the actor's gap in two: how far the
family itself is from the physical minimum (a damped joint-space attractor to the IK goal
cannot take the oracle's low-gravity detours), and what a better actor inside the family
could still save. Random search, two rounds per target: ``candidates`` uniform constants
(plus a = -1 and a = 0), then ``candidates`` Gaussian perturbations (σ = 0.25) of the best.

``python -m training.oracle.attractor_bound --episodes 40 --candidates 48 --json PATH``
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from arm import ArmModel, load_arm_model
from training.env import BatchedReachEnv, ReachEnvConfig
from training.targets import TargetSet, sample_target_set

#: Second-round perturbation of the first round's best constant action [-] (chosen: an
#: eighth of the action range [-1, 1]).
REFINE_SIGMA = 0.25


def constant_action_energies(arm: ArmModel, config: ReachEnvConfig, targets: TargetSet, j: int,
                             actions: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Absolute energy to the first entry [J] (``inf`` where it never entered) and steps [-]
    of target ``j`` under each constant action (K, 7) in [-1, 1], one batched environment."""
    k = len(actions)
    sub = targets.subset(np.full(k, j))
    env = BatchedReachEnv(k, config, seed=seed, arm=arm)
    env.reset(sub)
    dt = config.mdp.dt_s
    energy, steps, done = np.zeros(k), np.zeros(k), np.zeros(k, bool)
    for _ in range(config.mdp.horizon_steps):
        res = env.step(actions)
        live = ~done
        energy[live] += (res.info["power_w"][live] + env.power.baseline_w) * dt
        steps[live] += 1
        done |= res.terminated
        if done.all():
            break
    return np.where(done, energy, np.inf), steps


def best_constant_actions(targets: TargetSet, config: ReachEnvConfig, candidates: int = 48, seed: int = 0,
                          arm: ArmModel | None = None, progress: bool = True) -> list[dict]:
    """Per target: the best constant action found, its absolute energy [J] and steps, and
    the constants a = -1 (the slowest attractor) and a = 0 for reference."""
    if config.action_mode != "attractor_gain":
        raise ValueError(f"the bound is for the attractor-gain family, not {config.action_mode!r}")
    if candidates < 3:
        raise ValueError(f"candidates must be >= 3, got {candidates}")
    arm = arm or load_arm_model()
    rng = np.random.default_rng(seed)
    out = []
    for j in tqdm(range(len(targets)), desc="attractor bound", disable=not progress):
        first = np.vstack([np.full((1, 7), -1.0), np.zeros((1, 7)), rng.uniform(-1, 1, (candidates - 2, 7))])
        e1, _ = constant_action_energies(arm, config, targets, j, first, seed + j)
        best = first[int(np.argmin(e1))]
        second = np.clip(best + rng.normal(0.0, REFINE_SIGMA, (candidates, 7)), -1.0, 1.0)
        second[0] = best
        e2, s2 = constant_action_energies(arm, config, targets, j, second, seed + j)
        i = int(np.argmin(e2))
        out.append({"index": j, "energy_abs_best_constant_j": float(e2[i]), "steps_best_constant": int(s2[i]),
                    "best_constant_action": second[i].tolist(),
                    "energy_abs_constant_m1_j": float(e1[0]), "energy_abs_constant_0_j": float(e1[1])})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=40, help="first N targets of the oracle campaign's set")
    ap.add_argument("--seed", type=int, default=2026, help="target seed (the oracle campaign's)")
    ap.add_argument("--set-size", type=int, default=200, help="size of the campaign's target set")
    ap.add_argument("--candidates", type=int, default=48, help="constant actions per round and target")
    ap.add_argument("--oracle", default=None, help="oracle campaign JSON to compare with (same targets)")
    ap.add_argument("--json", required=True)
    args = ap.parse_args(argv)
    from policy_runtime.actor import load_actor
    from training.config import env_config_from_card

    arm = load_arm_model()
    targets = sample_target_set(arm, args.set_size, args.seed)
    n = min(args.episodes, len(targets))
    sub = targets.subset(np.arange(n))
    actor = load_actor(None, arm)
    rows = best_constant_actions(sub, env_config_from_card(actor.card), args.candidates, seed=args.seed, arm=arm)
    best = np.array([r["energy_abs_best_constant_j"] for r in rows])
    summary = {"episodes": n, "seed": args.seed, "candidates": args.candidates, "policy": actor.name,
               "energy_abs_best_constant_j": float(best.mean())}
    if args.oracle:
        ora = json.loads(Path(args.oracle).read_text())["targets"][:n]
        if not np.allclose([t["q_init_rad"] for t in ora], sub.q_init_rad):
            raise SystemExit(f"{args.oracle} was solved on other targets")
        o = np.array([t["region"]["energy_abs_oracle_j"] for t in ora])
        p = np.array([t["region"]["energy_abs_policy_j"] for t in ora])
        summary.update(energy_abs_oracle_j=float(o.mean()), energy_abs_policy_j=float(p.mean()),
                       ratio_best_constant_to_oracle={"mean": float(np.mean(best / o)), "median": float(np.median(best / o))},
                       ratio_policy_to_best_constant={"mean": float(np.mean(p / best)), "median": float(np.median(p / best))},
                       ratio_policy_to_oracle={"mean": float(np.mean(p / o)), "median": float(np.median(p / o))})
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"summary": summary, "targets": rows}, indent=2))
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
