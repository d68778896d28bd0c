"""Admission in a worker process (imports only arm, safety and the energy model: no torch).

Admission (30-restart IK, min-jerk prediction) costs ~10 ms of numpy/Pinocchio per
request; in the service process it would hold the GIL against the 100 Hz control thread.
"""

from __future__ import annotations

import numpy as np

from arm import load_arm_model
from policy_runtime.energy import build_power_model, predict_min_jerk
from safety.admission import AdmissionError, AdmissionLimits, admit

_W: dict = {}


def admission_init(model_path, power_params_path, limits: AdmissionLimits, dt_s: float) -> None:
    """Worker initialiser: load the arm and power models once."""
    arm = load_arm_model(model_path)
    _W.update(arm=arm, power=build_power_model(arm, power_params_path), limits=limits, dt_s=dt_s)


def admission_job(position_m, orientation_wxyz, frame, q_now_rad) -> tuple:
    """('ok', report, p, R, q_ik) or ('rejected', error dict): plain data, picklable."""
    arm = _W["arm"]
    try:
        adm = admit(arm, position_m, orientation_wxyz, frame, np.asarray(q_now_rad), _W["limits"])
    except AdmissionError as exc:
        return ("rejected", exc.to_dict())
    report = adm.to_dict()
    report["predicted_minjerk"] = predict_min_jerk(arm, _W["power"], q_now_rad, adm.ik.q_rad, _W["dt_s"])
    return ("ok", report, adm.p_target_m, adm.R_target, adm.ik.q_rad)
