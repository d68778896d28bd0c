"""Evaluation through the real control loop on a dynamics backend (paper sec:mujoco_validation).

Every episode runs :class:`policy_runtime.loop.ControlLoop` (the same loop and safety
pipeline as the service) on a lock-step backend with a simulated clock, from the
target's initial state, and is scored with the same metrics as the kinematic evaluation
plus actuator saturation (fraction of MuJoCo substeps with a clipped torque) and the
torque-clamp fraction.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from arm import ArmModel, load_arm_model
from arm.ik import IKOptions, solve_ik
from hw_interface import SimulatedPlant
from policy_runtime.controllers import MinJerkController, PolicyController, ReachTarget
from policy_runtime.energy import build_power_model
from arm.kinematics import orientation_error
from policy_runtime.driver import SessionError, SimulatedSession
from policy_runtime.loop import ControlLoop, LoopConfig, SimulatedClock
from safety.pipeline import FaultLatch, SafetyPipeline
from sim_backend.plant import PlantSpec
from training.episode_metrics import contacts_summary, loop_metrics
from training.evaluation import summary_stats
from training.targets import TargetSet, sample_envelope_targets, sample_target_set


def make_targets(arm: ArmModel, kind: str, episodes: int, seed: int) -> tuple[TargetSet, np.ndarray | None]:
    if kind == "joint":
        return sample_target_set(arm, episodes, seed), None
    if kind == "envelope":
        return sample_envelope_targets(arm, episodes, seed)
    raise ValueError(f"unknown target distribution {kind!r}; choose joint or envelope")


def make_backend(name: str, plant: PlantSpec | None = None, collisions: bool = True):
    """``collisions``: the MuJoCo plant carries the G1's body collision geoms (contacts
    are physical and counted); False: the arm alone, as the paper's tables were measured."""
    if name == "mujoco":
        from sim_backend.mujoco_backend import MujocoBackend

        return MujocoBackend(plant=plant, body_collision=collisions)
    if name == "kinematic":
        from sim_backend.kinematic import KinematicBackend

        if plant is not None and not plant.is_nominal:
            raise ValueError("a plant specification needs the mujoco backend (the kinematic one is a perfect tracker)")
        return KinematicBackend()
    raise ValueError(f"unknown backend {name!r}")


def loop_config(kp: float = 50.0, kd: float = 1.5, paper: bool = False, gravity_feedforward: bool | None = None,
                **overrides) -> LoopConfig:
    """The service's loop defaults (gravity feed-forward, integral action, settling), or with
    ``paper`` the paper's loop (:meth:`LoopConfig.paper`); ``gravity_feedforward`` overrides either."""
    base = LoopConfig.paper(kp_nm_per_rad=kp, kd_nm_s_per_rad=kd, **overrides) if paper else \
        LoopConfig(kp_nm_per_rad=kp, kd_nm_s_per_rad=kd, **overrides)
    if gravity_feedforward is not None:
        base = dataclasses.replace(base, gravity_feedforward=gravity_feedforward)
    return base


@dataclass
class HoldResult:
    """The hold after a reach, on the plant's true state (no sensor noise).

    Attributes:
        drift_m: largest distance of the true EE from its pose at the start of the hold [m].
        final_position_error_m, final_orientation_error_rad: true EE error to the target at
            the end of the hold [m], [rad].
        ticks: hold ticks run [-]; fewer than asked when the hold tripped (``trip``).
    """

    drift_m: float
    final_position_error_m: float
    final_orientation_error_rad: float
    ticks: int
    trip: str | None = None


def true_ee_pose(backend, arm: ArmModel) -> tuple[np.ndarray, np.ndarray]:
    """The plant's true EE pose (FK of the noise-free joint state when the backend has one)."""
    q = backend.true_state()[0] if isinstance(backend, SimulatedPlant) else backend.read_state().q_rad
    return arm.fk(q)


