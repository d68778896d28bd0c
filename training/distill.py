"""Distil a clairvoyant teacher into the attractor-gain actor (issue 15, deliverable 3).

The teacher is :mod:`training.oracle.attractor_bound`: per training target, the constant
action of the actor's own family with the least absolute energy to the first entry. The
student is the shipped actor's network (same observation, same action mapping),
initialised from the shipped weights and fitted by behaviour cloning: every observation
of the teacher's episode (up to its first entry) labelled with the teacher's action,
mean squared error on the tanh output. Training targets come from the training seeds'
range (never the selection seed 1,000,003 or the report seed 2026).

``python -m training.distill --targets 200 --seed 11 --out policy_runtime/models/NAME.pt``
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from arm import load_arm_model
from policy_runtime.actor import card_path_for, load_actor, sha256_file
from policy_runtime.torch_actor import MLPActor, write_npz
from training.env import BatchedReachEnv
from training.config import env_config_from_card
from training.oracle.attractor_bound import best_constant_actions
from training.targets import sample_target_set

#: Teacher labels are clipped inside tanh's open range before the loss [-] (atanh(0.999) = 3.8).
LABEL_CLIP = 0.999


def teacher_dataset(targets, config, actions: np.ndarray, arm) -> tuple[np.ndarray, np.ndarray]:
    """(observations (M, obs_dim), labels (M, 7)): the teacher's episodes replayed, every
    step up to and including its first entry (episodes that never enter are left out)."""
    n = len(targets)
    env = BatchedReachEnv(n, config, seed=0, arm=arm)
    obs = env.reset(targets)
    xs, ids, done = [], [], np.zeros(n, bool)
    for _ in range(config.mdp.horizon_steps):
        live = np.flatnonzero(~done)
        xs.append(obs[live].copy()); ids.append(live)
        res = env.step(actions)
        done |= res.terminated
        obs = res.obs
        if done.all():
            break
    x, episode = np.concatenate(xs), np.concatenate(ids)
    keep = done[episode]
    return x[keep].astype(np.float32), np.clip(actions[episode[keep]], -LABEL_CLIP, LABEL_CLIP).astype(np.float32)


def fit(net: MLPActor, x: np.ndarray, y: np.ndarray, epochs: int, lr: float, seed: int) -> list[float]:
    """Behaviour cloning (Adam, minibatch 256); returns the loss per epoch."""
    torch.manual_seed(seed)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    X, Y = torch.from_numpy(x), torch.from_numpy(y)
    losses = []
    for _ in tqdm(range(epochs), desc="distil"):
        perm = torch.randperm(len(X))
        total = 0.0
        for i in range(0, len(X), 256):
            b = perm[i:i + 256]
            loss = torch.mean((net(X[b]) - Y[b]) ** 2)
            opt.zero_grad(); loss.backward(); opt.step()
            total += loss.item() * len(b)
        losses.append(total / len(X))
    return losses


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--targets", type=int, default=200)
    ap.add_argument("--seed", type=int, default=11, help="training-target seed (not 1,000,003 nor 2026)")
    ap.add_argument("--candidates", type=int, default=32)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--teacher-cache", default=None, help="JSON of teacher actions (written, or read if present)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if args.seed in (1_000_003, 2026):
        raise SystemExit("the distillation targets must not be the selection or the report seed")
    torch.set_num_threads(1)
    arm = load_arm_model()
    shipped = load_actor(None, arm)
    config = env_config_from_card(shipped.card)
    targets = sample_target_set(arm, args.targets, args.seed)
    cache = Path(args.teacher_cache) if args.teacher_cache else None
    if cache is not None and cache.is_file():
        rows = json.loads(cache.read_text())
    else:
        rows = best_constant_actions(targets, config, args.candidates, seed=args.seed, arm=arm)
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            cache.write_text(json.dumps(rows))
    actions = np.array([r["best_constant_action"] for r in rows])
    x, y = teacher_dataset(targets, config, actions, arm)
    net = MLPActor(shipped.obs_spec.dim, list(shipped.card["network"]["net_arch"]))
    net.load_state_dict(torch.load(shipped.path, map_location="cpu", weights_only=True))
    losses = fit(net, x, y, args.epochs, args.lr, args.seed)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(net.state_dict(), out)
    card = json.loads(json.dumps(shipped.card))
    card.update(name=out.stem, created_unix_s=time.time(), weights_sha256=sha256_file(out))
    for key in ("evaluation", "weights_npz", "self_check"):  # the teacher's; write_npz writes the student's
        card.pop(key, None)
    card["training"] = {**card["training"], "distillation": {
        "teacher": "training.oracle.attractor_bound: per-target best constant action (absolute energy to first entry)",
        "student_init": shipped.name, "targets": args.targets, "seed": args.seed, "candidates": args.candidates,
        "samples": int(len(x)), "epochs": args.epochs, "lr": args.lr, "final_loss": losses[-1],
        "teacher_energy_abs_j": float(np.mean([r["energy_abs_best_constant_j"] for r in rows]))}}
    card_path_for(out).write_text(json.dumps(card, indent=2))
    write_npz(out)  # the torch-free weights and the self-check reference
    load_actor(out, arm)  # the card and the weights agree
    print(json.dumps(card["training"]["distillation"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
