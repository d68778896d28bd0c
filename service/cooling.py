"""Cool-down: a hot joint is moved to where it can cool instead of being held where it heats.

A joint at its warning level refuses new reaches (``safety.health``, 409 ``motor_hot``), but
the arm keeps holding the last goal: a raised arm with a payload keeps heating the shoulder
through the warning level to the stop level (measured: ``benchmarks/thermal_reaches.py``
with the foreign plant, 87 -> 100 degC in 50 refused attempts while held at the last goal).
This supervisor, on its own thread, watches the health guard's refusal; when a joint is hot
and the present load would keep it above the level where the refusal clears
(``cooled_in_s`` is None), the arm is idle and nothing waits, it submits one reach to the
cool-down pose (``cool_down_q_rad``) through the normal admission (IK, workspace,
collisions, planned path), recorded as a trial whose request carries ``purpose:
cool_down``. Only the ``motor_hot`` refusal is waived for it; every other refusal and every
guard stays. Then the arm holds there until the refusal clears.
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from arm.kinematics import matrix_to_quat_wxyz
from safety.admission import AdmissionError
from service.errors import ServiceError
from service.requests import ReachRequest

log = logging.getLogger("g1reach.cooling")

#: How often the supervisor looks at the health guard [s] (the thermal time constant is
#: minutes, ``power.thermal``; a second costs < 0.1 K at the warning level).
CHECK_PERIOD_S = 1.0
#: The arm counts as at the cool-down pose when its hand is this close to the pose's hand
#: [m] (the settle tolerance's order: then moving again would not cool it any more).
AT_POSE_M = 0.02
#: The cool-down reach's controller: min-jerk, the deterministic planner (its path is what
#: the admission checks; the policy's is too, but it was not trained for a hot arm).
CONTROLLER = "minjerk"


class CoolDown:
    """The supervisor thread. ``trials``: the :class:`service.trials.TrialManager`."""

    def __init__(self, trials, q_cool_rad, period_s: float = CHECK_PERIOD_S) -> None:
        self.trials = trials
        self.q_cool_rad = np.asarray(q_cool_rad, float)
        arm = trials.arm
        if self.q_cool_rad.shape != (len(arm.joint_names),) or not np.all(np.isfinite(self.q_cool_rad)):
            raise ValueError(f"cool_down_q_rad must be {len(arm.joint_names)} finite angles [rad]")
        if np.any(self.q_cool_rad < arm.q_min_rad) or np.any(self.q_cool_rad > arm.q_max_rad):
            raise ValueError(f"cool_down_q_rad {self.q_cool_rad.tolist()} is outside the joint limits")
        self.p_cool_m, R = arm.fk(self.q_cool_rad)
        self.quat_cool_wxyz = matrix_to_quat_wxyz(R)
        self.period_s = period_s
        self.started = 0  # cool-down reaches submitted [-]
        self.failed = 0  # cool-down reaches the admission refused [-]
        self.last: dict | None = None  # the latest cool-down decision (for /state)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="g1reach-cooling", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self.check()
            except Exception as exc:  # noqa: BLE001 - the supervisor must outlive one bad check
                log.error("cool_down_error", extra={"error": repr(exc)})

    def request(self) -> ReachRequest:
        """The cool-down reach: the pose's hand, min-jerk, the service's default tolerances."""
        return ReachRequest(position_m=[float(v) for v in self.p_cool_m],
                            orientation_wxyz=[float(v) for v in self.quat_cool_wxyz], controller=CONTROLLER,
                            purpose="cool_down")

    def needed(self) -> dict | None:
        """The motor_hot refusal that asks for a cool-down now, or None: a joint is hot, the
        present load keeps it hot, the arm is engaged and idle with nothing queued, and
        its hand is not at the cool-down pose already."""
        t = self.trials
        why = t.health_refusal()
        if why is None or why["error"] != "motor_hot" or why.get("cooled_in_s") is not None:
            return None
        if t.latch.active or not t.engage_wanted or t.running is not None or not t.queue.empty():
            return None
        if t.controller.state.value != "holding":
            return None
        latest = t.controller.latest
        if latest is None:
            return None
        p_m, _ = t.arm.fk(latest.q_rad)
        if float(np.linalg.norm(p_m - self.p_cool_m)) < AT_POSE_M:
            return None
        return why

    def check(self) -> dict | None:
        """One look: submit the cool-down reach when :meth:`needed`; returns the trial's body."""
        why = self.needed()
        if why is None:
            return None
        try:
            body, _ = self.trials.submit(self.request())
        except (ServiceError, AdmissionError) as exc:
            self.failed += 1
            self.last = {"status": "refused", "error": exc.error, "message": exc.message, "hot": why}
            log.error("cool_down_refused", extra={"error": exc.error, "values": exc.values, "hot_joint": why["joint"]})
            return None
        self.started += 1
        self.last = {"status": "submitted", "trial_id": body.get("trial_id"), "hot": why}
        log.warning("cool_down_started", extra={"trial_id": body.get("trial_id"), "joint": why["joint"],
                                                 "temperature_c": why["temperature_c"], "limit_c": why["limit_c"],
                                                 "q_cool_rad": self.q_cool_rad.tolist()})
        return body
