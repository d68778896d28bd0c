"""The 100 Hz control loop: wait, read, observe, act, safety, write, account energy, telemetry.

A reach *arrives and stays*: after the first entry into the success tolerance (the
paper's metric, recorded as ``first_entry``) the controller goes on until the arm has
settled (``policy_runtime.settle``: EE within 5 mm / 1.5 deg at rest) or the settle
timeout, with bounded integral action removing the steady-state error an unknown payload
or model error leaves. Between trials and after a reach the arm holds a *captured* pose
(the reference it settled on, or the pose at a safe stop), never the measured pose of
the same tick. ``SettleConfig(enabled=False)`` is the paper's stop at first entry.

One loop for every backend; it never branches on which one it drives. The safety
pipeline runs on every tick: a trip performs a safe stop (hold position with damping),
ends the trial with the trip's reason and latches a fault that only an explicit reset
clears. Deadlines are absolute (t0 + k dt): lateness and compute time are measured per
tick and reported.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from arm import ArmModel
from arm.kinematics import matrix_to_quat_wxyz, orientation_error
from policy_runtime.backend import Backend, BackendError, JointState
from policy_runtime.controllers import Controller, ReachTarget, TickInput
from policy_runtime.settle import IntegralConfig, JointIntegrator, SettleConfig, SettleDetector
from power import PowerModel
from safety.clamp import safe_stop_command
from safety.events import SafetyTrip
from safety.pipeline import FaultLatch, SafetyPipeline

#: Deployment PD gains of the paper (sec:mujoco_validation): k_p 50 N m/rad, k_d 1.5 N m s/rad.
DEPLOY_KP_NM_PER_RAD = 50.0
DEPLOY_KD_NM_S_PER_RAD = 1.5


class LoopClock(Protocol):
    def now(self) -> float: ...

    def sleep_until(self, t_s: float) -> None: ...


class RealTimeClock:
    """Monotonic wall clock; ``sleep_until`` sleeps to an absolute deadline.

    ``is_monotonic``: ``now()`` is ``time.monotonic()``, the clock of
    ``JointState.received_s`` (a clock without this attribute counts as another clock).
    """

    is_monotonic = True

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t_s: float) -> None:
        remaining = t_s - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)


class SimulatedClock:
    """Loop time that jumps to each deadline (lock-step simulation as fast as possible)."""

    is_monotonic = False

    def __init__(self, t0_s: float = 0.0) -> None:
        self.t_s = t0_s

    def now(self) -> float:
        return self.t_s

    def sleep_until(self, t_s: float) -> None:
        self.t_s = max(self.t_s, t_s)


@dataclass(frozen=True)
class LoopConfig:
    """Attributes:
    dt_s: control period [s] (paper sec:mdp: 0.01 s).
    kp_nm_per_rad, kd_nm_s_per_rad: driver gains [N m/rad], [N m s/rad] (paper: 50, 1.5).
    gravity_feedforward: add the model's gravity torque as tau_ff (the paper does not).
    max_ticks: trial timeout [ticks] (paper: T = 300).
    success_position_m, success_orientation_rad: success tolerances (eq:r_success); the
        first entry into them is the paper's success.
    settle: settling after the first entry (``SettleConfig(enabled=False)``: the paper's
        stop at first entry).
    integral: integral action on the joint error to the reference (gain 0: off).
    """

    dt_s: float = 0.01
    kp_nm_per_rad: float = DEPLOY_KP_NM_PER_RAD
    kd_nm_s_per_rad: float = DEPLOY_KD_NM_S_PER_RAD
    gravity_feedforward: bool = True
    max_ticks: int = 300
    success_position_m: float = 0.04
    success_orientation_rad: float = 0.15
    settle: SettleConfig = SettleConfig()
    integral: IntegralConfig = IntegralConfig()

    @classmethod
    def paper(cls, **overrides) -> "LoopConfig":
        """The paper's loop (sec:mujoco_validation): no gravity feed-forward, no integral
        action, the trial ends at the first entry into the success tolerance."""
        return cls(**{"gravity_feedforward": False, "settle": SettleConfig(enabled=False),
                      "integral": IntegralConfig(gain_nm_per_rad_s=0.0), **overrides})

    def __post_init__(self) -> None:
        if not (self.dt_s > 0 and self.kp_nm_per_rad >= 0 and self.kd_nm_s_per_rad >= 0 and self.max_ticks > 0):
            raise ValueError(f"invalid loop configuration {self}")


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
    """Result of :meth:`ControlLoop.run_trial`.

    status: ``succeeded`` (settled; with settling off: first entry) | ``failed`` (timeout,
        not settled) | ``aborted`` (safety, cancel, stop, error). A cancel holds the pose
        where it came (no fault); ``stopped`` and trips latch a fault.
    reason: ``success``, ``timeout`` (no entry within ``max_ticks``), ``not_settled``
        (entered, did not settle within the settle timeout), ``cancelled``, ``stopped``, a
        trip reason, ``backend_error``.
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


