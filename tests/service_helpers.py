"""What the service's end-to-end tests share: the arm, reachable joint targets and their pose
bodies, and the wait for a lock-step manager's start-up ticks."""

import contextlib
import time
import warnings

import numpy as np

from arm import load_arm_model
from arm.kinematics import matrix_to_quat_wxyz

ARM = load_arm_model()
Q_REACHABLE = np.array([-0.6, 0.4, 0.1, 0.8, 0.2, 0.1, 0.0])
Q_FAR = np.array([-1.4, 0.2, 0.0, 0.3, 0.0, 0.0, 0.0])  # ~1 s of min-jerk from q = 0


def reachable_body(q=Q_REACHABLE, **extra):
    p, R = ARM.fk(q)
    return {"position": p.tolist(), "orientation": matrix_to_quat_wxyz(R).tolist(), **extra}


#: A lock-step manager is settled when neither its tick count nor the backend's sample
#: changed for this long [s] (chosen: a hold tick takes ~1 ms here; 0.1 s is 100 of them).
SETTLED_WINDOW_S = 0.1


def wait_settled(m, timeout_s: float = 5.0) -> None:
    """Wait for the start-up ticks (engage, the first hold) to finish: a test's "before"
    reading is then the settled arm, not one tick short."""
    t_end = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < t_end:
        now = (m.controller.ticks, m.backend.read_state().seq)
        if now == last:
            return
        last = now
        time.sleep(SETTLED_WINDOW_S)


@contextlib.contextmanager
def lockstep_client(runs_dir, **settings):
    """A lock-step service (MuJoCo, simulated clock, no telemetry, no rerun) in-process, its
    FastAPI app behind the ASGI test client; closed on exit."""
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    from fastapi.testclient import TestClient

    from service.api import create_app
    from service.settings import load_settings
    from service.trials import TrialManager

    m = TrialManager(load_settings(runs_dir=runs_dir, realtime=False, telemetry=False, rerun=False, **settings))
    m.start()
    try:
        yield TestClient(create_app(m))
    finally:
        m.close()
