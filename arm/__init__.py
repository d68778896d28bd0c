"""The Unitree G1 left-arm model: one MJCF file, kinematics, dynamics and IK.

Bottom of the import graph: depends on numpy and Pinocchio only.
"""

from arm.errors import ArmModelError, IKInputError, NotWithinConfigurationLimits
from arm.model import (
    DQ_MAX_RAD_S,
    EE_FRAME,
    JOINT_NAMES,
    ArmModel,
    embedded_model_path,
    load_arm_model,
    load_vendor_model,
)

__all__ = [
    "ArmModel",
    "ArmModelError",
    "DQ_MAX_RAD_S",
    "EE_FRAME",
    "IKInputError",
    "JOINT_NAMES",
    "NotWithinConfigurationLimits",
    "embedded_model_path",
    "load_arm_model",
    "load_vendor_model",
]
