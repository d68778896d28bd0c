"""Composition of the arm model and the power model (tau_0 from the model's RNEA)."""

from __future__ import annotations

from pathlib import Path

from arm import ArmModel
from power import PowerModel, load_power_params


def build_power_model(arm: ArmModel, params_path: str | Path | None = None) -> PowerModel:
    """Power model with tau_0 = RNEA(q = 0) of ``arm`` (eq:delta_tau); shipped parameters by default."""
    params = load_power_params(params_path)
    if params.joint_order and tuple(params.joint_order) != tuple(arm.joint_names):
        raise ValueError(f"power parameters are for joints {params.joint_order}, model has {arm.joint_names}")
    return PowerModel(params, arm.tau0_nm())


def predict_min_jerk(arm: ArmModel, power: PowerModel, q_start_rad, q_goal_rad, dt_s: float = 0.01) -> dict:
    """Duration [s] and energy [J] of the min-jerk path q_start -> q_goal under the kinematic
    model (RNEA of the planned motion through the power model), as the admission report's
    prediction. Same discretisation as the environment: tau_k = RNEA(q_k, dq_k, ddq_k)."""
    import numpy as np

    from policy_runtime.minjerk import plan_min_jerk

    plan = plan_min_jerk(q_start_rad, q_goal_rad, float(arm.dq_max_rad_s[0]))
    T = float(plan.duration_s[0])
    n = max(int(np.ceil(T / dt_s)), 1)
    t = np.arange(n + 2) * dt_s
    q = np.stack([plan.position(tk)[0] for tk in t])
    dq = np.diff(q, axis=0) / dt_s            # dq_k = (q_{k+1} - q_k)/dt, n+1 rows
    dq = np.vstack([np.zeros(7), dq])[: n + 1]  # pre-update velocity, dq_0 = 0
    ddq = np.diff(np.vstack([dq, (q[-1] - q[-2]) / dt_s]), axis=0) / dt_s
    tau = arm.rnea_batch(q[: n + 1], dq, ddq[: n + 1])
    e = power.energy(tau, dq, dt_s)
    return {"duration_s": T, "energy_j": e.total_j, "energy_terms_j": e.by_term_j}
