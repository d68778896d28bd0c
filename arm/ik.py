"""Inverse kinematics for admission: damped least squares within joint limits.

``solve_ik`` runs damped-least-squares iterations from an initial guess and from
random restarts (the paper uses 30, sec:workspace), stops early once the residuals are
below tolerance, and returns the best solution found. Deterministic given ``seed``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Callable

import numpy as np

from arm.errors import IKInputError
from arm.kinematics import orientation_error
from arm.model import ArmModel


class IKMode(str, Enum):
    POSE = "pose"          # position + orientation
    POSITION = "position"  # position only


@dataclass(frozen=True)
class IKOptions:
    """Solver settings.

    Attributes:
        restarts: random restarts after the initial guess (paper: 30).
        max_iterations: DLS iterations per start.
        damping: DLS damping lambda [m] (Levenberg-Marquardt style).
        step_gain: fraction of the DLS step applied per iteration [-].
        max_step_rad: largest joint change per iteration [rad].
        position_tolerance_m: early-exit position residual [m].
        orientation_tolerance_rad: early-exit orientation residual [rad] (pose mode).
        orientation_weight_m_per_rad: weight of the orientation error against the
            position error in the pose objective [m/rad].
        stall_window: every this many iterations a random restart's cost (position
            residual [m] + weight x orientation residual) must have fallen by
            ``stall_progress`` or it is abandoned for the next one [iterations] (0: never;
            every start runs its ``max_iterations``, the paper's solver). The first start
            (the caller's guess: the arm's configuration, whose solution is the nearest
            posture) always runs its ``max_iterations``. A start stuck at a joint limit or a
            singularity otherwise burns 150 iterations: of 300 envelope targets (seed 2026),
            38 never meet the 1 mm / 0.01 rad tolerance and ran all 31 starts (4650
            iterations, p95 0.38 s); with 10 and 5 % the same 262 converge, the other 38 end
            with the same residuals (median 10.0 mm both) and the p95 time is 0.05 s
            (measured: ``benchmarks/bench_ik.py``).
        stall_progress: the fraction of the cost a start must shed per window [-].
    """

    restarts: int = 30
    max_iterations: int = 150
    damping: float = 0.03
    step_gain: float = 0.8
    max_step_rad: float = 0.4
    position_tolerance_m: float = 1e-3
    orientation_tolerance_rad: float = 1e-2
    orientation_weight_m_per_rad: float = 0.2
    stall_window: int = 0
    stall_progress: float = 0.05


@dataclass(frozen=True)
class IKSolution:
    """Result of :func:`solve_ik`.

    Attributes:
        q_rad: best joint configuration found, within limits [rad].
        position_residual_m: ||p* - p(q)|| [m].
        orientation_residual_rad: ||Log(R* R(q)^T)|| [rad] (nan in position mode
            without a target rotation).
        converged: residuals under the solver tolerances.
        starts: number of starts tried (1 + restarts used).
        iterations: total DLS iterations.
    """

    q_rad: np.ndarray
    position_residual_m: float
    orientation_residual_rad: float
    converged: bool
    starts: int
    iterations: int
    mode: IKMode = IKMode.POSE
    trace: list[float] = field(default_factory=list, repr=False)

    def check(self, arm: ArmModel, p_target: np.ndarray, R_target: np.ndarray | None = None, atol: float = 1e-9) -> bool:
        """Recompute the residuals from FK and confirm they match and q is within limits."""
        p, R = arm.fk(self.q_rad)
        ok = abs(np.linalg.norm(p_target - p) - self.position_residual_m) < atol + 1e-9
        if R_target is not None and np.isfinite(self.orientation_residual_rad):
            ok &= abs(np.linalg.norm(orientation_error(R_target, R)) - self.orientation_residual_rad) < 1e-7
        return bool(ok and arm.within_limits(self.q_rad))


def _validate(p_target: np.ndarray, R_target: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    p = np.asarray(p_target, dtype=float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise IKInputError(f"target position must be 3 finite numbers [m], got {p_target!r}")
    if R_target is None:
        return p, None
    R = np.asarray(R_target, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise IKInputError("target rotation must be a finite 3x3 matrix")
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise IKInputError("target rotation is not a rotation matrix")
    return p, R


def _residuals(arm: ArmModel, q: np.ndarray, p_t: np.ndarray, R_t: np.ndarray | None) -> tuple[float, float, np.ndarray, np.ndarray]:
    p, R = arm.fk(q)
    e_p = p_t - p
    e_o = orientation_error(R_t, R) if R_t is not None else np.zeros(3)
    return float(np.linalg.norm(e_p)), float(np.linalg.norm(e_o)) if R_t is not None else float("nan"), e_p, e_o


def solve_ik(
    arm: ArmModel,
    p_target: np.ndarray,
    R_target: np.ndarray | None = None,
    mode: IKMode | str = IKMode.POSE,
    q_init_rad: np.ndarray | None = None,
    seed: int = 0,
    options: IKOptions = IKOptions(),
    accept: Callable[[np.ndarray], bool] | None = None,
) -> IKSolution:
    """Solve IK for the EE frame.

    Args:
        arm: the arm model (its ``pin.Data`` is used; not thread-safe).
        p_target: target position in the pelvis frame [m], shape (3,).
        R_target: target rotation (pelvis <- EE), required in pose mode. In position
            mode it is only used to report the orientation residual.
        mode: ``pose`` or ``position``.
        q_init_rad: first initial guess [rad]; default the joint-range centre.
        seed: seed of the random restarts.
        options: solver settings.
        accept: q [rad] -> whether a converged solution is acceptable (e.g. clear of the
            body); restarts go on past a converged one it refuses, and the best accepted
            converged solution is preferred to any refused one.
    Raises:
        IKInputError: malformed target.
    """
    mode = IKMode(mode)
    if options.restarts < 0 or options.max_iterations < 1:
        raise ValueError(f"IK needs restarts >= 0 and max_iterations >= 1, got {options}")
    if mode is IKMode.POSE and R_target is None:
        raise IKInputError("pose mode needs a target rotation")
    p_t, R_t = _validate(p_target, R_target)
    use_rot = mode is IKMode.POSE
    rng = np.random.default_rng(seed)
    lo, hi = arm.q_min_rad, arm.q_max_rad
    w = options.orientation_weight_m_per_rad
    starts = [arm.q_centre_rad.copy() if q_init_rad is None else np.clip(np.asarray(q_init_rad, float), lo, hi)]
    best: tuple[float, np.ndarray, float, float] = (np.inf, starts[0], np.inf, np.inf)
    total_iters = 0
    n_starts = 0
    refused: tuple[float, np.ndarray, float, float] | None = None
    for s in range(options.restarts + 1):
        q = starts[0] if s == 0 else rng.uniform(lo, hi)
        n_starts += 1
        window_cost = np.inf
        for it in range(options.max_iterations):
            total_iters += 1
            pe, oe, e_p, e_o = _residuals(arm, q, p_t, R_t)
            done = pe < options.position_tolerance_m and (not use_rot or oe < options.orientation_tolerance_rad)
            if done:
                break
            if s > 0 and options.stall_window > 0 and it % options.stall_window == 0:  # restarts only
                cost_now = pe + (w * oe if use_rot else 0.0)
                if it > 0 and cost_now > (1.0 - options.stall_progress) * window_cost:
                    break  # this start has stalled (at a joint limit, a singularity): the next one
                window_cost = cost_now
            J = arm.jacobian(q)
            if use_rot:
                J_task = np.vstack([J[:3], w * J[3:]])
                err = np.concatenate([e_p, w * e_o])
            else:
                J_task, err = J[:3], e_p
            A = J_task @ J_task.T + options.damping**2 * np.eye(J_task.shape[0])
            dq = options.step_gain * (J_task.T @ np.linalg.solve(A, err))
            dq = np.clip(dq, -options.max_step_rad, options.max_step_rad)
            q = np.clip(q + dq, lo, hi)
        pe, oe, _, _ = _residuals(arm, q, p_t, R_t)
        cost = pe + (w * oe if use_rot else 0.0)
        converged = pe < options.position_tolerance_m and (not use_rot or oe < options.orientation_tolerance_rad)
        if converged and accept is not None:
            if accept(q):
                best = (cost, q.copy(), pe, oe)
                break
            if refused is None:
                refused = (cost, q.copy(), pe, oe)  # kept only if no accepted one is found
            continue
        if cost < best[0]:
            best = (cost, q.copy(), pe, oe)
        if converged:
            break
    if refused is not None and not (best[2] < options.position_tolerance_m
                                    and (not use_rot or best[3] < options.orientation_tolerance_rad)):
        best = refused
    _, q_best, pe, oe = best
    converged = pe < options.position_tolerance_m and (not use_rot or oe < options.orientation_tolerance_rad)
    return IKSolution(q_best, pe, oe, converged, n_starts, total_iters, mode)