def run_hold(session: SimulatedSession, backend, arm: ArmModel, target: ReachTarget, ticks: int) -> HoldResult:
    """``ticks`` holding ticks of the session's manager (the service's idle hold) after a
    reach; measures the true EE drift from the pose at the start of the hold."""
    p0, _ = true_ee_pose(backend, arm)
    drift, n = 0.0, 0
    for _ in session.hold(ticks):
        n += 1
        p, _ = true_ee_pose(backend, arm)
        drift = max(drift, float(np.linalg.norm(p - p0)))
    trip = session.loop.latch.reason if session.loop.latch.active else None
    p, R = true_ee_pose(backend, arm)
    return HoldResult(drift, float(np.linalg.norm(target.p_target_m - p)),
                      float(np.linalg.norm(orientation_error(target.R_target, R))), n, trip)


def _row(o, hold: HoldResult | None, plant) -> dict:
    fe, st = o.first_entry, o.settled
    row = {"status": o.status, "reason": o.reason, "ticks": o.ticks, "energy_j": o.energy_j,
           "final_position_error_m": o.final_position_error_m,
           "final_orientation_error_rad": o.final_orientation_error_rad,
           "entered": fe is not None, "settled": st is not None,
           "entry_ticks": fe["tick"] if fe else None, "entry_energy_j": fe["energy_j"] if fe else None,
           "settle_ticks": st["tick"] if st else None, "settle_energy_j": st["energy_j"] if st else None,
           "settle_position_error_m": st["position_error_m"] if st else None,
           "settle_orientation_error_rad": st["orientation_error_rad"] if st else None}
    if hold is not None:
        row.update(hold_drift_m=hold.drift_m, hold_final_position_error_m=hold.final_position_error_m,
                   hold_final_orientation_error_rad=hold.final_orientation_error_rad, hold_trip=hold.trip)
    if plant is not None:
        row["plant"] = plant.to_dict()
    return row


def run_loop_episodes(controller_name: str, targets: TargetSet, backend_name: str = "mujoco",
                      policy_path: str | Path | None = None, kp: float = 50.0, kd: float = 1.5,
                      arm: ArmModel | None = None, progress: bool = True, oracle_goal: bool = True,
                      gravity_feedforward: bool | None = None, paper: bool = False, plant: PlantSpec | None = None,
                      hold_ticks: int = 0, episode_offset: int = 0, keep_rows: bool = False,
                      loop_overrides: dict | None = None, collisions: bool = True,
                      oracle_options=None, ik_goals: np.ndarray | None = None, keep_traces: bool = False,
                      max_duration_s: float | None = None, executor=None, admission: bool = False,
                      pre_hold_ticks: int = 0) -> dict:
    """One loop trial per target (then ``hold_ticks`` of the service's hold); returns the metrics dict.

    The paper's tables (``success_rate``, ``energy_j``, durations, errors) are the first entry
    into the success tolerance; ``settled_*`` the settle (service default). ``paper``: the
    paper's loop (no gravity feed-forward, no integral, stop at the first entry).
    ``plant``: the simulated robot (default nominal = the controller's MJCF); a randomised
    plant realises episode ``episode_offset + i`` for target i. ``loop_overrides``: fields of
    :class:`LoopConfig` to replace (e.g. ``integral`` for an ablation). ``collisions``: the
    G1's body in the MuJoCo plant and the runtime proximity guard in the safety pipeline
    (False: neither, the arm alone as in the paper); the metrics report the plant's contacts.

    ``oracle_goal``: for joint-space targets, min-jerk aims at the sampled q* (the paper's
    oracle); the policy always gets the admission IK solution, as in the service.
    ``optimal``: the energy oracle's plan to the IK solution at rest (``policy_runtime.oracle``),
    solved per episode with ``oracle_options`` (default: 20 intervals, compiled and cached
    in ``DEFAULT_COMPILE_DIR``), min-jerk where it has none; rows say which.
    ``min_energy``: the default controller's plan (``policy_runtime.energy_plan``) from the
    start at rest to the IK solution, settled within ``max_duration_s`` [s] (None: the
    service's default), clear of the body with the admission margins when ``collisions``.
    ``ik_goals`` (n, 7) [rad]: the goal of every target instead of this function's IK (e.g.
    the service's admission solutions). ``keep_traces``: ``metrics["traces"]`` holds every
    episode's per-tick trace (numpy arrays, :attr:`TrialOutcome.trace`; not JSON).
    ``executor`` (``training.executors``): the episodes in chunks on it (a local pool, Ray
    tasks); None: here. Every episode is seeded by its index, so the metrics are the same.
    ``admission``: every target first goes through the service's admission
    (:class:`policy_runtime.admission.ReachAdmission`, the default limits, the body when
    ``collisions``) from the start at rest, as ``POST /reach`` would: a refused target is not
    run (``metrics["admission"]`` counts and lists them with their reason) and an admitted
    one runs to admission's IK goal on admission's plan; the metrics are then over the
    admitted episodes (every row says its ``episode``).
    ``pre_hold_ticks`` (with ``admission``): the loop engages and holds the start for this
    many ticks first, and admission plans from the state it then measures (position and
    speed), as the service admits a reach to an arm that holds: the plant's sag under a
    payload the model does not know is the hold's to correct (the integral), not the reach's
    first tenth of a second. 0: admitted from the start at rest, the reach's first tick the
    episode's first (the runs before 2026-12-21). A trip during that hold is the episode's
    row, aborted, with ``"phase": "pre_hold"``.
    """
    if max_duration_s is None:
        from policy_runtime.energy_plan.planner import DEFAULT_MAX_DURATION_S

        max_duration_s = DEFAULT_MAX_DURATION_S
    spec = EpisodeSpec(controller_name, backend_name, None if policy_path is None else str(policy_path), kp, kd,
                       oracle_goal, gravity_feedforward, paper, plant, hold_ticks, loop_overrides or {}, collisions,
                       oracle_options, max_duration_s, admission, int(pre_hold_ticks) if admission else 0)
    if executor is None:
        chunk = run_episodes(spec, targets, episode_offset, ik_goals, arm, progress)
    else:
        chunk = _fan_out(executor, spec, targets, episode_offset, ik_goals, progress)
    return _assemble(spec, chunk, len(targets), keep_rows, keep_traces)


