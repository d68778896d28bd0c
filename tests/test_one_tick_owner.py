"""One tick owner: the service and the evaluation drive the same controller manager.

The same target, from the same state, on the same plant: the service's path (the
TrialManager with its admission, queue, callbacks and ControllerManager, ticked here in
lock-step instead of on its thread) and the evaluation's path (``g1reach eval``'s
``run_loop_episodes``, which runs a :class:`policy_runtime.driver.SimulatedSession` per
episode) must produce the very same tick rows, bit for bit.
"""

import numpy as np
import pytest

from arm import load_arm_model
from policy_runtime.tick_record import TICK_DTYPE
from service.requests import ReachRequest
from service.settings import ServiceSettings
from service.trials import TrialManager
from sim_backend.mujoco_backend import MujocoBackend
from training.dynamics_eval import run_loop_episodes
from training.targets import sample_envelope_targets

#: Per-tick fields compared: the trace's (TrialOutcome.trace) keys and the tick row's names.
FIELDS = {"q": "q_rad", "dq": "dq_rad_s", "tau": "tau_nm", "q_target": "q_target_rad", "dq_cmd": "dq_cmd_rad_s",
          "pos_err": "position_error_m", "ori_err": "orientation_error_rad"}


class RowCapture:
    """A telemetry stand-in that keeps a copy of every tick row (the sink protocol)."""

    dropped = 0

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []

    def begin_trial(self, meta) -> None:
        self.rows = []

    def sink(self, record) -> None:
        self.rows.append(np.array(record, dtype=TICK_DTYPE).copy())

    def end_trial(self, result: dict) -> None: ...

    def close(self) -> None: ...


def _service_rows(tmp_path, q0, p, quat, controller):
    """The service's path: a TrialManager on a lock-step MuJoCo plant started at ``q0``, the
    reach submitted before its first tick, its manager ticked as its thread would."""
    cap = RowCapture()
    settings = ServiceSettings(backend="mujoco", realtime=False, telemetry=False, rerun=False,
                               runs_dir=tmp_path / "runs", default_controller=controller)
    m = TrialManager(settings, backend=MujocoBackend(q0_rad=q0), telemetry=cap)
    m.start(control_thread=False)
    try:
        c = m.controller
        dt = c.loop.config.dt_s
        out, _ = m.submit(ReachRequest(list(map(float, p)), list(map(float, quat))), None)
        deadline = c.loop.clock.now()
        for _ in range(2000):
            if c.run_ is not None:
                deadline = c.run_.deadline_s
            c.tick(deadline)
            deadline += dt
            if c.run_ is None and c.ticks > 2 and not m.queue.qsize() and m.running is None:
                break
        return np.array(cap.rows, dtype=TICK_DTYPE), out
    finally:
        m.close()


@pytest.mark.parametrize("controller", ["minjerk", "policy"])
def test_service_and_eval_paths_tick_identical_rows(tmp_path, controller):
    from arm.kinematics import matrix_to_quat_wxyz, quat_wxyz_to_matrix

    arm = load_arm_model()
    ts, _ = sample_envelope_targets(arm, 1, seed=7)
    q0, p, quat = ts.q_init_rad[0], ts.p_target_m[0], matrix_to_quat_wxyz(ts.R_target[0])
    ts.R_target[0] = quat_wxyz_to_matrix(quat / np.linalg.norm(quat))  # the pose as the request states it
    rows, out = _service_rows(tmp_path, q0, p, quat, controller)
    q_ik = np.asarray(out["admission"]["ik_solution_rad"])
    # the evaluation of the same target from the same state, aimed at the admission's IK solution
    m = run_loop_episodes(controller, ts, "mujoco", progress=False, ik_goals=q_ik[None], keep_traces=True)
    trace = m["traces"][0]
    assert m["success_rate"] == 1.0
    assert len(trace["q"]) == len(rows) > 50
    for key, name in FIELDS.items():
        np.testing.assert_array_equal(trace[key], rows[name], err_msg=key)
