"""Controllers with one contract: joint state + EE pose + target -> (q_target, dq_cmd).

``PolicyController`` runs the frozen actor (observation -> action -> eq:q_target,
eq:dq_cmd) with the observation built by :func:`policy_runtime.observation.build_observation`,
the same code the kinematic environment uses. ``MinJerkController`` tracks the joint-space
minimum-jerk trajectory (app:minjerk) to the admission IK solution. Both are tracked by
the same PD law downstream, and both pass through the same safety pipeline.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from policy_runtime.action import action_to_command, attractor_reference_step, effective_action
from policy_runtime.minjerk import MinJerkPlan, plan_min_jerk
from policy_runtime.observation import build_observation, observation_single
from policy_runtime.trajectory import PiecewiseQuadratic

if TYPE_CHECKING:
    from policy_runtime.actor import FrozenActor
    from policy_runtime.energy_plan.spline import SplineTrajectory


@dataclass(frozen=True)
class ReachTarget:
    """A target pose in the pelvis frame.

    Attributes:
        p_target_m: position [m], (3,).
        R_target: rotation (pelvis <- EE), (3, 3).
        q_ik_rad: admission IK solution for the pose [rad], (7,), or None.
        trajectory: the energy oracle's plan from the admission state to ``q_ik_rad`` at
            rest (the ``optimal`` controller's), or None.
        energy_plan: the minimum-energy plan (the ``min_energy`` controller's,
            :mod:`policy_runtime.energy_plan`), or None.
    """

    p_target_m: np.ndarray
    R_target: np.ndarray
    q_ik_rad: np.ndarray | None = None
    trajectory: "PiecewiseQuadratic | None" = None
    energy_plan: "SplineTrajectory | None" = None


@dataclass(frozen=True)
class TickInput:
    """What a controller sees at one tick.

    Attributes:
        q_rad, dq_rad_s: measured joint state [rad], [rad/s], (7,).
        p_ee_m, R_ee: EE pose from FK of q [m], (3,), (3, 3).
        e_o_rad: orientation error Log(R* R^T) [rad], (3,).
        step_index: ticks since the trial started (0 at the first tick).
    """

    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    p_ee_m: np.ndarray
    R_ee: np.ndarray
    e_o_rad: np.ndarray
    step_index: int


@dataclass(frozen=True)
class ControlOutput:
    """Attributes: q_target_rad, dq_cmd_rad_s (7,); observation and action when a policy ran;
    tau_ff_nm (7,) [N m]: the controller's own feed-forward, added to the loop's (gravity and
    integral), or None."""

    q_target_rad: np.ndarray
    dq_cmd_rad_s: np.ndarray
    observation: np.ndarray | None = None
    action: np.ndarray | None = None
    tau_ff_nm: np.ndarray | None = None


class Controller(Protocol):
    name: str

    def start(self, tick: TickInput, target: ReachTarget) -> None: ...

    def act(self, tick: TickInput) -> ControlOutput: ...


class ControllerInputError(ValueError):
    """A controller cannot run for this target (e.g. no IK solution where one is needed)."""


class PolicyController:
    """The frozen actor behind eq:q_target / eq:dq_cmd: a :class:`FrozenActor` (numpy,
    float64) evaluated on :func:`observation_single` with ``act1``, the tick's path; an
    actor without ``act1`` (a test's stand-in) gets the batched observation."""

    name = "policy"

    def __init__(self, actor: "FrozenActor") -> None:
        self.actor = actor
        self._act1 = getattr(actor, "act1", None)  # the tick's single-observation path
        self.needs_ik = actor.obs_spec.layout == "ik28" or actor.act_spec.mode in ("residual_attractor", "attractor_gain")
        self.target: ReachTarget | None = None

    def start(self, tick: TickInput, target: ReachTarget) -> None:
        if self.needs_ik and target.q_ik_rad is None:
            raise ControllerInputError(f"actor {self.actor.name} needs the admission IK solution")
        self.target = target
        if tick is not None:  # the attractor reference starts at the measured state
            self.q_ref, self.dq_ref = tick.q_rad.copy(), tick.dq_rad_s.copy()

    def act(self, tick: TickInput) -> ControlOutput:
        t = self.target
        # past the trained horizon (settling after the first entry) the remaining time stays 0
        k = min(tick.step_index, self.actor.obs_spec.horizon_steps)
        if self._act1 is not None:  # the tick's path: one observation, the float64 numpy actor
            obs = observation_single(self.actor.obs_spec, tick.q_rad, tick.dq_rad_s, tick.p_ee_m, t.p_target_m,
                                     tick.e_o_rad, k, t.q_ik_rad)
            a = self._act1(obs)
        else:
            q_ik = None if t.q_ik_rad is None else t.q_ik_rad[None]
            obs = build_observation(self.actor.obs_spec, tick.q_rad[None], tick.dq_rad_s[None], tick.p_ee_m[None],
                                    tick.R_ee[None], t.p_target_m[None], t.R_target[None],
                                    np.array([k]), q_ik, tick.e_o_rad[None])[0]
            a = self.actor.act(obs)
        spec = self.actor.act_spec
        if spec.mode == "attractor_gain":
            self.q_ref, self.dq_ref = attractor_reference_step(spec, self.q_ref, self.dq_ref, t.q_ik_rad, a)
            return ControlOutput(self.q_ref.copy(), self.dq_ref.copy(), obs, a)
        a_eff = effective_action(spec, a, tick.q_rad, tick.dq_rad_s, t.q_ik_rad)
        q_tgt, dq_cmd = action_to_command(spec, a_eff, tick.q_rad, tick.dq_rad_s)
        return ControlOutput(q_tgt, dq_cmd, obs, a)


class MinJerkController:
    """Tracks q(t) of the min-jerk plan from the start state to the IK solution.

    At tick k it commands q_target = q((k+1) dt) and dq_cmd = dq/dt((k+1) dt).
    """

    name = "minjerk"

    def __init__(self, dq_max_rad_s: float, dt_s: float) -> None:
        self.dq_max_rad_s, self.dt_s = dq_max_rad_s, dt_s
        self.plan: MinJerkPlan | None = None

    def start(self, tick: TickInput, target: ReachTarget) -> None:
        if target.q_ik_rad is None:
            raise ControllerInputError("min-jerk needs the admission IK solution as its goal")
        self.plan = plan_min_jerk(tick.q_rad, target.q_ik_rad, self.dq_max_rad_s)

    @property
    def planned_duration_s(self) -> float:
        return float(self.plan.duration_s[0])

    def act(self, tick: TickInput) -> ControlOutput:
        t = (tick.step_index + 1) * self.dt_s
        return ControlOutput(self.plan.position(t)[0], self.plan.velocity(t)[0])


#: The ``optimal`` controller follows its plan only from where the plan starts: the
#: measured joints within this of the plan's first node [rad] (chosen: 10 mrad, a fifth of
#: the hold's 0.05 rad capture band; a queued reach starts where the one before it ended) ...
OPTIMAL_START_TOL_RAD = 0.01
#: ... and no joint faster than this [rad/s]: the plan starts at rest, a moving arm (a
#: preempted reach) gets min-jerk from its state. Above the sensor noise: 0.05 rad/s
#: refused 46 of 50 plans on the foreign plant, whose velocity noise has sigma 0.05 rad/s
#: (``results/collision/foreign_plant.toml``, measured); 0.3 rad/s is 6 sigma, 12 % of the
#: 2.5 rad/s speed limit.
OPTIMAL_START_SPEED_RAD_S = 0.3


class _PlanFollower:
    """A reach planned at admission (``plan_of(target)``), tracked from where the plan starts,
    then the goal at rest; without a usable plan, min-jerk from the measured state, and
    :attr:`fallback` says why. Subclasses say where the plan is, where it ends, whether the
    measured start fits it (``accept``) and how it is sampled (``track``)."""

    name = "plan"

    def __init__(self, dq_max_rad_s: float, dt_s: float) -> None:
        self.dt_s = dt_s
        self._minjerk = MinJerkController(dq_max_rad_s, dt_s)
        self.plan = None
        self.fallback: str | None = None

    def start(self, tick: TickInput, target: ReachTarget) -> None:
        if target.q_ik_rad is None:
            raise ControllerInputError(f"the {self.name} controller needs the admission IK solution as its goal")
        plan, self.plan, self.fallback = self.plan_of(target), None, None
        if plan is None:
            self.fallback = "no plan"
        elif not np.allclose(self.goal_of(plan), target.q_ik_rad, atol=1e-6):
            self.fallback = "the plan does not end at the IK goal"
        else:
            self.fallback = self.accept(tick, plan)
            if self.fallback is None:
                self.plan = plan
        if self.plan is None:
            self._minjerk.start(tick, target)

    @property
    def planned_duration_s(self) -> float:
        return self.plan.duration_s if self.plan is not None else self._minjerk.planned_duration_s

    def act(self, tick: TickInput) -> ControlOutput:
        if self.plan is None:
            return self._minjerk.act(tick)
        return self.track((tick.step_index + 1) * self.dt_s)


class OptimalController(_PlanFollower):
    """Tracks the energy oracle's plan (``policy_runtime.oracle``: the minimum-energy reach to the
    IK goal at rest, solved at admission): q_target = q((k+1) dt), dq_cmd = dq/dt((k+1) dt),
    then the goal at rest.

    When the reach has no plan (the solver failed or ran out of its budget) or the arm is
    not where and as the plan starts (moved since admission, or moving), it runs min-jerk
    from the measured state instead and says why in :attr:`fallback`.
    """

    name = "optimal"

    @staticmethod
    def plan_of(target: ReachTarget):
        return target.trajectory

    @staticmethod
    def goal_of(plan) -> np.ndarray:
        return plan.q_rad[-1]

    def accept(self, tick: TickInput, plan) -> str | None:
        moved = float(np.max(np.abs(tick.q_rad - plan.q_rad[0])))
        speed = float(np.max(np.abs(tick.dq_rad_s)))
        if moved > OPTIMAL_START_TOL_RAD:
            return f"the arm is {moved:.4f} rad from the plan's start"
        if speed > OPTIMAL_START_SPEED_RAD_S:
            return f"the arm moves at {speed:.3f} rad/s, the plan starts at rest"
        return None

    def track(self, t: float) -> ControlOutput:
        return ControlOutput(self.plan.position(t), self.plan.velocity(t))


#: The ``min_energy`` controller follows its plan from a start that differs from the
#: plan's by at most this [rad] per joint, blending the difference out (chosen: a preempted
#: reach is planned from the state measured at admission, ~0.1-0.2 s before it starts; at
#: 1.5 rad/s that is 0.15-0.3 rad) ...
BLEND_MAX_OFFSET_RAD = 0.3
#: ... and this [rad/s] (the speed limit: any measured start speed blends).
BLEND_MAX_SPEED_OFFSET_RAD_S = 2.5
#: Time over which a start offset is blended out [s] (chosen: 0.4 s, 40 ticks; the plan's
#: duration when shorter).
BLEND_TIME_S = 0.4


def _blend(offset_rad: np.ndarray, offset_rad_s: np.ndarray, t_s: float, T_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A quintic c(t) from (c, c', c'') = (offset, speed offset, 0) at 0 to rest at ``T_s``:
    the correction added to a plan whose start differs from the measured state [rad], [rad/s]."""
    if t_s >= T_s:
        return np.zeros_like(offset_rad), np.zeros_like(offset_rad)
    s = t_s / T_s
    # Hermite quintic basis: h0 (value 1 at 0), h1 (slope 1 at 0, in s), all else 0
    h0 = 1 - 10 * s ** 3 + 15 * s ** 4 - 6 * s ** 5
    h1 = s - 6 * s ** 3 + 8 * s ** 4 - 3 * s ** 5
    dh0 = (-30 * s ** 2 + 60 * s ** 3 - 30 * s ** 4) / T_s
    dh1 = (1 - 18 * s ** 2 + 32 * s ** 3 - 15 * s ** 4) / T_s
    v1 = offset_rad_s * T_s
    return offset_rad * h0 + v1 * h1, offset_rad * dh0 + v1 * dh1


class MinEnergyController(_PlanFollower):
    """Tracks the minimum-energy plan (:mod:`policy_runtime.energy_plan`, planned at admission
    from the measured state to the IK goal at rest): q_target = q((k+1) dt) + c, dq_cmd =
    dq/dt((k+1) dt) + c', with c a quintic that blends out (over :data:`BLEND_TIME_S`) the
    difference between the measured start and the plan's (a preempted reach, planned while
    the arm still moved); then the goal at rest.

    With an arm model it also feeds forward the plan's torque less gravity at the reference:
    the inertial torque RNEA(q, dq, ddq) - RNEA(q, 0, 0) and the joints' friction
    ``ArmModel.friction_torque(dq)`` (the loop adds gravity at the measured state): the plan is
    tracked as planned, not with the PD law's lag (measured on the nominal MuJoCo plant:
    ``benchmarks/bench_energy_plan.py``). The plan itself is planned on the rigid-body RNEA:
    planned with the friction as well, its 12-iteration plans were 0.7 % cheaper on 20 reaches
    and its converged ones 1 % dearer (the dry friction's steep slope at rest slows the SQP;
    measured 2026-12-21), and the campaigns moved by less than their noise. The friction
    feed-forward, measured against min-jerk on the same episodes (``g1reach robustness``, 240
    episodes of seed 2026 through admission, ``results/energy_service/attribution_n240_ratio*.json``):
    0.780 -> 0.776 x min-jerk's energy to settled on the nominal plant, 0.853 -> 0.831 x with 3 x
    the joints' damping and friction, 0.831 x on the combined randomised plant either way; through
    the service, 0.766 -> 0.761 x (``results/energy_service/nominal_n200_v6.json``).

    Without a plan, or from a start too far from the plan's, it runs min-jerk from the
    measured state and says why in :attr:`fallback`.
    """

    name = "min_energy"

    def __init__(self, dq_max_rad_s: float, dt_s: float, arm=None) -> None:
        super().__init__(dq_max_rad_s, dt_s)
        self.nominal_arm = None if arm is None else arm.copy()  # its own Pinocchio data: the control thread's
        self.arm = self.nominal_arm  # the model the feed-forward uses (:meth:`use_load`)
        self._offset = (np.zeros(7), np.zeros(7))
        self._blend_s = BLEND_TIME_S

    def use_load(self, theta: np.ndarray | None) -> None:
        """Feed the plan's inertial torque forward on the arm carrying the load estimate theta
        (``policy_runtime.gravity_estimate``; ``ArmModel.with_load``), None: the model as it is.
        Called by the trial at a reach's first tick, after the loop fitted the estimate.
        Measured (issue 10's combined randomised plant with the body, episodes 43, 183 and 220 of
        seed 2026, 2026-12-21): with the plant's true load in this model the reaches settled
        0.56-0.72 s sooner (25.6 -> 20.3, 47.2 -> 28.9, 47.6 -> 36.8 J): a payload the model does
        not carry lags the plan and rings at the goal on the PD law's light damping."""
        if self.nominal_arm is None:
            return
        self.arm = self.nominal_arm if theta is None or not np.any(theta) else self.nominal_arm.with_load(theta)

    @staticmethod
    def plan_of(target: ReachTarget):
        return target.energy_plan

    @staticmethod
    def goal_of(plan) -> np.ndarray:
        return plan.q_goal_rad

    def accept(self, tick: TickInput, plan) -> str | None:
        off_q = tick.q_rad - plan.q_start_rad
        off_v = tick.dq_rad_s - plan.velocity(np.array(0.0))
        moved, dv = float(np.max(np.abs(off_q))), float(np.max(np.abs(off_v)))
        if moved > BLEND_MAX_OFFSET_RAD:
            return f"the arm is {moved:.4f} rad from the plan's start"
        if dv > BLEND_MAX_SPEED_OFFSET_RAD_S:
            return f"the arm moves {dv:.3f} rad/s off the plan's start speed"
        self._offset = (off_q, off_v)
        self._blend_s = min(BLEND_TIME_S, plan.duration_s)
        return None

    def track(self, t: float) -> ControlOutput:
        q, dq = self.plan.position(np.array(t)), self.plan.velocity(np.array(t))
        c, dc = _blend(self._offset[0], self._offset[1], t, self._blend_s)
        tau_ff = None
        if self.arm is not None and t < self.plan.duration_s:  # the plan's torque less gravity
            tau_ff = (self.arm.rnea(q, dq, self.plan.acceleration(np.array(t))) - self.arm.gravity_torque(q)
                      + self.arm.friction_torque(dq)[0])
        return ControlOutput(q + c, dq + dc, tau_ff_nm=tau_ff)


CONTROLLER_NAMES = ("policy", "minjerk", "optimal", "min_energy")
