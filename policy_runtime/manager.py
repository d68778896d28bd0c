"""The controller manager: the one thread that owns the arm, as a ticked state machine.

Every 100 Hz tick runs in the same fixed order, in every state::

    wait (absolute deadline; a streamed state that turns stale wakes it and trips)
    read the state
    state guards (shapes, finite, stale, joint limits, joint speed, proximity)
    health guards (motor errors, temperatures, robot type; posture while reaching)
    update the current state, which writes at most one command

States and their transitions (each one happens at a tick)::

    released --engage--> engaging --weight 1--> holding <--> reaching --> settling
        ^                   |  ^                   |  ^          |  cancel/preempt   |
        |                release  engage           |  |          v                   |
        +---- weight 0 -- releasing <--release-----+  +------ stopping <-------------+
                                                         (braked)      end: holding
    any engaged state --trip / stop / error--> faulted (damped hold of the captured pose)
    faulted --reset--> holding (weight 1) | engaging (weight < 1, engage wanted) | released

``engaging`` / ``releasing`` ramp the arm_sdk blend weight by ``dt / ramp_s`` per tick
with the hold command of the captured pose (only backends with a blend: the robot's
rt/arm_sdk; a simulator is engaged at once). The weight is the one last sent (the
backend's ``arm_sdk_weight``), so a ramp always starts where the robot is. A fault
*keeps holding*: the safe stop's damped hold of the pose captured at the stop, at the
weight last sent, while the robot is talking (a silent one gets nothing); when it talks
again after an outage the pose is captured anew (the arm may have moved). Releasing is
only ever explicit (:meth:`ControllerManager.request_release`, or shutdown).

Everything the manager hands out (trial start and end, transitions) goes through
callbacks that must not block: the service posts them to its recorder thread.
"""

from __future__ import annotations

import enum
import gc
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from hw_interface import BackendError, BlendBackend, JointState, StreamingBackend
from policy_runtime.controllers import Controller, ReachTarget
from policy_runtime.loop import ControlLoop, LoopConfig
from policy_runtime.trial import TrialRun
from safety.events import SafetyTrip

#: arm_sdk weight ramp duration [s] (reference README: Unitree's example ramps in over
#: seconds and out over 2-3 s; 1 s is the robot link's ``ARM_SDK_RAMP_S``, chosen to keep
#: the hand-over smooth without delaying a trial).
RAMP_S = 1.0
#: Braking after a cancel or preempt ends when every filtered joint speed is below this
#: [rad/s] (the settle speed of ``SettleConfig``) ...
BRAKE_SPEED_RAD_S = 0.05
#: ... or after this long [s] (chosen: a reach at the joint speed limit brakes in ~0.2 s
#: under the hold gains; the next reach waits no longer than this).
BRAKE_TIMEOUT_S = 0.5
#: Idle wait of a lock-step (simulated-clock) manager between requests [s]: a lock-step
#: simulation only advances when commanded, so it does not tick while nothing happens.
LOCKSTEP_IDLE_S = 0.05
#: How long a lock-step manager goes on ticking a faulted arm before it goes quiet [s]: a
#: real-time loop holds a faulted arm at every tick, so it comes to rest in the safe stop's
#: hold; a lock-step simulation that stopped ticking at the trip froze the arm as it moved, and
#: a reset met the same closing speed and tripped again (measured: a min-jerk reach stopped by
#: the proximity guard 17 mm from the torso closing at 0.13 m/s re-tripped on every reset,
#: ``benchmarks/bench_energy_service.py``, envelope target 62 of seed 2026). Chosen: 1 s, ~3x
#: the hold's settling time at the deployed gains (k_p = 50 N m/rad).
LOCKSTEP_FAULT_HOLD_S = 1.0


class ArmState(str, enum.Enum):
    """The controller manager's states (see the module docstring)."""

    RELEASED = "released"
    ENGAGING = "engaging"
    HOLDING = "holding"
    REACHING = "reaching"
    SETTLING = "settling"
    STOPPING = "stopping"
    FAULTED = "faulted"
    RELEASING = "releasing"


@dataclass
class Reach:
    """One reach handed to the manager (by ``next_reach``).

    Attributes:
        trial_id: for the callbacks and logs.
        controller, target: what to run, where to.
        config: the loop configuration of this reach (timeouts, tolerances, settle).
        cancel: set by any thread to end the reach with a hold (no fault).
        payload: whatever the caller wants back in its callbacks.
    """

    trial_id: str
    controller: Controller
    target: ReachTarget
    config: LoopConfig
    cancel: threading.Event
    payload: object = None


