"""What one tick hands to telemetry: a fixed-size row (:data:`TICK_DTYPE`), and the
:class:`TickRecord` view that the archive and rerun writers read.

The control thread never builds an object per tick for telemetry. :class:`TickRow` owns a
one-row numpy structured array, preallocated, with a view per field; the tick writes its
values into those views (``np.copyto``, scalar stores), copies the row into the trial's
trace (one row assignment) and hands the same row to the sink. A sink copies what it keeps
before it returns (the row is overwritten at the next tick): a queue puts ``row.copy()``,
the telemetry process's shared-memory ring assigns it into a slot. Telemetry converts rows
to :class:`TickRecord` on its own side (:meth:`TickRecord.from_row`), where the end-effector
quaternion is computed from the rotation matrix (only telemetry needs it).

Field units follow their names; arrays are (7,) unless noted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Names of the energy terms of eq:power, in the order of ``PowerTerms.by_term_w``.
ENERGY_TERMS = ("mechanical", "copper", "coulomb", "viscous", "interaction")
#: Longest observation a row carries [entries] (the largest layout, ``ik28``, has 28;
#: ``policy_runtime.observation.LAYOUTS``); ``obs_dim`` says how many are used.
OBS_MAX = 32
#: Action length [entries] (one per arm joint).
ACT_DIM = 7

TICK_DTYPE = np.dtype([
    ("tick", "<i8"), ("t_s", "<f8"),
    ("q_rad", "<f8", (7,)), ("dq_rad_s", "<f8", (7,)), ("tau_nm", "<f8", (7,)),
    ("q_target_rad", "<f8", (7,)), ("dq_cmd_rad_s", "<f8", (7,)),
    ("kp_nm_per_rad", "<f8", (7,)), ("kd_nm_s_per_rad", "<f8", (7,)), ("tau_ff_nm", "<f8", (7,)),
    ("clamped", "?", (7,)),
    ("p_ee_m", "<f8", (3,)), ("R_ee", "<f8", (3, 3)),
    ("position_error_m", "<f8"), ("orientation_error_rad", "<f8"),
    ("power_terms_w", "<f8", (len(ENERGY_TERMS),)), ("power_w", "<f8"), ("energy_j", "<f8"),
    ("lateness_s", "<f8"), ("compute_s", "<f8"),
    ("obs_dim", "<i4"), ("observation", "<f4", (OBS_MAX,)),
    ("has_action", "?"), ("action", "<f4", (ACT_DIM,)),
    ("saturated", "?"), ("measured_power_w", "<f8"),
])


def new_rows(n: int) -> np.ndarray:
    """``n`` zeroed rows of :data:`TICK_DTYPE` (a trial's trace, a ring)."""
    return np.zeros(int(n), dtype=TICK_DTYPE)


class TickRow:
    """One preallocated row and a view per field (write into the views; no allocation).

    Attributes: ``row`` ((1,) structured array), ``record`` (its ``np.record``, what sinks
    receive: fields by attribute or key, views into the row), and one attribute per array
    field (``q_rad``, ...): (7,) etc. views to ``np.copyto`` into.
    """

    __slots__ = ("row", "record", *(n for n in TICK_DTYPE.names))

    def __init__(self) -> None:
        self.row = new_rows(1)
        self.record = self.row.view(np.recarray)[0]
        for name in TICK_DTYPE.names:
            setattr(self, name, self.row[name][0] if TICK_DTYPE[name].shape else self.row[name])


@dataclass(frozen=True)
class TickRecord:
    """Everything one tick did, as telemetry reads it (arrays (7,) unless noted)."""

    tick: int
    t_s: float
    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    tau_nm: np.ndarray
    q_target_rad: np.ndarray
    dq_cmd_rad_s: np.ndarray
    kp_nm_per_rad: np.ndarray
    kd_nm_s_per_rad: np.ndarray
    tau_ff_nm: np.ndarray
    clamped: np.ndarray
    p_ee_m: np.ndarray
    quat_ee_wxyz: np.ndarray
    position_error_m: float
    orientation_error_rad: float
    power_terms_w: dict
    power_w: float
    energy_j: float
    lateness_s: float
    compute_s: float
    observation: np.ndarray | None = None
    action: np.ndarray | None = None
    measured_power_w: float = float("nan")

    @classmethod
    def from_row(cls, row) -> "TickRecord":
        """A record from a :data:`TICK_DTYPE` row (``np.void``/``np.record``; copies)."""
        from arm.kinematics import matrix_to_quat_wxyz

        n_obs = int(row["obs_dim"])
        return cls(
            int(row["tick"]), float(row["t_s"]), np.array(row["q_rad"]), np.array(row["dq_rad_s"]),
            np.array(row["tau_nm"]), np.array(row["q_target_rad"]), np.array(row["dq_cmd_rad_s"]),
            np.array(row["kp_nm_per_rad"]), np.array(row["kd_nm_s_per_rad"]), np.array(row["tau_ff_nm"]),
            np.array(row["clamped"]), np.array(row["p_ee_m"]), matrix_to_quat_wxyz(np.array(row["R_ee"])),
            float(row["position_error_m"]), float(row["orientation_error_rad"]),
            {n: float(v) for n, v in zip(ENERGY_TERMS, row["power_terms_w"])}, float(row["power_w"]),
            float(row["energy_j"]), float(row["lateness_s"]), float(row["compute_s"]),
            np.array(row["observation"][:n_obs], dtype=float) if n_obs >= 0 else None,
            np.array(row["action"], dtype=float) if bool(row["has_action"]) else None,
            float(row["measured_power_w"]))

    def to_row(self) -> np.ndarray:
        """This record as a (1,) :data:`TICK_DTYPE` array (the rotation from the quaternion)."""
        from arm.kinematics import quat_wxyz_to_matrix

        r = new_rows(1)
        for name in ("tick", "t_s", "q_rad", "dq_rad_s", "tau_nm", "q_target_rad", "dq_cmd_rad_s", "kp_nm_per_rad",
                     "kd_nm_s_per_rad", "tau_ff_nm", "clamped", "p_ee_m", "position_error_m",
                     "orientation_error_rad", "power_w", "energy_j", "lateness_s", "compute_s", "measured_power_w"):
            r[name][0] = getattr(self, name)
        r["R_ee"][0] = quat_wxyz_to_matrix(np.asarray(self.quat_ee_wxyz, float))
        r["power_terms_w"][0] = [float(self.power_terms_w.get(n, 0.0)) for n in ENERGY_TERMS]
        if self.observation is None:
            r["obs_dim"][0] = -1
        else:
            obs = np.asarray(self.observation, dtype=np.float32).ravel()[:OBS_MAX]
            r["obs_dim"][0] = obs.size
            r["observation"][0, :obs.size] = obs
        r["has_action"][0] = self.action is not None
        if self.action is not None:
            r["action"][0] = np.asarray(self.action, dtype=np.float32)
        return r
