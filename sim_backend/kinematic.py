"""The kinematic perfect tracker (the training assumption, paper eq:q_next).

:func:`perfect_tracker_step` is the functional core shared with ``training.env``;
:class:`KinematicBackend` wraps it in the ``hw_interface.Backend`` Protocol
(implemented structurally).
"""

from __future__ import annotations

import numpy as np

from arm.model import N_JOINTS, ArmModel, load_arm_model
from hw_interface import (
    CONTROL_PERIOD_S,
    BackendClosedError,
    JointState,
    command_arrays,
    joint_array,
    within_range,
)


def perfect_tracker_step(
    q_rad: np.ndarray, dq_cmd_rad_s: np.ndarray, dt_s: float, q_min_rad: np.ndarray, q_max_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """q_{t+1} = clip(q_t + dq_cmd dt, q_min, q_max); realised dq_{t+1} = (q_{t+1} - q_t)/dt.

    Returns (q_next_rad, dq_next_rad_s).
    """
    q_next = np.clip(q_rad + dq_cmd_rad_s * dt_s, q_min_rad, q_max_rad)
    return q_next, (q_next - q_rad) / dt_s


class KinematicBackend:
    """Lock-step perfect tracker: every ``write_command`` advances the arm by ``dt_s``.

    The command's gains, position target and feed-forward are validated but ignored:
    the joints follow ``dq_cmd_rad_s`` exactly (clipped at the joint limits), as the
    training environment assumes. The reported torque is the rigid-body RNEA of the
    realised motion, tau = RNEA(q_t, dq_t, (dq_{t+1} - dq_t)/dt) (paper eq:rnea, as in
    ``training.env``); after :meth:`reset` it is the gravity torque at rest.
    ``power_w`` is nan (no measurement).

    Args:
        arm: the arm model (limits and RNEA); default: the embedded MJCF.
        dt_s: control period [s]; default 0.01 s (paper sec:mdp).
        q0_rad: initial configuration [rad], (7,); default: zeros (inside every range).
    """

    name = "kinematic"

    def __init__(self, arm: ArmModel | None = None, dt_s: float = CONTROL_PERIOD_S,
                 q0_rad: np.ndarray | None = None) -> None:
        if not (np.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s must be a positive number of seconds, got {dt_s!r}")
        self.arm = arm.copy() if arm is not None else load_arm_model()
        self.dt_s = float(dt_s)
        self._closed = False
        self._steps = 0  # control periods simulated since construction [-]
        self._seq = 0
        self.reset(np.zeros(N_JOINTS) if q0_rad is None else q0_rad)

    # ------------------------------------------------------------------ Protocol
    def read_state(self) -> JointState:
        """The latest sample (never blocks)."""
        self._require_open("read_state")
        return self._state

    def write_command(self, command: object) -> None:
        """Advance one control period following ``command.dq_cmd_rad_s``.

        Raises:
            InvalidCommandError: a command array is missing, mis-shaped or non-finite
                (nothing is stepped).
            BackendClosedError: after :meth:`close`.
        """
        self._require_open("write_command")
        _, dq_cmd, _, _, _ = command_arrays(command)
        q, dq = self._state.q_rad, self._state.dq_rad_s
        q_next, dq_next = perfect_tracker_step(q, dq_cmd, self.dt_s, self.arm.q_min_rad, self.arm.q_max_rad)
        ddq = (dq_next - dq) / self.dt_s
        tau = self.arm.rnea(q, dq, ddq)
        self._steps += 1
        self._publish(q_next, dq_next, tau)

    def reset(self, q_rad: np.ndarray) -> None:
        """Place the arm at rest at ``q_rad`` (within the joint limits). The clock is not
        rewound; ``seq`` advances (the reset state is a new sample)."""
        self._require_open("reset")
        q = within_range("q_rad", joint_array("q_rad", q_rad).copy(), self.arm.q_min_rad, self.arm.q_max_rad)
        self._publish(q, np.zeros(N_JOINTS), self.arm.gravity_torque(q))

    def close(self) -> None:
        """Release the backend; later calls raise :class:`BackendClosedError`. Idempotent."""
        self._closed = True

    # ------------------------------------------------------------------ helpers
    def _publish(self, q_rad: np.ndarray, dq_rad_s: np.ndarray, tau_nm: np.ndarray) -> None:
        self._seq += 1
        self._state = JointState(q_rad, dq_rad_s, tau_nm, stamp_s=self._steps * self.dt_s, seq=self._seq)

    def _require_open(self, operation: str) -> None:
        if self._closed:
            raise BackendClosedError(self.name, operation)
