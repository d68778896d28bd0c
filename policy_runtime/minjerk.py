"""Joint-space minimum-jerk trajectory (paper app:minjerk, eq:minjerk).

q(t) = q0 + (q* - q0) (10 xi^3 - 15 xi^4 + 6 xi^5), xi = t/T, with
T = (15/8) max_i |q*_i - q0_i| / dq_max so that the peak joint speed is dq_max.
Vectorised over a leading batch axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Peak of d/dxi (10 xi^3 - 15 xi^4 + 6 xi^5), reached at xi = 1/2 [-].
PEAK_VELOCITY_FACTOR = 15.0 / 8.0


@dataclass(frozen=True)
class MinJerkPlan:
    """Attributes:
    q_start_rad, q_goal_rad: (N, 7) [rad].
    duration_s: T per trajectory (N,) [s]; 0 when start == goal.
    """

    q_start_rad: np.ndarray
    q_goal_rad: np.ndarray
    duration_s: np.ndarray

    def position(self, t_s: float | np.ndarray) -> np.ndarray:
        """q(t) [rad], (N, 7); holds q* for t >= T."""
        T = self.duration_s
        xi = np.clip(np.where(T > 0, np.asarray(t_s, dtype=float) / np.where(T > 0, T, 1.0), 1.0), 0.0, 1.0)
        s = xi**3 * (10.0 - 15.0 * xi + 6.0 * xi * xi)
        return self.q_start_rad + (self.q_goal_rad - self.q_start_rad) * s[..., None]

    def velocity(self, t_s: float | np.ndarray) -> np.ndarray:
        """dq/dt(t) [rad/s], (N, 7)."""
        T = self.duration_s
        safe_T = np.where(T > 0, T, 1.0)
        xi = np.clip(np.asarray(t_s, dtype=float) / safe_T, 0.0, 1.0)
        ds = 30.0 * xi**2 * (1.0 - xi) ** 2 / safe_T * (T > 0)
        return (self.q_goal_rad - self.q_start_rad) * ds[..., None]


def plan_min_jerk(q_start_rad: np.ndarray, q_goal_rad: np.ndarray, dq_max_rad_s: float) -> MinJerkPlan:
    """Plan with T = (15/8) max|dq| / dq_max [s]; inputs (N, 7) or (7,)."""
    q0 = np.atleast_2d(np.asarray(q_start_rad, dtype=float))
    q1 = np.atleast_2d(np.asarray(q_goal_rad, dtype=float))
    if q0.shape != q1.shape or not (np.all(np.isfinite(q0)) and np.all(np.isfinite(q1))):
        raise ValueError("start and goal must be finite arrays of the same shape")
    if dq_max_rad_s <= 0:
        raise ValueError(f"dq_max_rad_s must be positive, got {dq_max_rad_s}")
    T = PEAK_VELOCITY_FACTOR * np.max(np.abs(q1 - q0), axis=-1) / dq_max_rad_s
    return MinJerkPlan(q0, q1, T)
