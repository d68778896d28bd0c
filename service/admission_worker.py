"""Admission in a worker process (imports arm, safety, the energy model and the numpy
actor: no torch).

Admission (30-restart IK, collision checks, the rollout of the chosen controller in the
kinematic model, min-jerk prediction) costs ~20-100 ms of numpy/Pinocchio per request;
in the service process it would hold the GIL against the 100 Hz control thread.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sys

import numpy as np

from arm import load_arm_model
from arm.collision import CollisionModel, CollisionModelError, primitive_from_dict
from policy_runtime.controllers import (MinEnergyController, MinJerkController, OptimalController, PolicyController,
                                       ReachTarget)
from policy_runtime.energy import build_power_model, predict_min_jerk
from policy_runtime.loop import LoopConfig
from policy_runtime.rollout import planned_path
from safety.admission import AdmissionError, AdmissionLimits, admit

_W: dict = {}
#: Admission errors of a colliding path: for an optimal reach, the plan is dropped and
#: min-jerk's path checked instead (``safety.admission``).
COLLISION_ERRORS = ("self_collision", "obstacle_collision")


#: prctl(2) option: the signal this process gets when its parent dies (linux/prctl.h).
PR_SET_PDEATHSIG = 1


def _die_with_parent(parent_pid: int) -> None:
    """Linux: have the kernel send SIGTERM to this worker when the service process dies
    (SIGKILL, a crash), so that no orphaned worker outlives it; elsewhere nothing."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
        return  # not fatal: the service's close() stops the worker on a clean shutdown
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(0)


def admission_init(model_path, power_params_path, limits: AdmissionLimits, dt_s: float,
                   parent_pid: int | None = None, actor=None, hand: dict | None = None, thermal=None,
                   optimal: dict | None = None) -> None:
    """Worker initialiser: tie the worker's life to the service process (``parent_pid``),
    then load the arm, power and collision models once. ``actor``: the policy as a
    :class:`policy_runtime.actor.FrozenActor` (numpy) (None: no policy rollouts);
    ``hand``: the configured hand volume (a primitive's JSON) or None; ``thermal``: the
    service's ``power.thermal.ThermalParams`` (None: no temperature prediction);
    ``optimal``: the optimal controller's planning options (``policy_runtime.oracle.problem.
    OracleOptions`` fields; its planner is built at the first optimal reach)."""
    if parent_pid is not None:
        _die_with_parent(parent_pid)
    arm = load_arm_model(model_path)
    hand_prim = primitive_from_dict(hand) if hand is not None else None
    _W.update(arm=arm, power=build_power_model(arm, power_params_path), limits=limits, dt_s=dt_s, actor=actor,
              collision=CollisionModel(arm, hand=hand_prim), scene_key="[]", thermal=thermal,
              optimal_options=dict(optimal or {}), planner=None, energy_planner=None)


#: The stricter plan's extra clearance at its nodes [m], tried once when the plan's 100 Hz
#: rollout is not clear (chosen: 25 mm, three times the default 8 mm: the rollouts refused
#: in the service campaign passed 38-61 mm from the hip closing at the guard's approach rule
#: between the nodes; ``results/energy_service/nominal_n200.json``).
STRICT_CLEARANCE_EXTRA_M = 0.025


def _energy_planner(strict: bool = False):
    """The min_energy controller's planner (the Gauss-Newton SQP on Pinocchio's dynamics),
    built once; ``strict``: the same with :data:`STRICT_CLEARANCE_EXTRA_M`."""
    key = "energy_planner_strict" if strict else "energy_planner"
    if _W.get(key) is None:
        from policy_runtime.energy_plan.planner import MinEnergyPlanner, PlanOptions

        options = PlanOptions(clearance_extra_m=STRICT_CLEARANCE_EXTRA_M) if strict else PlanOptions()
        _W[key] = MinEnergyPlanner(_W["arm"], _W["power"], options)
    return _W[key]


def _planner():
    """The optimal controller's planner, built once (CasADi, IPOPT: imported only here)."""
    if _W["planner"] is None:
        from policy_runtime.oracle.planner import OptimalPlanner
        from policy_runtime.oracle.problem import OracleOptions

        _W["planner"] = OptimalPlanner(_W["arm"], _W["power"], OracleOptions(**_W["optimal_options"]))
    return _W["planner"]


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


