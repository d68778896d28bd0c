"""The minimum-energy reach's trajectory: one quintic B-spline per joint over normalised time.

q(t) = sum_k P_k N_k(t / T), t in [0, T], with N_k the clamped uniform quintic B-spline
basis on s in [0, 1] (de Boor). The first three and the last three control points are fixed
by the boundary state: q(0) = q0, dq(0) = dq0, ddq(0) = 0 (the measured start, also from
motion) and q(T) = q_goal, dq(T) = ddq(T) = 0 (arrive and stay); the interior ones are the
planner's decision variables. A quintic is the lowest degree whose second derivative is
continuous with position, speed and acceleration fixed at both ends, so the commanded
acceleration (the torque) has no jump.

Two properties the planner relies on (convex hull of a B-spline): the curve stays within
the per-joint range of its control points, and its derivative is a quartic B-spline whose
control points are scaled differences of these, so limits on positions and speeds become
linear inequalities on the control points.

Plain numpy and scipy: :class:`SplineTrajectory` is what the control thread samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.interpolate import BSpline

#: Degree of the spline [-] (see the module docstring: quintic).
DEGREE = 5
#: Control points fixed by each end's state (position, speed, acceleration) [-].
FIXED_PER_END = 3


class SplineError(ValueError):
    """A malformed spline or trajectory. Attributes: field, why."""

    def __init__(self, field: str, why: str) -> None:
        self.field, self.why = field, why
        super().__init__(f"spline {field}: {why}")


def clamped_knots(n_ctrl: int, degree: int = DEGREE) -> np.ndarray:
    """Clamped uniform knot vector on [0, 1] for ``n_ctrl`` control points [-]."""
    if n_ctrl < 2 * FIXED_PER_END + 1:
        raise SplineError("n_ctrl", f"{n_ctrl}: needs >= {2 * FIXED_PER_END + 1} (one free point between the ends)")
    interior = np.linspace(0.0, 1.0, n_ctrl - degree + 1)[1:-1]
    return np.concatenate([np.zeros(degree + 1), interior, np.ones(degree + 1)])


@dataclass(frozen=True)
class SplineBasis:
    """Design matrices of the basis at the nodes ``s`` (normalised time, [0, 1]).

    Attributes:
        n_ctrl: control points per joint [-].
        s: node times [-], (M,).
    Derived (cached): ``B[d]`` the d-th derivative (d/ds) of every basis function at the
    nodes, (M, n_ctrl); ``start_map`` / ``end_map`` the 3x3 maps from an end's (q, q', q'')
    in s to its three fixed control points.
    """

    n_ctrl: int
    s: np.ndarray

    @cached_property
    def knots(self) -> np.ndarray:
        return clamped_knots(self.n_ctrl)

    @cached_property
    def B(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        spl = BSpline(self.knots, np.eye(self.n_ctrl), DEGREE, extrapolate=False)
        s = np.clip(np.asarray(self.s, float), 0.0, 1.0)
        out = []
        for d in range(3):
            f = spl if d == 0 else spl.derivative(d)
            v = f(s)
            v[np.isnan(v)] = 0.0
            # BSpline's right end is open: evaluate s = 1 as the limit from the left
            at_end = s >= 1.0
            if at_end.any():
                v[at_end] = f(np.nextafter(1.0, 0.0))
            out.append(v)
        return tuple(out)

    def _end_map(self, at: float, cols: slice) -> np.ndarray:
        spl = BSpline(self.knots, np.eye(self.n_ctrl), DEGREE)
        x = min(at, np.nextafter(1.0, 0.0))
        rows = np.stack([spl(x), spl.derivative(1)(x), spl.derivative(2)(x)])[:, cols]  # (3 conditions, 3 points)
        return np.linalg.inv(rows)

    @cached_property
    def start_map(self) -> np.ndarray:
        """(3, 3): the first three control points from (q(0), q'(0), q''(0))."""
        return self._end_map(0.0, slice(0, FIXED_PER_END))

    @cached_property
    def end_map(self) -> np.ndarray:
        """(3, 3): the last three control points from (q(1), q'(1), q''(1))."""
        return self._end_map(1.0, slice(self.n_ctrl - FIXED_PER_END, self.n_ctrl))

    @cached_property
    def derivative_map(self) -> np.ndarray:
        """(n_ctrl - 1, n_ctrl): the control points of d/ds of the spline (a quartic
        B-spline on the inner knots) from its control points: p (P_{i+1} - P_i) / (u_{i+p+1} - u_{i+1})."""
        u, n, p = self.knots, self.n_ctrl, DEGREE
        D = np.zeros((n - 1, n))
        for i in range(n - 1):
            w = p / (u[i + p + 1] - u[i + 1])
            D[i, i], D[i, i + 1] = -w, w
        return D


def boundary_points(basis: SplineBasis, q0_rad: np.ndarray, dq0_rad_s: np.ndarray, q_goal_rad: np.ndarray,
                    duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The fixed control points [rad]: start (3, n) from q0, dq0 (ddq0 = 0), end (3, n) from
    the goal at rest. In s, q'(0) = T dq0."""
    start = basis.start_map @ np.stack([q0_rad, duration_s * dq0_rad_s, np.zeros_like(q0_rad)])
    end = basis.end_map @ np.stack([q_goal_rad, np.zeros_like(q_goal_rad), np.zeros_like(q_goal_rad)])
    return start, end


@dataclass(frozen=True)
class SplineTrajectory:
    """A planned reach: control points ``ctrl_rad`` (n_ctrl, n) of the quintic B-spline in
    normalised time and its duration ``duration_s`` [s]. Beyond T it stays at the goal at rest."""

    ctrl_rad: np.ndarray
    duration_s: float

    def __post_init__(self) -> None:
        c = np.asarray(self.ctrl_rad, dtype=float)
        if c.ndim != 2 or c.shape[0] < 2 * FIXED_PER_END + 1:
            raise SplineError("ctrl_rad", f"needs shape (n_ctrl >= {2 * FIXED_PER_END + 1}, n), got {c.shape}")
        if not np.all(np.isfinite(c)):
            raise SplineError("ctrl_rad", "not all finite")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise SplineError("duration_s", f"must be a positive number of seconds, got {self.duration_s!r}")
        object.__setattr__(self, "ctrl_rad", c)
        spl = BSpline(clamped_knots(c.shape[0]), c, DEGREE)
        object.__setattr__(self, "_spl", (spl, spl.derivative(1), spl.derivative(2)))

    def _eval(self, d: int, t_s) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        s = np.clip(t / self.duration_s, 0.0, np.nextafter(1.0, 0.0))
        v = self._spl[d](s) / self.duration_s ** d
        if d > 0:  # at rest beyond the end
            v = np.where((t >= self.duration_s)[..., None], 0.0, v)
        return v

    def position(self, t_s) -> np.ndarray:
        """q(t) [rad], shape t.shape + (n,); the goal beyond T."""
        t = np.asarray(t_s, dtype=float)
        q = self._eval(0, t)
        return np.where((t >= self.duration_s)[..., None], self.ctrl_rad[-1], q)

    def velocity(self, t_s) -> np.ndarray:
        """dq/dt(t) [rad/s]; 0 beyond T."""
        return self._eval(1, t_s)

    def acceleration(self, t_s) -> np.ndarray:
        """d2q/dt2(t) [rad/s^2]; 0 beyond T."""
        return self._eval(2, t_s)

    @property
    def q_start_rad(self) -> np.ndarray:
        return self.ctrl_rad[0]

    @property
    def q_goal_rad(self) -> np.ndarray:
        return self.ctrl_rad[-1]

    def sample(self, dt_s: float) -> np.ndarray:
        """Positions on the control grid [rad], (K + 1, n): q(k dt), the goal last."""
        K = max(1, int(math.ceil(self.duration_s / dt_s - 1e-9)))
        return self.position(np.minimum(np.arange(K + 1) * dt_s, self.duration_s))

    def to_dict(self) -> dict:
        return {"kind": "quintic_bspline", "ctrl_rad": self.ctrl_rad.tolist(), "duration_s": float(self.duration_s)}

    @classmethod
    def from_dict(cls, d: dict) -> "SplineTrajectory":
        try:
            if d.get("kind") != "quintic_bspline":
                raise SplineError("kind", f"{d.get('kind')!r}: need 'quintic_bspline'")
            return cls(np.asarray(d["ctrl_rad"], float), float(d["duration_s"]))
        except (KeyError, TypeError, AttributeError) as exc:
            raise SplineError("dict", f"missing or malformed field: {exc}") from exc
