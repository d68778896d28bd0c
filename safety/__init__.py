"""Safety layer run every control tick on every backend (kinematic, MuJoCo, robot).

Works on plain numpy arrays in ``arm.JOINT_NAMES`` order; depends only on ``arm`` and
numpy (import direction: arm/power < safety, sim_backend < policy_runtime).

- ``safety.events``: the :class:`SafetyTrip` hierarchy (one type per failure, ``reason``
  and ``to_dict()``);
- ``safety.guards``: :class:`FiniteGuard`, :class:`JointLimitWatchdog`,
  :class:`JointVelocityWatchdog`, :class:`StaleStateWatchdog`;
- ``safety.clamp``: :class:`TorqueClamp` (target shaping), :class:`PdCommand`,
  :func:`safe_stop_command`;
- ``safety.pipeline``: :class:`SafetyPipeline` (fixed order) and :class:`FaultLatch`.
"""

from safety.clamp import (
    SAFE_STOP_KD_NM_S_PER_RAD,
    SAFE_STOP_KP_NM_PER_RAD,
    MIN_SHAPING_GAIN,
    ClampResult,
    PdCommand,
    TorqueClamp,
    predicted_pd_torque_nm,
    safe_stop_command,
    shape_pd_target,
)
from safety.events import (
    JointLimitTrip,
    JointTrip,
    JointVelocityTrip,
    MalformedArrayTrip,
    NegativeGainTrip,
    NonFiniteTrip,
    SafetyConfigError,
    SafetyTrip,
    StaleStateTrip,
    TorqueLimitTrip,
)
from safety.guards import (
    JOINT_LIMIT_MARGIN_RAD,
    JOINT_VELOCITY_LIMIT_RAD_S,
    STALE_STATE_MAX_AGE_S,
    FiniteGuard,
    JointLimitWatchdog,
    JointVelocityWatchdog,
    StaleStateWatchdog,
)
from safety.pipeline import FaultLatch, LatchedFault, SafetyPipeline, ShapedCommand

__all__ = [
    "SAFE_STOP_KD_NM_S_PER_RAD", "SAFE_STOP_KP_NM_PER_RAD", "MIN_SHAPING_GAIN", "ClampResult", "PdCommand", "TorqueClamp",
    "predicted_pd_torque_nm", "safe_stop_command", "shape_pd_target",
    "JointLimitTrip", "JointTrip", "JointVelocityTrip", "MalformedArrayTrip", "NegativeGainTrip", "NonFiniteTrip",
    "SafetyConfigError", "SafetyTrip", "StaleStateTrip", "TorqueLimitTrip",
    "JOINT_LIMIT_MARGIN_RAD", "JOINT_VELOCITY_LIMIT_RAD_S", "STALE_STATE_MAX_AGE_S", "FiniteGuard",
    "JointLimitWatchdog", "JointVelocityWatchdog", "StaleStateWatchdog",
    "FaultLatch", "LatchedFault", "SafetyPipeline", "ShapedCommand",
]
