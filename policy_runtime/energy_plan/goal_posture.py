"""Which posture the minimum-energy reach ends in: the cheapest on the pose's self-motion.

A 7-DOF arm reaches a 6-D pose with a one-parameter family of postures
(:mod:`arm.self_motion`); the IK returns the one nearest the start. The energy to settled of
a reach depends on the posture it ends in twice: the motion to it, and the holding power
(gravity's copper loss) from the plan's end until the settle detector's dwell is over
(and on, while the hand holds the pose). :func:`choose_goal_posture` scores every posture of
the walk by the planner's cheap estimate (the straight start at its least-energy duration,
``MinEnergyPlanner.straight_estimate``, under 1 ms) plus the absolute holding power there
times ``tail_s``, and keeps the IK's posture unless another scores at least ``min_saving``
lower; a goal closer to the body than the plan's clearance moves to the cheapest posture
that keeps it.

Measured (``scripts/goal_posture_lever.py``, ``results/energy_service/goal_posture_lever_n60_v2.json``:
60 service reaches from home, nominal model, the body's clearance rows; planner energies, plan
plus 0.32 s of holding): planning to every second posture of a 0.05 rad walk and keeping the
best saves 4.1 % (27 plans per reach); this choice, one plan, 2.5 % (22 of 60 moved, 2 of
them slightly worse than the IK's once planned; before the rule for goals by the body below).
Through the service (``results/energy_service/nominal_n200_v5.json``, 169 reaches from home):
3.0 % of the energy to settled against the same controller ending in the IK's posture.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from arm.self_motion import SelfMotionOptions, self_motion_postures
from policy_runtime.energy_plan import SETTLE_ALLOWANCE_S


class GoalPostureOptionsError(ValueError):
    """A :class:`GoalPostureOptions` field is out of range. Attributes: field, value."""

    def __init__(self, field: str, value) -> None:
        self.field, self.value = field, value
        super().__init__(f"goal posture {field} = {value!r} is out of range")


@dataclass(frozen=True)
class GoalPostureOptions:
    """Attributes:
        walk: the self-motion walk (:class:`arm.self_motion.SelfMotionOptions`).
        tail_s: the holding time a posture's holding power is weighted with [s]: the plan's
            end to settled (:data:`policy_runtime.energy_plan.SETTLE_ALLOWANCE_S`, 0.3 s; the
            default's measured mean is 0.32 s, ``docs/energy.md``).
        min_saving: another posture is chosen only where its score is this fraction below
            the IK's [-] (chosen: 0.02: the estimate's ranking is noise below it; on the 60
            lever reaches, planned, before the rule for goals by the body: 0 moved 39, 10 of them worse than the IK's, saving 2.3 %;
            0.02 moved 22, 2 worse, saving 2.5 %; ``results/energy_service/goal_posture_lever_n60_v2*.json``).
        limit_margin_rad: a posture keeps this from every joint limit [rad] (0.02: the
            IK's bounds' scale; the planner's own margin is 1 mrad).
    """

    walk: SelfMotionOptions = SelfMotionOptions()
    tail_s: float = SETTLE_ALLOWANCE_S
    min_saving: float = 0.02
    limit_margin_rad: float = 0.02

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tail_s) and self.tail_s >= 0):
            raise GoalPostureOptionsError("tail_s", self.tail_s)
        if not (0 <= self.min_saving < 1):
            raise GoalPostureOptionsError("min_saving", self.min_saving)
        if not (math.isfinite(self.limit_margin_rad) and self.limit_margin_rad >= 0):
            raise GoalPostureOptionsError("limit_margin_rad", self.limit_margin_rad)


@dataclass(frozen=True)
class GoalPosture:
    """The chosen goal posture and why.

    Attributes:
        q_rad: the posture the plan ends in [rad] (7,).
        ik_q_rad: the IK's posture [rad] (7,).
        self_motion_rad: q_rad's signed distance from the IK's along the manifold [rad] (0: the IK's).
        score_j, ik_score_j: estimate + tail_s x holding power of q_rad and of the IK's [J].
        hold_w, ik_hold_w: absolute holding power at q_rad and at the IK's [W].
        postures: postures scored (the IK's among them) [-].
        solve_s: wall time of the walk and the scoring [s].
        why: how it was chosen (``"cheapest"``, ``"ik: ..."``).
    """

    q_rad: np.ndarray
    ik_q_rad: np.ndarray
    self_motion_rad: float
    score_j: float
    ik_score_j: float
    hold_w: float
    ik_hold_w: float
    postures: int
    solve_s: float
    why: str

    @property
    def moved(self) -> bool:
        """Whether the goal is not the IK's posture."""
        return self.self_motion_rad != 0.0

    def as_ik(self, why: str) -> "GoalPosture":
        """The IK's posture after all (e.g. no plan to the chosen one), saying why."""
        return GoalPosture(self.ik_q_rad.copy(), self.ik_q_rad, 0.0, self.ik_score_j, self.ik_score_j,
                           self.ik_hold_w, self.ik_hold_w, self.postures, self.solve_s, why)

    def report(self) -> dict:
        """The admission report's ``goal_posture`` entry (JSON-ready)."""
        def num(v):
            return float(v) if math.isfinite(v) else None

        return {"q_rad": [float(v) for v in self.q_rad], "ik_q_rad": [float(v) for v in self.ik_q_rad],
                "self_motion_rad": float(self.self_motion_rad), "score_j": num(self.score_j),
                "ik_score_j": num(self.ik_score_j), "hold_w": num(self.hold_w), "ik_hold_w": num(self.ik_hold_w),
                "postures": self.postures, "solve_s": self.solve_s, "why": self.why}


def holding_power_w(arm, power, q_rad: np.ndarray) -> float:
    """The absolute arm power holding still at ``q_rad`` [W]: eq:power at dq = 0 with the
    gravity torque, plus the baseline eq:delta_tau subtracts (the planner's objective's terms)."""
    return power.step_power_w(arm.gravity_torque(q_rad), np.zeros(len(q_rad))) + power.baseline_w


def choose_goal_posture(planner, q0_rad: np.ndarray, dq0_rad_s: np.ndarray, q_ik_rad: np.ndarray,
                        p_target_m: np.ndarray, R_target: np.ndarray, max_plan_s: float,
                        clearance: Callable[[np.ndarray], float] | None = None, clearance_m: float = 0.0,
                        options: GoalPostureOptions = GoalPostureOptions()) -> GoalPosture:
    """The goal posture of a reach from q0 [rad] moving at dq0 [rad/s] to the pose (p [m],
    R pelvis <- EE) that ``q_ik_rad`` [rad] reaches, its plan at most ``max_plan_s`` [s] long,
    among the postures of the self-motion walk within the joint limits less the margin:

    - ``clearance`` (q -> distance from the body and the scene [m]; None: no collision model):
      the walk goes on through postures at least as clear as ``clearance_m`` (the plan's
      clearance) or, where the IK's posture is closer than that, as the IK's;
    - where the IK's posture keeps ``clearance_m``: the cheapest by estimate + tail x holding
      power where it beats the IK's by ``min_saving``, else the IK's;
    - where it does not (a goal by the body, whose plan the clearance rows squeeze): the
      cheapest of the postures that keep ``clearance_m``, else the IK's.

    ``planner``: a ``MinEnergyPlanner``."""
    t0 = time.perf_counter()
    arm, power = planner.arm, planner.power
    q_ik = np.asarray(q_ik_rad, float)
    margin = options.limit_margin_rad
    ik_clear_m = math.inf if clearance is None else float(clearance(q_ik))
    walk_clear_m = min(clearance_m, ik_clear_m)
    tight = ik_clear_m < clearance_m

    def ok(q):
        return arm.within_limits(q, margin) and (clearance is None or float(clearance(q)) >= walk_clear_m)

    walk = self_motion_postures(arm, q_ik, np.asarray(p_target_m, float), np.asarray(R_target, float), ok, options.walk)

    def score(q):
        _, e_j = planner.straight_estimate(q0_rad, dq0_rad_s, q, max_plan_s)
        hold = holding_power_w(arm, power, q)
        return e_j + options.tail_s * hold, hold

    scored = [(s, q, *score(q)) for s, q in walk]
    _, _, ik_score, ik_hold = next(x for x in scored if x[0] == 0.0)

    def ik(why):
        return GoalPosture(q_ik.copy(), q_ik, 0.0, ik_score, ik_score, ik_hold, ik_hold, len(walk),
                           time.perf_counter() - t0, why)

    if tight:
        clear = [x for x in scored if x[0] != 0.0 and float(clearance(x[1])) >= clearance_m]
        if not clear:
            return ik(f"ik: closer than the plan's clearance ({ik_clear_m * 1e3:.1f} < {clearance_m * 1e3:.1f} mm) "
                      "and no posture of the self-motion keeps it")
        s_best, q_best, best_score, best_hold = min(clear, key=lambda x: x[2])
        return GoalPosture(q_best, q_ik, float(s_best), best_score, ik_score, best_hold, ik_hold, len(walk),
                           time.perf_counter() - t0,
                           f"clear: the IK's posture is closer than the plan's clearance ({ik_clear_m * 1e3:.1f} "
                           f"< {clearance_m * 1e3:.1f} mm)")
    s_best, q_best, best_score, best_hold = min(scored, key=lambda x: x[2])
    if s_best == 0.0 or not best_score < (1.0 - options.min_saving) * ik_score:
        return ik("ik: no posture of the self-motion is cheaper by the margin" if len(walk) > 1 else
                  "ik: the self-motion leaves no room (joint limits, the body or a singularity)")
    return GoalPosture(q_best, q_ik, float(s_best), best_score, ik_score, best_hold, ik_hold, len(walk),
                       time.perf_counter() - t0, "cheapest")
