"""The paper's dynamics validation: PD-gain sweep (tab:kp_sweep, fig:kp_sweep) and the
workspace reachability analysis with restricted-envelope screening (tab:reachability)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from arm import load_arm_model
from arm.ik import IKMode, IKOptions, solve_ik
from safety.envelope import WorkspaceBox
from training.dynamics_eval import run_loop_episodes
from training.evaluation import ActorBatchController, run_kinematic_episodes
from training.targets import REACHABLE_RESIDUAL_M, sample_envelope_targets, sample_target_set

#: The paper's sweep (sec:mujoco_validation): k_p in {30, 50, 100, 400} N m/rad, k_d = k_p / 20.
PAPER_KP_SWEEP = (30.0, 50.0, 100.0, 400.0)
RAD2DEG = 180.0 / np.pi


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def sweep_gains(kps=PAPER_KP_SWEEP, episodes: int = 100, seed: int = 0, policy_path=None,
                out_dir: str | Path = "results/kp_sweep", progress: bool = True) -> dict:
    """Frozen policy in MuJoCo at each k_p (k_d = k_p/20) on the same joint-space targets,
    with the kinematic success on those targets as reference. Writes JSON and a PNG."""
    from policy_runtime.actor import load_actor
    from training.config import env_config_from_card

    arm = load_arm_model()
    targets = sample_target_set(arm, episodes, seed)
    actor = load_actor(policy_path, arm)
    kin, _ = run_kinematic_episodes(ActorBatchController(actor), targets, env_config_from_card(actor.card), arm,
                                    progress=False, seed=seed)
    rows = []
    for kp in tqdm(kps, desc="k_p sweep", disable=not progress):
        # the paper's tables: the arm alone (its MuJoCo validation has no body collisions)
        m = run_loop_episodes("policy", targets, "mujoco", policy_path, kp, kp / 20.0, arm, progress=False, paper=True,
                              collisions=False)
        rows.append({
            "kp": kp, "kd": kp / 20.0, "kinematic_success_pct": 100 * kin["success_rate"],
            "dynamic_success_pct": 100 * m["success_rate"],
            "action_saturation_pct": 100 * m["saturation_fraction"],
            "actuator_saturation_pct": 100 * (m["actuator_saturation_fraction"] or 0.0),
            "clamp_pct": 100 * m["clamp_fraction"],
            "energy_j": m["energy_j"]["mean"],
            "orientation_error_deg": RAD2DEG * m["final_orientation_error_rad"]["mean"],
            "position_error_cm": 100 * m["final_position_error_m"]["mean"],
            "reasons": m["reasons"],
        })
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    result = {"episodes": episodes, "seed": seed, "policy": {"name": actor.name, "sha256": actor.sha256}, "rows": rows}
    (out_dir / "kp_sweep.json").write_text(json.dumps(result, indent=2))
    plot_kp_sweep(result, out_dir / "kp_sweep.png")
    return result


def plot_kp_sweep(result: dict, path: str | Path) -> None:
    """fig:kp_sweep from a ``sweep_gains`` result: (a) success vs k_p, (b) saturation and energy."""
    plt = _plt()
    rows = result["rows"]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    k = [r["kp"] for r in rows]
    a1.plot(k, [r["dynamic_success_pct"] for r in rows], "o-", label="MuJoCo")
    a1.plot(k, [r["kinematic_success_pct"] for r in rows], "k--", label="kinematic (same targets)")
    a2.plot(k, [r["actuator_saturation_pct"] for r in rows], "o-", label="actuator saturation [%]")
    a2.plot(k, [r["action_saturation_pct"] for r in rows], "s-", label="action saturation [%]")
    for ax in (a1, a2):
        ax.set_xscale("log")
        ax.set_xticks(k, [f"{x:g}" for x in k])
        ax.minorticks_off()
        ax.set_xlabel("k_p [N m/rad] (k_d = k_p/20)")
    a1.set_ylabel("success [%]"); a1.legend(); a1.set_title("(a) success vs k_p")
    a2.set_ylabel("[%]")
    ax = a2.twinx(); ax.plot(k, [r["energy_j"] for r in rows], "r^-", label="energy [J]"); ax.set_ylabel("energy [J]")
    a2.legend(loc="upper left"); ax.legend(loc="lower right"); a2.set_title("(b) saturation and energy")
    fig.suptitle(f"policy {result['policy']['name']}, n = {result['episodes']}")
    fig.tight_layout(); fig.savefig(path, dpi=120); plt.close(fig)


def reachability(n_points: int = 80, seed: int = 0, screening=(20, 200), policy_path=None,
                 box: WorkspaceBox = WorkspaceBox(), out_dir: str | Path = "results/reachability",
                 progress: bool = True) -> dict:
    """tab:reachability: position IK (30 restarts) on n points of the box, then the frozen
    policy in MuJoCo (k_p 50, k_d 1.5) on the restricted reachable envelope."""
    arm = load_arm_model()
    rng = np.random.default_rng(seed)
    pts = box.sample(rng, n_points, restricted=False)
    res = np.array([solve_ik(arm, p, None, IKMode.POSITION, seed=seed + i, options=IKOptions(restarts=30)).position_residual_m
                    for i, p in enumerate(tqdm(pts, desc="position IK", disable=not progress))])
    reach = res < REACHABLE_RESIDUAL_M
    miss = res[~reach]
    out = {
        "box": {"lower_m": box.lower_m, "upper_m": box.upper_m, "min_x_m": box.min_x_m},
        "n_points": n_points, "reachable": int(reach.sum()), "reachable_pct": 100.0 * reach.mean(),
        "miss_median_m": float(np.median(miss)) if miss.size else None,
        "miss_p90_m": float(np.percentile(miss, 90)) if miss.size else None,
        "miss_max_m": float(miss.max()) if miss.size else None,
        "screening": [],
    }
    for n in screening:
        targets, ik_res = sample_envelope_targets(arm, n, seed + 1000 + n, box)
        m = run_loop_episodes("policy", targets, "mujoco", policy_path, 50.0, 1.5, arm, progress=progress, paper=True,
                              collisions=False)  # the paper's table: the arm alone
        out["screening"].append({
            "n": n, "success_pct": 100 * m["success_rate"],
            "position_error_cm_median": 100 * m["final_position_error_m"]["median"],
            "orientation_error_deg_median": RAD2DEG * m["final_orientation_error_rad"]["median"],
            "energy_j_mean": m["energy_j"]["mean"], "ik_residual_cm_mean": 100 * float(np.mean(ik_res)),
            "reasons": m["reasons"], "policy": m.get("policy"),
        })
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "reachability.json").write_text(json.dumps(out, indent=2))
    plt = _plt()
    fig = plt.figure(figsize=(10, 4))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.scatter(*pts[reach].T, c="g", label="reachable < 2 cm")
    ax.scatter(*pts[~reach].T, c="r", label="unreachable")
    ax.set_xlabel("x [m]"); ax.set_ylabel("y [m]"); ax.set_zlabel("z [m]"); ax.legend(); ax.set_title("box points (pelvis frame)")
    a2 = fig.add_subplot(1, 2, 2)
    a2.hist(100 * res, bins=20); a2.axvline(2.0, color="k", ls="--"); a2.set_xlabel("position IK residual [cm]")
    a2.set_ylabel("points"); a2.set_title("IK residual (30 restarts)")
    fig.tight_layout(); fig.savefig(out_dir / "reachability.png", dpi=120); plt.close(fig)
    return out