class EpisodeFailed(RuntimeError):
    """An episode of a loop evaluation raised. Attributes: ``episode`` (its index in the
    campaign, the seed of its IK and plant), ``error_type``, ``error_message``."""

    def __init__(self, episode: int, error_type: str, error_message: str) -> None:
        self.episode, self.error_type, self.error_message = episode, error_type, error_message
        super().__init__(f"episode {episode}: {error_type}: {error_message}")


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything but the targets that an episode of :func:`run_loop_episodes` depends on
    (picklable: it travels to pool processes and Ray workers)."""

    controller: str
    backend: str
    policy_path: str | None
    kp: float
    kd: float
    oracle_goal: bool
    gravity_feedforward: bool | None
    paper: bool
    plant: PlantSpec | None
    hold_ticks: int
    loop_overrides: dict
    collisions: bool
    oracle_options: object
    max_duration_s: float
    admission: bool = False
    pre_hold_ticks: int = 0


@dataclass
class EpisodeChunk:
    """The episodes of one run of :func:`run_episodes`, in target order."""

    outs: list
    rows: list
    sat: list
    dt_s: float
    baseline_w: float
    config: LoopConfig
    policy: dict | None
    #: the targets admission refused: {"episode", "error", "message", ...} (``admission``)
    refused: list = dataclasses.field(default_factory=list)


def run_episodes(spec: EpisodeSpec, targets: TargetSet, episode_offset: int = 0, ik_goals: np.ndarray | None = None,
                 arm: ArmModel | None = None, progress: bool = False) -> EpisodeChunk:
    """One loop trial (then the hold) per target, episodes ``episode_offset + i``."""
    arm = arm or load_arm_model()
    controller_name, backend_name, plant, collisions = spec.controller, spec.backend, spec.plant, spec.collisions
    max_duration_s, hold_ticks = spec.max_duration_s, spec.hold_ticks
    backend = make_backend(backend_name, plant, collisions)
    cfg = loop_config(spec.kp, spec.kd, spec.paper, spec.gravity_feedforward, **spec.loop_overrides)
    if controller_name == "min_energy":  # the first entry may come as late as the cap allows
        cfg = dataclasses.replace(cfg, max_ticks=max(cfg.max_ticks, int(math.ceil(max_duration_s / cfg.dt_s))))
    loop = ControlLoop(backend, arm, SafetyPipeline.for_arm(arm, proximity=collisions), FaultLatch(),
                       build_power_model(arm), cfg, SimulatedClock())
    if controller_name == "policy":
        from policy_runtime.actor import load_actor

        actor = load_actor(spec.policy_path, arm)
        controller = PolicyController(actor)
    elif controller_name == "minjerk":
        actor = None
        controller = MinJerkController(arm.dq_max_rad_s[0], loop.config.dt_s)
    elif controller_name == "optimal":
        from policy_runtime.controllers import OptimalController
        from policy_runtime.oracle.planner import OptimalPlanner
        from policy_runtime.oracle.problem import DEFAULT_COMPILE_DIR, OracleOptions

        actor = None
        planner = None if spec.admission else OptimalPlanner(
            arm, loop.power, spec.oracle_options or OracleOptions(compile_dir=DEFAULT_COMPILE_DIR))
        controller = OptimalController(arm.dq_max_rad_s[0], loop.config.dt_s)
    elif controller_name == "min_energy":
        from policy_runtime.controllers import MinEnergyController
        from policy_runtime.energy_plan.planner import MinEnergyPlanner

        actor = None
        planner = None if spec.admission else MinEnergyPlanner(arm, loop.power)  # admission's plans it
        from arm.collision import CollisionModel
        from policy_runtime.energy_plan.planner import Clearances

        clearances = Clearances.of_admission(CollisionModel(arm)) if collisions and not spec.admission else None
        controller = MinEnergyController(arm.dq_max_rad_s[0], loop.config.dt_s, arm)
    else:
        raise ValueError(f"unknown controller {controller_name!r}")
    n = len(targets)
    rows = []
    outs = []
    sat = []
    simulated = isinstance(backend, SimulatedPlant)  # MuJoCo: plant, contacts, saturation
    refused: list[dict] = []
    gate = _admission(spec, arm, loop, actor) if spec.admission else None
    for i in tqdm(range(n), desc=f"{backend_name} {controller_name}", disable=not progress, leave=False):
        try:
            admit = None
            if gate is not None:
                def admit(q_start_rad, dq_start_rad_s, i=i):
                    return _admit(gate, spec, loop.config, targets, i, episode_offset, refused, q_start_rad,
                                  dq_start_rad_s)
            _episode(i, spec, targets, episode_offset, ik_goals, arm, backend, loop, controller, simulated,
                     planner if controller_name in ("optimal", "min_energy") else None,
                     clearances if controller_name == "min_energy" else None, outs, rows, sat, admit)
        except Exception as exc:
            backend.close()
            raise EpisodeFailed(episode_offset + i, type(exc).__name__, str(exc)) from exc
    backend.close()
    policy = None if actor is None else {"path": str(actor.path), "sha256": actor.sha256, "name": actor.name}
    return EpisodeChunk(outs, rows, sat, loop.config.dt_s, loop.power.baseline_w, loop.config, policy, refused)


def _admission(spec: EpisodeSpec, arm: ArmModel, loop: ControlLoop, actor):
    """The service's admission for these episodes (default limits; the body when ``collisions``)."""
    from policy_runtime.admission import ReachAdmission
    from safety.admission import AdmissionLimits

    optimal = None
    if spec.controller == "optimal":
        from policy_runtime.oracle.problem import DEFAULT_COMPILE_DIR, OracleOptions

        optimal = dataclasses.asdict(spec.oracle_options or OracleOptions(compile_dir=DEFAULT_COMPILE_DIR))
    return ReachAdmission(arm, loop.power, AdmissionLimits(), loop.config.dt_s, actor, optimal=optimal,
                          collisions=spec.collisions)


