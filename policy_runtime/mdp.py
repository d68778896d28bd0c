"""Constants of the paper's MDP shared by the training environment and the runtime.

Every value cites the paper section it comes from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arm import DQ_MAX_RAD_S


@dataclass(frozen=True)
class MDPConstants:
    """Attributes:
    dt_s: control period Delta t [s] (sec:mdp).
    horizon_steps: episode length T [steps] (sec:mdp).
    kp_per_s: position gain k_p of eq:dq_desired [1/s] (sec:action_space).
    kd: velocity gain k_d of eq:dq_desired [-] (sec:action_space: 0).
    dq_max_rad_s: joint speed limit [rad/s] (tab:joint_limits).
    d_norm_m: position-error normalisation d_norm [m] (eq:state).
    success_position_m: d_p [m] (eq:r_success).
    success_orientation_rad: d_o [rad] (eq:r_success).
    """

    dt_s: float = 0.01
    horizon_steps: int = 300
    kp_per_s: float = 15.0
    kd: float = 0.0
    dq_max_rad_s: float = DQ_MAX_RAD_S
    d_norm_m: float = 0.5
    success_position_m: float = 0.04
    success_orientation_rad: float = 0.15

    @property
    def dq_step_max_rad(self) -> float:
        """Delta q_max = dq_max / k_p [rad] (sec:action_space: about 0.1667 rad)."""
        return self.dq_max_rad_s / self.kp_per_s


PAPER_MDP = MDPConstants()


def is_success(pos_err_m: np.ndarray, ori_err_rad: np.ndarray, mdp: MDPConstants = PAPER_MDP) -> np.ndarray:
    """(||e_p|| < d_p) and (||e_o|| < d_o), elementwise (eq:r_success)."""
    return (np.asarray(pos_err_m) < mdp.success_position_m) & (np.asarray(ori_err_rad) < mdp.success_orientation_rad)
