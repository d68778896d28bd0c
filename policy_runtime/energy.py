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
