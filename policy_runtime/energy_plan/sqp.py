"""A small trust-region SQP for the minimum-energy reach (dense, tens of variables).

Each iteration solves the quadratic program

    min_p  1/2 p' H p + g' p   s.t.  c(z) + J p >= 0,  lo <= z + p <= hi,  |p| <= delta

with DAQP (a dual active-set QP solver, ``daqp``) on the Gauss-Newton Hessian ``H`` the
caller supplies (the energy is a weighted sum of squares of the torques and speeds, so
``J_tau' diag(2 b) J_tau + ...`` is its natural curvature: SciPy's SLSQP, which learns the
curvature by BFGS from the identity, needed 40+ iterations where this needs ~8, measured in
``benchmarks/bench_energy_plan.py``), then accepts or shrinks the step by the actual against
the predicted decrease of the l1 merit E + mu sum max(0, -c). Rows the linearisation cannot
meet together are soft in the QP (DAQP's soft constraints), so an infeasible start (an arm
that starts in contact, a path through the body) still moves towards feasibility.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import daqp
import numpy as np

#: DAQP's constraint kinds (``daqp.solve`` docstring): an inequality, a soft inequality.
_HARD, _SOFT = 0, 8
#: DAQP's exit flags that return a usable step (1 optimal, 2 soft optimal; daqp docs).
_DAQP_OK = (1, 2)


class QPSolverCheckError(RuntimeError):
    """The QP solver's answer to a problem with a known solution is wrong. Attributes: got, expected."""

    def __init__(self, got, expected) -> None:
        self.got, self.expected = got, expected
        super().__init__(f"daqp returned {got} for a QP whose solution is {expected}: a broken build; "
                         "reinstall the pinned daqp (pyproject.toml)")


def check_qp_solver() -> None:
    """Import-time check of the new dependency: min (x - 1)^2 + (y - 2)^2 s.t. x + y <= 1
    has the solution (0, 1) (KKT by hand), to rounding (1e-9, DAQP's default tolerances
    are 1e-6 on feasibility; this problem is solved exactly in one active-set step)."""
    x, _, flag, _ = daqp.solve(2.0 * np.eye(2), np.array([-2.0, -4.0]), np.array([[1.0, 1.0]]), np.array([1.0]),
                               np.array([-1e30]), np.zeros(1, dtype=np.int32))
    if flag not in _DAQP_OK or not np.allclose(x, [0.0, 1.0], atol=1e-9):
        raise QPSolverCheckError(np.asarray(x).tolist(), [0.0, 1.0])


check_qp_solver()


@dataclass(frozen=True)
class SQPResult:
    """Attributes: z (the last accepted iterate, or the best feasible one: ``status``), energy_j,
    violation (largest row violation, in the rows' own units), iterations, status
    (``converged``: a feasible step below the tolerances, or a feasible point where the trust
    radius collapsed; ``iteration_limit``; ``qp_failed``; ``stalled``: the radius collapsed at
    an infeasible point; ``best_feasible``: the last iterate is infeasible, and z is the
    lowest-energy feasible iterate accepted before it)."""

    z: np.ndarray
    energy_j: float
    violation: float
    iterations: int
    status: str