def _admit(gate, spec: EpisodeSpec, config: LoopConfig, targets: TargetSet, i: int, episode_offset: int,
           refused: list, q_start_rad: np.ndarray, dq_start_rad_s: np.ndarray) -> tuple | None:
    """Target i through admission from the start q [rad], dq [rad/s]: the admitted (report,
    ReachTarget), or None (refused: appended to ``refused`` with its reason)."""
    from arm.kinematics import matrix_to_quat_wxyz
    from policy_runtime.admission import plans_from_dict

    out = gate.job(targets.p_target_m[i].tolist(), matrix_to_quat_wxyz(targets.R_target[i]).tolist(), "pelvis",
                   np.asarray(q_start_rad, float).tolist(), spec.controller, config, [],
                   dq_now_rad_s=np.asarray(dq_start_rad_s, float).tolist(), max_duration_s=spec.max_duration_s)
    if out[0] == "rejected":
        body = out[1]
        refused.append({"episode": episode_offset + i, "error": body["error"], "message": body["message"],
                        **{k: body[k] for k in ("pair", "distance_m", "where", "rule") if k in body}})
        return None
    _, report, p_t, R_t, q_ik, plan = out
    return report, ReachTarget(p_t, R_t, q_ik, *plans_from_dict(plan))


def _episode(i, spec, targets, episode_offset, ik_goals, arm, backend, loop, controller, simulated, planner,
             clearances, outs, rows, sat, admit=None) -> None:
    """Episode i: reset the plant at the start; with ``admit`` ((q, dq) -> admitted or None),
    the target through admission (after the pre-hold, from the state it measures), then the
    reach and the hold; appends its outcome and row (none for a refused target)."""
    controller_name, plant = spec.controller, spec.plant
    if simulated:
        backend.seek_episode(episode_offset + i)
    backend.reset(targets.q_init_rad[i])
    loop.reset_plant_estimates()  # a new episode: a new plant at rest, nothing learnt yet
    loop.q_hold_rad = None
    session = SimulatedSession(loop)  # each episode: a service that starts, engages and reaches
    admitted = None
    if admit is not None:
        q_start, dq_start = targets.q_init_rad[i], np.zeros(len(targets.q_init_rad[i]))
        if spec.pre_hold_ticks:
            try:
                session.engage()
                for state in session.hold(spec.pre_hold_ticks):
                    q_start, dq_start = state.q_rad, state.dq_rad_s
            except SessionError:
                if not loop.latch.active:
                    raise
            if loop.latch.active:  # the engage or the hold tripped: the episode's row, before any reach
                o = session.unstarted(controller, ReachTarget(targets.p_target_m[i], targets.R_target[i],
                                                               np.asarray(q_start, float)))
                loop.latch.reset()
                outs.append(o)
                rows.append({**_row(o, None, backend.plant if simulated and plant is not None else None),
                             "episode": episode_offset + i, "phase": "pre_hold"})
                _contacts_and_saturation(rows[-1], sat, backend, simulated)
                return
        admitted = admit(q_start, dq_start)
        if admitted is None:
            return
    if admitted is not None:
        q_goal = admitted[1].q_ik_rad
    elif ik_goals is not None:
        q_goal = np.asarray(ik_goals[i], dtype=float)
    elif controller_name == "minjerk" and spec.oracle_goal:
        q_goal = targets.q_goal_rad[i]
    else:
        q_goal = solve_ik(arm, targets.p_target_m[i], targets.R_target[i], q_init_rad=targets.q_init_rad[i],
                          seed=episode_offset + i, options=IKOptions()).q_rad
    if admitted is not None:  # admission planned it, as in the service
        plan = eplan = None
        target = admitted[1]
    else:
        plan = planner.plan(targets.q_init_rad[i], q_goal) if controller_name == "optimal" else None
        eplan = (planner.plan(targets.q_init_rad[i], np.zeros(len(q_goal)), q_goal, spec.max_duration_s, clearances)
                 if controller_name == "min_energy" else None)
        target = ReachTarget(targets.p_target_m[i], targets.R_target[i], q_goal,
                             None if plan is None else plan.trajectory,
                             None if eplan is None else eplan.trajectory)
    o = session.reach(controller, target)
    hold = (run_hold(session, backend, arm, target, spec.hold_ticks)
            if spec.hold_ticks and o.status != "aborted" else None)
    if loop.latch.active:
        loop.latch.reset()
    outs.append(o)
    rows.append(_row(o, hold, backend.plant if simulated and plant is not None else None))
    rows[-1]["episode"] = episode_offset + i
    if admitted is not None:
        report = admitted[0]
        for key in ("min_energy", "optimal"):
            if report.get(key) is not None:
                rows[-1][key] = {**report[key], "controller_fallback": controller.fallback}
                rows[-1][key].setdefault("ran", "plan" if controller.fallback is None else "minjerk")
    if eplan is not None:
        rows[-1]["min_energy"] = {**eplan.report(), "ran": "plan" if controller.fallback is None else "minjerk",
                                  "controller_fallback": controller.fallback}
    if plan is not None:
        rows[-1]["optimal"] = {**plan.report(), "ran": "plan" if controller.fallback is None else "minjerk",
                               "controller_fallback": controller.fallback}
    _contacts_and_saturation(rows[-1], sat, backend, simulated)


