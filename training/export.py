"""Export a run's SAC actor: the ``.pt`` (torch), the ``.npz`` (numpy, what the service loads)
and their card; evaluate it."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
from stable_baselines3 import SAC

from arm import JOINT_NAMES, load_arm_model
from policy_runtime.actor import CARD_FORMAT, card_path_for, load_actor, sha256_file
from policy_runtime.artifact import npz_path_for
from policy_runtime.selfcheck import HINT_F32, U_FLOAT32, SelfCheckError, compare, rounding_sigma
from policy_runtime.torch_actor import MLPActor, write_npz
from training.config import config_from_dict, env_config_from_card  # noqa: F401 - env_config_from_card re-exported
from training.env import build_specs
from training.learners import load_sac, resolve_checkpoint, sbx_actor_state_dict


def actor_state_dict(model: SAC) -> dict[str, torch.Tensor]:
    """SB3 actor weights renamed for :class:`MLPActor` (latent_pi.*, mu.*)."""
    sd = model.policy.actor.state_dict()
    return {k: v.detach().clone().cpu() for k, v in sd.items() if k.startswith(("latent_pi.", "mu."))}


def export_run(run_dir: str | Path, out: str | Path, name: str | None = None, checkpoint: str = "best",
               eval_episodes: int = 1000, eval_seed: int = 2026, overwrite: bool = False) -> dict:
    """Write ``out`` (.pt), its ``.npz`` and its card; evaluate on ``eval_episodes`` targets from
    ``eval_seed``. An artifact already there (a shipped, committed one) is a FileExistsError
    and stays as it is, unless ``overwrite``."""
    run_dir, out = Path(run_dir), Path(out)
    there = [p for p in (out, npz_path_for(out), card_path_for(out)) if p.exists()]
    if there and not overwrite:
        raise FileExistsError(f"{', '.join(map(str, there))} exists: an artifact is not overwritten "
                              "(choose another --out, or --force)")
    saved = json.loads((run_dir / "config.json").read_text())
    cfg = config_from_dict(saved["config"])
    state = json.loads((run_dir / "state.json").read_text()) if (run_dir / "state.json").exists() else {}
    model = load_sac(cfg.learner, resolve_checkpoint(run_dir, checkpoint), env=None)
    arm = load_arm_model()
    obs_spec, act_spec = build_specs(arm, cfg.env)
    sd = sbx_actor_state_dict(model) if cfg.learner == "sbx" else actor_state_dict(model)
    net = MLPActor(obs_spec.dim, list(cfg.net_arch))
    net.load_state_dict(sd)  # refuses a shape mismatch
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(sd, out)
    best_eval = json.loads((run_dir / "best" / "eval.json").read_text()) if (run_dir / "best" / "eval.json").exists() else {}
    held_out = {"eval_seed": cfg.eval_seed, "episodes": cfg.eval_episodes,
                "success_rate": best_eval.get("success_rate"),
                "energy_success_j": (best_eval.get("energy_success_j") or {}).get("mean")}
    card = {
        "format": CARD_FORMAT,
        "name": name or out.stem,
        "created_unix_s": time.time(),
        "weights_sha256": sha256_file(out),
        "network": {"kind": "mlp_relu_tanh", "net_arch": list(cfg.net_arch), "obs_dim": obs_spec.dim, "act_dim": 7},
        "observation": obs_spec.to_card(),
        "action": act_spec.to_card(),
        "joint_order": list(JOINT_NAMES),
        "limits": {"q_min_rad": arm.q_min_rad.tolist(), "q_max_rad": arm.q_max_rad.tolist(),
                   "dq_max_rad_s": arm.dq_max_rad_s.tolist(), "torque_limit_nm": arm.torque_limit_nm.tolist()},
        "model_file_sha256": arm.source_sha256,
        "training": {
            "algorithm": "SAC (sbx-rl, JAX)" if cfg.learner == "sbx" else "SAC (stable-baselines3)",
            "config": cfg.to_dict(),
            "seed": saved["seed"],
            "checkpoint": checkpoint,
            "checkpoint_steps": int(model.num_timesteps),
            "run_steps": state.get("steps"),
            "wall_clock_s": state.get("wall_clock_s"),
            # what chose this checkpoint: the held-out selection ("best"), or the run's last
            # checkpoint (the paper's protocol: the checkpoint at the step budget), beside which
            # the selection's best is named, not claimed for these weights
            "selection": ({"criterion": "held-out success rate, then energy on successes", **held_out}
                          if checkpoint == "best" else
                          {"criterion": f"the checkpoint {checkpoint!r}, not the held-out selection",
                           "best_held_out": {"steps": best_eval.get("steps"), **held_out}}),
        },
    }
    card_path_for(out).write_text(json.dumps(card, indent=2))
    write_npz(out)  # the torch-free weights the service loads, and the self-check reference
    card = json.loads(card_path_for(out).read_text())
    if eval_episodes > 0:
        from training.evaluation import evaluate

        m = evaluate("policy", eval_episodes, eval_seed, policy_path=out, progress=True)
        card["evaluation"] = {k: m[k] for k in ("episodes", "seed", "success_rate", "energy_j", "energy_success_j",
                                                "duration_s", "final_position_error_m",
                                                "final_orientation_error_rad", "saturation_fraction",
                                                "energy_terms_j")}
        card_path_for(out).write_text(json.dumps(card, indent=2))
    # round trip: the artifact reproduces the SB3 deterministic actions
    actor = load_actor(out, arm)
    obs = np.random.default_rng(0).normal(size=(64, obs_spec.dim)).astype(np.float32)
    a_sb3, _ = model.predict(obs, deterministic=True)  # SB3's float32 path
    check = compare("sb3_float32_vs_npz_float64", a_sb3, actor.act(obs), rounding_sigma(actor.layers, obs, U_FLOAT32),
                    U_FLOAT32, "SB3's deterministic float32 actions against the exported float64 function", HINT_F32)
    if not check.passed:
        raise SelfCheckError(check, str(out))
    return card