class ControlLoop:
    """Runs trials on one backend with one safety pipeline and fault latch.

    Args:
        backend: any :class:`Backend`.
        arm: arm model (FK of the measured state, gravity feed-forward).
        safety: the safety pipeline (always on).
        latch: the fault latch shared with whoever may reset it.
        power: power model for per-tick energy accounting.
        config: gains, period, timeout, tolerances.
        clock: :class:`RealTimeClock` on a robot, :class:`SimulatedClock` for lock-step
            simulation as fast as possible.
        sink: telemetry hand-off, called once per tick with a :class:`TickRecord`; must
            not block (e.g. ``queue.put_nowait``).
    """

    def __init__(self, backend: Backend, arm: ArmModel, safety: SafetyPipeline, latch: FaultLatch,
                 power: PowerModel, config: LoopConfig = LoopConfig(), clock: LoopClock | None = None,
                 sink: Callable[[TickRecord], None] | None = None) -> None:
        self.backend, self.arm, self.safety, self.latch, self.power = backend, arm.copy(), safety, latch, power
        self._config = config
        self.clock = clock or RealTimeClock()
        self.sink = sink
        n = len(arm.joint_names)
        self.kp = np.full(n, config.kp_nm_per_rad)
        self.kd = np.full(n, config.kd_nm_s_per_rad)
        self.stop_event = threading.Event()  # POST /stop: trips every running trial
        self.sink_errors = 0  # telemetry hand-offs that raised [-]
        self.integrator = JointIntegrator(config.integral, self.safety.clamp.torque_limit_nm)
        self.q_hold_rad: np.ndarray | None = None  # the captured pose the hold holds [rad]
        self._last_clamped = np.zeros(n, dtype=bool)

    @property
    def config(self) -> LoopConfig:
        return self._config

    @config.setter
    def config(self, config: LoopConfig) -> None:
        """A new configuration keeps the integral state (the arm carries the same payload)."""
        self._config = config
        if getattr(self, "integrator", None) is not None:
            self.integrator.config = config.integral
            self.integrator.limit_nm = config.integral.limit_fraction * self.safety.clamp.torque_limit_nm

    # ------------------------------------------------------------ helpers
    def _observe(self, s: JointState, target: ReachTarget, k: int) -> TickInput:
        p, R = self.arm.fk(s.q_rad)
        return TickInput(s.q_rad, s.dq_rad_s, p, R, orientation_error(target.R_target, R), k)

    def received_s(self, state: JointState) -> float:
        """``state.received_s`` when it is on this loop's clock (a monotonic loop clock and a
        backend that reports it), else nan: the stale-state watchdog's receive time [s]."""
        if not getattr(self.clock, "is_monotonic", False):
            return float("nan")
        return float(getattr(state, "received_s", float("nan")))

    def wait_until(self, deadline_s: float, state: JointState | None) -> None:
        """Sleep until the tick's ``deadline_s``; when the latest sample goes stale before
        it (its receive time + the watchdog's limit), wake at that moment, read again and
        trip there if nothing newer came: a silent robot is caught at 30 ms after its last
        state, not at the first tick after that. A wake-up that came late, past the
        sample's stale moment, checks it at once too. Only for states with a receive time
        on this loop's clock (a robot link); raises :class:`StaleStateTrip` (``trigger``
        ``"deadline"``) or :class:`BackendError`."""
        while state is not None:
            stale_at_s = self.safety.stale.deadline_s(self.received_s(state))
            if not stale_at_s <= deadline_s:
                break
            self.clock.sleep_until(stale_at_s)
            state = self.backend.read_state()
            self.safety.check_freshness(self.clock.now(), state.seq, state.stamp_s, self.received_s(state))
        self.clock.sleep_until(deadline_s)
        if state is not None and self.safety.stale.deadline_s(self.received_s(state)) <= self.clock.now():
            state = self.backend.read_state()  # overslept past the stale moment: check it now
            self.safety.check_freshness(self.clock.now(), state.seq, state.stamp_s, self.received_s(state))

    def _tau_ff(self, q_rad: np.ndarray) -> np.ndarray:
        """Feed-forward [N m]: the model's gravity torque (when configured) plus the integral torque."""
        g = self.arm.gravity_torque(q_rad) if self.config.gravity_feedforward else np.zeros(7)
        return g + self.integrator.tau_nm

    def safe_stop(self, state: JointState | None) -> None:
        """Hold the position at the stop with damping (best effort if the backend failed);
        that pose becomes the captured hold pose. The feed-forward keeps the integral torque
        (the best estimate of what holds the arm up)."""
        if state is None:
            return
        self.q_hold_rad = state.q_rad.copy()
        try:
            self.backend.write_command(safe_stop_command(state.q_rad, state.dq_rad_s,
                                                         tau_ff_nm=self._tau_ff(state.q_rad)))
        except (BackendError, SafetyTrip, ValueError):
            pass

    def fault_hold(self) -> None:
        """With a fault latched: the safe stop's damped hold of the captured pose (kp 20, kd 2,
        the model gravity plus the integral torque at that pose), independent of the measured
        state, which may be what faulted. Nothing when no pose was captured."""
        if self.q_hold_rad is None:
            return
        q = self.q_hold_rad
        self.backend.write_command(safe_stop_command(q, np.zeros(len(q)), tau_ff_nm=self._tau_ff(q)))

    def capture_hold(self, q_rad: np.ndarray) -> None:
        """Set the pose the hold holds [rad], (7,) (a copy)."""
        self.q_hold_rad = np.array(q_rad, dtype=float)

    def hold(self, state: JointState) -> None:
        """One hold tick with the deployment gains: the target is the captured pose
        (:attr:`q_hold_rad`; captured from ``state`` when none is), with the integral action
        removing the sag an unknown payload leaves. Through the safety pipeline."""
        if self.q_hold_rad is None:
            self.capture_hold(state.q_rad)
        zero = np.zeros(7)
        self.integrator.update(self.q_hold_rad, zero, state.q_rad, self.config.dt_s, self._last_clamped)
        shaped = self.safety.shape_command(state.q_rad, state.dq_rad_s, self.q_hold_rad, zero, self.kp, self.kd,
                                           self._tau_ff(state.q_rad))
        self._last_clamped = shaped.clamped
        self.backend.write_command(shaped.command)

    def hold_tick(self, deadline_s: float | None = None) -> JointState:
        """Wait for ``deadline_s`` (when given), read, check the state and hold (the
        service's idle tick and the robustness harness's hold); raises a trip or a backend error."""
        if deadline_s is not None:
            self.wait_until(deadline_s, None)
        s = self.backend.read_state()
        self.safety.check_state(self.clock.now(), s.q_rad, s.dq_rad_s, s.seq, s.stamp_s, s.tau_nm, self.received_s(s))
        self.hold(s)
        return s

    def _hand_off(self, record: TickRecord) -> None:
        """Telemetry never stops the arm: a failing sink is counted, not raised."""
        try:
            self.sink(record)
        except Exception:
            self.sink_errors += 1

    # ---------------------------------------------------------------- run
    def run_trial(self, controller: Controller, target: ReachTarget, cancel: threading.Event | None = None,
                  on_start: Callable[[], None] | None = None) -> TrialOutcome:
        """Drive ``controller`` towards ``target`` until success, timeout, trip or cancel."""
        cfg, dt = self.config, self.config.dt_s
        if self.latch.active:
            raise BackendError(f"fault latched ({self.latch.reason}); reset before a new trial")
        self.safety.reset()
        rec: dict[str, list] = {k: [] for k in ("q", "dq", "tau", "q_target", "dq_cmd", "power_w", "clamped",
                                                "saturated", "lateness", "compute", "pos_err", "ori_err")}
        terms_j = {k: 0.0 for k in ("mechanical", "copper", "coulomb", "viscous", "interaction")}
        joint_j = np.zeros(7)
        energy_j = 0.0
        events: list[dict] = []
        state: JointState | None = None
        status, reason = "failed", "timeout"
        settle_cfg = cfg.settle
        if target.q_ik_rad is not None:
            # a target admitted with an IK residual cannot be reached closer than that: settle
            # within the tolerance *beyond* the residual (both are in the record)
            p_ik, R_ik = self.arm.fk(target.q_ik_rad)
            settle_cfg = dataclasses.replace(
                settle_cfg, position_m=settle_cfg.position_m + float(np.linalg.norm(target.p_target_m - p_ik)),
                orientation_rad=settle_cfg.orientation_rad
                + float(np.linalg.norm(orientation_error(target.R_target, R_ik))))
        detector = SettleDetector(settle_cfg, dt)
        first_entry: dict | None = None
        settled: dict | None = None
        q_ref = dq_ref = None  # the controller's last reference (before the clamp)

        def snapshot(k_: int, pe: float, oe: float) -> dict:
            return {"tick": k_, "duration_s": k_ * dt, "energy_j": energy_j, "energy_terms_j": dict(terms_j),
                    "position_error_m": pe, "orientation_error_rad": oe}

        if on_start:
            on_start()
        t0 = self.clock.now()
        tick = None
        k = 0
        while k < (cfg.max_ticks if first_entry is None else first_entry["tick"] + settle_cfg.timeout_ticks):
            deadline = t0 + k * dt
            try:
                self.wait_until(deadline, state)                                 # wait
                t_wake = self.clock.now()
                lateness = t_wake - deadline
                if cancel is not None and cancel.is_set():
                    status, reason = "aborted", "cancelled"
                    break
                if self.stop_event.is_set():
                    status, reason = "aborted", "stopped"
                    break
                state = self.backend.read_state()                                # read
                self.safety.check_state(t_wake, state.q_rad, state.dq_rad_s, state.seq, state.stamp_s, state.tau_nm,
                                        self.received_s(state))
                tick = self._observe(state, target, k)                           # observe
                pos_err, ori_err = float(np.linalg.norm(target.p_target_m - tick.p_ee_m)), float(np.linalg.norm(tick.e_o_rad))
                if k == 0:
                    detector.reset(state.dq_rad_s)
                near = pos_err < settle_cfg.position_m and ori_err < settle_cfg.orientation_rad
                # the joint error to the reference, seen at the hand (only near the pose: a Jacobian)
                e_ee = None if q_ref is None else \
                    (self.arm.jacobian(state.q_rad) @ (q_ref - state.q_rad) if near else np.full(6, np.inf))
                at_rest = detector.update(pos_err, ori_err, state.dq_rad_s, e_ee, dq_ref)
                if first_entry is None and pos_err < cfg.success_position_m and ori_err < cfg.success_orientation_rad:
                    first_entry = snapshot(k, pos_err, ori_err)
                    if not settle_cfg.enabled:
                        status, reason = "succeeded", "success"
                        break
                if first_entry is not None and at_rest:
                    settled = snapshot(k, pos_err, ori_err)
                    status, reason = "succeeded", "success"
                    break
                if k == 0:
                    controller.start(tick, target)
                out = controller.act(tick)                                       # act
                if out.observation is not None:
                    self.safety.check_observation(out.observation)
                    self.safety.check_action(out.action)
                q_ref, dq_ref = out.q_target_rad, out.dq_cmd_rad_s
                self.integrator.update(q_ref, dq_ref, state.q_rad, dt, self._last_clamped)
                shaped = self.safety.shape_command(state.q_rad, state.dq_rad_s, out.q_target_rad,  # safety
                                                   out.dq_cmd_rad_s, self.kp, self.kd, self._tau_ff(state.q_rad))
                self._last_clamped = shaped.clamped
                self.backend.write_command(shaped.command)                       # write
            except SafetyTrip as trip:
                self.latch.latch_trip(trip, self.clock.now())
                events.append({"tick": k, **trip.to_dict()})
                status, reason = "aborted", trip.reason
                break
            except BackendError as exc:
                self.latch.latch("backend_error", {"message": str(exc)}, self.clock.now())
                events.append({"tick": k, "reason": "backend_error", "message": str(exc)})
                status, reason = "aborted", "backend_error"
                break
            except Exception as exc:  # a controller, actor or model bug: stop the arm, say why
                self.latch.latch("internal_error", {"message": repr(exc)}, self.clock.now())
                events.append({"tick": k, "reason": "internal_error", "message": repr(exc)})
                status, reason = "aborted", "internal_error"
                break
            terms = self.power.terms(state.tau_nm[None], state.dq_rad_s[None])     # account energy
            p_w = float(terms.total_w[0])
            energy_j += p_w * dt
            by_term = terms.by_term_w()
            for name, v in by_term.items():
                terms_j[name] += float(v[0]) * dt
            joint_j += terms.per_joint_w[0] * dt
            compute = self.clock.now() - t_wake
            rec["q"].append(state.q_rad); rec["dq"].append(state.dq_rad_s); rec["tau"].append(state.tau_nm)
            rec["q_target"].append(shaped.command.q_target_rad); rec["dq_cmd"].append(shaped.command.dq_cmd_rad_s)
            rec["power_w"].append(p_w); rec["clamped"].append(bool(shaped.clamped.any()))
            rec["saturated"].append(bool(out.action is not None and np.any(np.abs(out.action) >= 0.98)))
            rec["lateness"].append(lateness); rec["compute"].append(compute)
            rec["pos_err"].append(pos_err); rec["ori_err"].append(ori_err)
            if self.sink is not None:                                            # telemetry
                self._hand_off(TickRecord(k, t_wake - t0, state.q_rad, state.dq_rad_s, state.tau_nm,
                                     shaped.command.q_target_rad, shaped.command.dq_cmd_rad_s, self.kp, self.kd,
                                     shaped.command.tau_ff_nm, shaped.clamped, tick.p_ee_m,
                                     matrix_to_quat_wxyz(tick.R_ee), pos_err, ori_err,
                                     {n: float(v[0]) for n, v in by_term.items()}, p_w, energy_j,
                                     lateness, compute, out.observation, out.action, state.power_w))
            k += 1
        if status == "failed" and first_entry is not None:
            reason = "not_settled"
        if status == "aborted" and reason == "cancelled":
            # a cancel is not a fault: brake and hold where the arm is, the next reach may follow
            events.append({"tick": k, "reason": reason})
            if state is not None:
                self.capture_hold(state.q_rad)
                try:
                    self.hold(state)
                except (BackendError, SafetyTrip) as exc:
                    events.append({"tick": k, "reason": "hold_failed", "message": str(exc)})
        elif status == "aborted":
            self.safe_stop(state)
            if reason == "stopped":
                self.latch.latch(reason, {"tick": k}, self.clock.now())
                events.append({"tick": k, "reason": reason})
        elif state is not None:
            # hold where the reference came to rest (the settled goal), not where the arm is
            self.capture_hold(q_ref if q_ref is not None else state.q_rad)
            try:
                self.hold(state)
            except (BackendError, SafetyTrip) as exc:
                events.append({"tick": k, "reason": "hold_failed", "message": str(exc)})
        if tick is not None and state is not None:
            final_tick = self._observe(state, target, k)
            fpe = float(np.linalg.norm(target.p_target_m - final_tick.p_ee_m))
            foe = float(np.linalg.norm(final_tick.e_o_rad))
        else:
            fpe = foe = float("nan")
        n = max(len(rec["power_w"]), 1)
        tau = np.array(rec["tau"]) if rec["tau"] else np.zeros((1, 7))
        dq = np.array(rec["dq"]) if rec["dq"] else np.zeros((1, 7))
        return TrialOutcome(
            status=status, reason=reason, ticks=k, duration_s=k * dt, final_position_error_m=fpe,
            final_orientation_error_rad=foe, energy_j=energy_j, energy_terms_j=terms_j,
            energy_per_joint_j=joint_j.tolist(), peak_torque_nm=np.abs(tau).max(axis=0).tolist(),
            peak_velocity_rad_s=np.abs(dq).max(axis=0).tolist(),
            mean_power_w=energy_j / (k * dt) if k else 0.0,
            peak_power_w=float(max(rec["power_w"])) if rec["power_w"] else 0.0,
            clamp_fraction=sum(rec["clamped"]) / n, action_saturation_fraction=sum(rec["saturated"]) / n,
            lateness_s=_percentiles(rec["lateness"]), compute_s=_percentiles(rec["compute"]),
            safety_events=events, first_entry=first_entry, settled=settled,
            settle_tolerance={"position_m": settle_cfg.position_m, "orientation_rad": settle_cfg.orientation_rad,
                              "enabled": settle_cfg.enabled},
            trace={k2: np.asarray(v) for k2, v in rec.items()},
        )