def _contacts_and_saturation(row: dict, sat: list, backend, simulated: bool) -> None:
    """The episode's contacts (since its reset) into its row, its saturation into ``sat``."""
    contacts = backend.contacts if simulated else None
    row["contact_substeps"] = contacts["substeps"] if contacts is not None else None
    row["contact_pairs"] = contacts["pairs"] if contacts is not None else {}
    sat.append(float(backend.saturation_fraction) if simulated else float("nan"))


@dataclass(frozen=True)
class _ChunkJob:
    spec: EpisodeSpec
    targets: TargetSet
    start: int
    ik_goals: np.ndarray | None


def _run_chunk(job: _ChunkJob) -> EpisodeChunk:
    return run_episodes(job.spec, job.targets, job.start, job.ik_goals)


def _fan_out(executor, spec: EpisodeSpec, targets: TargetSet, episode_offset: int, ik_goals, progress: bool) -> EpisodeChunk:
    """The episodes in chunks on ``executor``, joined in episode order."""
    from training.executors import ordered

    n = len(targets)
    size = max(1, math.ceil(n / max(1, 4 * executor.parallelism)))
    jobs = [_ChunkJob(spec, targets.subset(np.arange(s, min(s + size, n))), episode_offset + s,
                      None if ik_goals is None else np.asarray(ik_goals)[s:s + size]) for s in range(0, n, size)]
    labels = [f"episodes {j.start}..{j.start + len(j.targets) - 1}" for j in jobs]
    results = tqdm(executor.map_unordered(f"{spec.backend} {spec.controller}", _run_chunk, jobs, labels),
                   total=len(jobs), desc=f"{spec.backend} {spec.controller}", disable=not progress, leave=False)
    chunks = ordered(results, len(jobs))
    first = chunks[0]
    return EpisodeChunk([o for c in chunks for o in c.outs], [r for c in chunks for r in c.rows],
                        [x for c in chunks for x in c.sat], first.dt_s, first.baseline_w, first.config, first.policy,
                        [x for c in chunks for x in c.refused])


