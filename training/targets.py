"""Target sampling (paper sec:target_sampling) and fixed target sets for evaluation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arm import ArmModel
from arm.sampling import INIT_BAND_FRACTION, sample_initial_states  # noqa: F401  (re-exported)
from arm.ik import IKMode, IKOptions, solve_ik
from safety.envelope import WorkspaceBox

from safety.envelope import REACHABLE_RESIDUAL_M  # noqa: F401  (re-exported)

#: Targets with ||p*|| <= this are redrawn [m] (sec:target_sampling); admission refuses them too.
from safety.admission import TRAINING_MIN_TARGET_NORM_M as MIN_TARGET_NORM_M  # noqa: E402


@dataclass(frozen=True)
class TargetSet:
    """N reaching problems.

    Attributes:
        q_goal_rad: joint configuration the target was sampled from [rad], (N, 7)
            (the min-jerk oracle's goal; unknown to a Cartesian controller).
        p_target_m: target EE position, pelvis frame [m], (N, 3).
        R_target: target EE rotation (pelvis <- EE), (N, 3, 3).
        q_init_rad: initial joint configuration [rad], (N, 7); initial velocity is 0.
    """

    q_goal_rad: np.ndarray
    p_target_m: np.ndarray
    R_target: np.ndarray
    q_init_rad: np.ndarray

    def __len__(self) -> int:
        return self.q_goal_rad.shape[0]

    def subset(self, idx: np.ndarray) -> "TargetSet":
        return TargetSet(self.q_goal_rad[idx], self.p_target_m[idx], self.R_target[idx], self.q_init_rad[idx])


def sample_joint_targets(arm: ArmModel, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q* ~ U(q_min, q_max), p*, R* = FK(q*), redrawn while ||p*|| <= 0.15 m."""
    q = rng.uniform(arm.q_min_rad, arm.q_max_rad, size=(n, 7))
    p, R = arm.fk_batch(q)
    bad = np.linalg.norm(p, axis=1) <= MIN_TARGET_NORM_M
    while np.any(bad):
        idx = np.flatnonzero(bad)
        q[idx] = rng.uniform(arm.q_min_rad, arm.q_max_rad, size=(len(idx), 7))
        p[idx], R[idx] = arm.fk_batch(q[idx])
        bad[idx] = np.linalg.norm(p[idx], axis=1) <= MIN_TARGET_NORM_M
    return q, p, R


def sample_target_set(arm: ArmModel, n: int, seed: int) -> TargetSet:
    """The paper's evaluation targets: n joint-space targets and initial states from ``seed``."""
    rng = np.random.default_rng(seed)
    q, p, R = sample_joint_targets(arm, n, rng)
    q0 = sample_initial_states(arm, n, rng)
    return TargetSet(q, p, R, q0)


def sample_envelope_targets(arm: ArmModel, n: int, seed: int, box: WorkspaceBox = WorkspaceBox(),
                            max_draws: int = 100_000) -> tuple[TargetSet, np.ndarray]:
    """The restricted task envelope (sec:workspace, sec:hardware protocol).

    A point p* is drawn in the box with x >= 0.1 m; position IK (30 restarts) is solved from
    the initial state; the point is kept only if the residual is < 2 cm, and its target
    rotation is that of the IK solution. Returns (targets with q_goal = the IK solution,
    IK position residuals [m]).
    """
    rng = np.random.default_rng(seed)
    q0_all = sample_initial_states(arm, n, rng)
    q_goal, p_t, R_t, res = [], [], [], []
    draws = 0
    while len(q_goal) < n:
        if draws >= max_draws:
            raise RuntimeError(f"only {len(q_goal)} reachable envelope points in {draws} draws; check the box")
        draws += 1
        p = box.sample(rng, 1)[0]
        sol = solve_ik(arm, p, None, IKMode.POSITION, q_init_rad=q0_all[len(q_goal)], seed=int(rng.integers(2**31)),
                       options=IKOptions(restarts=30))
        if sol.position_residual_m < REACHABLE_RESIDUAL_M:
            _, R = arm.fk(sol.q_rad)
            q_goal.append(sol.q_rad); p_t.append(p); R_t.append(R); res.append(sol.position_residual_m)
    return TargetSet(np.array(q_goal), np.array(p_t), np.array(R_t), q0_all), np.array(res)
