"""The robot link's errors. Every one is a ``hw_interface.BackendError``: the controller
manager catches it and latches ``backend_error``."""

from __future__ import annotations

import math

import numpy as np

from hw_interface import BackendError


class RobotLinkError(BackendError):
    """Base class of the robot backend's errors."""


class LinkUnavailableError(RobotLinkError):
    """The Zenoh session cannot be opened.

    Attributes:
        endpoints: the connect endpoints tried; cause: zenoh's error text.
    """

    def __init__(self, endpoints: tuple[str, ...], cause: str) -> None:
        self.endpoints, self.cause = endpoints, cause
        super().__init__(f"robot link unavailable (connect {list(endpoints)}): {cause}")


class NoStateError(RobotLinkError):
    """No (fresh) LowState has been received.

    Attributes:
        waited_s: how long was waited [s] (0 for a non-blocking read).
        received: valid samples received so far; malformed: malformed payloads so far.
        age_s: age of the latest sample [s], nan when none was ever received.
    """

    def __init__(self, waited_s: float, received: int, malformed: int, age_s: float = float("nan")) -> None:
        self.waited_s, self.received, self.malformed, self.age_s = waited_s, received, malformed, age_s
        what = "no lowstate ever received" if math.isnan(age_s) else f"latest lowstate is {age_s * 1e3:.1f} ms old"
        super().__init__(f"{what} (waited {waited_s:.3f} s; {received} valid, {malformed} malformed payloads)")


class StaleStateError(RobotLinkError):
    """The latest state is older than a limit where a live one is required (a ramp).

    Attributes:
        age_s: age of the latest sample [s]; limit_s: the limit it exceeds [s].
    """

    def __init__(self, age_s: float, limit_s: float) -> None:
        self.age_s, self.limit_s = age_s, limit_s
        super().__init__(f"latest lowstate is {age_s * 1e3:.1f} ms old (limit {limit_s * 1e3:.1f} ms)")


class RobotCommandError(RobotLinkError, ValueError):
    """A command (or a reset configuration) is malformed; nothing was published.

    Attributes:
        field: offending attribute; problem: ``missing``, ``shape``, ``non_finite`` or
        ``negative``; index, value: first offending joint and its value (or None).
    """

    def __init__(self, field: str, problem: str, index: int | None = None, value: object = None) -> None:
        self.field, self.problem, self.index, self.value = field, problem, index, value
        where = f" at joint {index} (= {value!r})" if index is not None else (f" ({value!r})" if value is not None else "")
        super().__init__(f"invalid {field}: {problem}{where}")


class ArmSdkNotEngagedError(RobotLinkError):
    """``write_command`` on ``rt/arm_sdk`` while the blend weight is below 1 (before
    ``ZenohRobotBackend.ramp_in`` or after ``ZenohRobotBackend.ramp_out``).

    Attributes:
        weight: the current blend weight [1].
    """

    def __init__(self, weight: float) -> None:
        self.weight = weight
        super().__init__(f"arm_sdk blend weight is {weight:.3f}, not 1: call ramp_in() before write_command()")


class ResetRefusedError(RobotLinkError):
    """``reset(q)`` on the robot, whose measured q is not within the tolerance of q.

    Attributes:
        requested_rad, measured_rad: (7,) joint positions [rad].
        joint: index of the joint with the largest gap; error_rad: that gap [rad];
        tolerance_rad: the accepted gap [rad].
    """

    def __init__(self, requested_rad: np.ndarray, measured_rad: np.ndarray, joint: int, error_rad: float,
                 tolerance_rad: float) -> None:
        self.requested_rad, self.measured_rad = requested_rad, measured_rad
        self.joint, self.error_rad, self.tolerance_rad = joint, error_rad, tolerance_rad
        super().__init__(f"cannot teleport the robot: joint {joint} is {error_rad:.4f} rad from the requested "
                         f"reset pose (tolerance {tolerance_rad:.4f} rad); move it there first")


class RobotLinkClosedError(RobotLinkError):
    """A call after ``ZenohRobotBackend.close``.

    Attributes:
        operation: the refused method.
    """

    def __init__(self, operation: str) -> None:
        self.operation = operation
        super().__init__(f"robot backend is closed: {operation} refused")