def _assemble(spec: EpisodeSpec, chunk: EpisodeChunk, n: int, keep_rows: bool, keep_traces: bool) -> dict:
    """The metrics dict of :func:`run_loop_episodes` from its episodes."""
    controller_name, backend_name, plant = spec.controller, spec.backend, spec.plant
    outs, rows, sat, config = chunk.outs, chunk.rows, chunk.sat, chunk.config
    max_duration_s = spec.max_duration_s
    metrics = loop_metrics(outs, rows, sat, chunk.dt_s, chunk.baseline_w)
    metrics["contacts"] = contacts_summary(rows, spec.collisions and backend_name == "mujoco")
    if spec.admission:  # the metrics are over the admitted episodes
        n = len(rows)
        metrics["admission"] = {"targets": n + len(chunk.refused), "admitted": n,
                                "refused": {e: sum(r["error"] == e for r in chunk.refused)
                                            for e in sorted({r["error"] for r in chunk.refused})},
                                "refused_episodes": chunk.refused,
                                "pre_hold_ticks": spec.pre_hold_ticks,
                                "pre_hold_trips": int(sum(r.get("phase") == "pre_hold" for r in rows))}
    metrics.update({"controller": controller_name, "backend": backend_name, "episodes": n, "kp": spec.kp,
                    "kd": spec.kd, "gravity_feedforward": config.gravity_feedforward, "paper_loop": spec.paper,
                    "settle": dataclasses.asdict(config.settle), "integral": dataclasses.asdict(config.integral),
                    "plant": plant.to_dict() if plant is not None else PlantSpec().to_dict()})
    if controller_name == "min_energy":
        mp = [r["min_energy"] for r in rows if "min_energy" in r]  # not a hold that tripped before admission
        metrics["min_energy"] = {"planned": int(sum(x["ran"] == "plan" for x in mp)), "episodes": n,
                                 "max_duration_s": max_duration_s,
                                 "fallbacks": {k: int(sum((x["failure"] or x["controller_fallback"]) == k for x in mp))
                                               for k in {x["failure"] or x["controller_fallback"] for x in mp} - {None}},
                                 "solve_s": summary_stats([x["solve_s"] for x in mp]),
                                 "detours": int(sum(bool(x["detour"]) for x in mp)),
                                 "planned_duration_s": summary_stats([x["duration_s"] for x in mp if x["duration_s"] is not None])}
    if controller_name == "optimal":
        opt = [r["optimal"] for r in rows if "optimal" in r]
        metrics["optimal"] = {"planned": int(sum(x["ran"] == "plan" for x in opt)), "episodes": n,
                              "fallbacks": {k: int(sum((x["fallback"] or x["controller_fallback"]) == k for x in opt))
                                            for k in {x["fallback"] or x["controller_fallback"] for x in opt} - {None}},
                              "solve_s": summary_stats([x["solve_s"] for x in opt if np.isfinite(x["solve_s"])]),
                              "planned_duration_s": summary_stats([x["duration_s"] for x in opt if x["duration_s"] is not None])}
    if keep_rows:
        metrics["rows"] = rows
    if keep_traces:
        metrics["traces"] = [o.trace for o in outs]
    if chunk.policy is not None:
        metrics["policy"] = chunk.policy
    return metrics