@dataclass(frozen=True)
class Transition:
    """A state change: from, to, why (snake_case), at loop time ``t_s`` [s], blend weight [1]."""

    old: ArmState
    new: ArmState
    why: str
    t_s: float
    weight: float
    trial_id: str | None = None


class ControllerManager:
    """Owns the arm: the state machine above, one tick at a time on :meth:`run`'s thread.

    Args:
        loop: the control loop (backend, model, safety pipeline, fault latch, gains).
        next_reach: called at a holding tick, returns the next :class:`Reach` or None;
            must not block.
        on_reach_start(reach), on_reach_end(reach, run): the first tick of a reach, and
            its end (``run`` is the finished :class:`TrialRun`); must not block.
        on_transition(transition): every state change; must not block.
        engage: engage at start-up (``auto_engage``); else only on :meth:`request_engage`.
        ramp_s: blend ramp duration [s].
        pause_gc: disable Python's cyclic garbage collector from a reach's first tick to its
            end (a collection run by any thread holds the GIL and so delays the tick; the
            service also ``gc.freeze()``s its start-up objects so that the collections
            between reaches are short). Process-wide: only for the process that owns the arm.

    Thread-safety: :meth:`run` is the only thread that commands the backend. The
    ``request_*`` methods, :meth:`wake` and the read-only properties may be used from
    any thread; they set flags that the next tick acts on.
    """

    def __init__(self, loop: ControlLoop, next_reach: Callable[[], Reach | None],
                 on_reach_start: Callable[[Reach], None] | None = None,
                 on_reach_end: Callable[[Reach, TrialRun], None] | None = None,
                 on_transition: Callable[[Transition], None] | None = None,
                 engage: bool = False, ramp_s: float = RAMP_S,
                 brake_speed_rad_s: float = BRAKE_SPEED_RAD_S, brake_timeout_s: float = BRAKE_TIMEOUT_S,
                 pause_gc: bool = False) -> None:
        if not (math.isfinite(ramp_s) and ramp_s > 0):
            raise ValueError(f"ramp_s must be finite and > 0 s, got {ramp_s!r}")
        self.loop, self.backend, self.latch = loop, loop.backend, loop.latch
        self.next_reach = next_reach
        self.on_reach_start, self.on_reach_end, self.on_transition = on_reach_start, on_reach_end, on_transition
        self.ramp_s, self.brake_speed_rad_s, self.brake_timeout_s = ramp_s, brake_speed_rad_s, brake_timeout_s
        self.pause_gc = bool(pause_gc)
        self.blend = isinstance(self.backend, BlendBackend) and bool(self.backend.has_blend)
        self.streaming = isinstance(self.backend, StreamingBackend)  # its samples age on their own
        self.lockstep = not getattr(loop.clock, "is_monotonic", False)
        self.engage_wanted = bool(engage) or not self.blend  # a simulator has no one else to hand the arm to
        self.state = ArmState.RELEASED
        self.reach: Reach | None = None
        self.run_: TrialRun | None = None
        self.latest: JointState | None = None
        self.latest_wall_s = float("nan")
        self.ticks = 0
        self.ticks_by_state: dict[str, int] = {s.value: 0 for s in ArmState}
        self.transitions = 0
        self._faulted_at_tick = 0  # the tick the arm last went faulted (LOCKSTEP_FAULT_HOLD_S)
        self.overruns = 0  # ticks that started more than one period late (the schedule skipped) [-]
        self.errors = 0  # exceptions inside a tick that were not trips (latched as internal_error) [-]
        self.lateness_s = 0.0  # of the latest tick [s]
        self._release_wanted = False
        self.engage_blocked: dict | None = None  # why an engage waits (the health guard's refusal)
        self._commanded = False  # this manager has sent a command (shutdown only releases what it engaged)
        self._shutdown = False
        self._wake = threading.Event()
        self._link_was_alive = True
        self._brake_until_s = float("nan")
        self._dq_filtered = np.zeros(len(loop.arm.joint_names))

    # ------------------------------------------------------------ requests (any thread)
    @property
    def weight(self) -> float:
        """The blend weight of the last command sent [1] (1 without a blend)."""
        return float(self.backend.arm_sdk_weight) if self.blend else 1.0

    def request_engage(self) -> None:
        """Engage at the next tick (a ramp on a blend backend). The caller refuses it
        while a fault is latched."""
        self.engage_wanted, self._release_wanted = True, False
        self._wake.set()

    def request_release(self) -> None:
        """Ramp the blend weight to 0 at the next tick (the robot's own controller takes
        the arm); only on a blend backend, never during a reach (the caller refuses)."""
        if not self.blend:
            raise ValueError("nothing to release to: the backend has no blend")
        self.engage_wanted, self._release_wanted = False, True
        self._wake.set()

    def wake(self) -> None:
        """Tick now (a lock-step manager waits between requests)."""
        self._wake.set()

    @property
    def idle(self) -> bool:
        """No reach runs and none is braking."""
        return self.state not in (ArmState.REACHING, ArmState.SETTLING, ArmState.STOPPING)

    # ------------------------------------------------------------ the thread
    def run(self, stop: threading.Event, on_error: Callable[[BaseException], None] | None = None) -> None:
        """Tick until ``stop`` is set, then shut down: a running reach is cancelled (held),
        a blend backend is ramped out (while the robot talks), and the method returns.
        Worst case after ``stop``: one brake (``brake_timeout_s``) plus one ramp (``ramp_s``)."""
        dt = self.loop.config.dt_s
        deadline = self.loop.clock.now()
        while True:
            if stop.is_set() and not self._shutdown:
                self._shutdown = True
                if self.reach is not None:
                    self.reach.cancel.set()
            if self._shutdown and self._finished():
                if self.pause_gc:
                    gc.enable()
                return
            if self.lockstep and self._quiet():
                woke = self._wake.wait(LOCKSTEP_IDLE_S)
                if not woke:
                    # timed out: do not clear (a wake() that came after the timeout, with its
                    # reach already queued, would be lost and the reach never started)
                    if not stop.is_set():
                        continue
                else:
                    self._wake.clear()  # a wake() after this is seen at the next wait; one
                    # before it queued its reach before setting, so this tick's next_reach sees it
                deadline = self.loop.clock.now()
            if self.run_ is not None:
                deadline = self.run_.deadline_s  # a reach keeps its own absolute schedule
            try:
                self.tick(deadline)
            except Exception as exc:  # noqa: BLE001 - a bug must not end the thread that holds the arm
                self.errors += 1
                self.latch.latch_from(exc, state=self.state.value)
                if on_error is not None:
                    on_error(exc)
            deadline += dt
            now = self.loop.clock.now()
            if self.run_ is None and deadline < now - dt:  # far behind: skip, do not burst
                self.overruns += 1
                deadline = now

    def _quiet(self) -> bool:
        """Nothing for a lock-step tick to do: no reach, no ramp, nothing requested."""
        if self.state in (ArmState.REACHING, ArmState.SETTLING, ArmState.STOPPING, ArmState.ENGAGING,
                          ArmState.RELEASING) or self._shutdown:
            return False
        if self.state is ArmState.RELEASED:
            return not self._release_wanted and not (self.engage_wanted and not self.latch.active)
        if self.state is ArmState.FAULTED:
            held_s = (self.ticks - self._faulted_at_tick) * self.loop.config.dt_s
            return self.latch.active and not self._release_wanted and held_s >= LOCKSTEP_FAULT_HOLD_S
        return not self._release_wanted  # holding: a reach wakes it (wake())

    def _finished(self) -> bool:
        """Shut down may end: nothing runs, and a blend backend is released (or cannot be:
        the robot does not talk)."""
        if not self.idle:
            return False
        if not self.blend or self.weight <= 0.0 or not self._commanded:
            return True  # nothing to hand back, or not ours to (never commanded by this process)
        if not self._link_alive():
            return True
        self._release_wanted = True
        self.engage_wanted = False
        return False

    # ------------------------------------------------------------ one tick
    def tick(self, deadline_s: float) -> None:
        """Wait for ``deadline_s`` [s, loop clock], read, check, update the current state."""
        loop = self.loop
        watched = self.latest if self.state not in (ArmState.FAULTED, ArmState.RELEASED) else None
        try:
            loop.wait_until(deadline_s, watched)                                  # wait
        except (SafetyTrip, BackendError) as exc:
            self._fault(exc, None, loop.clock.now())
            return
        t_wake = loop.clock.now()
        lateness = t_wake - deadline_s
        self.lateness_s = lateness
        self.ticks += 1
        self.ticks_by_state[self.state.value] += 1
        s: JointState | None = None
        try:
            s = self.backend.read_state()                                         # read
            self.latest, self.latest_wall_s = s, time.monotonic()
            if self.state is ArmState.RELEASED and not math.isfinite(loop.received_s(s)):
                # a simulator steps only when commanded: a released one's sample does not age
                # (a robot's has a receive time, and its stream is watched in every state)
                loop.safety.stale.reset()
            loop.safety.check_state(t_wake, s.q_rad, s.dq_rad_s, s.seq, s.stamp_s, s.tau_nm,  # guards
                                    loop.received_s(s))
            loop.safety.check_health(t_wake, s.health, s.tau_nm,                            # health
                                     engaged=self.state is not ArmState.RELEASED,
                                     reaching=self.state in (ArmState.REACHING, ArmState.SETTLING))
        except (SafetyTrip, BackendError) as exc:
            if self.state in (ArmState.FAULTED, ArmState.RELEASED, ArmState.RELEASING):
                self.latch.latch_from(exc, t_wake)
                self._update(s if isinstance(exc, SafetyTrip) else None, t_wake, lateness)  # keeps holding
            else:
                self._fault(exc, s, t_wake)
            return
        self._update(s, t_wake, lateness)                                         # update, write

    def _update(self, s: JointState | None, t_wake: float, lateness: float) -> None:
        st = self.state
        try:
            if st is ArmState.RELEASED:
                self._released(s)
            elif st is ArmState.ENGAGING:
                self._ramp(s, +1)
            elif st is ArmState.RELEASING:
                self._ramp(s, -1)
            elif st is ArmState.HOLDING:
                self._holding(s, t_wake, lateness)
            elif st in (ArmState.REACHING, ArmState.SETTLING):
                self._reaching(s, t_wake, lateness)
            elif st is ArmState.STOPPING:
                self._stopping(s, t_wake)
            else:
                self._faulted(s)
        except Exception as exc:  # noqa: BLE001 - trips, backend errors and bugs all stop the arm
            if st in (ArmState.FAULTED, ArmState.RELEASED):
                return  # already latched (or nothing commanded): the next tick tries again
            self._fault(exc, s, t_wake)

    # ------------------------------------------------------------ states
    def _go(self, new: ArmState, why: str) -> None:
        old = self.state
        if new is old:
            return
        self.state = new
        self.transitions += 1
        if new is ArmState.FAULTED:
            self._faulted_at_tick = self.ticks
        if new is ArmState.HOLDING:
            self._wake.set()  # a lock-step manager looks for the next reach at once
        if self.on_transition is not None:
            self.on_transition(Transition(old, new, why, self.loop.clock.now(), self.weight,
                                          self.reach.trial_id if self.reach is not None else None))

    def _write(self, command) -> None:
        """Write at the current blend weight (``write_command`` at weight 1)."""
        self._commanded = True
        if self.blend and self.weight < 1.0:
            self.backend.write_blend(command, self.weight)
        else:
            self.backend.write_command(command)

    def _released(self, s: JointState | None) -> None:
        """Nothing is commanded (the robot keeps whatever it last received: a weight above 0
        here is one a previous process left, see ``robot_link.weight_file``). An explicit
        release ramps such a weight out; an engage ramps on from it (weight 1: holds at once)."""
        if self._release_wanted:
            self._release_wanted = self.blend and self.weight > 0.0 and s is not None
            if self._release_wanted:
                if self.loop.q_hold_rad is None:
                    self.loop.capture_hold(s.q_rad)
                self._go(ArmState.RELEASING, "release")
                self._ramp(s, -1)
            return
        if not self.engage_wanted or self.latch.active or self._shutdown or s is None:
            return  # nothing is commanded; the guards above keep watching
        health = self.loop.safety.health
        self.engage_blocked = health.engage_refusal() if health is not None else None
        if self.engage_blocked is not None:
            return  # e.g. the robot is not the type the arm model is for: never engage it
        self.loop.capture_hold(s.q_rad)
        if self.blend and self.weight < 1.0:
            self._go(ArmState.ENGAGING, "engage")
            self._ramp(s, +1)
        else:
            self._go(ArmState.HOLDING, "engage")
            self._write(self.loop.hold_command(s))

    def _ramp(self, s: JointState | None, direction: int) -> None:
        """One ramp tick: weight +- dt/ramp_s, the hold of the captured pose (the fault
        hold while latched). Ends in holding (weight 1) or released (weight 0)."""
        if direction > 0 and (self._release_wanted or self._shutdown):
            self._go(ArmState.RELEASING, "release")
            direction = -1
        elif direction < 0 and self.engage_wanted and not self._shutdown and not self.latch.active:
            self._go(ArmState.ENGAGING, "engage")
            direction = +1
        if direction > 0 and self.latch.active:
            self._go(ArmState.FAULTED, "fault")
            self._faulted(s)
            return
        if s is None or not self._link_alive():
            return  # the ramp waits for the robot (a fault is latched by the guards meanwhile)
        step = self.loop.config.dt_s / self.ramp_s
        w = min(1.0, self.weight + step) if direction > 0 else max(0.0, self.weight - step)
        if w > 1.0 - 1e-9:
            w = 1.0
        if w < 1e-9:
            w = 0.0
        cmd = self._fault_hold_command() if self.latch.active else self.loop.hold_command(s)
        self._commanded = True
        self.backend.write_blend(cmd, w)
        if w >= 1.0:
            self._go(ArmState.HOLDING, "engaged")
        elif w <= 0.0:
            self._release_wanted = False
            self._go(ArmState.RELEASED, "released")

    def _engaged_or_fault(self, s: JointState, t_wake: float) -> bool:
        """Holding and braking need the arm: a latched fault or a stop, or a blend weight
        that dropped (a robot that restarted), ends them."""
        if self.latch.active or self.loop.stop_event.is_set():
            self._fault(None, s, t_wake)
            return False
        if self.blend and self.weight < 1.0:
            self._fault(BackendError(f"arm_sdk weight dropped to {self.weight:.3f} while {self.state.value} "
                                     "(the robot restarted)"), s, t_wake)
            return False
        return True

    def _holding(self, s: JointState, t_wake: float, lateness: float) -> None:
        if not self._engaged_or_fault(s, t_wake):
            return
        if self._release_wanted or self._shutdown:
            self._go(ArmState.RELEASING, "release")
            self._ramp(s, -1)
            return
        reach = self.next_reach()
        if reach is None:
            self._write(self.loop.hold_command(s))
            return
        self.loop.config = reach.config
        self.loop.safety.reset()  # a reach starts its own watch of the stream (e.g. after a simulator's reset)
        self.reach = reach
        self.run_ = TrialRun(self.loop, reach.controller, reach.target, t_wake - lateness)  # t0 = this deadline
        if self.pause_gc:
            gc.disable()  # no collection pause inside a reach (re-enabled at its end)
        self._go(ArmState.REACHING, "reach")
        if self.on_reach_start is not None:
            self.on_reach_start(reach)
        self._reaching(s, t_wake, lateness)

    def _reaching(self, s: JointState, t_wake: float, lateness: float) -> None:
        run, reach = self.run_, self.reach
        if reach.cancel.is_set():
            run.interrupt("cancelled")
        elif self.loop.stop_event.is_set() or self.latch.active:
            run.interrupt("stopped")
        else:
            command = run.step(s, t_wake, lateness)
            if command is not None:
                self._write(command)  # a failing write ends the run: _update -> _fault -> run.fail
                run.record()
        if not run.done:
            if run.settling and self.state is ArmState.REACHING:
                self._go(ArmState.SETTLING, "first_entry")
            return
        self._write_end(run, s)  # the end command on this tick, with this tick's state
        self._end_reach(run, s, t_wake)

    def _write_end(self, run: TrialRun, s: JointState | None) -> None:
        """Write what a finished run decided (:meth:`ControlLoop.end_command`): a hold that
        cannot be written is an event of the run; a safe stop that cannot is tried again by
        the faulted ticks."""
        command = self.loop.end_command(run, s)
        if command is None:
            return
        try:
            self._write(command)
        except (BackendError, SafetyTrip, ValueError) as exc:
            if run.end == "hold":
                run.events.append({"tick": run.k, "reason": "hold_failed", "message": str(exc)})

    def _end_reach(self, run: TrialRun, s: JointState | None, t_wake: float) -> None:
        reach = self.reach
        self.run_, self.reach = None, None
        if self.pause_gc:
            gc.enable()
        if self.latch.active:
            self._go(ArmState.FAULTED, run.reason)
        elif run.reason == "cancelled":
            self._dq_filtered[:] = s.dq_rad_s if s is not None else 0.0
            self._brake_until_s = t_wake + self.brake_timeout_s
            self._go(ArmState.STOPPING, "cancelled")
        else:
            self._go(ArmState.HOLDING, run.reason)
        if self.on_reach_end is not None:
            self.on_reach_end(reach, run)

    def _stopping(self, s: JointState, t_wake: float) -> None:
        """Brake after a cancel: hold the pose of the cancel until the arm is still."""
        if not self._engaged_or_fault(s, t_wake):
            return
        self._write(self.loop.hold_command(s))
        a = 1.0 - math.exp(-self.loop.config.dt_s / 0.05)  # 50 ms filter, as the settle detector's
        self._dq_filtered += a * (s.dq_rad_s - self._dq_filtered)
        if np.all(np.abs(self._dq_filtered) < self.brake_speed_rad_s) or t_wake >= self._brake_until_s:
            self._go(ArmState.HOLDING, "braked")

    def _faulted(self, s: JointState | None) -> None:
        if not self.latch.active:  # an operator reset
            self.loop.stop_event.clear()
            if not self.blend or self.weight >= 1.0:
                self._go(ArmState.HOLDING, "reset")
            elif self.weight > 0.0 and self.engage_wanted:
                self._go(ArmState.ENGAGING, "reset")
            else:
                self._go(ArmState.RELEASING if self.weight > 0.0 else ArmState.RELEASED, "reset")
            return
        if self.blend and self.weight <= 0.0:
            self._go(ArmState.RELEASED, "weight_zero")  # e.g. the robot restarted: nothing to hold
            return
        if self._release_wanted or self._shutdown:
            self._go(ArmState.RELEASING, "release")
            self._ramp(s, -1)
            return
        alive = self._link_alive()
        if alive and not self._link_was_alive and s is not None and np.all(np.isfinite(s.q_rad)):
            self.loop.capture_hold(s.q_rad)  # the robot talks again: hold where the arm is now
        self._link_was_alive = alive
        if alive:  # a silent robot gets nothing
            self._write(self._fault_hold_command())

    def _fault(self, exc: BaseException | None, s: JointState | None, t_wake: float) -> None:
        """A trip, an error or a stop in an engaged state: latch (when ``exc``), end a
        running reach, safe stop at ``s`` (the latest state when None), go faulted."""
        if self.run_ is not None:
            run = self.run_
            if exc is None:
                run.interrupt("stopped")
            else:
                run.fail(exc, s)
            self._write_end(run, run.state if s is None else s)
            self._end_reach(run, s, t_wake)
            return
        if exc is not None:
            self.latch.latch_from(exc, t_wake, state=self.state.value)
        elif not self.latch.active:
            self.latch.latch("stopped", {"while": self.state.value}, t_wake)
        stop_at = s if s is not None else self.latest
        if stop_at is not None and self.state is not ArmState.RELEASED:
            self.loop.capture_hold(stop_at.q_rad)
        self._link_was_alive = True
        if self.state is ArmState.RELEASED:
            return  # nothing was commanded: nothing to stop
        if self.blend and self.weight <= 0.0:
            self._go(ArmState.RELEASED, self.latch.reason or "fault")  # nothing was commanded yet
            return
        self._go(ArmState.FAULTED, self.latch.reason or "fault")
        if stop_at is not None and self._link_alive():
            try:
                self._write(self.loop.safe_stop_command(stop_at))
            except (BackendError, SafetyTrip, ValueError):
                pass  # e.g. the link is gone: the next faulted tick tries the hold again

    # ------------------------------------------------------------ helpers
    def _fault_hold_command(self):
        """The loop's fault hold of the captured pose (the latest measured pose when none was)."""
        return self.loop.fault_hold_command(self.latest.q_rad if self.latest is not None else None)

    def _link_alive(self) -> bool:
        """The robot is talking: its latest sample is younger than the stale-state limit
        (a backend's own ``state_age_s``, else the sample's receive time; simulators: always)."""
        limit_s = self.loop.safety.stale.max_age_s
        if self.streaming and not self.backend.state_age_s() <= limit_s:
            return False
        s = self.latest
        if s is None:
            return False
        received_s = self.loop.received_s(s)
        return not math.isfinite(received_s) or self.loop.clock.now() - received_s <= limit_s
