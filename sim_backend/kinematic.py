"""The kinematic perfect tracker (the training assumption, paper eq:q_next)."""

from __future__ import annotations

import numpy as np


def perfect_tracker_step(
    q_rad: np.ndarray, dq_cmd_rad_s: np.ndarray, dt_s: float, q_min_rad: np.ndarray, q_max_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """q_{t+1} = clip(q_t + dq_cmd dt, q_min, q_max); realised dq_{t+1} = (q_{t+1} - q_t)/dt.

    Returns (q_next_rad, dq_next_rad_s).
    """
    q_next = np.clip(q_rad + dq_cmd_rad_s * dt_s, q_min_rad, q_max_rad)
    return q_next, (q_next - q_rad) / dt_s
