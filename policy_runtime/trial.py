"""One reach, one tick at a time: :class:`TrialRun`, and what a trial hands on.

:class:`TrialRun` is the body of a reach as a controller of the tick: the controller
manager (the one owner of the arm, on the service's thread and in every evaluation) waits
for the tick's deadline, reads the state and runs the state guards, then calls
:meth:`TrialRun.step`, which observes, detects the first entry and the settle, acts and
shapes the command through the safety pipeline, and returns it: the run never touches the
backend. The manager writes the command and calls :meth:`TrialRun.record`, which records
the tick and accounts the energy. A trip or backend error seen by the manager goes to
:meth:`TrialRun.fail`. When the run is done it has decided what the arm does next
(:attr:`TrialRun.end`): ``hold`` the settled reference or the pose of a cancel, or
``safe_stop`` (aborted: a fault is latched); the manager writes that command
(:meth:`policy_runtime.loop.ControlLoop.end_command`).

A reach *arrives and stays*: after the first entry into the success tolerance (the
paper's metric, recorded as ``first_entry``) the controller goes on until the arm has
settled (``policy_runtime.settle``) or the settle timeout.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from arm.kinematics import orientation_error
from hw_interface import BackendError, JointState
from policy_runtime.controllers import Controller, ControlOutput, ReachTarget
from policy_runtime.settle import SettleDetector
from policy_runtime.tick_record import ENERGY_TERMS, TickRecord, TickRow, new_rows  # noqa: F401 - re-exported
from safety.events import SafetyTrip

if TYPE_CHECKING:  # pragma: no cover
    from policy_runtime.loop import ControlLoop

@dataclass
class TrialOutcome:
    """Result of a trial.

    status: ``succeeded`` (settled; with settling off: first entry) | ``failed`` (timeout,
        not settled) | ``aborted`` (safety, cancel, stop, error). A cancel holds the pose
        where it came (no fault); ``stopped`` and trips latch a fault.
    reason: ``success``, ``timeout`` (no entry within ``max_ticks``), ``not_settled``
        (entered, did not settle within the settle timeout), ``cancelled``, ``stopped``, a
        trip reason, ``backend_error``, ``internal_error``.
    first_entry: the paper's metrics at the first tick inside the success tolerance
        (``tick``, ``duration_s``, ``energy_j``, ``energy_terms_j``, ``position_error_m``,
        ``orientation_error_rad``), or None.
    settled: the same at the tick the settle dwell completed, or None.
    settle_tolerance: the settle tolerances applied (``position_m``, ``orientation_rad``):
        the configured ones plus the IK residual of the admitted goal.
    ticks, duration_s, energy_j, energy_terms_j: the whole trial (through settling).
    gravity_estimate: the load estimate the loop fed forward during the reach
        (``policy_runtime.gravity_estimate``: sigma [-], payload [kg], first moment [kg m], the
        fits made, and whether this reach's still start refitted it), or None when off.
    """

    status: str
    reason: str
    ticks: int
    duration_s: float
    final_position_error_m: float
    final_orientation_error_rad: float
    energy_j: float
    energy_terms_j: dict
    energy_per_joint_j: list
    peak_torque_nm: list
    peak_velocity_rad_s: list
    mean_power_w: float
    peak_power_w: float
    clamp_fraction: float
    action_saturation_fraction: float
    lateness_s: dict
    compute_s: dict
    safety_events: list = field(default_factory=list)
    first_entry: dict | None = None
    settled: dict | None = None
    settle_tolerance: dict | None = None
    gravity_estimate: dict | None = None
    trace: dict = field(default_factory=dict, repr=False)

    @property
    def success(self) -> bool:
        return self.status == "succeeded"

    def to_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "trace"}
        d["success"] = self.success
        return d


#: The energy is integrated from the trace every this many ticks [ticks] (the service's
#: progress events, every 10 ticks, report it; telemetry integrates its own per tick).
ENERGY_ACCOUNT_TICKS = 10
#: An action component at or above this magnitude counts as saturated [-] (tanh output).
ACTION_SATURATION = 0.98
#: The hand tracking error when not near the pose (the settle detector ignores it) [m, rad].
_FAR_EE = np.full(6, np.inf)
_FAR_EE.setflags(write=False)


def _percentiles(x) -> dict:
    if len(x) == 0:
        return {"p50": None, "p99": None, "max": None, "mean": None}
    a = np.asarray(x)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "mean": float(a.mean())}


class TrialRun:
    """A reach driven one tick at a time by its caller (see the module docstring).

    Args:
        loop: the :class:`~policy_runtime.loop.ControlLoop` whose backend, model, safety
            pipeline, gains, integrator and sink the run uses (``loop.config`` at
            construction applies for the whole run).
        controller, target: what to run, where to.
        t0_s: loop time of tick 0 [s]; tick k's deadline is ``t0_s + k dt_s``.

    Attributes:
        k: the next tick's index [ticks]. done: the run has ended. status, reason: as in
        :class:`TrialOutcome`. end: ``"hold"`` | ``"safe_stop"`` once done (what the
        caller writes next). command: the command :meth:`step` decided this tick (None when
        the run ended on it). state: the latest state the run used.
    """

    def __init__(self, loop: "ControlLoop", controller: Controller, target: ReachTarget, t0_s: float) -> None:
        self.loop, self.controller, self.target = loop, controller, target
        self.cfg = cfg = loop.config
        self.dt_s = cfg.dt_s
        self.t0_s = float(t0_s)
        self.terms_j = {k: 0.0 for k in ENERGY_TERMS}
        self.joint_j = np.zeros(7)
        self.energy_j = 0.0
        self._accounted = 0  # ticks whose energy is in energy_j, terms_j, joint_j [ticks]
        self.events: list[dict] = []
        self.state: JointState | None = None
        self.status, self.reason = "failed", "timeout"
        settle_cfg = cfg.settle
        if target.q_ik_rad is not None:
            # a target admitted with an IK residual cannot be reached closer than that: settle
            # within the tolerance *beyond* the residual (both are in the record)
            p_ik, R_ik = loop.arm.fk(target.q_ik_rad)
            settle_cfg = dataclasses.replace(
                settle_cfg, position_m=settle_cfg.position_m + float(np.linalg.norm(target.p_target_m - p_ik)),
                orientation_rad=settle_cfg.orientation_rad
                + float(np.linalg.norm(orientation_error(target.R_target, R_ik))))
        self.settle_cfg = settle_cfg
        self.detector = SettleDetector(settle_cfg, self.dt_s)
        # the trace: one TICK_DTYPE row per tick, preallocated for the longest run
        self.trace = new_rows(cfg.max_ticks + settle_cfg.timeout_ticks + 1)
        self.row: TickRow = loop.tick_row
        self.first_entry: dict | None = None
        self.settled: dict | None = None
        self.q_ref: np.ndarray | None = None  # the controller's last reference (before the clamp)
        self.dq_ref: np.ndarray | None = None
        self.k = 0
        self.done = False
        self.end: str | None = None
        self.command = None
        self._observed = False
        self.gravity_estimate: dict | None = None  # the load estimate fed forward (ControlLoop.begin_reach)
        self._pending = None  # (tick input, errors, output, shaped, t_wake_s, lateness_s) until record()

    # ------------------------------------------------------------ schedule
    @property
    def deadline_s(self) -> float:
        """Loop time of the next tick [s]."""
        return self.t0_s + self.k * self.dt_s

    @property
    def limit_ticks(self) -> int:
        """The tick count at which the run ends unfinished: ``max_ticks`` before the first
        entry, the first entry's tick + the settle timeout after it [ticks]."""
        return self.cfg.max_ticks if self.first_entry is None else \
            self.first_entry["tick"] + self.settle_cfg.timeout_ticks

    @property
    def expired(self) -> bool:
        return self.k >= self.limit_ticks

    @property
    def settling(self) -> bool:
        """Past the first entry, not yet settled."""
        return self.first_entry is not None and not self.done

    # ------------------------------------------------------------ ticks
    def _account(self, upto: int | None = None) -> None:
        """Integrate eq:power over the trace's rows recorded since the last call, up to
        ``upto`` (default :attr:`k`) (one vectorised ``PowerModel.terms``): ``energy_j``,
        ``terms_j`` and ``joint_j`` then cover ticks 0 .. upto-1 [J]."""
        a, b = self._accounted, self.k if upto is None else upto
        if b <= a:
            return
        rows = self.trace[a:b]
        terms = self.loop.power.terms(rows["tau_nm"], rows["dq_rad_s"])
        rows["power_w"] = terms.total_w  # the trace keeps each tick's P_net [W] (the outcome's peak)
        dt = self.dt_s
        self.energy_j += float(terms.total_w.sum()) * dt
        for name, v in terms.by_term_w().items():
            self.terms_j[name] += float(v.sum()) * dt
        self.joint_j += terms.per_joint_w.sum(axis=0) * dt
        self._accounted = b

    def _snapshot(self, k: int, pe: float, oe: float) -> dict:
        self._account()
        return {"tick": k, "duration_s": k * self.dt_s, "energy_j": self.energy_j,
                "energy_terms_j": dict(self.terms_j), "position_error_m": pe, "orientation_error_rad": oe}

    def expire(self) -> None:
        """End the run at its tick limit (``timeout`` or ``not_settled``)."""
        self.status, self.reason = "failed", "not_settled" if self.first_entry is not None else "timeout"
        self._finish()

    def interrupt(self, reason: str) -> None:
        """End the run before this tick's command: ``cancelled`` (hold where the arm is, no
        fault) or ``stopped`` (safe stop; the fault is latched here)."""
        self.status, self.reason = "aborted", reason
        if reason == "stopped":
            self.loop.latch.latch(reason, {"tick": self.k}, self.loop.clock.now())
        self.events.append({"tick": self.k, "reason": reason})
        self._finish()

    def fail(self, exc: BaseException, state: JointState | None = None) -> None:
        """End the run on a trip or an error seen at this tick (by the caller or by
        :meth:`step`): latch the fault, record the event, safe stop next (at ``state``, the
        sample that tripped, when the caller read one)."""
        loop, k = self.loop, self.k
        if state is not None:
            self.state = state
        self._pending, self.command = None, None
        reason = loop.latch.latch_from(exc, loop.clock.now())  # a bug in a controller: internal_error
        if isinstance(exc, SafetyTrip):
            self.events.append({"tick": k, **exc.to_dict()})
        else:
            self.events.append({"tick": k, "reason": reason,
                                "message": str(exc) if isinstance(exc, BackendError) else repr(exc)})
        self.status, self.reason = "aborted", reason
        self._finish()

    def step(self, state: JointState, t_wake_s: float, lateness_s: float):
        """One tick after the wait, with ``state`` read and checked by the manager: observe,
        detect entry and settle, act, shape. Returns the command to write (the manager
        writes it, then calls :meth:`record`), or None when the run ended on this tick
        (:attr:`done`; a trip or error inside is :meth:`fail`'s)."""
        self.command = None
        if self.done:
            return None
        if self.expired:
            self.expire()
            return None
        loop, cfg, dt, k = self.loop, self.cfg, self.dt_s, self.k
        self.state = state
        try:
            tick = loop.observe(state, self.target, k)                            # observe
            self._observed = True
            e_p = self.target.p_target_m - tick.p_ee_m
            pos_err = math.sqrt(float(e_p @ e_p))
            e_o = tick.e_o_rad
            ori_err = math.sqrt(float(e_o @ e_o))
            if k == 0:
                self.detector.reset(state.dq_rad_s)
                self.gravity_estimate = loop.begin_reach(state)
            sc = self.settle_cfg
            near = pos_err < sc.position_m and ori_err < sc.orientation_rad
            # the joint error to the reference, seen at the hand (only near the pose: a Jacobian)
            e_ee = None if self.q_ref is None else \
                (loop.arm.jacobian(state.q_rad) @ (self.q_ref - state.q_rad) if near else _FAR_EE)
            at_rest = self.detector.update(pos_err, ori_err, state.dq_rad_s, e_ee, self.dq_ref)
            if self.first_entry is None and pos_err < cfg.success_position_m and ori_err < cfg.success_orientation_rad:
                self.first_entry = self._snapshot(k, pos_err, ori_err)
                if not sc.enabled:
                    self.status, self.reason = "succeeded", "success"
                    self._finish()
                    return None
            if self.first_entry is not None and at_rest:
                self.settled = self._snapshot(k, pos_err, ori_err)
                self.status, self.reason = "succeeded", "success"
                self._finish()
                return None
            if k == 0:
                use_load = getattr(self.controller, "use_load", None)  # a controller with a model's feed-forward
                if use_load is not None:
                    use_load(loop.gravity_estimator.theta.copy() if self.gravity_estimate is not None else None)
                self.controller.start(tick, self.target)
            out: ControlOutput = self.controller.act(tick)                        # act
            if out.observation is not None:
                loop.safety.check_observation(out.observation)
                loop.safety.check_action(out.action)
            self.q_ref, self.dq_ref = out.q_target_rad, out.dq_cmd_rad_s
            loop.integrator.update(self.q_ref, self.dq_ref, state.q_rad, state.dq_rad_s, dt, loop.last_clamped)
            tau_ff = loop.tau_ff(state.q_rad)
            if out.tau_ff_nm is not None:  # the controller's own (a plan's inertial torque)
                tau_ff = tau_ff + out.tau_ff_nm
            shaped = loop.safety.shape_command(state.q_rad, state.dq_rad_s, out.q_target_rad,  # safety
                                               out.dq_cmd_rad_s, loop.kp, loop.kd, tau_ff)
            loop.last_clamped = shaped.clamped
        except Exception as exc:  # noqa: BLE001 - a trip, a backend error or a bug: fail() says which
            self.fail(exc)
            return None
        self._pending = (tick, pos_err, ori_err, out, shaped, t_wake_s, lateness_s)
        self.command = shaped.command
        return shaped.command

    def record(self) -> None:
        """After the manager wrote :meth:`step`'s command: record the tick.

        The record is the trace row of this tick (:data:`policy_runtime.tick_record.TICK_DTYPE`),
        written into preallocated views and handed to the sink; the energy is integrated
        from the trace every :data:`ENERGY_ACCOUNT_TICKS` ticks and at the end."""
        if self._pending is None:
            raise RuntimeError("record() without a command from step()")
        tick, pos_err, ori_err, out, shaped, t_wake_s, lateness_s = self._pending
        self._pending = None
        loop, k, state = self.loop, self.k, self.state
        row = self.row                                                           # record
        cmd = shaped.command
        row.tick[0] = k
        row.t_s[0] = t_wake_s - self.t0_s
        np.copyto(row.q_rad, state.q_rad)
        np.copyto(row.dq_rad_s, state.dq_rad_s)
        np.copyto(row.tau_nm, state.tau_nm)
        np.copyto(row.q_target_rad, cmd.q_target_rad)
        np.copyto(row.dq_cmd_rad_s, cmd.dq_cmd_rad_s)
        np.copyto(row.kp_nm_per_rad, cmd.kp_nm_per_rad)
        np.copyto(row.kd_nm_s_per_rad, cmd.kd_nm_s_per_rad)
        np.copyto(row.tau_ff_nm, cmd.tau_ff_nm)
        np.copyto(row.clamped, shaped.clamped)
        np.copyto(row.p_ee_m, tick.p_ee_m)
        np.copyto(row.R_ee, tick.R_ee)
        row.position_error_m[0] = pos_err
        row.orientation_error_rad[0] = ori_err
        row.lateness_s[0] = lateness_s
        row.measured_power_w[0] = state.power_w
        if out.observation is not None:
            n_obs = out.observation.shape[0]
            row.obs_dim[0] = n_obs
            row.observation[:n_obs] = out.observation
        else:
            row.obs_dim[0] = -1
        if out.action is not None:
            row.has_action[0] = True
            np.copyto(row.action, out.action, casting="unsafe")
        else:
            row.has_action[0] = False
        row.compute_s[0] = loop.clock.now() - t_wake_s  # wake -> command written
        self.trace[k] = row.row[0]
        if k % ENERGY_ACCOUNT_TICKS == 0:
            self._account(k + 1)
            row.energy_j[0] = self.trace["energy_j"][k] = self.energy_j  # through this tick
        else:
            row.energy_j[0] = self.trace["energy_j"][k] = math.nan  # telemetry integrates its own
        if loop.sink is not None:                                                # telemetry
            loop.hand_off(row.record)
        self.k += 1

    # ------------------------------------------------------------ the end
    def _finish(self) -> None:
        """Decide what the arm does next and fix the final errors (on the calling thread:
        the loop's model copy belongs to it)."""
        self.done = True
        self._account()
        loop, state = self.loop, self.state
        if self.status == "aborted" and self.reason == "cancelled":
            # a cancel is not a fault: brake and hold where the arm is, the next reach may follow
            self.end = "hold"
            if state is not None:
                loop.capture_hold(state.q_rad)
        elif self.status == "aborted":
            self.end = "safe_stop"
            if state is not None:
                loop.capture_hold(state.q_rad)
        else:
            # hold where the reference came to rest (the settled goal), not where the arm is
            self.end = "hold"
            if state is not None:
                loop.capture_hold(self.q_ref if self.q_ref is not None else state.q_rad)
        if self._observed and state is not None:
            final_tick = loop.observe(state, self.target, self.k)
            self.final_position_error_m = float(np.linalg.norm(self.target.p_target_m - final_tick.p_ee_m))
            self.final_orientation_error_rad = float(np.linalg.norm(final_tick.e_o_rad))
        else:
            self.final_position_error_m = self.final_orientation_error_rad = float("nan")

    def outcome(self) -> TrialOutcome:
        """The trial's :class:`TrialOutcome` (once done; pure array work, any thread)."""
        if not self.done:
            raise RuntimeError("the trial is still running")
        k, dt = self.k, self.dt_s
        rows = self.trace[:k]
        n = max(k, 1)
        tau = rows["tau_nm"] if k else np.zeros((1, 7))
        dq = rows["dq_rad_s"] if k else np.zeros((1, 7))
        power_w = rows["power_w"].copy()  # integrated by _account (all ticks: the run is done)
        saturated = rows["has_action"] & np.any(np.abs(rows["action"]) >= ACTION_SATURATION, axis=1)
        sc = self.settle_cfg
        return TrialOutcome(
            status=self.status, reason=self.reason, ticks=k, duration_s=k * dt,
            final_position_error_m=self.final_position_error_m,
            final_orientation_error_rad=self.final_orientation_error_rad, energy_j=self.energy_j,
            energy_terms_j=self.terms_j, energy_per_joint_j=self.joint_j.tolist(),
            peak_torque_nm=np.abs(tau).max(axis=0).tolist(), peak_velocity_rad_s=np.abs(dq).max(axis=0).tolist(),
            mean_power_w=self.energy_j / (k * dt) if k else 0.0,
            peak_power_w=float(power_w.max()) if k else 0.0,
            clamp_fraction=int(rows["clamped"].any(axis=1).sum()) / n,
            action_saturation_fraction=int(saturated.sum()) / n,
            lateness_s=_percentiles(rows["lateness_s"]), compute_s=_percentiles(rows["compute_s"]),
            safety_events=self.events, first_entry=self.first_entry, settled=self.settled,
            settle_tolerance={"position_m": sc.position_m, "orientation_rad": sc.orientation_rad,
                              "enabled": sc.enabled},
            gravity_estimate=self.gravity_estimate,
            trace={"q": rows["q_rad"].copy(), "dq": rows["dq_rad_s"].copy(), "tau": rows["tau_nm"].copy(),
                   "q_target": rows["q_target_rad"].copy(), "dq_cmd": rows["dq_cmd_rad_s"].copy(),
                   "power_w": power_w, "clamped": rows["clamped"].any(axis=1), "saturated": saturated,
                   "lateness": rows["lateness_s"].copy(), "compute": rows["compute_s"].copy(),
                   "pos_err": rows["position_error_m"].copy(), "ori_err": rows["orientation_error_rad"].copy()},
        )
