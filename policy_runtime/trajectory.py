"""A planned joint trajectory with piecewise-constant acceleration (the energy oracle's
transcription, ``policy_runtime.oracle.problem``), sampled by the ``optimal`` controller on the
control thread: plain numpy, no solver."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class TrajectoryError(ValueError):
    """A malformed trajectory. Attributes: field, why."""

    def __init__(self, field: str, why: str) -> None:
        self.field, self.why = field, why
        super().__init__(f"trajectory {field}: {why}")


@dataclass(frozen=True)
class PiecewiseQuadratic:
    """N intervals of length ``h_s``; in interval i, q(t) = q_i + dq_i s + ddq_i s^2 / 2,
    s = t - i h.

    Attributes:
        q_rad, dq_rad_s: node positions [rad] and velocities [rad/s], (N + 1, n).
        ddq_rad_s2: interval accelerations [rad/s^2], (N, n).
        h_s: interval length [s].
    """

    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    ddq_rad_s2: np.ndarray
    h_s: float

    def __post_init__(self) -> None:
        q, dq, ddq = (np.asarray(a, dtype=float) for a in (self.q_rad, self.dq_rad_s, self.ddq_rad_s2))
        if q.ndim != 2 or q.shape[0] < 2:
            raise TrajectoryError("q_rad", f"needs shape (N + 1, n) with N >= 1, got {q.shape}")
        if dq.shape != q.shape or ddq.shape != (q.shape[0] - 1, q.shape[1]):
            raise TrajectoryError("shapes", f"q {q.shape}, dq {dq.shape}, ddq {ddq.shape}: need (N+1, n), (N+1, n), (N, n)")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq)) and np.all(np.isfinite(ddq))):
            raise TrajectoryError("values", "not all finite")
        if not (math.isfinite(self.h_s) and self.h_s > 0):
            raise TrajectoryError("h_s", f"must be a positive number of seconds, got {self.h_s!r}")
        object.__setattr__(self, "q_rad", q)
        object.__setattr__(self, "dq_rad_s", dq)
        object.__setattr__(self, "ddq_rad_s2", ddq)

    @property
    def duration_s(self) -> float:
        return self.h_s * self.ddq_rad_s2.shape[0]

    def _at(self, t_s):
        t = np.clip(np.asarray(t_s, dtype=float), 0.0, self.duration_s)
        i = np.minimum((t / self.h_s).astype(int), self.ddq_rad_s2.shape[0] - 1)
        return i, (t - i * self.h_s)[..., None]

    def position(self, t_s) -> np.ndarray:
        """q(t) [rad] at times ``t_s`` [s] (clamped to [0, T]), shape t.shape + (n,)."""
        i, s = self._at(t_s)
        return self.q_rad[i] + self.dq_rad_s[i] * s + 0.5 * self.ddq_rad_s2[i] * s * s

    def velocity(self, t_s) -> np.ndarray:
        """dq/dt(t) [rad/s]; 0 beyond T only if the trajectory ends at rest."""
        i, s = self._at(t_s)
        v = self.dq_rad_s[i] + self.ddq_rad_s2[i] * s
        return np.where(np.asarray(t_s, dtype=float)[..., None] >= self.duration_s, self.dq_rad_s[-1], v)

    def sample(self, dt_s: float) -> np.ndarray:
        """Positions on the control grid [rad], (K + 1, n): q(k dt) for k < K and q(T) last,
        K = ceil(T / dt) (the last step lands on the end node)."""
        K = max(1, int(math.ceil(self.duration_s / dt_s - 1e-9)))
        return self.position(np.minimum(np.arange(K + 1) * dt_s, self.duration_s))

    def to_dict(self) -> dict:
        return {"q_rad": self.q_rad.tolist(), "dq_rad_s": self.dq_rad_s.tolist(),
                "ddq_rad_s2": self.ddq_rad_s2.tolist(), "h_s": float(self.h_s)}

    @classmethod
    def from_dict(cls, d: dict) -> "PiecewiseQuadratic":
        try:
            return cls(np.asarray(d["q_rad"], float), np.asarray(d["dq_rad_s"], float),
                       np.asarray(d["ddq_rad_s2"], float), float(d["h_s"]))
        except (KeyError, TypeError) as exc:
            raise TrajectoryError("dict", f"missing or malformed field: {exc}") from exc
