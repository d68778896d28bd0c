"""The declared interfaces at the bottom of the import graph: the joint state and command
(:mod:`hw_interface.types`), the backend error family (:mod:`hw_interface.errors`), and
what a backend is and can do (:mod:`hw_interface.protocols`: :class:`Backend` and the
capability protocols :class:`StreamingBackend`, :class:`BlendBackend`,
:class:`BatteryBackend`, :class:`LinkStatsBackend`, :class:`SimulatedPlant`).

numpy and the standard library only; every other package may import it.
"""

from hw_interface.errors import BackendClosedError, BackendError, ControlPeriodError, InvalidCommandError
from hw_interface.protocols import (
    Backend,
    BatteryBackend,
    BlendBackend,
    LinkStatsBackend,
    SimulatedPlant,
    StreamingBackend,
)
from hw_interface.types import (
    COMMAND_FIELDS,
    CONTROL_PERIOD_S,
    N_JOINTS,
    JointCommand,
    JointState,
    command_arrays,
    joint_array,
    within_range,
)

__all__ = [
    "Backend", "BackendClosedError", "BackendError", "BatteryBackend", "BlendBackend", "COMMAND_FIELDS",
    "CONTROL_PERIOD_S", "ControlPeriodError", "InvalidCommandError", "JointCommand", "JointState",
    "LinkStatsBackend", "N_JOINTS", "SimulatedPlant", "StreamingBackend", "command_arrays", "joint_array",
    "within_range",
]
