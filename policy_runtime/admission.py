"""A reach's admission: the checks of ``safety.admission`` with the path the chosen
controller will take, planned and rolled out here.

:class:`ReachAdmission` holds the models (arm, power, collision with the scene, the planners,
built once) and answers one request with :meth:`ReachAdmission.job`: plain, picklable data,
``('ok', report, p, R, q_ik, plan)`` or ``('rejected', error dict)``. The service runs it in
its admission worker process (``service.admission_worker``: away from the control thread's
GIL); campaigns that judge the product with the body in the plant run the same object
in-process (``training.dynamics_eval``, ``benchmarks/collision_campaign.py``), so a target
the service would refuse is refused there too, for the same reason.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass

import numpy as np

from arm import ArmModel, load_arm_model
from arm.collision import CollisionModel, CollisionModelError, Primitive, primitive_from_dict
from arm.kinematics import quat_wxyz_to_matrix
from policy_runtime.controllers import (MinEnergyController, MinJerkController, OptimalController, PolicyController,
                                       ReachTarget)
from policy_runtime.energy import build_power_model, predict_min_jerk
from policy_runtime.loop import LoopConfig
from policy_runtime.rollout import PlannedPath, planned_path
from power import PowerModel
from safety.admission import AdmissionError, AdmissionLimits, admit

#: Admission errors of a colliding path: for an optimal reach, the plan is dropped and
#: min-jerk's path checked instead (``safety.admission``).
COLLISION_ERRORS = ("self_collision", "obstacle_collision")

#: The stricter plan's extra clearance at its nodes [m], tried once when the plan's 100 Hz
#: rollout is not clear (chosen: 25 mm, three times the default 8 mm: the rollouts refused
#: in the service campaign passed 38-61 mm from the hip closing at the guard's approach rule
#: between the nodes; ``results/energy_service/nominal_n200.json``).
STRICT_CLEARANCE_EXTRA_M = 0.025

#: The min_energy plans tried in turn, each when the one before has no plan or its rollout
#: is not clear, before min-jerk's path: the default (room for a foreign plant in the guard's
#: approach rule: ``PlanOptions.approach_allowance_m`` and ``approach_lookahead_factor``),
#: ``strict`` (the same, :data:`STRICT_CLEARANCE_EXTRA_M` wider at the nodes) and ``nominal``
#: (the guard's own rule, no room: a reach close around the body that the room makes
#: infeasible; measured: 2 of 6 targets refused for their straight path, reached around before
#: the room was added, were refused with it: ``benchmarks/bench_around_body.py``).
PLAN_VARIANTS = ("default", "strict", "nominal")
#: The variants whose rows are only stricter than the one before them (a subset of its
#: feasible plans): tried after a plan whose rollout was not clear, skipped after no plan.
STRICTER_ONLY = ("strict",)
#: The variants whose plan keeps no room for a foreign plant in the guard's approach rule: it
#: is slowed along its path until the default's rule holds (``policy_runtime.energy_plan.room``).
ROOM_BY_TIME = ("nominal",)


def variant_options(variant: str):
    """The ``PlanOptions`` of a min_energy plan variant of :data:`PLAN_VARIANTS`."""
    from policy_runtime.energy_plan.planner import PlanOptions

    return {"default": PlanOptions(), "strict": PlanOptions(clearance_extra_m=STRICT_CLEARANCE_EXTRA_M),
            "nominal": PlanOptions(approach_allowance_m=0.0, approach_lookahead_factor=1.0)}[variant]


def plans_from_dict(plan: dict | None) -> tuple:
    """The plan of an admitted job's ``plan`` dict as (the optimal controller's
    ``PiecewiseQuadratic``, the min_energy controller's ``SplineTrajectory``), None for the
    one it is not (both None without a plan): the ``ReachTarget``'s ``trajectory`` and
    ``energy_plan``."""
    if plan is None:
        return None, None
    if plan.get("kind") == "quintic_bspline":
        from policy_runtime.energy_plan.spline import SplineTrajectory

        return None, SplineTrajectory.from_dict(plan)
    from policy_runtime.trajectory import PiecewiseQuadratic

    return PiecewiseQuadratic.from_dict(plan), None


def predict_temperatures(params, winding_c, casing_c, tau_nm: np.ndarray, dt_s: float) -> dict:
    """Winding and casing temperatures [degC] after a planned torque series (T, 7) [N m]
    sampled every ``dt_s`` [s], from ``winding_c`` / ``casing_c`` now (``power.thermal``)."""
    from power.thermal import ThermalModel

    model = ThermalModel(params, np.asarray(winding_c, float), None if casing_c is None else np.asarray(casing_c, float))
    peak = model.winding_c.copy()
    for tau in np.asarray(tau_nm, float):
        model.step(tau, dt_s)
        np.maximum(peak, model.winding_c, out=peak)
    return {"start_winding_c": [float(v) for v in winding_c], "predicted_winding_c": model.winding_c.tolist(),
            "predicted_casing_c": model.casing_c.tolist(), "peak_winding_c": peak.tolist(),
            "duration_s": float(len(tau_nm) * dt_s), "model": "power.thermal (first-order winding, lagged casing)"}


@dataclass
class _Attempt:
    """What one admission job learnt while it ran (nothing carries over to the next job)."""

    last_plan: PlannedPath | None = None
    last_optimal: object = None  # policy_runtime.oracle.planner.OptimalPlan
    last_energy: object = None  # policy_runtime.energy_plan.planner.EnergyPlan
    energy_fallback: str | None = None
    energy_variant: int = 0  # index into PLAN_VARIANTS
    goal: object = None  # policy_runtime.energy_plan.goal_posture.GoalPosture: the plan's goal


class ReachAdmission:
    """The admission of reaches on one arm (models built once; not thread-safe: one job at a time).

    Args:
        arm, power: the arm's model and its identified power model.
        limits: the admission limits (margins, IK settings).
        dt_s: the loop's tick period [s] (the min-jerk prediction's sampling).
        actor: the policy as a :class:`policy_runtime.actor.FrozenActor` (numpy) (None: no
            policy rollouts).
        hand: the configured hand volume (None: the arm model's default).
        thermal: ``power.thermal.ThermalParams`` (None: no temperature prediction).
        optimal: the optimal controller's planning options (``policy_runtime.oracle.problem.
            OracleOptions`` fields; its planner is built at the first optimal reach).
        collisions: False: no body and no scene (the arm alone, as in the paper's tables):
            admission without its collision checks, and no obstacles accepted.
        goal_posture: whether a min_energy reach ends in the cheapest posture of the pose's
            self-motion (``policy_runtime.energy_plan.goal_posture``) rather than the IK's
            (the posture nearest the start, which every other controller ends in).
    """

    def __init__(self, arm: ArmModel, power: PowerModel, limits: AdmissionLimits, dt_s: float, actor=None,
                 hand: Primitive | None = None, thermal=None, optimal: dict | None = None,
                 collisions: bool = True, goal_posture: bool = True) -> None:
        self.arm, self.power, self.limits, self.dt_s = arm, power, limits, dt_s
        self.actor, self.thermal = actor, thermal
        self.collision: CollisionModel | None = CollisionModel(arm, hand=hand) if collisions else None
        self._scene_key = "[]"
        self.optimal_options = dict(optimal or {})
        #: the optimal controller's planner (CasADi, IPOPT), built at its first use
        self.optimal_planner = None
        #: the min_energy planners by variant (:data:`PLAN_VARIANTS`), built at their first use
        self.energy_planners: dict[str, object] = {}
        self.goal_posture = bool(goal_posture)
        self._goal_estimator = None

    @classmethod
    def load(cls, model_path, power_params_path, limits: AdmissionLimits, dt_s: float, actor=None,
             hand: dict | None = None, thermal=None, optimal: dict | None = None,
             goal_posture: bool = True) -> "ReachAdmission":
        """From files (None: the embedded defaults) and the hand volume's JSON."""
        arm = load_arm_model(model_path)
        return cls(arm, build_power_model(arm, power_params_path), limits, dt_s, actor,
                   primitive_from_dict(hand) if hand is not None else None, thermal, optimal,
                   goal_posture=goal_posture)

    # -- the planners --------------------------------------------------------------------
    def energy_planner(self, variant: str = "default"):
        """The min_energy controller's planner (the Gauss-Newton SQP on Pinocchio's dynamics),
        built once per variant of :data:`PLAN_VARIANTS`."""
        if variant not in self.energy_planners:
            from policy_runtime.energy_plan.planner import MinEnergyPlanner

            self.energy_planners[variant] = MinEnergyPlanner(self.arm, self.power, variant_options(variant))
        return self.energy_planners[variant]

    def warm_up(self) -> None:
        """Build what the first reaches would otherwise build on their clock: every min_energy
        variant's planner (the warm-start libraries loaded once) and the collision model's
        queries (a service's admission worker calls this at its start)."""
        for variant in PLAN_VARIANTS:
            self.energy_planner(variant)
        self._estimator()
        if self.collision is not None:
            self.collision.distances(self.arm.q_centre_rad)

    def _optimal(self):
        if self.optimal_planner is None:
            from policy_runtime.oracle.planner import OptimalPlanner
            from policy_runtime.oracle.problem import OracleOptions

            self.optimal_planner = OptimalPlanner(self.arm, self.power, OracleOptions(**self.optimal_options))
        return self.optimal_planner

    def collision_for(self, obstacles: list[dict]) -> CollisionModel | None:
        """The collision model with this scene (the last one is kept: scenes change rarely).
        Raises ``CollisionModelError`` for a malformed obstacle, ``ValueError`` for obstacles
        where there is no collision model (``collisions=False``)."""
        if self.collision is None:
            if obstacles:
                raise ValueError("obstacles given to an admission without collision checks")
            return None
        key = json.dumps(obstacles, sort_keys=True)
        if key != self._scene_key:
            self.collision = self.collision.with_obstacles([primitive_from_dict(o) for o in obstacles])
            self._scene_key = key
        return self.collision

    # -- one request ---------------------------------------------------------------------
    def job(self, position_m, orientation_wxyz, frame, q_now_rad, controller: str | None = None,
            config: LoopConfig | None = None, obstacles: list[dict] | None = None,
            winding_c: list[float] | None = None, casing_c: list[float] | None = None,
            dq_now_rad_s: list[float] | None = None, max_duration_s: float | None = None,
            ik_seed_rad: list[float] | None = None) -> tuple:
        """('ok', report, p, R, q_ik, plan) or ('rejected', error dict): plain data, picklable.

        ``min_energy``: the minimum-energy plan (``policy_runtime.energy_plan``) from ``q_now_rad``
        moving at ``dq_now_rad_s`` (the reach's expected start) to the IK solution at rest,
        settled within ``max_duration_s`` [s], clear of the body and the scene by the admission
        margins, is solved in the path check; ``plan`` is then its ``SplineTrajectory.to_dict()``.
        A target whose plan cannot be found, or whose plan's rollout is not clear, is checked on
        min-jerk's path instead (the report's ``min_energy.fallback`` says why) and refused only if
        that is not clear either (with the planner's reason in ``min_energy``).

        ``controller`` (``policy``, ``minjerk`` or ``optimal``) and ``config``: the reach's; for
        ``optimal`` the energy oracle's plan from ``q_now_rad`` (at rest) to the IK solution is
        solved first (``plan``: its ``PiecewiseQuadratic.to_dict()``, None without one; the
        report's ``optimal`` says how the solve went); its rollout in the kinematic model is
        the path checked for collisions (None: only the target).
        ``obstacles``: the scene (primitives' JSON). ``winding_c``, ``casing_c``: the motors'
        temperatures now [degC] (7,): the report's ``thermal`` gives them after the planned path.
        ``ik_seed_rad``: the IK's first guess [rad] (7,) (None: ``q_now_rad``): the goal is the
        posture nearest it, and a min_energy reach keeps it (the caller named the posture)."""
        at = _Attempt()
        dq_now = np.zeros(len(q_now_rad)) if dq_now_rad_s is None else np.asarray(dq_now_rad_s, dtype=float)
        if max_duration_s is None:
            from policy_runtime.energy_plan import DEFAULT_MAX_DURATION_S

            max_duration_s = DEFAULT_MAX_DURATION_S
        try:
            collision = self.collision_for(list(obstacles or []))
        except CollisionModelError as exc:
            return ("rejected", {"error": "malformed", "message": str(exc), "field": exc.field})
        q_now = np.asarray(q_now_rad, dtype=float)
        path = None
        if controller is not None and config is not None:
            def path(q_ik):
                return self._path(at, collision, position_m, orientation_wxyz, q_now, dq_now, q_ik, controller,
                                  config, max_duration_s, ik_seed_rad is not None)

        def again():
            return admit(self.arm, position_m, orientation_wxyz, frame, q_now, self.limits, collision=collision,
                         path=path, ik_seed_rad=ik_seed_rad)

        def first():
            """(admitted, None) or (None, the AdmissionError); a plan to another posture than
            the IK's that admission refuses is tried once more to the IK's posture (as without
            the posture's choice) before the variants below."""
            try:
                return again(), None
            except AdmissionError as exc:
                if not (at.goal is not None and at.goal.moved and at.energy_fallback is None):
                    return None, exc
                at.goal = at.goal.as_ik(f"ik: the plan to the cheapest posture was refused ({exc.error}: "
                                        f"{exc.message})")
                at.energy_variant, at.last_energy = 0, None
                try:
                    return again(), None
                except AdmissionError as exc2:
                    return None, exc2

        adm, exc = first()
        if exc is not None:
            eplan = at.last_energy
            if (exc.error in COLLISION_ERRORS and eplan is not None and eplan.trajectory is not None
                    and at.energy_fallback is None):
                # the plan's 100 Hz rollout came closer than its nodes: the next variants (a wider
                # berth, then the guard's own rule) ...
                while at.energy_fallback is None and at.energy_variant + 1 < len(PLAN_VARIANTS):
                    at.energy_variant += 1
                    try:
                        return self._admitted(at, again(), controller, collision, winding_c, casing_c, q_now_rad)
                    except AdmissionError as exc_next:
                        if exc_next.error not in COLLISION_ERRORS:
                            return ("rejected", {**exc_next.to_dict(), "min_energy": self._energy_report(at)})
                        exc = exc_next
                if at.energy_fallback is not None:  # the last variant had no plan: min-jerk's path ran, refused
                    return ("rejected", {**exc.to_dict(), "min_energy": self._energy_report(at)})
                # ... then check (and run) min-jerk's path
                at.energy_fallback = f"the plan's rollout is not clear ({exc.error}: {exc.message})"
                try:
                    adm = again()
                except AdmissionError as exc2:
                    return ("rejected", {**exc2.to_dict(), "min_energy": self._energy_report(at)})
                return self._admitted(at, adm, controller, collision, winding_c, casing_c, q_now_rad)
            if exc.error in COLLISION_ERRORS and eplan is not None:  # neither the plan nor min-jerk: say both
                return ("rejected", {**exc.to_dict(), "min_energy": self._energy_report(at)})
            opt = at.last_optimal
            if exc.error not in COLLISION_ERRORS or opt is None or opt.trajectory is None:
                return ("rejected", exc.to_dict())
            # the oracle knows no collision model: a plan that touches the body or the scene is
            # dropped and the reach admitted (or refused) on min-jerk's path, which it then runs
            at.last_optimal = dataclasses.replace(opt, trajectory=None,
                                                  fallback=f"the plan collides ({exc.error}: {exc.message})")
            try:
                adm = again()
            except AdmissionError as exc2:
                return ("rejected", exc2.to_dict())
        return self._admitted(at, adm, controller, collision, winding_c, casing_c, q_now_rad)

    def _path(self, at: _Attempt, collision, position_m, orientation_wxyz, q_now, dq_now, q_ik, controller, config,
              max_duration_s, seeded: bool = False) -> tuple[np.ndarray, float]:
        """The configurations [rad] of the chosen controller's path to ``q_ik`` and its tick [s]."""
        arm = self.arm
        p = np.asarray(position_m, float)
        quat = np.asarray(orientation_wxyz, float)
        R = quat_wxyz_to_matrix(quat / np.linalg.norm(quat))
        if controller == "policy" and self.actor is None:
            raise RuntimeError("a policy reach, but the admission has no actor")
        trajectory = energy_traj = None
        if controller == "policy":
            ctl = PolicyController(self.actor)
        elif controller == "min_energy" and at.energy_fallback is None:
            from policy_runtime.energy_plan.planner import Clearances

            clear = None if collision is None else Clearances.of_admission(collision, self.limits)
            if at.goal is None:
                at.goal = self._goal(collision, p, R, q_now, dq_now, q_ik, max_duration_s, seeded)
            if at.goal.moved:  # the cheapest posture gets the variant's plan, not the chain below
                eplan = self.energy_planner(PLAN_VARIANTS[at.energy_variant]).plan(q_now, dq_now, at.goal.q_rad,
                                                                                 max_duration_s, clear)
                if eplan.trajectory is None:  # none: the IK's posture, as without the choice
                    at.goal = at.goal.as_ik(f"ik: no plan to the cheapest posture ({eplan.failure})")
            if not at.goal.moved:
                eplan = self._plan_variants(at, clear, q_now, dq_now, at.goal.q_rad, max_duration_s)
            at.last_energy = eplan
            if eplan.trajectory is None:
                at.energy_fallback = f"no plan: {eplan.failure}"
                ctl = MinJerkController(float(arm.dq_max_rad_s[0]), config.dt_s)
            else:
                energy_traj = eplan.trajectory
                ctl = MinEnergyController(float(arm.dq_max_rad_s[0]), config.dt_s, arm)
                q_ik = at.goal.q_rad  # the plan's goal: the rollout ends there
        elif controller == "optimal":
            opt = at.last_optimal  # set: the plan collided, this is the min-jerk retry
            if opt is None:
                opt = self._optimal().plan(q_now, q_ik)
                at.last_optimal = opt
            trajectory = opt.trajectory
            ctl = OptimalController(float(arm.dq_max_rad_s[0]), config.dt_s)
        else:
            ctl = MinJerkController(float(arm.dq_max_rad_s[0]), config.dt_s)
        plan = planned_path(arm, self.power, ctl, ReachTarget(p, R, q_ik, trajectory, energy_traj), config, q_now)
        at.last_plan = plan
        return plan.q_rad, plan.dt_s

    def _goal(self, collision, p, R, q_now, dq_now, q_ik, max_duration_s, seeded: bool = False):
        """The min_energy plan's goal posture (``GoalPosture``): the cheapest of the pose's
        self-motion clear of the body and the scene by the plan's clearance, or the IK's
        (``goal_posture`` off, or a request that names its posture, ``seeded``: always)."""
        from policy_runtime.energy_plan import SETTLE_ALLOWANCE_S
        from policy_runtime.energy_plan.goal_posture import GoalPosture, choose_goal_posture, holding_power_w

        planner = self._estimator()
        q_ik = np.asarray(q_ik, float)
        if seeded or not self.goal_posture:
            hold = holding_power_w(self.arm, self.power, q_ik)
            return GoalPosture(q_ik.copy(), q_ik, 0.0, math.nan, math.nan, hold, hold, 1, 0.0,
                               "ik: the request names the posture (ik_seed_rad)" if seeded else
                               "ik: the posture's choice is off (goal_posture)")
        if collision is None:
            return choose_goal_posture(planner, q_now, dq_now, q_ik, p, R, max_duration_s - SETTLE_ALLOWANCE_S)
        return choose_goal_posture(planner, q_now, dq_now, q_ik, p, R, max_duration_s - SETTLE_ALLOWANCE_S,
                                   lambda q: collision.clearance(q).distance_m,
                                   self.limits.collision_margin_m + planner.options.clearance_extra_m)

    def _estimator(self):
        """The planner whose straight-start estimates score goal postures (the default
        variant's options; its own instance, built once)."""
        if self._goal_estimator is None:
            from policy_runtime.energy_plan.planner import MinEnergyPlanner

            self._goal_estimator = MinEnergyPlanner(self.arm, self.power)
        return self._goal_estimator

    def _plan_variants(self, at: _Attempt, clear, q_now, dq_now, q_goal, max_duration_s):
        """The min_energy plan to ``q_goal`` with the variant ``at`` holds, then the next ones
        that ask less while there is none."""
        eplan = self.energy_planner(PLAN_VARIANTS[at.energy_variant]).plan(q_now, dq_now, q_goal, max_duration_s,
                                                                         clear)
        while eplan.trajectory is None and clear is not None and at.energy_variant + 1 < len(PLAN_VARIANTS):
            # no plan: the next variant that asks less (``strict`` only ever asks more: where
            # the default has no plan it has none either, and its starts cost ~0.25 s)
            at.energy_variant += 1
            while PLAN_VARIANTS[at.energy_variant] in STRICTER_ONLY and at.energy_variant + 1 < len(PLAN_VARIANTS):
                at.energy_variant += 1
            eplan = self.energy_planner(PLAN_VARIANTS[at.energy_variant]).plan(q_now, dq_now, q_goal,
                                                                             max_duration_s, clear)
        if PLAN_VARIANTS[at.energy_variant] in ROOM_BY_TIME and eplan.trajectory is not None and clear is not None:
            from policy_runtime.energy_plan import SETTLE_ALLOWANCE_S
            from policy_runtime.energy_plan.room import with_room

            # no room for a foreign plant in space: slowed along its path, room in time
            eplan = with_room(self.energy_planner(PLAN_VARIANTS[at.energy_variant]), eplan, q_now, dq_now, clear,
                              variant_options(PLAN_VARIANTS[0]), max_duration_s - SETTLE_ALLOWANCE_S)
        return eplan

    @staticmethod
    def _energy_report(at: _Attempt) -> dict | None:
        """The report's ``min_energy``: the plan's numbers, whether it runs, and why not."""
        if at.last_energy is None:
            return None
        fallback = at.energy_fallback
        return {**at.last_energy.report(), "ran": "minjerk" if fallback else "plan", "fallback": fallback,
                "variant": PLAN_VARIANTS[at.energy_variant],
                "goal_posture": None if at.goal is None else at.goal.report()}

    def _admitted(self, at: _Attempt, adm, controller, collision, winding_c, casing_c, q_now_rad) -> tuple:
        arm = self.arm
        report = adm.to_dict()
        plan, opt = at.last_plan, at.last_optimal
        if opt is not None:
            report["optimal"] = opt.report()
        if plan is not None:
            report["planned_path"] = {"controller": controller, "steps": int(len(plan.q_rad)), "duration_s":
                                      (len(plan.q_rad) - 1) * plan.dt_s, "status": plan.status,
                                      "min_clearance_m": None if collision is None else
                                      min(collision.clearance(q).distance_m for q in plan.q_rad[::5])}
            if self.thermal is not None and winding_c is not None and plan.tau_nm is not None:
                report["thermal"] = predict_temperatures(self.thermal, winding_c, casing_c, plan.tau_nm, plan.dt_s)
        report["predicted_minjerk"] = predict_min_jerk(arm, self.power, q_now_rad, adm.ik.q_rad, self.dt_s)
        report["start_q_rad"] = [float(v) for v in q_now_rad]  # where the path was planned from
        trajectory = None if opt is None or opt.trajectory is None else opt.trajectory.to_dict()
        eplan, fallback = at.last_energy, at.energy_fallback
        q_goal = adm.ik.q_rad
        if eplan is not None:
            report["min_energy"] = self._energy_report(at)
            if fallback is None and eplan.trajectory is not None:
                trajectory = eplan.trajectory.to_dict()
                if at.goal is not None:  # the plan ends in the chosen posture: the reach's goal
                    q_goal = np.asarray(at.goal.q_rad, float)
        return ("ok", report, adm.p_target_m, adm.R_target, q_goal, trajectory)
