"""The policy observation, built by the one implementation that training and runtime share.

Layouts (an actor's card names the one it expects):

``paper21`` (eq:state), 21 dims:
    [ 2 (q - q_c)/Dq (7), dq/dq_max (7), e_p/d_norm (3), e_o/pi (3), t_rem (1) ]
``ik28``: ``paper21`` followed by 2 (q_ik - q)/Dq (7), the normalised joint-space
    offset to the admission IK solution q_ik.

Shapes: every array carries a leading batch axis N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arm.kinematics import orientation_error

LAYOUTS: dict[str, int] = {"paper21": 21, "ik28": 28}


class ObservationLayoutError(ValueError):
    """Unknown layout or missing inputs for a layout."""


@dataclass(frozen=True)
class ObservationSpec:
    """Normalisation constants of an observation layout.

    Attributes:
        layout: layout name (a key of :data:`LAYOUTS`).
        q_centre_rad, q_range_rad: joint-range centre and width [rad], (7,).
        dq_max_rad_s: speed normalisation [rad/s].
        d_norm_m: position-error normalisation [m].
        horizon_steps: T [steps] for t_rem = 1 - k/T.
    """

    layout: str
    q_centre_rad: np.ndarray
    q_range_rad: np.ndarray
    dq_max_rad_s: float
    d_norm_m: float
    horizon_steps: int

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            raise ObservationLayoutError(f"unknown observation layout {self.layout!r}; known: {sorted(LAYOUTS)}")

    @property
    def dim(self) -> int:
        return LAYOUTS[self.layout]

    def to_card(self) -> dict:
        return {
            "layout": self.layout,
            "dim": self.dim,
            "q_centre_rad": [float(x) for x in self.q_centre_rad],
            "q_range_rad": [float(x) for x in self.q_range_rad],
            "dq_max_rad_s": self.dq_max_rad_s,
            "d_norm_m": self.d_norm_m,
            "e_o_norm_rad": float(np.pi),
            "horizon_steps": self.horizon_steps,
            "fields": (
                ["q_norm"] * 7 + ["dq_norm"] * 7 + ["e_p_norm"] * 3 + ["e_o_norm"] * 3 + ["t_rem"]
                + (["dq_ik_norm"] * 7 if self.layout == "ik28" else [])
            ),
        }


def build_observation(
    spec: ObservationSpec,
    q_rad: np.ndarray,
    dq_rad_s: np.ndarray,
    p_ee_m: np.ndarray,
    R_ee: np.ndarray,
    p_target_m: np.ndarray,
    R_target: np.ndarray,
    step_index: np.ndarray,
    q_ik_rad: np.ndarray | None = None,
    e_o_rad: np.ndarray | None = None,
) -> np.ndarray:
    """Observation of shape (N, spec.dim) (float32).

    Args:
        q_rad, dq_rad_s: joint state [rad], [rad/s], (N, 7).
        p_ee_m, R_ee: EE pose in the pelvis frame [m], (N, 3) and (N, 3, 3).
        p_target_m, R_target: target pose, same shapes.
        step_index: steps k taken in the episode, (N,); t_rem = 1 - k/T.
        q_ik_rad: IK solution for the target [rad], (N, 7); needed by ``ik28``.
        e_o_rad: precomputed Log(R* R^T) [rad], (N, 3), to avoid recomputing it.
    """
    n = q_rad.shape[0]
    out = np.empty((n, spec.dim), dtype=np.float32)
    out[:, 0:7] = 2.0 * (q_rad - spec.q_centre_rad) / spec.q_range_rad
    out[:, 7:14] = dq_rad_s / spec.dq_max_rad_s
    out[:, 14:17] = (p_target_m - p_ee_m) / spec.d_norm_m
    e_o = orientation_error(R_target, R_ee) if e_o_rad is None else e_o_rad
    out[:, 17:20] = e_o / np.pi
    out[:, 20] = 1.0 - np.asarray(step_index, dtype=float) / spec.horizon_steps
    if spec.layout == "ik28":
        if q_ik_rad is None:
            raise ObservationLayoutError("layout ik28 needs q_ik_rad (the admission IK solution)")
        out[:, 21:28] = 2.0 * (q_ik_rad - q_rad) / spec.q_range_rad
    return out


def observation_single(spec: ObservationSpec, q_rad: np.ndarray, dq_rad_s: np.ndarray, p_ee_m: np.ndarray,
                       p_target_m: np.ndarray, e_o_rad: np.ndarray, step_index: int,
                       q_ik_rad: np.ndarray | None = None) -> np.ndarray:
    """One observation (spec.dim,) float32: :func:`build_observation` for a single state
    (the same expressions, without the batch axis: the control loop's tick). Arguments as
    there, (7,) and (3,) arrays; ``e_o_rad`` is required (the loop has it)."""
    out = np.empty(spec.dim, dtype=np.float32)
    out[0:7] = 2.0 * (q_rad - spec.q_centre_rad) / spec.q_range_rad
    out[7:14] = dq_rad_s / spec.dq_max_rad_s
    out[14:17] = (p_target_m - p_ee_m) / spec.d_norm_m
    out[17:20] = e_o_rad / np.pi
    out[20] = 1.0 - float(step_index) / spec.horizon_steps
    if spec.layout == "ik28":
        if q_ik_rad is None:
            raise ObservationLayoutError("layout ik28 needs q_ik_rad (the admission IK solution)")
        out[21:28] = 2.0 * (q_ik_rad - q_rad) / spec.q_range_rad
    return out
