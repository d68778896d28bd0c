"""The backend interface the control loop needs, declared as a Protocol.

Backends (kinematic, MuJoCo, the Zenoh robot link) implement it structurally, without
importing the loop. The plain data types :class:`JointState`, :class:`JointCommand` and
the :class:`BackendError` family live in ``sim_backend.types`` (a layer below this one)
and are re-exported here, so ``from policy_runtime.backend import JointState`` keeps
working. Arrays are in the paper's joint order (``arm.JOINT_NAMES``).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from sim_backend.types import (
    BackendClosedError,
    BackendError,
    ControlPeriodError,
    InvalidCommandError,
    JointCommand,
    JointState,
)

__all__ = [
    "Backend", "BackendClosedError", "BackendError", "ControlPeriodError", "InvalidCommandError",
    "JointCommand", "JointState",
]


@runtime_checkable
class Backend(Protocol):
    """What the 100 Hz loop needs from a robot or a simulator.

    Simulated backends advance their physics by one control period ``dt_s`` inside
    ``write_command`` (lock-step); the robot link returns at once and the robot moves
    on its own clock. ``read_state`` never blocks: it returns the latest sample.
    ``write_command`` accepts a :class:`JointCommand` or any object with its five array
    attributes (e.g. ``safety.PdCommand``).
    """

    name: str
    dt_s: float

    def read_state(self) -> JointState: ...

    def write_command(self, command: JointCommand) -> None: ...

    def reset(self, q_rad: np.ndarray) -> None: ...

    def close(self) -> None: ...