def _collision_for(obstacles: list[dict]) -> CollisionModel:
    """The collision model with this scene (the last one is kept: scenes change rarely)."""
    key = json.dumps(obstacles, sort_keys=True)
    if key != _W["scene_key"]:
        _W["collision"] = _W["collision"].with_obstacles([primitive_from_dict(o) for o in obstacles])
        _W["scene_key"] = key
    return _W["collision"]


def admission_job(position_m, orientation_wxyz, frame, q_now_rad, controller: str | None = None,
                  config: LoopConfig | None = None, obstacles: list[dict] | None = None,
                  winding_c: list[float] | None = None, casing_c: list[float] | None = None,
                  dq_now_rad_s: list[float] | None = None, max_duration_s: float | None = None) -> tuple:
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
    report's ``optimal`` says how the solve went); its rollout in
    the kinematic model is the path checked for collisions (None: only the target).
    ``obstacles``: the scene (primitives' JSON). ``winding_c``, ``casing_c``: the motors'
    temperatures now [degC] (7,): the report's ``thermal`` gives them after the planned path."""
    arm = _W["arm"]
    _W.pop("last_plan", None)  # nothing of an earlier, rejected admission
    _W.pop("last_optimal", None)
    _W.pop("last_energy", None)
    _W.pop("energy_fallback", None)
    _W.pop("energy_strict", None)
    dq_now = np.zeros(len(q_now_rad)) if dq_now_rad_s is None else np.asarray(dq_now_rad_s, dtype=float)
    if max_duration_s is None:
        from policy_runtime.energy_plan import DEFAULT_MAX_DURATION_S

        max_duration_s = DEFAULT_MAX_DURATION_S
    try:
        collision = _collision_for(list(obstacles or []))
    except CollisionModelError as exc:
        return ("rejected", {"error": "malformed", "message": str(exc), "field": exc.field})
    q_now = np.asarray(q_now_rad, dtype=float)
    path = None
    if controller is not None and config is not None:
        def path(q_ik, p=np.asarray(position_m, float), quat=orientation_wxyz):
            from arm.kinematics import quat_wxyz_to_matrix

            R = quat_wxyz_to_matrix(np.asarray(quat, float) / np.linalg.norm(quat))
            if controller == "policy" and _W["actor"] is None:
                raise RuntimeError("a policy reach, but the worker has no actor")
            trajectory = energy_traj = None
            if controller == "policy":
                ctl = PolicyController(_W["actor"])
            elif controller == "min_energy" and _W.get("energy_fallback") is None:
                from policy_runtime.energy_plan.planner import Clearances

                lim = _W["limits"]
                clear = Clearances(collision, lim.collision_margin_m, lim.guard_margin_m, lim.guard_lookahead_s)
                eplan = _energy_planner(_W.get("energy_strict", False)).plan(q_now, dq_now, q_ik, max_duration_s,
                                                                             clear)
                _W["last_energy"] = eplan
                if eplan.trajectory is None:
                    _W["energy_fallback"] = f"no plan: {eplan.failure}"
                    ctl = MinJerkController(float(arm.dq_max_rad_s[0]), config.dt_s)
                else:
                    energy_traj = eplan.trajectory
                    ctl = MinEnergyController(float(arm.dq_max_rad_s[0]), config.dt_s, arm)
            elif controller == "optimal":
                opt = _W.get("last_optimal")  # set: the plan collided, this is the min-jerk retry
                if opt is None:
                    opt = _planner().plan(q_now, q_ik)
                    _W["last_optimal"] = opt
                trajectory = opt.trajectory
                ctl = OptimalController(float(arm.dq_max_rad_s[0]), config.dt_s)
            else:
                ctl = MinJerkController(float(arm.dq_max_rad_s[0]), config.dt_s)
            plan = planned_path(arm, _W["power"], ctl, ReachTarget(p, R, q_ik, trajectory, energy_traj), config, q_now)
            _W["last_plan"] = plan
            return plan.q_rad, plan.dt_s
    try:
        adm = admit(arm, position_m, orientation_wxyz, frame, q_now, _W["limits"], collision=collision, path=path)
    except AdmissionError as exc:
        opt = _W.get("last_optimal")
        eplan = _W.get("last_energy")
        if (exc.error in COLLISION_ERRORS and eplan is not None and eplan.trajectory is not None
                and _W.get("energy_fallback") is None):
            # the plan's 100 Hz rollout came closer than its nodes: once more with a wider berth ...
            _W["energy_strict"] = True
            try:
                adm = admit(arm, position_m, orientation_wxyz, frame, q_now, _W["limits"], collision=collision,
                            path=path)
                return _admitted(adm, controller, collision, winding_c, casing_c, q_now_rad)
            except AdmissionError as exc_strict:
                if exc_strict.error not in COLLISION_ERRORS:
                    return ("rejected", {**exc_strict.to_dict(), "min_energy": _energy_report()})
                exc = exc_strict
            # ... then check (and run) min-jerk's path
            _W["energy_fallback"] = f"the plan's rollout is not clear ({exc.error}: {exc.message})"
            try:
                adm = admit(arm, position_m, orientation_wxyz, frame, q_now, _W["limits"], collision=collision,
                            path=path)
            except AdmissionError as exc2:
                return ("rejected", {**exc2.to_dict(), "min_energy": _energy_report()})
            return _admitted(adm, controller, collision, winding_c, casing_c, q_now_rad)
        if exc.error in COLLISION_ERRORS and eplan is not None:  # neither the plan nor min-jerk: say both
            return ("rejected", {**exc.to_dict(), "min_energy": _energy_report()})
        if exc.error not in COLLISION_ERRORS or opt is None or opt.trajectory is None:
            return ("rejected", exc.to_dict())
        # the oracle knows no collision model: a plan that touches the body or the scene is
        # dropped and the reach admitted (or refused) on min-jerk's path, which it then runs
        _W["last_optimal"] = dataclasses.replace(opt, trajectory=None,
                                                 fallback=f"the plan collides ({exc.error}: {exc.message})")
        try:
            adm = admit(arm, position_m, orientation_wxyz, frame, q_now, _W["limits"], collision=collision, path=path)
        except AdmissionError as exc2:
            return ("rejected", exc2.to_dict())
    return _admitted(adm, controller, collision, winding_c, casing_c, q_now_rad)


def _energy_report() -> dict | None:
    """The report's ``min_energy``: the plan's numbers, whether it runs, and why not."""
    eplan = _W.get("last_energy")
    if eplan is None:
        return None
    fallback = _W.get("energy_fallback")
    return {**eplan.report(), "ran": "minjerk" if fallback else "plan", "fallback": fallback}


def _admitted(adm, controller, collision, winding_c, casing_c, q_now_rad) -> tuple:
    arm = _W["arm"]
    report = adm.to_dict()
    plan = _W.pop("last_plan", None)
    opt = _W.pop("last_optimal", None)
    if opt is not None:
        report["optimal"] = opt.report()
    if plan is not None:
        report["planned_path"] = {"controller": controller, "steps": int(len(plan.q_rad)), "duration_s":
                                  (len(plan.q_rad) - 1) * plan.dt_s, "status": plan.status,
                                  "min_clearance_m": min(collision.clearance(q).distance_m for q in plan.q_rad[::5])}
        if _W.get("thermal") is not None and winding_c is not None and plan.tau_nm is not None:
            report["thermal"] = predict_temperatures(_W["thermal"], winding_c, casing_c, plan.tau_nm, plan.dt_s)
    report["predicted_minjerk"] = predict_min_jerk(arm, _W["power"], q_now_rad, adm.ik.q_rad, _W["dt_s"])
    report["start_q_rad"] = [float(v) for v in q_now_rad]  # where the path was planned from
    trajectory = None if opt is None or opt.trajectory is None else opt.trajectory.to_dict()
    eplan, fallback = _W.get("last_energy"), _W.get("energy_fallback")  # this job's (reset at its start)
    if eplan is not None:
        report["min_energy"] = _energy_report()
        if fallback is None and eplan.trajectory is not None:
            trajectory = eplan.trajectory.to_dict()
    return ("ok", report, adm.p_target_m, adm.R_target, adm.ik.q_rad, trajectory)
