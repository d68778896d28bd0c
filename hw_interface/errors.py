"""The backend error family: what a backend raises and the control loop catches.

Every backend error is a :class:`BackendError`; the controller manager latches any of them
as ``backend_error``. The robot link's own errors (``robot_link.errors``) and the MuJoCo
model's (``sim_backend.mujoco_model.MujocoModelError``) derive from it.
"""

from __future__ import annotations


class BackendError(RuntimeError):
    """A backend cannot serve a request (not connected, closed, bad command)."""


class BackendClosedError(BackendError):
    """A call on a backend after :meth:`close`.

    Attributes:
        backend: the backend's ``name``.
        operation: the refused method (``read_state``, ``write_command``, ``reset``).
    """

    def __init__(self, backend: str, operation: str) -> None:
        self.backend, self.operation = backend, operation
        super().__init__(f"{backend} backend is closed: {operation} refused")


class InvalidCommandError(BackendError):
    """A command (or reset configuration) is malformed; the backend did not step.

    Attributes:
        field: offending attribute, e.g. ``"kp_nm_per_rad"`` or ``"q_rad"`` for reset.
        problem: ``"missing"``, ``"shape"``, ``"non_finite"`` or ``"out_of_range"``.
        shape: shape received (``None`` when missing).
        index: first offending joint index, when one applies, else ``None``.
        value: offending value at ``index``, else ``None``.
    """

    def __init__(self, field: str, problem: str, shape: tuple | None = None,
                 index: int | None = None, value: float | None = None, detail: str = "") -> None:
        self.field, self.problem, self.shape, self.index, self.value = field, problem, shape, index, value
        where = f" at joint {index} (= {value!r})" if index is not None else ""
        got = f" {shape}" if shape is not None and problem == "shape" else ""
        super().__init__(f"invalid {field}: {problem}{got}{where}" + (f"; {detail}" if detail else ""))


class ControlPeriodError(BackendError):
    """The control period is not a positive integer multiple of the model timestep.

    Attributes:
        dt_s: requested control period [s].
        timestep_s: the model's physics timestep [s].
    """

    def __init__(self, dt_s: float, timestep_s: float) -> None:
        self.dt_s, self.timestep_s = dt_s, timestep_s
        super().__init__(f"control period {dt_s!r} s is not a positive integer multiple of the "
                         f"model timestep {timestep_s!r} s")
