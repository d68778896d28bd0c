"""The paper's kinematic reaching environment (sec:rl), batched with numpy.

``BatchedReachEnv`` steps N environments in one process: action mapping, transition,
observation and reward are vectorised; forward kinematics and RNEA are Pinocchio calls
per environment. ``G1ReachEnv`` is the single-environment Gymnasium view of it.

Step order for each environment at step k (state q_k, dq_k):
  a -> (q_tgt, dq_cmd) (eq:q_target-eq:dq_cmd) -> q_{k+1}, dq_{k+1} (eq:q_next)
  -> ddq_k = (dq_{k+1} - dq_k)/dt -> tau_k = RNEA(q_k, dq_k, ddq_k) (eq:rnea)
  -> P_k = P_net(tau_k, dq_k) (eq:power, logged) -> pose at q_{k+1} -> reward r_k.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import gymnasium as gym
import numpy as np

from arm import ArmModel, load_arm_model
from arm.ik import IKOptions, solve_ik
from arm.kinematics import constellation_distance, orientation_error
from policy_runtime.action import ActionSpec, action_to_command, effective_action
from policy_runtime.energy import build_power_model
from policy_runtime.mdp import PAPER_MDP, MDPConstants
from policy_runtime.observation import ObservationSpec, build_observation
from power import PowerModel
from power.metrics import METRICS, metric_power_w
from sim_backend.kinematic import perfect_tracker_step
from training.targets import TargetSet, sample_initial_states, sample_joint_targets

#: |a_i| at or above this counts as a saturated action component [-]. The paper does not
#: define its saturation threshold; we take "within 2 % of the Delta q_max ceiling".
SATURATION_THRESHOLD = 0.98


@dataclass(frozen=True)
class RewardWeights:
    """Reward weights of eq:r_progress-eq:r_success (sec:reward), and alpha of rem:energy_proxy."""

    delta_con: float = 5.0          # progress shaping [1/m^2]
    beta_res: float = 0.1           # residual position penalty [1/m]
    w_con: float = 40.0             # exponential sharpness [1/m^2]
    c_step: float = 0.001           # per-step cost [-]
    lambda_smooth: float = 0.005    # velocity smoothness [s^2/rad^2]
    lambda_tau: float = 5e-5        # torque-norm proxy [1/(N m)^2]
    r_success: float = 700.0        # terminal bonus [-]
    alpha_power_per_j: float = 0.0  # full power model in the reward, alpha * P dt [1/J]; 0 in the paper
    #: which power alpha prices (``power.metrics``): "net" (eq:power, the paper's, baseline
    #: subtracted: pays for dawdling in low-gravity poses), "absolute" (the arm's drivers'
    #: draw, net + PowerModel.baseline_w) or "battery" (absolute + ``standby_power_w``) [-]
    energy_metric: str = "net"
    standby_power_w: float = 0.0    # the rest of the robot's draw for "battery" [W] (setting; measure it)

    def __post_init__(self) -> None:
        if self.energy_metric not in METRICS:
            raise ValueError(f"energy_metric must be one of {METRICS}, got {self.energy_metric!r}")
        if not (np.isfinite(self.standby_power_w) and self.standby_power_w >= 0.0):
            raise ValueError(f"standby_power_w must be finite and >= 0 W, got {self.standby_power_w}")
        if self.standby_power_w > 0.0 and self.energy_metric != "battery":
            raise ValueError(f"standby_power_w = {self.standby_power_w} W is only priced by energy_metric "
                             f"'battery', not {self.energy_metric!r}")

    def priced_power_w(self, net_power_w: np.ndarray, baseline_w: float) -> np.ndarray:
        """The power [W] that ``alpha_power_per_j`` prices, from eq:power's net power [W] and
        the power model's subtracted baseline [W] (``PowerModel.baseline_w``)."""
        return metric_power_w(self.energy_metric, net_power_w, baseline_w, self.standby_power_w)


@dataclass(frozen=True)
class ReachEnvConfig:
    """Everything that defines the environment; defaults are the paper's MDP."""

    mdp: MDPConstants = PAPER_MDP
    reward: RewardWeights = field(default_factory=RewardWeights)
    observation_layout: str = "paper21"
    action_mode: str = "incremental"
    attractor_omega_rad_s: float = 5.0
    residual_scale: float = 0.5
    ik_restarts: int = 30

    @property
    def needs_ik(self) -> bool:
        return self.observation_layout == "ik28" or self.action_mode in ("residual_attractor", "attractor_gain")


