"""Safety trips: one exception type per failure, each carrying the values that caused it.

Guards *return* a trip (or ``None``); :class:`safety.SafetyPipeline` raises it; the
control loop latches it in a :class:`safety.FaultLatch` and sends the safe-stop command.
Every trip has a short snake_case ``reason`` and a JSON-ready :meth:`SafetyTrip.to_dict`.
"""

from __future__ import annotations

from typing import ClassVar


class SafetyTrip(Exception):
    """Base of every safety trip.

    Attributes:
        reason: short snake_case name of the failure (class constant).
    """

    reason: ClassVar[str] = "safety_trip"

    def details(self) -> dict:
        """The trip's values (joint, value, limit, ...) as plain Python scalars."""
        return {}

    def to_dict(self) -> dict:
        """``{"reason": ..., "message": ..., **details}``, JSON-serialisable."""
        return {"reason": self.reason, "message": str(self), **self.details()}


class JointTrip(SafetyTrip):
    """A trip about one joint's value against a limit.

    Attributes:
        joint_index: index in ``arm.JOINT_NAMES`` order.
        joint: joint name.
        value: offending value (unit in the subclass).
        limit: the limit it crossed (same unit).
    """

    unit: ClassVar[str] = ""
    quantity: ClassVar[str] = "value"

    def __init__(self, joint_index: int, joint: str, value: float, limit: float) -> None:
        self.joint_index, self.joint, self.value, self.limit = int(joint_index), str(joint), float(value), float(limit)
        super().__init__(f"{self.reason}: {joint} {self.quantity} {self.value:.4f} {self.unit} "
                         f"beyond limit {self.limit:.4f} {self.unit}")

    def details(self) -> dict:
        return {"joint_index": self.joint_index, "joint": self.joint, "value": self.value,
                "limit": self.limit, "unit": self.unit}


class JointLimitTrip(JointTrip):
    """A joint position left its range widened by the watchdog margin; ``value`` and
    ``limit`` (the widened bound that was crossed) in [rad]."""

    reason = "joint_limit"
    unit = "rad"
    quantity = "position"


class JointVelocityTrip(JointTrip):
    """|dq| of a joint exceeded the velocity trip limit; ``value`` (signed) and ``limit``
    (positive) in [rad/s]."""

    reason = "joint_velocity"
    unit = "rad/s"
    quantity = "velocity"


class TorqueLimitTrip(JointTrip):
    """The predicted PD torque exceeds the limit and the command cannot be shaped into
    it (kp and kd ~ 0 on that joint, so tau_ff sets the torque); ``value`` is tau_ff [N m]."""

    reason = "torque_limit"
    unit = "N m"
    quantity = "predicted torque"


class NegativeGainTrip(SafetyTrip):
    """A PD gain is negative (destabilising).

    Attributes:
        joint_index, joint: the joint.
        gain: ``"kp_nm_per_rad"`` or ``"kd_nm_s_per_rad"``.
        value: the gain [N m/rad or N m s/rad].
    """

    reason = "negative_gain"

    def __init__(self, joint_index: int, joint: str, gain: str, value: float) -> None:
        self.joint_index, self.joint, self.gain, self.value = int(joint_index), str(joint), gain, float(value)
        self.limit = 0.0
        super().__init__(f"{self.reason}: {joint} {gain} = {self.value!r} < 0")

    def details(self) -> dict:
        return {"joint_index": self.joint_index, "joint": self.joint, "gain": self.gain,
                "value": self.value, "limit": self.limit}


class StaleStateTrip(SafetyTrip):
    """No new state sample (sequence number unchanged) for longer than ``limit_s``.

    Attributes:
        age_s: age of the latest sample [s]: time since it was received when the backend
            reports that, else loop time since the tick that first saw it.
        limit_s: the watchdog's maximum age [s].
        seq: the sequence number seen last.
        stamp_s: backend stamp of that sample [s].
        trigger: what ran the check that tripped: ``"tick"`` (a loop tick's state check)
            or ``"deadline"`` (the loop woke at the moment the sample turned stale).
    """

    reason = "stale_state"

    def __init__(self, age_s: float, limit_s: float, seq: int, stamp_s: float, trigger: str = "tick") -> None:
        self.age_s, self.limit_s, self.seq, self.stamp_s = float(age_s), float(limit_s), int(seq), float(stamp_s)
        self.trigger = trigger
        super().__init__(f"{self.reason}: no new sample for {self.age_s * 1e3:.1f} ms "
                         f"(limit {self.limit_s * 1e3:.1f} ms, last seq {self.seq})")

    def details(self) -> dict:
        return {"age_s": self.age_s, "limit_s": self.limit_s, "seq": self.seq, "stamp_s": self.stamp_s,
                "trigger": self.trigger}


class NonFiniteTrip(SafetyTrip):
    """An observation, action, state or command array holds nan/inf.

    Attributes:
        array: name of the array (e.g. ``"q_rad"``, ``"action"``, ``"kp_nm_per_rad"``).
        index: first offending flat index.
        value: the offending value (nan, inf or -inf).
    """

    reason = "non_finite"

    def __init__(self, array: str, index: int, value: float) -> None:
        self.array, self.index, self.value = str(array), int(index), float(value)
        super().__init__(f"{self.reason}: {array}[{self.index}] = {self.value!r}")

    def details(self) -> dict:
        # nan/inf are not valid JSON numbers: report them as strings
        return {"array": self.array, "index": self.index, "value": repr(self.value)}


class MalformedArrayTrip(SafetyTrip):
    """An array handed to the safety layer has the wrong shape or is not numeric.

    Attributes:
        array: name of the array.
        shape: shape received (``None`` when not numeric).
        expected: expected shape (``None``: any shape, but numeric).
    """

    reason = "malformed_array"

    def __init__(self, array: str, shape: tuple | None, expected: tuple | None) -> None:
        self.array, self.shape = str(array), shape
        self.expected = None if expected is None else tuple(expected)
        got = "is not numeric" if shape is None else f"has shape {shape}"
        want = "a numeric array" if expected is None else f"shape {self.expected}"
        super().__init__(f"{self.reason}: {array} {got}, expected {want}")

    def details(self) -> dict:
        return {"array": self.array, "shape": None if self.shape is None else list(self.shape),
                "expected": None if self.expected is None else list(self.expected)}


class SafetyConfigError(ValueError):
    """A safety component was configured with an invalid parameter (not a trip).

    Attributes:
        parameter: parameter name.
        value: the value given.
    """

    def __init__(self, parameter: str, value: object, requirement: str) -> None:
        self.parameter, self.value = parameter, value
        super().__init__(f"{parameter} = {value!r}: {requirement}")
