"""The 100 Hz control loop's parts: clocks, the loop configuration, and :class:`ControlLoop`,
what every tick uses (the backend to read, the model, the safety pipeline and fault latch,
the gains, the integral action, the captured hold pose, the telemetry hand-off).

The loop decides commands; it never writes them. The one writer of the backend is the
controller manager (:class:`policy_runtime.manager.ControllerManager`), which ticks in
every state, on the service's thread and, through
:class:`policy_runtime.driver.SimulatedSession`, in evaluation, robustness and every
campaign.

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

import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from arm import ArmModel
from arm.kinematics import orientation_error
from hw_interface import Backend, BackendError, JointState
from policy_runtime.controllers import Controller, ReachTarget, TickInput
from policy_runtime.gravity_estimate import GravityEstimateConfig, GravityEstimator, still
from policy_runtime.settle import IntegralConfig, JointIntegrator, SettleConfig
from policy_runtime.tick_record import TickRecord, TickRow
from power import PowerModel
from safety.clamp import safe_stop_command
from safety.events import SafetyTrip
from safety.pipeline import FaultLatch, SafetyPipeline

__all__ = ["ControlLoop", "LoopConfig", "RealTimeClock", "SimulatedClock", "TickRecord"]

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
    gravity_estimate: the load estimate fitted at each reach's still start and fed forward
        (``policy_runtime.gravity_estimate``; only with ``gravity_feedforward``).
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
    gravity_estimate: GravityEstimateConfig = GravityEstimateConfig()

    @classmethod
    def paper(cls, **overrides) -> "LoopConfig":
        """The paper's loop (sec:mujoco_validation): no gravity feed-forward, no integral
        action, no load estimate, the trial ends at the first entry into the success tolerance."""
        return cls(**{"gravity_feedforward": False, "settle": SettleConfig(enabled=False),
                      "integral": IntegralConfig(gain_nm_per_rad_s=0.0),
                      "gravity_estimate": GravityEstimateConfig(enabled=False), **overrides})

    def __post_init__(self) -> None:
        if not (self.dt_s > 0 and self.kp_nm_per_rad >= 0 and self.kd_nm_s_per_rad >= 0 and self.max_ticks > 0):
            raise ValueError(f"invalid loop configuration {self}")


class ControlLoop:
    """What the ticks of one backend share: its safety pipeline and fault latch, gains,
    integral action, captured hold pose and telemetry hand-off. It reads the backend and
    decides commands; the controller manager writes them.

    Args:
        backend: any :class:`Backend`.
        arm: arm model (FK of the measured state, gravity feed-forward).
        safety: the safety pipeline (always on).
        latch: the fault latch shared with whoever may reset it.
        power: power model for per-tick energy accounting.
        config: gains, period, timeout, tolerances.
        clock: :class:`RealTimeClock` on a robot, :class:`SimulatedClock` for lock-step
            simulation as fast as possible.
        sink: telemetry hand-off, called once per reach tick with the tick's row (an
            ``np.record`` of :data:`policy_runtime.tick_record.TICK_DTYPE`, fields by
            attribute or key); the row is reused at the next tick, so a sink copies what it
            keeps; must not block (e.g. ``queue.put_nowait(row.copy())``).
    """

    def __init__(self, backend: Backend, arm: ArmModel, safety: SafetyPipeline, latch: FaultLatch,
                 power: PowerModel, config: LoopConfig = LoopConfig(), clock: LoopClock | None = None,
                 sink: Callable[[np.record], None] | None = None) -> None:
        self.backend, self.arm, self.safety, self.latch, self.power = backend, arm.copy(), safety, latch, power
        self._config = config
        self.clock = clock or RealTimeClock()
        self.sink = sink
        self.tick_row = TickRow()  # the tick's record, reused every tick (policy_runtime.tick_record)
        n = len(arm.joint_names)
        self.kp = np.full(n, config.kp_nm_per_rad)
        self.kd = np.full(n, config.kd_nm_s_per_rad)
        self.stop_event = threading.Event()  # POST /stop: trips every running trial
        self.sink_errors = 0  # telemetry hand-offs that raised [-]
        self.integrator = JointIntegrator(config.integral, self.safety.clamp.torque_limit_nm)
        self.gravity_estimator = GravityEstimator(arm, config.gravity_estimate)
        self.q_hold_rad: np.ndarray | None = None  # the captured pose the hold holds [rad]
        self.last_clamped = np.zeros(n, dtype=bool)  # the last shaped command's clamped joints

    @property
    def config(self) -> LoopConfig:
        return self._config

    @config.setter
    def config(self, config: LoopConfig) -> None:
        """A new configuration keeps the integral state and the load estimate (the arm carries
        the same payload); an estimate switched off is dropped."""
        self._config = config
        if getattr(self, "integrator", None) is not None:
            self.integrator.config = config.integral
            self.integrator.limit_nm = config.integral.limit_fraction * self.safety.clamp.torque_limit_nm
        est = getattr(self, "gravity_estimator", None)
        if est is not None and est.config != config.gravity_estimate:
            theta = est.theta.copy() if config.gravity_estimate.enabled else None
            self.gravity_estimator = GravityEstimator(self.arm, config.gravity_estimate)
            if theta is not None:
                self.gravity_estimator.theta[:] = np.clip(theta, config.gravity_estimate.theta_min,
                                                          config.gravity_estimate.theta_max)

    def reset_plant_estimates(self) -> None:
        """A new plant at rest (an evaluation episode): no integral torque, no load estimate."""
        self.integrator.reset()
        self.gravity_estimator.reset()

    @property
    def estimating_gravity(self) -> bool:
        """The load estimate is fitted and fed forward (configured, with the gravity feed-forward)."""
        return self.config.gravity_feedforward and self.config.gravity_estimate.enabled

    # ------------------------------------------------------------ helpers
    def observe(self, s: JointState, target: ReachTarget, k: int) -> TickInput:
        """The controller's input at tick ``k``: the measured state, its FK and the
        orientation error to ``target``."""
        p, R = self.arm.fk(s.q_rad)
        return TickInput(s.q_rad, s.dq_rad_s, p, R, orientation_error(target.R_target, R), k)

    def received_s(self, state: JointState) -> float:
        """``state.received_s`` when it is on this loop's clock (a monotonic loop clock and a
        backend that reports it), else nan: the stale-state watchdog's receive time [s]."""
        if not getattr(self.clock, "is_monotonic", False):
            return float("nan")
        return float(state.received_s)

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

    def tau_ff(self, q_rad: np.ndarray) -> np.ndarray:
        """Feed-forward [N m]: the model's gravity torque and the load estimate's (when
        configured) plus the integral torque."""
        if not self.config.gravity_feedforward:
            return self.integrator.tau_nm.copy()
        g = self.arm.gravity_torque(q_rad)
        if self.config.gravity_estimate.enabled and self.gravity_estimator.active:
            g += self.gravity_estimator.torque_nm(q_rad)
        return g + self.integrator.tau_nm

    def begin_reach(self, state: JointState) -> dict | None:
        """At a reach's first tick, before its command: from a still arm, fit the load estimate
        to the torque now holding it beyond the model's gravity (the estimate's, the integral's
        and the PD law's kp (q_hold - q)) and rebase the integral onto the fit's residual beyond
        the stiction band, so that the goal meets the load it will hold
        (``policy_runtime.gravity_estimate``). From a moving arm (a preempt) the estimate stays as
        it was. Returns the estimate in use (:meth:`GravityEstimator.to_dict` plus ``refit``),
        or None when not estimating."""
        if not self.estimating_gravity:
            return None
        est, integ = self.gravity_estimator, self.integrator
        refit = still(integ.dq_filtered_rad_s, est.config)
        if refit:
            q = state.q_rad
            z = integ.tau_nm + est.torque_nm(q)
            if self.q_hold_rad is not None:
                z = z + self.kp * (self.q_hold_rad - q)
            integ.rebase(est.fit(q, z))
        return {**est.to_dict(), "refit": refit}

    def safe_stop_command(self, state: JointState):
        """The safe stop at ``state``: hold its position with damping; that pose becomes the
        captured hold pose. The feed-forward keeps the integral torque (the best estimate of
        what holds the arm up). Not written."""
        self.q_hold_rad = state.q_rad.copy()
        return safe_stop_command(state.q_rad, state.dq_rad_s, tau_ff_nm=self.tau_ff(state.q_rad))

    def fault_hold_command(self, q_fallback_rad: np.ndarray | None = None):
        """With a fault latched: the safe stop's damped hold of the captured pose (kp 20, kd 2,
        the model gravity plus the integral torque at that pose), independent of the measured
        state, which may be what faulted; ``q_fallback_rad`` when no pose was captured.
        Raises :class:`BackendError` when there is neither."""
        q = self.q_hold_rad if self.q_hold_rad is not None else q_fallback_rad
        if q is None:
            raise BackendError("no pose to hold yet")
        return safe_stop_command(q, np.zeros(len(q)), tau_ff_nm=self.tau_ff(q))

    def capture_hold(self, q_rad: np.ndarray) -> None:
        """Set the pose the hold holds [rad], (7,) (a copy)."""
        self.q_hold_rad = np.array(q_rad, dtype=float)

    def hold_command(self, state: JointState):
        """One hold tick's command with the deployment gains: the target is the captured
        pose (:attr:`q_hold_rad`; captured from ``state`` when none is), with the integral
        action removing the sag an unknown payload leaves. Through the safety pipeline
        (raises its trips); not written."""
        if self.q_hold_rad is None:
            self.capture_hold(state.q_rad)
        zero = np.zeros(7)
        self.integrator.update(self.q_hold_rad, zero, state.q_rad, state.dq_rad_s, self.config.dt_s,
                               self.last_clamped)
        shaped = self.safety.shape_command(state.q_rad, state.dq_rad_s, self.q_hold_rad, zero, self.kp, self.kd,
                                           self.tau_ff(state.q_rad))
        self.last_clamped = shaped.clamped
        return shaped.command

    def hand_off(self, record: np.record) -> None:
        """Telemetry never stops the arm: a failing sink is counted, not raised."""
        try:
            self.sink(record)
        except Exception:
            self.sink_errors += 1

    # ---------------------------------------------------------------- a reach's end
    def end_command(self, run, state: JointState | None):
        """The command a finished run decided (:attr:`policy_runtime.trial.TrialRun.end`) at
        ``state``: the safe stop of an aborted run, else the hold of its captured pose (a
        hold that fails its checks is an event of the run, not a new fault: None). Not written."""
        if state is None:
            return None
        if run.end == "safe_stop":
            return self.safe_stop_command(state)
        try:
            return self.hold_command(state)
        except (BackendError, SafetyTrip) as exc:
            run.events.append({"tick": run.k, "reason": "hold_failed", "message": str(exc)})
            return None