def build_specs(arm: ArmModel, config: ReachEnvConfig) -> tuple[ObservationSpec, ActionSpec]:
    """Observation and action specs of an environment configuration."""
    mdp = config.mdp
    obs = ObservationSpec(config.observation_layout, arm.q_centre_rad, arm.q_range_rad,
                          mdp.dq_max_rad_s, mdp.d_norm_m, mdp.horizon_steps)
    act = ActionSpec(config.action_mode, arm.q_min_rad, arm.q_max_rad, mdp.dq_max_rad_s, mdp.kp_per_s, mdp.kd,
                     mdp.dt_s, config.attractor_omega_rad_s, config.residual_scale)
    return obs, act


@dataclass
class StepResult:
    obs: np.ndarray            # (N, obs_dim) float32, after the step (before any reset)
    reward: np.ndarray         # (N,)
    terminated: np.ndarray     # (N,) bool: success
    truncated: np.ndarray      # (N,) bool: horizon reached without success
    info: dict[str, np.ndarray]


class BatchedReachEnv:
    """N kinematic reaching environments stepped together.

    Args:
        num_envs: N.
        config: environment configuration (paper defaults).
        seed: seed of target/initial-state sampling and IK restarts.
        arm: arm model (default: the embedded one); a private copy is used.
        power_model: power model for logging (default: shipped parameters).
    """

    def __init__(self, num_envs: int, config: ReachEnvConfig = ReachEnvConfig(), seed: int = 0,
                 arm: ArmModel | None = None, power_model: PowerModel | None = None) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.n = num_envs
        self.config = config
        self.arm = (arm or load_arm_model()).copy()
        self.power = power_model or build_power_model(self.arm)
        self.obs_spec, self.act_spec = build_specs(self.arm, config)
        self.rng = np.random.default_rng(seed)
        self.ik_options = IKOptions(restarts=config.ik_restarts)
        n = num_envs
        self.q = np.zeros((n, 7)); self.dq = np.zeros((n, 7))
        self.q_goal = np.zeros((n, 7)); self.q_ik = np.zeros((n, 7))
        self.p_target = np.zeros((n, 3)); self.R_target = np.tile(np.eye(3), (n, 1, 1))
        self.p = np.zeros((n, 3)); self.R = np.tile(np.eye(3), (n, 1, 1))
        self.e_o = np.zeros((n, 3))
        self.d_con = np.zeros(n)
        self.step_index = np.zeros(n, dtype=np.int64)
        self.ik_position_residual_m = np.zeros(n)

    @property
    def obs_dim(self) -> int:
        return self.obs_spec.dim

    # ---------------------------------------------------------------- resets
    def reset(self, targets: TargetSet | None = None) -> np.ndarray:
        """Reset all environments (sampled targets, or the given fixed set of N)."""
        return self.reset_indices(np.arange(self.n), targets)

    def reset_indices(self, idx: np.ndarray, targets: TargetSet | None = None) -> np.ndarray:
        """Reset environments ``idx``; returns the full observation (N, obs_dim)."""
        idx = np.asarray(idx, dtype=np.int64)
        if len(idx):
            if targets is None:
                q_goal, p_t, R_t = sample_joint_targets(self.arm, len(idx), self.rng)
                q0 = sample_initial_states(self.arm, len(idx), self.rng)
            else:
                if len(targets) != len(idx):
                    raise ValueError(f"{len(targets)} targets for {len(idx)} environments")
                q_goal, p_t, R_t, q0 = targets.q_goal_rad, targets.p_target_m, targets.R_target, targets.q_init_rad
            self.q_goal[idx], self.p_target[idx], self.R_target[idx] = q_goal, p_t, R_t
            self.q[idx] = q0
            self.dq[idx] = 0.0
            self.step_index[idx] = 0
            if self.config.needs_ik:
                for k, i in enumerate(idx):
                    sol = solve_ik(self.arm, p_t[k], R_t[k], q_init_rad=q0[k],
                                   seed=int(self.rng.integers(2**31)), options=self.ik_options)
                    self.q_ik[i] = sol.q_rad
                    self.ik_position_residual_m[i] = sol.position_residual_m
            else:
                self.q_ik[idx] = q_goal
            self.p[idx], self.R[idx] = self.arm.fk_batch(self.q[idx])
            self.e_o[idx] = orientation_error(self.R_target[idx], self.R[idx])
            self.d_con[idx] = constellation_distance(self.p[idx], self.R[idx], self.p_target[idx], self.R_target[idx])
        return self.observe()

    def observe(self) -> np.ndarray:
        return build_observation(self.obs_spec, self.q, self.dq, self.p, self.R, self.p_target, self.R_target,
                                 self.step_index, self.q_ik, self.e_o)

    # ------------------------------------------------------------------ step
    def step(self, action: np.ndarray) -> StepResult:
        """Advance every environment by one step with policy actions (N, 7) in [-1, 1]."""
        action = np.asarray(action, dtype=float)
        if action.shape != (self.n, 7):
            raise ValueError(f"action must have shape ({self.n}, 7), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError("action contains non-finite values")
        a = effective_action(self.act_spec, action, self.q, self.dq, self.q_ik)
        return self._advance(a)

    def step_effective(self, a_effective: np.ndarray) -> StepResult:
        """Advance with effective actions (already in eq:q_target's [-1, 1]); used by baselines."""
        return self._advance(np.clip(np.asarray(a_effective, dtype=float), -1.0, 1.0))

    def _advance(self, a: np.ndarray) -> StepResult:
        mdp, rw, arm = self.config.mdp, self.config.reward, self.arm
        q, dq = self.q, self.dq
        q_tgt, dq_cmd = action_to_command(self.act_spec, a, q, dq)
        q_next, dq_next = perfect_tracker_step(q, dq_cmd, mdp.dt_s, arm.q_min_rad, arm.q_max_rad)
        ddq = (dq_next - dq) / mdp.dt_s
        tau = arm.rnea_batch(q, dq, ddq)
        terms = self.power.terms(tau, dq)
        power_w = terms.total_w

        p, R = arm.fk_batch(q_next)
        e_p = self.p_target - p
        e_o = orientation_error(self.R_target, R)
        pos_err = np.linalg.norm(e_p, axis=1)
        ori_err = np.linalg.norm(e_o, axis=1)
        d_con = constellation_distance(p, R, self.p_target, self.R_target)
        success = (pos_err < mdp.success_position_m) & (ori_err < mdp.success_orientation_rad)

        smooth = np.sum((dq_next - dq) ** 2, axis=1) * (self.step_index > 0)
        r_terms = {
            "progress": rw.delta_con * (self.d_con - d_con),
            "residual": -rw.beta_res * pos_err,
            "constellation": np.exp(-rw.w_con * d_con),
            "step": np.full(self.n, -rw.c_step),
            "smooth": -rw.lambda_smooth * smooth,
            "torque": -rw.lambda_tau * np.sum(tau * tau, axis=1),
            "power": -rw.alpha_power_per_j * rw.priced_power_w(power_w, self.power.baseline_w) * mdp.dt_s,
            "success": rw.r_success * success,
        }
        reward = sum(r_terms.values())

        self.q, self.dq, self.p, self.R, self.e_o, self.d_con = q_next, dq_next, p, R, e_o, d_con
        self.step_index = self.step_index + 1
        truncated = (self.step_index >= mdp.horizon_steps) & ~success
        info = {
            "tau_nm": tau, "dq_rad_s": dq, "q_target_rad": q_tgt, "dq_cmd_rad_s": dq_cmd,
            "a_effective": a, "power_w": power_w, "power_terms_w": terms.by_term_w(),
            "power_per_joint_w": terms.per_joint_w,
            "position_error_m": pos_err, "orientation_error_rad": ori_err, "d_con_m2": d_con,
            "saturated": np.abs(a) >= SATURATION_THRESHOLD, "success": success,
            "reward_terms": r_terms, "ddq_rad_s2": ddq,
        }
        return StepResult(self.observe(), reward, success, truncated, info)


class G1ReachEnv(gym.Env):
    """Single-environment Gymnasium view of :class:`BatchedReachEnv` (paper sec:rl)."""

    metadata = {"render_modes": []}

    def __init__(self, config: ReachEnvConfig = ReachEnvConfig(), arm: ArmModel | None = None) -> None:
        self._config = config
        self._arm = arm
        self._env = BatchedReachEnv(1, config, 0, arm)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self._env.obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (7,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.rng = np.random.default_rng(seed)
        obs = self._env.reset()
        return obs[0], {"q_goal_rad": self._env.q_goal[0].copy()}

    def step(self, action):
        res = self._env.step(np.asarray(action, dtype=float).reshape(1, 7))
        info = {k: (v[0] if isinstance(v, np.ndarray) else {kk: vv[0] for kk, vv in v.items()})
                for k, v in res.info.items()}
        return res.obs[0], float(res.reward[0]), bool(res.terminated[0]), bool(res.truncated[0]), info
