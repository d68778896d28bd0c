"""The path a controller will take: its rollout in the kinematic model (admission, issue 12).

The same controller manager (:func:`policy_runtime.driver.run_reach`), controller and loop
configuration as the reach, on a :class:`~sim_backend.kinematic.KinematicBackend` (the commanded joint speed
tracked exactly) with a simulated clock, so the measured configuration of every tick is
the plan. A foreign plant strays from it by its tracking error: admission keeps a margin.
The rollout's own safety pipeline has no proximity guard (the caller checks the path).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from arm import ArmModel
from policy_runtime.controllers import Controller, ReachTarget
from policy_runtime.driver import run_reach
from policy_runtime.loop import ControlLoop, LoopConfig, SimulatedClock
from power import PowerModel
from safety.pipeline import FaultLatch, SafetyPipeline
from sim_backend.kinematic import KinematicBackend


@dataclasses.dataclass(frozen=True)
class PlannedPath:
    """Attributes:
        q_rad: measured configuration of every tick, the start first [rad], (N + 1, 7).
        dt_s: tick period [s].
        status, reason: the rollout's outcome (``succeeded`` when it arrived and settled).
        tau_nm: the torque of every tick (RNEA of the realised motion) [N m], (N, 7).
    """

    q_rad: np.ndarray
    dt_s: float
    status: str
    reason: str
    tau_nm: np.ndarray | None = None


def planned_path(arm: ArmModel, power: PowerModel, controller: Controller, target: ReachTarget,
                 config: LoopConfig, q_start_rad: np.ndarray) -> PlannedPath:
    """Roll ``controller`` out from rest at ``q_start_rad`` [rad] to ``target`` under ``config``."""
    backend = KinematicBackend(arm)
    backend.reset(np.clip(np.asarray(q_start_rad, float), arm.q_min_rad, arm.q_max_rad))
    qs = [backend.read_state().q_rad.copy()]
    taus: list[np.ndarray] = []

    def sink(rec) -> None:
        qs.append(np.array(rec.q_rad, dtype=float))
        taus.append(np.array(rec.tau_nm, dtype=float))

    loop = ControlLoop(backend, arm, SafetyPipeline.for_arm(arm, proximity=False, health=False), FaultLatch(), power,
                       config, SimulatedClock(), sink=sink)
    out = run_reach(loop, controller, target)  # the service's manager: engage, then the reach
    qs.append(backend.read_state().q_rad.copy())  # the state after the last command
    return PlannedPath(np.array(qs), config.dt_s, out.status, out.reason,
                       np.array(taus) if taus else np.zeros((0, len(arm.joint_names))))
