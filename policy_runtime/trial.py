"""One reach, one tick at a time: :class:`TrialRun`, and what a trial hands on.

:class:`TrialRun` is the body of a reach as a step function: the caller waits for the
tick's deadline, reads the state and runs the state guards (the controller manager does
that for every state, :meth:`policy_runtime.loop.ControlLoop.run_trial` for evaluation),
then calls :meth:`TrialRun.step`, which observes, detects the first entry and the settle,
acts, shapes the command through the safety pipeline, writes it and accounts the energy.
A trip or backend error seen by the caller goes to :meth:`TrialRun.fail`. When the run is
done it has decided what the arm does next (:attr:`TrialRun.end`): ``hold`` the settled
reference or the pose of a cancel, or ``safe_stop`` (aborted: a fault is latched); the
caller writes that command (so it can do it with a fresh state).

A reach *arrives and stays*: after the first entry into the success tolerance (the
paper's metric, recorded as ``first_entry``) the controller goes on until the arm has
settled (``policy_runtime.settle``) or the settle timeout.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from arm.kinematics import matrix_to_quat_wxyz, orientation_error
from policy_runtime.backend import BackendError, JointState
from policy_runtime.controllers import Controller, ControlOutput, ReachTarget
from policy_runtime.settle import SettleDetector
from safety.events import SafetyTrip

if TYPE_CHECKING:  # pragma: no cover
    from policy_runtime.loop import ControlLoop

#: Names of the energy terms of eq:power, in the order of ``PowerTerms.by_term_w``.
ENERGY_TERMS = ("mechanical", "copper", "coulomb", "viscous", "interaction")


@dataclass(frozen=True)
class TickRecord:
    """Everything one tick did, handed to telemetry (arrays (7,) unless noted)."""

    tick: int
    t_s: float
    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    tau_nm: np.ndarray
    q_target_rad: np.ndarray
    dq_cmd_rad_s: np.ndarray
    kp_nm_per_rad: np.ndarray
    kd_nm_s_per_rad: np.ndarray
    tau_ff_nm: np.ndarray
    clamped: np.ndarray
    p_ee_m: np.ndarray
    quat_ee_wxyz: np.ndarray
    position_error_m: float
    orientation_error_rad: float
    power_terms_w: dict
    power_w: float
    energy_j: float
    lateness_s: float
    compute_s: float
    observation: np.ndarray | None = None
    action: np.ndarray | None = None
    measured_power_w: float = float("nan")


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
    trace: dict = field(default_factory=dict, repr=False)

    @property
    def success(self) -> bool:
        return self.status == "succeeded"

    def to_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "trace"}
        d["success"] = self.success
        return d


def _percentiles(x: list[float]) -> dict:
    if not x:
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
        caller writes next). wrote: this tick's command was written by :meth:`step`.
        state: the latest state the run used.
    """

    def __init__(self, loop: "ControlLoop", controller: Controller, target: ReachTarget, t0_s: float) -> None:
        self.loop, self.controller, self.target = loop, controller, target
        self.cfg = cfg = loop.config
        self.dt_s = cfg.dt_s
        self.t0_s = float(t0_s)
        loop.safety.reset()
        self.rec: dict[str, list] = {k: [] for k in ("q", "dq", "tau", "q_target", "dq_cmd", "power_w", "clamped",
                                                     "saturated", "lateness", "compute", "pos_err", "ori_err")}
        self.terms_j = {k: 0.0 for k in ENERGY_TERMS}
        self.joint_j = np.zeros(7)
        self.energy_j = 0.0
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
        self.first_entry: dict | None = None
        self.settled: dict | None = None
        self.q_ref: np.ndarray | None = None  # the controller's last reference (before the clamp)
        self.dq_ref: np.ndarray | None = None
        self.k = 0
        self.done = False
        self.end: str | None = None
        self.wrote = False
        self._observed = False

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
    def _snapshot(self, k: int, pe: float, oe: float) -> dict:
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
        if isinstance(exc, SafetyTrip):
            loop.latch.latch_trip(exc, loop.clock.now())
            self.events.append({"tick": k, **exc.to_dict()})
            reason = exc.reason
        elif isinstance(exc, BackendError):
            loop.latch.latch("backend_error", {"message": str(exc)}, loop.clock.now())
            self.events.append({"tick": k, "reason": "backend_error", "message": str(exc)})
            reason = "backend_error"
        else:  # a controller, actor or model bug: stop the arm, say why
            loop.latch.latch("internal_error", {"message": repr(exc)}, loop.clock.now())
            self.events.append({"tick": k, "reason": "internal_error", "message": repr(exc)})
            reason = "internal_error"
        self.status, self.reason = "aborted", reason
        self._finish()

    def step(self, state: JointState, t_wake_s: float, lateness_s: float) -> bool:
        """One tick after the wait, with ``state`` read and checked by the caller: observe,
        detect entry and settle, act, shape, write, account. Returns :attr:`done`."""
        self.wrote = False
        if self.done:
            return True
        if self.expired:
            self.expire()
            return True
        loop, cfg, dt, k = self.loop, self.cfg, self.dt_s, self.k
        self.state = state
        try:
            tick = loop._observe(state, self.target, k)                           # observe
            self._observed = True
            pos_err = float(np.linalg.norm(self.target.p_target_m - tick.p_ee_m))
            ori_err = float(np.linalg.norm(tick.e_o_rad))
            if k == 0:
                self.detector.reset(state.dq_rad_s)
            sc = self.settle_cfg
            near = pos_err < sc.position_m and ori_err < sc.orientation_rad
            # the joint error to the reference, seen at the hand (only near the pose: a Jacobian)
            e_ee = None if self.q_ref is None else \
                (loop.arm.jacobian(state.q_rad) @ (self.q_ref - state.q_rad) if near else np.full(6, np.inf))
            at_rest = self.detector.update(pos_err, ori_err, state.dq_rad_s, e_ee, self.dq_ref)
            if self.first_entry is None and pos_err < cfg.success_position_m and ori_err < cfg.success_orientation_rad:
                self.first_entry = self._snapshot(k, pos_err, ori_err)
                if not sc.enabled:
                    self.status, self.reason = "succeeded", "success"
                    self._finish()
                    return True
            if self.first_entry is not None and at_rest:
                self.settled = self._snapshot(k, pos_err, ori_err)
                self.status, self.reason = "succeeded", "success"
                self._finish()
                return True
            if k == 0:
                self.controller.start(tick, self.target)
            out: ControlOutput = self.controller.act(tick)                        # act
            if out.observation is not None:
                loop.safety.check_observation(out.observation)
                loop.safety.check_action(out.action)
            self.q_ref, self.dq_ref = out.q_target_rad, out.dq_cmd_rad_s
            loop.integrator.update(self.q_ref, self.dq_ref, state.q_rad, dt, loop._last_clamped)
            shaped = loop.safety.shape_command(state.q_rad, state.dq_rad_s, out.q_target_rad,  # safety
                                               out.dq_cmd_rad_s, loop.kp, loop.kd, loop._tau_ff(state.q_rad))
            loop._last_clamped = shaped.clamped
            loop.backend.write_command(shaped.command)                           # write
            self.wrote = True
        except Exception as exc:  # noqa: BLE001 - a trip, a backend error or a bug: fail() says which
            self.fail(exc)
            return True
        terms = loop.power.terms(state.tau_nm[None], state.dq_rad_s[None])         # account energy
        p_w = float(terms.total_w[0])
        self.energy_j += p_w * dt
        by_term = terms.by_term_w()
        for name, v in by_term.items():
            self.terms_j[name] += float(v[0]) * dt
        self.joint_j += terms.per_joint_w[0] * dt
        compute = loop.clock.now() - t_wake_s
        rec = self.rec
        rec["q"].append(state.q_rad); rec["dq"].append(state.dq_rad_s); rec["tau"].append(state.tau_nm)
        rec["q_target"].append(shaped.command.q_target_rad); rec["dq_cmd"].append(shaped.command.dq_cmd_rad_s)
        rec["power_w"].append(p_w); rec["clamped"].append(bool(shaped.clamped.any()))
        rec["saturated"].append(bool(out.action is not None and np.any(np.abs(out.action) >= 0.98)))
        rec["lateness"].append(lateness_s); rec["compute"].append(compute)
        rec["pos_err"].append(pos_err); rec["ori_err"].append(ori_err)
        if loop.sink is not None:                                                # telemetry
            loop._hand_off(TickRecord(k, t_wake_s - self.t0_s, state.q_rad, state.dq_rad_s, state.tau_nm,
                                      shaped.command.q_target_rad, shaped.command.dq_cmd_rad_s, loop.kp, loop.kd,
                                      shaped.command.tau_ff_nm, shaped.clamped, tick.p_ee_m,
                                      matrix_to_quat_wxyz(tick.R_ee), pos_err, ori_err,
                                      {n: float(v[0]) for n, v in by_term.items()}, p_w, self.energy_j,
                                      lateness_s, compute, out.observation, out.action, state.power_w))
        self.k += 1
        return False

    # ------------------------------------------------------------ the end
    def _finish(self) -> None:
        """Decide what the arm does next and fix the final errors (on the calling thread:
        the loop's model copy belongs to it)."""
        self.done = True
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
            final_tick = loop._observe(state, self.target, self.k)
            self.final_position_error_m = float(np.linalg.norm(self.target.p_target_m - final_tick.p_ee_m))
            self.final_orientation_error_rad = float(np.linalg.norm(final_tick.e_o_rad))
        else:
            self.final_position_error_m = self.final_orientation_error_rad = float("nan")

    def outcome(self) -> TrialOutcome:
        """The trial's :class:`TrialOutcome` (once done; pure array work, any thread)."""
        if not self.done:
            raise RuntimeError("the trial is still running")
        rec, k, dt = self.rec, self.k, self.dt_s
        n = max(len(rec["power_w"]), 1)
        tau = np.array(rec["tau"]) if rec["tau"] else np.zeros((1, 7))
        dq = np.array(rec["dq"]) if rec["dq"] else np.zeros((1, 7))
        sc = self.settle_cfg
        return TrialOutcome(
            status=self.status, reason=self.reason, ticks=k, duration_s=k * dt,
            final_position_error_m=self.final_position_error_m,
            final_orientation_error_rad=self.final_orientation_error_rad, energy_j=self.energy_j,
            energy_terms_j=self.terms_j, energy_per_joint_j=self.joint_j.tolist(),
            peak_torque_nm=np.abs(tau).max(axis=0).tolist(), peak_velocity_rad_s=np.abs(dq).max(axis=0).tolist(),
            mean_power_w=self.energy_j / (k * dt) if k else 0.0,
            peak_power_w=float(max(rec["power_w"])) if rec["power_w"] else 0.0,
            clamp_fraction=sum(rec["clamped"]) / n, action_saturation_fraction=sum(rec["saturated"]) / n,
            lateness_s=_percentiles(rec["lateness"]), compute_s=_percentiles(rec["compute"]),
            safety_events=self.events, first_entry=self.first_entry, settled=self.settled,
            settle_tolerance={"position_m": sc.position_m, "orientation_rad": sc.orientation_rad,
                              "enabled": sc.enabled},
            trace={k2: np.asarray(v) for k2, v in rec.items()},
        )
