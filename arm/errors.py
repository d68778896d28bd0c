"""Exception types of the arm package; each carries the values that caused it."""

from __future__ import annotations


class ArmModelError(Exception):
    """A model file cannot be loaded or does not describe the G1 left arm."""


class NotWithinConfigurationLimits(ArmModelError):
    """A joint value lies outside its limits.

    Attributes:
        joint: joint name.
        value: offending value [rad].
        lower: lower limit [rad].
        upper: upper limit [rad].
    """

    def __init__(self, joint: str, value: float, lower: float, upper: float) -> None:
        self.joint, self.value, self.lower, self.upper = joint, value, lower, upper
        super().__init__(f"{joint} = {value:.4f} rad not within [{lower:.4f}, {upper:.4f}] rad")


class IKInputError(ValueError):
    """An IK target is malformed (non-finite, wrong shape, not a rotation)."""
