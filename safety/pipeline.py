"""The safety pipeline run every tick on every backend, and the fault latch.

Usage in a control loop (sketch)::

    try:
        safety.check_state(now_s, s.q_rad, s.dq_rad_s, s.seq, s.stamp_s, s.tau_nm)
        safety.check_observation(obs); safety.check_action(action)
        shaped = safety.shape_command(s.q_rad, s.dq_rad_s, q_t, dq_c, kp, kd, tau_ff)
        backend.write_command(shaped.command)
    except SafetyTrip as trip:
        latch.latch_trip(trip, now_s)
    if latch.active:
        backend.write_command(safe_stop_command(s.q_rad, s.dq_rad_s))
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from arm.collision import CollisionModel
from hw_interface import BackendError
from arm.model import ArmModel
from safety.clamp import PdCommand, TorqueClamp
from safety.events import MalformedArrayTrip, NegativeGainTrip, SafetyTrip
from safety.health import HealthGuard, HealthLimits
from safety.proximity import GUARD_LOOKAHEAD_S, GUARD_MARGIN_M, ProximityGuard
from safety.guards import (
    JOINT_LIMIT_MARGIN_RAD,
    JOINT_VELOCITY_LIMIT_RAD_S,
    STALE_STATE_MAX_AGE_S,
    FiniteGuard,
    JointLimitWatchdog,
    JointVelocityWatchdog,
    StaleStateWatchdog,
    joint_vector,
)


class ShapedCommand(NamedTuple):
    """Output of :meth:`SafetyPipeline.shape_command`.

    Attributes:
        command: the command to send (targets shaped, gains and feed-forward unchanged).
        clamped: bool (n,): the joint's target was shaped by the torque clamp.
    """

    command: PdCommand
    clamped: np.ndarray


class SafetyPipeline:
    """The guards in a fixed order; every check raises the first :class:`SafetyTrip`.

    :meth:`check_state` order: array shapes (``malformed_array``), finite values
    (``non_finite``), stale state (``stale_state``), joint limits (``joint_limit``), joint
    speed (``joint_velocity``), proximity to the body and the scene (``collision_imminent``). Non-finite values are caught first because nan compares
    false and would slip through the limit checks.

    :meth:`shape_command` order: shapes, finite values of state and command, gains >= 0
    (``negative_gain``), torque clamp; a joint the clamp cannot shape (kp, kd ~ 0 with
    |tau_ff| above the limit) raises ``torque_limit``.

    Args:
        joint_limit, joint_velocity, stale, clamp: the configured guards.
        finite: the finite-value guard; default a new :class:`FiniteGuard`.
    """

    def __init__(self, joint_limit: JointLimitWatchdog, joint_velocity: JointVelocityWatchdog,
                 stale: StaleStateWatchdog, clamp: TorqueClamp, finite: FiniteGuard | None = None,
                 proximity: ProximityGuard | None = None, health: HealthGuard | None = None) -> None:
        self.joint_limit, self.joint_velocity, self.stale, self.clamp = joint_limit, joint_velocity, stale, clamp
        self.finite = finite if finite is not None else FiniteGuard()
        self.proximity = proximity
        self.health = health
        self.joint_names = clamp.joint_names
        self.n_joints = len(self.joint_names)
        self._unclamped = np.zeros(self.n_joints, dtype=bool)  # shared, read-only: nothing clamped
        self._unclamped.setflags(write=False)

    @classmethod
    def for_arm(cls, arm: ArmModel, margin_rad: float = JOINT_LIMIT_MARGIN_RAD,
                velocity_limit_rad_s: float | np.ndarray = JOINT_VELOCITY_LIMIT_RAD_S,
                max_age_s: float = STALE_STATE_MAX_AGE_S, torque_limit_nm: np.ndarray | None = None,
                collision: CollisionModel | None = None, collision_margin_m: float = GUARD_MARGIN_M,
                collision_lookahead_s: float = GUARD_LOOKAHEAD_S,
                proximity: bool = True, health: HealthGuard | None | bool = True) -> "SafetyPipeline":
        """The pipeline with the arm's joint and torque limits and the documented defaults
        (``safety.guards`` and ``safety.proximity`` constants). The proximity guard uses
        ``collision`` (default: the G1 body without a scene); ``proximity=False`` leaves it
        out (only for tests that isolate another guard, and for arms that are not the G1's).
        ``health``: the health guard (``True``: the default limits and thermal model on the
        paper's copper coefficients; ``False``/None: none)."""
        names = tuple(arm.joint_names)
        guard = None
        if proximity:
            guard = ProximityGuard(collision if collision is not None else CollisionModel(arm),
                                   collision_margin_m, collision_lookahead_s)
        return cls(
            JointLimitWatchdog(arm.q_min_rad, arm.q_max_rad, margin_rad, names),
            JointVelocityWatchdog(velocity_limit_rad_s, names),
            StaleStateWatchdog(max_age_s),
            TorqueClamp(arm.torque_limit_nm if torque_limit_nm is None else torque_limit_nm, names),
            proximity=guard,
            health=default_health_guard(names) if health is True else (health or None),
        )

    def reset(self) -> None:
        """Forget per-run state (the stale watchdog's last sample), e.g. after a backend reset."""
        self.stale.reset()

    # ------------------------------------------------------------------ checks
    def _all_plain(self, *arrays) -> bool:
        """The tick's fast path: every array is an (n,) float64 ndarray and all are finite
        (the sum of their squares is finite exactly when every entry is: a nan or an inf
        makes it nan or inf; an overflow only sends the tick down the checking path). False: take
        :meth:`_vectors`, which names the first bad array and entry."""
        n = self.n_joints
        total = 0.0
        for a in arrays:
            if type(a) is not np.ndarray or a.shape != (n,) or a.dtype != np.float64:
                return False
            total += np.dot(a, a)  # finite exactly when every entry is (an overflow: the checking path)
        return math.isfinite(total)

    def _vectors(self, named: Mapping[str, object]) -> dict[str, np.ndarray]:
        out = {}
        for name, value in named.items():
            arr = joint_vector(name, value, self.n_joints)
            if isinstance(arr, MalformedArrayTrip):
                raise arr
            out[name] = arr
        trip = self.finite.check(out)
        if trip is not None:
            raise trip
        return out

    def check_state(self, now_s: float, q_rad: np.ndarray, dq_rad_s: np.ndarray, seq: int, stamp_s: float,
                    tau_nm: np.ndarray | None = None, received_s: float = float("nan")) -> None:
        """Check one state sample at loop time ``now_s`` [s]; raises the first trip.

        Args:
            now_s: loop clock [s] (monotonic).
            q_rad, dq_rad_s: joint positions [rad] and velocities [rad/s], (n,).
            seq, stamp_s: the sample's sequence number and backend stamp [s].
            tau_nm: measured/applied torques [N m], (n,); only checked for finiteness.
            received_s: the sample's receive time on the clock of ``now_s`` [s], or nan;
                when finite the stale-state age is ``now_s - received_s`` (see
                :class:`safety.guards.StaleStateWatchdog`).
        """
        if not (self._all_plain(q_rad, dq_rad_s) if tau_nm is None else self._all_plain(q_rad, dq_rad_s, tau_nm)):
            named = {"q_rad": q_rad, "dq_rad_s": dq_rad_s}
            if tau_nm is not None:
                named["tau_nm"] = tau_nm
            v = self._vectors(named)
            q_rad, dq_rad_s = v["q_rad"], v["dq_rad_s"]
        for trip in (self.stale.check(now_s, seq, stamp_s, received_s), self.joint_limit.check(q_rad),
                     self.joint_velocity.check(dq_rad_s)):
            if trip is not None:
                raise trip
        if self.proximity is not None:
            trip = self.proximity.check(q_rad, dq_rad_s)
            if trip is not None:
                raise trip

    def check_health(self, now_s: float, health, tau_nm: np.ndarray, engaged: bool = True,
                     reaching: bool = True) -> None:
        """The health guard's tick (``safety.health``): advance the thermal estimate with the
        measured torques [N m] and take ``health`` (a ``robot_link.health.RobotHealth``, or
        None on a simulator), then raise its first stop condition. ``engaged``: the arm is
        commanded (robot type checked); ``reaching``: a reach runs (posture checked)."""
        if self.health is None:
            return
        self.health.update(now_s, health, tau_nm)
        self._raise(self.health.check(now_s, engaged, reaching))

    def check_freshness(self, now_s: float, seq: int, stamp_s: float, received_s: float = float("nan")) -> None:
        """Only the stale-state check of :meth:`check_state`, run between ticks at the
        moment the latest sample goes stale; raises :class:`StaleStateTrip` with
        ``trigger = "deadline"``."""
        trip = self.stale.check(now_s, seq, stamp_s, received_s)
        if trip is not None:
            trip.trigger = "deadline"
            raise trip

    def check_observation(self, observation: np.ndarray) -> None:
        """Raise :class:`NonFiniteTrip` (array ``"observation"``) on a nan/inf entry."""
        if type(observation) is np.ndarray and math.isfinite(np.dot(observation, observation)):
            return
        self._raise(self.finite.check({"observation": observation}))

    def check_action(self, action: np.ndarray) -> None:
        """Raise :class:`NonFiniteTrip` (array ``"action"``) on a nan/inf entry."""
        if type(action) is np.ndarray and math.isfinite(np.dot(action, action)):
            return
        self._raise(self.finite.check({"action": action}))

    def shape_command(self, q_rad: np.ndarray, dq_rad_s: np.ndarray, q_target_rad: np.ndarray,
                      dq_cmd_rad_s: np.ndarray, kp_nm_per_rad: np.ndarray, kd_nm_s_per_rad: np.ndarray,
                      tau_ff_nm: np.ndarray) -> ShapedCommand:
        """Validate a PD command at state (q, dq) and shape its targets so the predicted
        torque is within the clamp's limits (see ``safety.clamp``); raises the first trip.

        All arguments are (n,) arrays: q [rad], dq [rad/s], q_target [rad], dq_cmd [rad/s],
        kp [N m/rad], kd [N m s/rad], tau_ff [N m].
        """
        if self._all_plain(q_rad, dq_rad_s, q_target_rad, dq_cmd_rad_s, kp_nm_per_rad, kd_nm_s_per_rad, tau_ff_nm) \
                and np.minimum.reduce(kp_nm_per_rad) >= 0.0 and np.minimum.reduce(kd_nm_s_per_rad) >= 0.0:
            within = self.clamp.within(q_rad, dq_rad_s, q_target_rad, dq_cmd_rad_s, kp_nm_per_rad, kd_nm_s_per_rad,
                                       tau_ff_nm)
            if within:  # the common tick: nothing to shape, the targets pass as they are
                return ShapedCommand(PdCommand(q_target_rad.copy(), dq_cmd_rad_s.copy(), kp_nm_per_rad.copy(),
                                               kd_nm_s_per_rad.copy(), tau_ff_nm.copy()), self._unclamped)
        v = self._vectors({"q_rad": q_rad, "dq_rad_s": dq_rad_s, "q_target_rad": q_target_rad,
                           "dq_cmd_rad_s": dq_cmd_rad_s, "kp_nm_per_rad": kp_nm_per_rad,
                           "kd_nm_s_per_rad": kd_nm_s_per_rad, "tau_ff_nm": tau_ff_nm})
        for gain in ("kp_nm_per_rad", "kd_nm_s_per_rad"):
            neg = np.flatnonzero(v[gain] < 0)
            if neg.size:
                i = int(neg[0])
                raise NegativeGainTrip(i, self.joint_names[i], gain, v[gain][i])
        result = self.clamp.shape(v["q_rad"], v["dq_rad_s"], v["q_target_rad"], v["dq_cmd_rad_s"],
                                  v["kp_nm_per_rad"], v["kd_nm_s_per_rad"], v["tau_ff_nm"])
        self._raise(self.clamp.trip_for(result, v["tau_ff_nm"]))
        command = PdCommand(result.q_target_rad, result.dq_cmd_rad_s, v["kp_nm_per_rad"].copy(),
                            v["kd_nm_s_per_rad"].copy(), v["tau_ff_nm"].copy())
        return ShapedCommand(command, result.clamped)

    @staticmethod
    def _raise(trip: SafetyTrip | None) -> None:
        if trip is not None:
            raise trip


def default_health_guard(joint_names: tuple[str, ...], limits: HealthLimits | None = None,
                         thermal=None) -> HealthGuard:
    """A :class:`HealthGuard` with ``limits`` (default: :class:`HealthLimits`) and the
    thermal model ``thermal`` (default: ``power.thermal`` defaults on the copper
    coefficients b of the shipped power parameters, paper tab:energy_params)."""
    if thermal is None:
        from power.model import load_power_params
        from power.thermal import ThermalParams

        thermal = ThermalParams(tuple(float(v) for v in load_power_params().b))
    return HealthGuard(limits or HealthLimits(), thermal, tuple(joint_names))


@dataclass(frozen=True)
class LatchedFault:
    """A latched fault.

    Attributes:
        reason: snake_case reason (a trip's ``reason``, or e.g. ``"backend_error"``).
        details: structured values (a trip's ``to_dict()``).
        latched_at_s: loop time of the latch [s] (nan when not given).
        trip: the trip object, when the fault is one.
    """

    reason: str
    details: dict = field(default_factory=dict)
    latched_at_s: float = float("nan")
    trip: SafetyTrip | None = None


class FaultLatch:
    """Holds the *first* fault until an explicit :meth:`reset`; later faults while latched
    are only counted (the first cause is what an operator needs)."""

    def __init__(self) -> None:
        self._fault: LatchedFault | None = None
        self.count = 0  # faults reported since the latch was last clear [-]
        #: Faults latched since construction [-]: increments when a fault latches on a clear
        #: latch (never on reset). A request that reads it before its admission and finds
        #: it changed afterwards knows a fault latched meanwhile, even one already reset.
        self.generation = 0
        self.last: LatchedFault | None = None  # the latest fault latched, kept after a reset
        self._lock = threading.Lock()  # the control thread latches, an operator's thread resets
        self._listeners: list = []

    def add_listener(self, fn) -> None:
        """Call ``fn(fault)`` (outside the lock, in the latching thread) whenever a new fault
        latches, e.g. to persist or log it. ``fn`` must not block: it runs on the control thread."""
        self._listeners.append(fn)

    def _notify(self, fault: LatchedFault | None) -> None:
        if fault is None:
            return
        for fn in self._listeners:
            try:
                fn(fault)
            except Exception:  # a listener never stops the latch
                pass

    @property
    def active(self) -> bool:
        return self._fault is not None

    @property
    def fault(self) -> LatchedFault | None:
        return self._fault

    @property
    def reason(self) -> str | None:
        return None if self._fault is None else self._fault.reason

    @property
    def details(self) -> dict | None:
        return None if self._fault is None else dict(self._fault.details)

    def latch(self, reason: str, details: Mapping | None = None, now_s: float = float("nan")) -> None:
        """Latch a fault by reason and details (e.g. a backend error); no-op but counted
        when already latched."""
        new = None
        with self._lock:
            self.count += 1
            if self._fault is None:
                self._fault = self.last = new = LatchedFault(str(reason), dict(details or {}), float(now_s))
                self.generation += 1
        self._notify(new)

    def latch_trip(self, trip: SafetyTrip, now_s: float = float("nan")) -> None:
        """Latch a :class:`SafetyTrip` (reason and ``to_dict()`` as details)."""
        new = None
        with self._lock:
            self.count += 1
            if self._fault is None:
                self._fault = self.last = new = LatchedFault(trip.reason, trip.to_dict(), float(now_s), trip)
                self.generation += 1
        self._notify(new)

    def latch_from(self, exc: BaseException, now_s: float = float("nan"), **context) -> str:
        """Latch what ``exc`` means for the arm: the one mapping from an exception to a fault.
        A :class:`SafetyTrip` latches its own reason and values; a backend error (the link,
        the simulator: :class:`hw_interface.BackendError`) ``backend_error`` with its
        message; anything else is a bug in a controller, the model or this code:
        ``internal_error`` with its repr. ``context`` (e.g. ``state``) joins the details of the
        latter two. Returns the reason latched (or that would have been, when already latched)."""
        if isinstance(exc, SafetyTrip):
            self.latch_trip(exc, now_s)
            return exc.reason
        if isinstance(exc, BackendError):
            self.latch("backend_error", {"message": str(exc), **context}, now_s)
            return "backend_error"
        self.latch("internal_error", {"message": repr(exc), **context}, now_s)
        return "internal_error"

    def snapshot(self) -> tuple[int, LatchedFault | None]:
        """(generation, the latched fault or None), read together under the lock."""
        with self._lock:
            return self.generation, self._fault

    def reset(self) -> LatchedFault | None:
        """Clear the latch (operator action); returns the fault that was latched."""
        with self._lock:
            fault, self._fault, self.count = self._fault, None, 0
        return fault

