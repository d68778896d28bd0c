"""Admission in a worker process (imports arm, safety, the energy model and the numpy
actor: no torch).

Admission (30-restart IK, collision checks, the rollout of the chosen controller in the
kinematic model, min-jerk prediction) costs ~20-100 ms of numpy/Pinocchio per request;
in the service process it would hold the GIL against the 100 Hz control thread. The
admission itself is :class:`policy_runtime.admission.ReachAdmission` (campaigns run the
same object in-process); this module gives it a process: the initialiser builds it once,
:func:`admission_job` answers one request with it.
"""

from __future__ import annotations

import os
import signal
import sys

from policy_runtime.admission import ReachAdmission
from safety.admission import AdmissionLimits

_WORKER: dict[str, ReachAdmission] = {}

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
                   parent_pid: int | None = None, actor=None, hand: dict | None = None, thermal=None,
                   optimal: dict | None = None, goal_posture: bool = True) -> None:
    """Worker initialiser: tie the worker's life to the service process (``parent_pid``),
    then build this process's :class:`ReachAdmission` (:meth:`ReachAdmission.load`: the
    arm, power and collision models, once) and warm it up (:meth:`ReachAdmission.warm_up`)."""
    if parent_pid is not None:
        _die_with_parent(parent_pid)
    _WORKER["admission"] = ReachAdmission.load(model_path, power_params_path, limits, dt_s, actor, hand, thermal,
                                               optimal, goal_posture)
    _WORKER["admission"].warm_up()  # the planners and libraries now, not on the first reaches' clock


def worker_admission() -> ReachAdmission:
    """This process's admission (built by :func:`admission_init`)."""
    try:
        return _WORKER["admission"]
    except KeyError:
        raise RuntimeError("admission_init has not run in this process") from None


def admission_job(*args, **kwargs) -> tuple:
    """:meth:`ReachAdmission.job` of this process's admission: ('ok', report, p, R, q_ik,
    plan) or ('rejected', error dict), plain data, picklable."""
    return worker_admission().job(*args, **kwargs)
