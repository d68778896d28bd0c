"""Synthetic tick records for the telemetry tests, and the writer process of the SIGKILL test.

Run as ``python tests/telemetry_helpers.py ARCHIVE N_TICKS``: writes a trial at real-time
pace (one tick per 10 ms) and prints ``tick K`` after handing tick K to the hub, then
waits to be killed.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

if __name__ == "__main__":  # run as a script from the repository root
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from arm.kinematics import matrix_to_quat_wxyz  # noqa: E402
from telemetry.archive import TrialMeta  # noqa: E402
from telemetry.archive_schemas import POWER_TERMS  # noqa: E402

#: Control period of the synthetic trials [s] (paper sec:mdp).
DT_S = 0.01
#: Observation length of the synthetic records [entries] (any length is archived).
N_OBS = 24


def synthetic_record(arm, k: int, t_s: float | None = None, energy_j: float = 0.0):
    """A plausible TickRecord for tick k: a slow sinusoid about the joint-range centre."""
    from policy_runtime.loop import TickRecord

    t = k * DT_S if t_s is None else t_s
    w = 2 * np.pi * 0.5  # 0.5 Hz [rad/s]
    phase = np.arange(7) * 0.4
    q = arm.q_centre_rad + 0.3 * np.sin(w * t + phase)
    dq = 0.3 * w * np.cos(w * t + phase)
    tau = 2.0 * np.sin(w * t + phase + 0.2)
    p, R = arm.fk(q)
    terms = {name: float(i + 1) * (1.0 + np.sin(w * t)) for i, name in enumerate(POWER_TERMS)}
    power = float(sum(terms.values()))
    clamped = np.zeros(7, dtype=bool)
    clamped[k % 7] = k % 10 == 0
    return TickRecord(
        tick=k, t_s=t, q_rad=q, dq_rad_s=dq, tau_nm=tau, q_target_rad=q + 0.01, dq_cmd_rad_s=dq,
        kp_nm_per_rad=np.full(7, 50.0), kd_nm_s_per_rad=np.full(7, 1.5), tau_ff_nm=np.zeros(7), clamped=clamped,
        p_ee_m=p, quat_ee_wxyz=matrix_to_quat_wxyz(R), position_error_m=0.1 * np.exp(-t),
        orientation_error_rad=0.2 * np.exp(-t), power_terms_w=terms, power_w=power, energy_j=energy_j + power * DT_S,
        lateness_s=1e-4, compute_s=5e-4, observation=np.linspace(-1, 1, N_OBS) * np.sin(t),
        action=np.clip(np.sin(w * t + phase), -1, 1), measured_power_w=float("nan"),
    )


def synthetic_meta(trial_id: str, archive: Path, card: dict | None = None) -> TrialMeta:
    return TrialMeta(trial_id=trial_id, archive_path=archive, controller="policy",
                     target_p_m=(0.25, 0.2, 0.1), target_quat_wxyz=(1.0, 0.0, 0.0, 0.0),
                     kp_nm_per_rad=50.0, kd_nm_s_per_rad=1.5, dt_s=DT_S, policy_sha256="ab" * 32,
                     policy_card=card, settings={"backend": "synthetic"})


def _writer_main(archive: Path, n_ticks: int) -> None:
    from arm import load_arm_model
    from telemetry.hub import TelemetryHub

    arm = load_arm_model()
    hub = TelemetryHub(arm)
    hub.begin_trial(synthetic_meta("killed", archive, {"name": "synthetic"}))
    hub.wait_idle()
    records = [synthetic_record(arm, k) for k in range(n_ticks)]  # precomputed: pace is the clock's
    sys.stdout.write("ready\n")
    sys.stdout.flush()
    t0 = time.monotonic()
    for k, rec in enumerate(records):
        delay = t0 + k * DT_S - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        hub.sink(rec)
        sys.stdout.write(f"tick {k}\n")
        sys.stdout.flush()
    time.sleep(60.0)  # the parent kills us before this ends


if __name__ == "__main__":
    _writer_main(Path(sys.argv[1]), int(sys.argv[2]))
