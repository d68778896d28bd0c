"""Admission in a worker process (imports only arm, safety and the energy model: no torch).

Admission (30-restart IK, min-jerk prediction) costs ~10 ms of numpy/Pinocchio per
request; in the service process it would hold the GIL against the 100 Hz control thread.
"""

from __future__ import annotations

import os
import signal
import sys

import numpy as np

from arm import load_arm_model
from policy_runtime.energy import build_power_model, predict_min_jerk
from safety.admission import AdmissionError, AdmissionLimits, admit

_W: dict = {}


#: prctl(2) option: the signal this process gets when its parent dies (linux/prctl.h).
PR_SET_PDEATHSIG = 1


def _die_with_parent(parent_pid: int) -> None:
    """Linux: have the kernel send SIGTERM to this worker when the service process dies
    (SIGKILL, a crash), so that no orphaned worker outlives it; elsewhere nothing."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
        return  # not fatal: the service's close() stops the worker on a clean shutdown
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(0)


def admission_init(model_path, power_params_path, limits: AdmissionLimits, dt_s: float,
                   parent_pid: int | None = None) -> None:
    """Worker initialiser: tie the worker's life to the service process (``parent_pid``),
    then load the arm and power models once."""
    if parent_pid is not None:
        _die_with_parent(parent_pid)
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