def solve_sqp(objective: Callable[[np.ndarray], tuple[float, np.ndarray, np.ndarray]],
              rows: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], z0: np.ndarray,
              lo: np.ndarray, hi: np.ndarray, soft: np.ndarray, *, max_iter: int = 20,
              delta0: float = 0.5, step_tol: float = 1e-4, decrease_tol_j: float = 1e-4,
              feasibility_tol: float = 2e-4, scale: np.ndarray | None = None, trace: list | None = None) -> SQPResult:
    """Minimise ``objective`` (z -> energy [J], gradient, Gauss-Newton Hessian) subject to
    ``rows`` (z -> c, dc/dz; feasible where c >= 0) and bounds ``lo <= z <= hi``.

    Args:
        soft: (m,) bool: rows whose linearisation may be violated in the QP (DAQP soft rows).
        delta0: initial trust radius (infinity norm, the variables' units: rad and s).
        step_tol: stop when the step's infinity norm is below this and the iterate feasible.
        decrease_tol_j: ... or when the predicted decrease of the merit is below this [J].
        feasibility_tol: largest row violation that counts as feasible.
        scale: (n,) per-variable factor of the trust radius (None: 1), e.g. a smaller one
            for a duration, to which the torques respond as 1 / T^2.
        trace: a list to append, per iteration, (iteration, merit's energy [J], the trial
            point's [J], the row violation, the trust radius, the actual over the predicted
            decrease) (None: no trace; for diagnosing a plan's iterations).
    """
    z = np.clip(np.asarray(z0, float), lo, hi)
    n = len(z)
    scale = np.ones(n) if scale is None else np.asarray(scale, float)
    E, g, H = objective(z)
    c, J = rows(z)
    mu = 10.0
    delta = delta0
    status = "iteration_limit"
    it = 0
    sense = np.concatenate([np.zeros(n, dtype=np.int32), np.where(soft, _SOFT, _HARD).astype(np.int32)])

    def merit(E_, c_) -> float:
        return E_ + mu * float(np.sum(np.maximum(0.0, -c_)))

    def violation_of(c_) -> float:
        return float(max(0.0, -np.min(c_))) if len(c_) else 0.0

    # the lowest-energy feasible iterate: the l1 merit may trade a violation of a soft row for
    # energy, and a start that ends a few mm inside its clearance is then worth its best
    # feasible iterate rather than nothing (measured: docs/energy.md, 2026-12-22)
    best = (float(E), z.copy(), violation_of(c)) if violation_of(c) <= feasibility_tol else None
    S = np.zeros((n, n))  # structured quasi-Newton correction: what Gauss-Newton misses (SR1)
    for it in range(1, max_iter + 1):
        H_reg = 0.5 * (H + H.T) + 1e-6 * (1.0 + np.abs(np.diag(H)).max()) * np.eye(n)
        H_try = H_reg + S
        try:
            np.linalg.cholesky(H_try)
            H_reg = H_try
        except np.linalg.LinAlgError:  # the correction made it indefinite: Gauss-Newton alone
            S[:] = 0.0
        b_lo = np.concatenate([np.maximum(lo - z, -delta * scale), -c])
        b_hi = np.concatenate([np.minimum(hi - z, delta * scale), np.full(len(c), 1e30)])
        p, _, flag, info = daqp.solve(H_reg, g, J, b_hi, b_lo, sense)
        if flag not in _DAQP_OK or not np.all(np.isfinite(p)):
            status = "qp_failed"
            break
        lam = np.asarray(info["lam"], float)[n:]
        mu = max(mu, 2.0 * float(np.max(np.abs(lam), initial=0.0)))
        lin = c + J @ p
        predicted = -(g @ p + 0.5 * p @ H_reg @ p) + mu * (np.sum(np.maximum(0.0, -c)) - np.sum(np.maximum(0.0, -lin)))
        violation = float(max(0.0, -np.min(c))) if len(c) else 0.0
        if (np.max(np.abs(p)) < step_tol or predicted < decrease_tol_j) and violation <= feasibility_tol:
            status = "converged"
            break
        z_new = np.clip(z + p, lo, hi)
        E_new, g_new, H_new = objective(z_new)
        c_new, J_new = rows(z_new)
        actual = merit(E, c) - merit(E_new, c_new)
        ratio = actual / predicted if predicted > 0 else -1.0
        if trace is not None:
            trace.append((it, float(E), float(E_new), violation, float(delta), float(ratio)))
        if ratio > 0.1 and math.isfinite(E_new):
            step = z_new - z
            r = (g_new - g) - H_new @ step - S @ step  # secant residual of the correction
            rs = float(r @ step)
            if abs(rs) > 1e-8 * np.linalg.norm(r) * np.linalg.norm(step):
                S += np.outer(r, r) / rs
            z, E, g, H, c, J = z_new, E_new, g_new, H_new, c_new, J_new
            if violation_of(c) <= feasibility_tol and (best is None or E < best[0]):
                best = (float(E), z.copy(), violation_of(c))
            if ratio > 0.75 and np.max(np.abs(p) / scale) > 0.9 * delta:
                delta = min(2.0 * delta, 4.0 * delta0)
        else:
            delta *= 0.3
            if delta < step_tol:  # no step of any size lowers the merit: a stationary point of it
                status = "converged" if violation_of(c) <= feasibility_tol else "stalled"
                break
    violation = violation_of(c)
    if violation > feasibility_tol and best is not None:
        return SQPResult(best[1], best[0], best[2], it, "best_feasible")
    return SQPResult(z, float(E), violation, it, status)