def evaluate_dynamics(controller_name: str, episodes: int, seed: int, policy_path: str | Path | None = None,
                      targets_kind: str = "joint", kp: float = 50.0, kd: float = 1.5, backend: str = "mujoco",
                      progress: bool = True, gravity_feedforward: bool | None = None, paper: bool = False,
                      plant: PlantSpec | None = None, collisions: bool = True, oracle_options=None,
                      workers: int = 1, ray_address: str | None = None) -> dict:
    """``g1reach eval --backend mujoco``: targets from ``seed``, PD gains kp [N m/rad], kd [N m s/rad];
    ``collisions``: the G1's body in the plant and the proximity guard (see :func:`run_loop_episodes`).
    ``workers`` > 1: the episodes in a local pool of processes; ``ray_address``: as Ray tasks
    (``training.executors``); the metrics are the serial run's."""
    from training.executors import make_executor

    arm = load_arm_model()
    targets, ik_res = make_targets(arm, targets_kind, episodes, seed)
    kwargs = dict(gravity_feedforward=gravity_feedforward, paper=paper, plant=plant, collisions=collisions,
                  oracle_options=oracle_options)
    if workers == 1 and ray_address is None:
        m = run_loop_episodes(controller_name, targets, backend, policy_path, kp, kd, arm, progress, **kwargs)
    else:
        with make_executor(workers, ray_address) as executor:
            m = run_loop_episodes(controller_name, targets, backend, policy_path, kp, kd, arm, progress,
                                  executor=executor, **kwargs)
    m.update(seed=seed, targets=targets_kind)
    if ik_res is not None:
        m["ik_residual_m"] = summary_stats(ik_res)
    return m
