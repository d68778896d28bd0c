"""The robot link's check of a command: the five ``JointCommand`` arrays of any object,
each a finite (7,) array, the gains >= 0, else :class:`robot_link.errors.RobotCommandError`
(nothing is published)."""

from __future__ import annotations

import numpy as np

from hw_interface import COMMAND_FIELDS
from robot_link import hg_codec as hg
from robot_link.errors import RobotCommandError

#: Number of arm motors a command drives [-].
N_ARM = len(hg.LEFT_ARM_MOTOR_INDICES)


def joint_array(name: str, value: object) -> np.ndarray:
    """``value`` as a finite float (7,) array, else :class:`RobotCommandError`."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise RobotCommandError(name, "shape", value=type(value).__name__) from None
    if arr.shape != (N_ARM,):
        raise RobotCommandError(name, "shape", value=arr.shape)
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise RobotCommandError(name, "non_finite", int(bad[0]), float(arr[bad[0]]))
    return arr


def command_arrays(command: object) -> tuple[np.ndarray, ...]:
    """(q_target_rad, dq_cmd_rad_s, kp_nm_per_rad, kd_nm_s_per_rad, tau_ff_nm) of any
    object carrying these attributes, each a finite (7,) float array, gains >= 0.

    Raises:
        RobotCommandError: a missing, mis-shaped, non-finite or (gain) negative field.
    """
    out = []
    for name in COMMAND_FIELDS:
        if not hasattr(command, name):
            raise RobotCommandError(name, "missing", value=type(command).__name__)
        out.append(joint_array(name, getattr(command, name)))
    for name, arr in zip(COMMAND_FIELDS[2:4], out[2:4]):
        neg = np.flatnonzero(arr < 0)
        if neg.size:
            raise RobotCommandError(name, "negative", int(neg[0]), float(arr[neg[0]]))
    return tuple(out)
