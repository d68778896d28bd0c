"""The service's tick owner, driven from the caller's thread: evaluation, robustness,
campaigns, admission rollouts and tests run the very :class:`ControllerManager` the
service runs, not a second loop.

:class:`SimulatedSession` is one session of the arm as the service would live it: a
manager that starts released, engages at its first tick (holding the pose it finds),
starts a reach at the next holding tick, brakes, holds, faults and resets exactly as on
the service's control thread. The caller ticks it; with a
:class:`~policy_runtime.loop.SimulatedClock` and a lock-step simulator the time jumps to
each deadline (as fast as possible), with a real clock each tick waits for its deadline
(the robot link's tests).

:func:`run_reach` is one session's first reach: the backend's state as it stands, one
engage tick, the reach; what ``ControlLoop.run_trial`` was.
"""

from __future__ import annotations

import threading

from hw_interface import BackendError, JointState
from policy_runtime.controllers import Controller, ReachTarget
from policy_runtime.loop import ControlLoop, LoopConfig
from policy_runtime.manager import ArmState, ControllerManager, Reach
from policy_runtime.trial import TrialOutcome, TrialRun

#: Longest engagement [ticks]: a simulator engages at its first tick; a blend backend ramps
#: in over ``RAMP_S`` (100 ticks at 100 Hz) plus a few ticks for the first state.
ENGAGE_MAX_TICKS = 300


class SessionError(BackendError):
    """The session cannot do what was asked (a latched fault, no engagement). Attributes:
    state (the manager's state), reason (the latched fault's reason, or None)."""

    def __init__(self, message: str, state: str, reason: str | None) -> None:
        self.state, self.reason = state, reason
        super().__init__(f"{message} (state {state}, fault {reason})")


class SimulatedSession:
    """A :class:`ControllerManager` around ``loop``, ticked by the caller (see the module
    docstring). ``engage``: engage at the first tick (the service's ``auto_engage``)."""

    def __init__(self, loop: ControlLoop, engage: bool = True, **manager_options) -> None:
        self.loop = loop
        self._pending: Reach | None = None
        self._ended: tuple[Reach, TrialRun] | None = None
        self.manager = ControllerManager(loop, self._next_reach, on_reach_end=self._on_reach_end, engage=engage,
                                         **manager_options)
        self._deadline_s = loop.clock.now()

    # --------------------------------------------------------------- the manager's callbacks
    def _next_reach(self) -> Reach | None:
        reach, self._pending = self._pending, None
        return reach

    def _on_reach_end(self, reach: Reach, run: TrialRun) -> None:
        self._ended = (reach, run)

    # --------------------------------------------------------------- ticks
    @property
    def state(self) -> ArmState:
        return self.manager.state

    def tick(self) -> JointState | None:
        """One tick at the next deadline (a reach keeps its own absolute schedule, as on the
        service's thread); returns the state the tick read (None when it read none)."""
        m = self.manager
        if m.run_ is not None:
            self._deadline_s = m.run_.deadline_s
        elif self._deadline_s < self.loop.clock.now() - self.loop.config.dt_s:
            self._deadline_s = self.loop.clock.now()  # the caller paused: no burst of late ticks
        m.tick(self._deadline_s)
        self._deadline_s += self.loop.config.dt_s
        return m.latest

    def engage(self) -> None:
        """Tick until the arm is held (the first tick on a simulator). Raises
        :class:`SessionError` when a fault is latched or the engagement does not come."""
        for _ in range(ENGAGE_MAX_TICKS):
            if self.manager.state is ArmState.HOLDING:
                return
            if self.loop.latch.active and self.manager.state in (ArmState.RELEASED, ArmState.FAULTED):
                raise SessionError("cannot engage with a fault latched; reset first", self.manager.state.value,
                                   self.loop.latch.reason)
            self.tick()
        raise SessionError(f"not engaged after {ENGAGE_MAX_TICKS} ticks", self.manager.state.value,
                           self.loop.latch.reason)

    def reach(self, controller: Controller, target: ReachTarget, config: LoopConfig | None = None,
              cancel: threading.Event | None = None, trial_id: str = "reach", on_start=None) -> TrialOutcome:
        """Engage if needed, hand the manager one reach and tick until it ends (its end
        command written); returns its outcome. The arm then holds (or is faulted).
        ``on_start()``: called at the reach's first tick (e.g. to start a fault injector)."""
        self.manager.on_reach_start = (lambda _reach: on_start()) if on_start is not None else None
        if self.loop.latch.active:
            raise SessionError("fault latched; reset before a new trial", self.manager.state.value,
                               self.loop.latch.reason)
        try:
            self.engage()
        except SessionError:
            if not self.loop.latch.active:
                raise
            return self.unstarted(controller, target)  # the engage tick tripped (e.g. a pose inside the margin)
        self._ended = None
        self._pending = Reach(trial_id, controller, target, config or self.loop.config, cancel or threading.Event())
        ticks_left = 10 * (self._pending.config.max_ticks + self._pending.config.settle.timeout_ticks) + 10
        while self._ended is None:
            if ticks_left <= 0:
                raise SessionError("the reach did not end", self.manager.state.value, self.loop.latch.reason)
            self.tick()
            ticks_left -= 1
            if self._pending is not None and self.loop.latch.active:  # tripped before the reach's first tick
                self._pending = None
                return self.unstarted(controller, target)
        return self._ended[1].outcome()

    def unstarted(self, controller: Controller, target: ReachTarget) -> TrialOutcome:
        """The outcome of a reach that a fault stopped before its first tick (the latch is
        active): aborted with the fault's reason, no tick (what the service records for a
        reach a fault aborts in the queue; a campaign's for a hold that tripped before it)."""
        run = TrialRun(self.loop, controller, target, self.loop.clock.now())
        fault = self.loop.latch.fault
        run.interrupt(fault.reason)  # aborted at tick 0, nothing observed (the fault is latched already)
        run.events[-1] = {"tick": 0, **fault.details, "reason": fault.reason}
        return run.outcome()

    def hold(self, ticks: int):
        """Tick ``ticks`` times while holding (no reach); yields each tick's state. Stops
        early when a tick faults (the latch says why)."""
        for _ in range(int(ticks)):
            if self.manager.state is not ArmState.HOLDING:
                return
            s = self.tick()
            if self.loop.latch.active:
                return
            yield s


def run_reach(loop: ControlLoop, controller: Controller, target: ReachTarget,
              cancel: threading.Event | None = None, on_start=None) -> TrialOutcome:
    """One session's first reach on ``loop`` (see the module docstring)."""
    return SimulatedSession(loop).reach(controller, target, cancel=cancel, on_start=on_start)
