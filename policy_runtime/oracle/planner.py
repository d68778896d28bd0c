"""The ``optimal`` controller's planner: the energy oracle's SETTLED problem from the arm
at rest to the IK goal at rest, solved within a budget, or a stated reason why not (the
controller then runs min-jerk, ``policy_runtime.controllers.OptimalController``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arm import ArmModel
from power import PowerModel
from policy_runtime.oracle.problem import EndCondition, OracleOptions, OracleProblem, Trajectory, min_jerk_guess


@dataclass(frozen=True)
class OptimalPlan:
    """Attributes: trajectory (None: no plan, see ``fallback``), status (IPOPT's),
    solve_s [s], iterations, objective_j (the solver's smoothed metric [J]), fallback
    (why there is no plan, or None)."""

    trajectory: Trajectory | None
    status: str
    solve_s: float
    iterations: int
    objective_j: float
    fallback: str | None

    def report(self) -> dict:
        """The admission report's ``optimal`` entry (JSON-ready)."""
        t = self.trajectory
        return {"status": self.status, "solve_s": self.solve_s, "iterations": self.iterations,
                "objective_j": self.objective_j if np.isfinite(self.objective_j) else None,
                "duration_s": None if t is None else t.duration_s, "fallback": self.fallback}


class OptimalPlanner:
    """Builds the SETTLED problem once (``options``; ``max_wall_time_s`` is the budget)."""

    def __init__(self, arm: ArmModel, power: PowerModel, options: OracleOptions) -> None:
        self.arm, self.options = arm, options
        self.problem = OracleProblem(arm, power, EndCondition.SETTLED, options)

    def plan(self, q0_rad: np.ndarray, q_goal_rad: np.ndarray) -> OptimalPlan:
        """From ``q0_rad`` [rad] at rest to ``q_goal_rad`` [rad] at rest."""
        q0, q1 = np.asarray(q0_rad, float), np.asarray(q_goal_rad, float)
        o = self.options
        try:
            sol = self.problem.solve(q0, min_jerk_guess(q0, q1, o.intervals, float(o.mdp.dq_max_rad_s)), q_end_rad=q1)
        except Exception as exc:  # a solver error is a missing plan, not a failed admission
            return OptimalPlan(None, f"error: {type(exc).__name__}: {exc}", float("nan"), 0, float("nan"),
                               "solver error")
        if not sol.solved or sol.trajectory is None:
            return OptimalPlan(None, sol.status, sol.solve_s, sol.iterations, sol.objective_j,
                               f"not solved ({sol.status})")
        return OptimalPlan(sol.trajectory, sol.status, sol.solve_s, sol.iterations, sol.objective_j, None)
