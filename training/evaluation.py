"""Controller evaluation on the kinematic environment (paper sec:sim_results).

Runs N fixed targets at once in one :class:`BatchedReachEnv` (the same episode logic,
RNEA and power model as training), and reports the metrics of tab:sim_results and
tab:sim_perjoint.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
from tqdm import tqdm

from arm import JOINT_NAMES, ArmModel, load_arm_model
from policy_runtime.minjerk import plan_min_jerk
from power.metrics import energy_metric_arrays
from power import TERM_NAMES
from training.env import BatchedReachEnv, ReachEnvConfig, StepResult
from training.targets import TargetSet, sample_target_set


class BatchController(Protocol):
    """A controller for batched kinematic evaluation."""

    name: str

    def reset(self, env: BatchedReachEnv) -> None: ...

    def step(self, env: BatchedReachEnv, obs: np.ndarray) -> StepResult: ...


class MinJerkBatchController:
    """The min-jerk oracle (sec:minjerk_baseline): tracks q(t) towards the sampled q*.

    Each step commands the effective action that makes the perfect tracker land on
    q((k+1) dt): a = (q((k+1) dt) - q_k) / (dt dq_max).
    """

    name = "minjerk"

    def reset(self, env: BatchedReachEnv) -> None:
        self.plan = plan_min_jerk(env.q, env.q_goal, env.config.mdp.dq_max_rad_s)

    @property
    def planned_duration_s(self) -> np.ndarray:
        return self.plan.duration_s

    def step(self, env: BatchedReachEnv, obs: np.ndarray) -> StepResult:
        mdp = env.config.mdp
        t_next = (env.step_index + 1) * mdp.dt_s
        q_next = self.plan.position(t_next)
        a = (q_next - env.q) / (mdp.dt_s * mdp.dq_max_rad_s)
        return env.step_effective(a)


class ActorBatchController:
    """A frozen actor (observation -> action), e.g. :class:`policy_runtime.actor.FrozenActor`."""

    def __init__(self, actor, name: str = "policy") -> None:
        self.actor = actor
        self.name = name

    def reset(self, env: BatchedReachEnv) -> None:
        pass

    def step(self, env: BatchedReachEnv, obs: np.ndarray) -> StepResult:
        return env.step(self.actor.act(obs))


def summary_stats(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return {"mean": None, "std": None, "median": None, "n": 0}
    return {"mean": float(x.mean()), "std": float(x.std()), "median": float(np.median(x)), "n": int(x.size)}


@dataclass
class EpisodeStats:
    """Per-episode accumulators for N episodes."""

    n: int
    done: np.ndarray = field(init=False)
    success: np.ndarray = field(init=False)
    steps: np.ndarray = field(init=False)
    energy_j: np.ndarray = field(init=False)
    terms_j: dict = field(init=False)
    joint_energy_j: np.ndarray = field(init=False)
    final_pos_m: np.ndarray = field(init=False)
    final_ori_rad: np.ndarray = field(init=False)
    jerk_sq_sum: np.ndarray = field(init=False)
    jerk_count: np.ndarray = field(init=False)
    sat_steps: np.ndarray = field(init=False)
    sat_joint_steps: np.ndarray = field(init=False)
    dq_abs_sum: np.ndarray = field(init=False)
    dq_abs_max: np.ndarray = field(init=False)
    tau_abs_sum: np.ndarray = field(init=False)
    tau_abs_max: np.ndarray = field(init=False)
    prev_ddq: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        n = self.n
        self.done = np.zeros(n, bool); self.success = np.zeros(n, bool); self.steps = np.zeros(n, int)
        self.energy_j = np.zeros(n); self.terms_j = {k: np.zeros(n) for k in TERM_NAMES}
        self.joint_energy_j = np.zeros((n, 7))
        self.final_pos_m = np.zeros(n); self.final_ori_rad = np.zeros(n)
        self.jerk_sq_sum = np.zeros(n); self.jerk_count = np.zeros(n)
        self.sat_steps = np.zeros(n); self.sat_joint_steps = np.zeros((n, 7))
        self.dq_abs_sum = np.zeros((n, 7)); self.dq_abs_max = np.zeros((n, 7))
        self.tau_abs_sum = np.zeros((n, 7)); self.tau_abs_max = np.zeros((n, 7))
        self.prev_ddq = np.zeros((n, 7))

    def record(self, res: StepResult, dt_s: float) -> None:
        act = ~self.done
        info = res.info
        self.steps[act] += 1
        self.energy_j[act] += info["power_w"][act] * dt_s
        for k, v in info["power_terms_w"].items():
            self.terms_j[k][act] += v[act] * dt_s
        self.joint_energy_j[act] += info["power_per_joint_w"][act] * dt_s
        ddq = info["ddq_rad_s2"]
        has_prev = act & (self.steps > 1)
        jerk = (ddq - self.prev_ddq) / dt_s
        self.jerk_sq_sum[has_prev] += np.mean(jerk[has_prev] ** 2, axis=1)
        self.jerk_count[has_prev] += 1
        self.prev_ddq = np.where(act[:, None], ddq, self.prev_ddq)
        sat = info["saturated"]
        self.sat_steps[act] += np.any(sat[act], axis=1)
        self.sat_joint_steps[act] += sat[act]
        dq_abs = np.abs(info["dq_rad_s"]); tau_abs = np.abs(info["tau_nm"])
        self.dq_abs_sum[act] += dq_abs[act]; self.tau_abs_sum[act] += tau_abs[act]
        self.dq_abs_max[act] = np.maximum(self.dq_abs_max[act], dq_abs[act])
        self.tau_abs_max[act] = np.maximum(self.tau_abs_max[act], tau_abs[act])
        self.final_pos_m[act] = info["position_error_m"][act]
        self.final_ori_rad[act] = info["orientation_error_rad"][act]
        self.success[act] |= res.terminated[act]
        self.done |= act & (res.terminated | res.truncated)

    def metrics(self, dt_s: float, baseline_w: float, standby_w: float = 0.0) -> dict:
        """The table's numbers; ``baseline_w``: the power model's subtracted copper loss [W]
        (``PowerModel.baseline_w``), ``standby_w``: the rest of the robot's draw [W], for the
        absolute and battery energies (``power.metrics``)."""
        succ = self.success
        steps = np.maximum(self.steps, 1)
        per_joint = {
            "joint": list(JOINT_NAMES),
            "dq_abs_mean_rad_s": (self.dq_abs_sum / steps[:, None]).mean(axis=0).tolist(),
            "dq_abs_max_rad_s": self.dq_abs_max.max(axis=0).tolist(),
            "saturation_pct": (100.0 * self.sat_joint_steps.sum(axis=0) / steps.sum()).tolist(),
            "tau_abs_mean_nm": (self.tau_abs_sum / steps[:, None]).mean(axis=0).tolist(),
            "tau_abs_max_nm": self.tau_abs_max.max(axis=0).tolist(),
            "energy_mean_j": self.joint_energy_j.mean(axis=0).tolist(),
        }
        terms_mean = {k: float(v.mean()) for k, v in self.terms_j.items()}
        total = sum(terms_mean.values())
        msj = self.jerk_sq_sum / np.maximum(self.jerk_count, 1)
        absolute, battery = energy_metric_arrays(self.energy_j, self.steps * dt_s, baseline_w, standby_w)
        return {
            "episodes": self.n,
            "success_rate": float(succ.mean()),
            "energy_j": summary_stats(self.energy_j),
            "energy_success_j": summary_stats(self.energy_j[succ]),
            "energy_absolute_j": summary_stats(absolute), "energy_battery_j": summary_stats(battery), "standby_w": standby_w,
            "energy_absolute_success_j": summary_stats(absolute[succ]), "energy_battery_success_j": summary_stats(battery[succ]),
            "duration_s": summary_stats(self.steps * dt_s),
            "steps": summary_stats(self.steps),
            "final_position_error_m": summary_stats(self.final_pos_m),
            "final_orientation_error_rad": summary_stats(self.final_ori_rad),
            "msj_rad2_s6": float(msj.mean()),
            "saturation_fraction": float(self.sat_steps.sum() / steps.sum()),
            "energy_terms_j": terms_mean,
            "energy_terms_share_pct": {k: (100.0 * v / total if total else 0.0) for k, v in terms_mean.items()},
            "per_joint": per_joint,
        }


def run_kinematic_episodes(
    controller: BatchController, targets: TargetSet, config: ReachEnvConfig = ReachEnvConfig(),
    arm: ArmModel | None = None, progress: bool = True, seed: int = 0,
) -> tuple[dict, EpisodeStats]:
    """Run one episode per target (all in one batch) and return (metrics, raw stats)."""
    env = BatchedReachEnv(len(targets), config, seed=seed, arm=arm)
    obs = env.reset(targets)
    controller.reset(env)
    stats = EpisodeStats(len(targets))
    dt = config.mdp.dt_s
    for _ in tqdm(range(config.mdp.horizon_steps), desc=f"eval {controller.name}", disable=not progress, leave=False):
        res = controller.step(env, obs)
        stats.record(res, dt)
        obs = res.obs
        if stats.done.all():
            break
    metrics = stats.metrics(dt, env.power.baseline_w, config.reward.standby_power_w)
    metrics["controller"] = controller.name
    if isinstance(controller, MinJerkBatchController):
        metrics["planned_duration_s"] = summary_stats(controller.planned_duration_s)
    return metrics, stats


def evaluate(
    controller_name: str, episodes: int, seed: int, policy_path: str | Path | None = None,
    targets_kind: str = "joint", progress: bool = True, arm: ArmModel | None = None,
) -> dict:
    """Evaluate a named controller on ``episodes`` targets sampled from ``seed`` (kinematic backend)."""
    arm = arm or load_arm_model()
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if targets_kind == "joint":
        targets = sample_target_set(arm, episodes, seed)
    elif targets_kind == "envelope":
        from training.targets import sample_envelope_targets

        targets, _ = sample_envelope_targets(arm, episodes, seed)
    else:
        raise ValueError(f"unknown target distribution {targets_kind!r}; choose joint or envelope")
    if controller_name == "minjerk":
        controller: BatchController = MinJerkBatchController()
        config = ReachEnvConfig()
    elif controller_name == "policy":
        from policy_runtime.actor import load_actor

        actor = load_actor(policy_path)
        controller = ActorBatchController(actor)
        from training.config import env_config_from_card

        config = env_config_from_card(actor.card)
    else:
        raise ValueError(f"unknown controller {controller_name!r}; choose minjerk or policy")
    metrics, _ = run_kinematic_episodes(controller, targets, config, arm, progress, seed)
    metrics.update(backend="kinematic", seed=seed, targets=targets_kind)
    if controller_name == "policy":
        metrics["policy"] = {"path": str(actor.path), "sha256": actor.sha256, "name": actor.name}
    return metrics


def strict_json_value(o):
    """``o`` with every non-finite float (NaN, +-Infinity: no JSON values) as None and numpy
    scalars and arrays as plain Python, for ``json.dumps(..., allow_nan=False)``."""
    if isinstance(o, dict):
        return {k: strict_json_value(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [strict_json_value(v) for v in o]
    if isinstance(o, np.ndarray):
        return strict_json_value(o.tolist())
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not np.isfinite(o):
        return None
    return o


def write_json(metrics: dict, path: str | Path) -> None:
    """Strict JSON (RFC 8259: a metric that has no value, e.g. the energy mean of a run
    without a success, is null, never a bare NaN)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(strict_json_value(metrics), indent=2, allow_nan=False))
