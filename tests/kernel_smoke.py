"""A short service smoke run whose answers must not depend on the CPU's kernels.

Run as a subprocess under another kernel selection (``OPENBLAS_CORETYPE``, ``MKL_CBWR``)
by ``tests/test_kernel_variants.py``; prints one JSON document on stdout: the self-checks'
results, the admission decision of every target in :data:`TARGETS`, and the outcome of a
reach to each of the first :data:`REACHES` admitted ones (lock-step MuJoCo, the shipped
controller, settle on).

``python tests/kernel_smoke.py RUNS_DIR``
"""

from __future__ import annotations

import json
import sys

#: Fixed targets (position [m] and quaternion wxyz, pelvis frame): six from
#: ``sample_envelope_targets(arm, 6, seed=2026)`` rounded to 0.1 mm, then one outside the
#: envelope and one behind the body (both refused).
TARGETS = [
    ([0.2177, 0.3406, 0.0867], [0.8328, 0.2365, 0.3287, 0.3774]),
    ([0.361, -0.0178, 0.3887], [0.5866, -0.4508, -0.2544, -0.6228]),
    ([0.3468, 0.2851, 0.1733], [0.8097, -0.5678, -0.0766, 0.1269]),
    ([0.3227, 0.179, 0.3554], [0.8396, 0.2751, -0.4636, -0.067]),
    ([0.3337, 0.0786, 0.25], [0.8491, 0.4008, -0.2541, -0.2321]),
    ([0.2612, 0.361, 0.1385], [0.9136, 0.1926, 0.3217, 0.1573]),
    ([0.9, 0.2, 0.2], [1.0, 0.0, 0.0, 0.0]),
    ([-0.1, 0.2, 0.1], [1.0, 0.0, 0.0, 0.0]),
]
#: Reaches actually run (the rest are admitted or refused only) [-].
REACHES = 3


def main(runs_dir: str) -> dict:
    from safety.admission import AdmissionError
    from service.errors import ServiceError
    from service.settings import ServiceSettings
    from service.trials import ReachRequest, TrialManager

    import importlib.util
    from pathlib import Path

    tree = Path(importlib.util.find_spec("policy_runtime").origin).parent
    if not (tree / "selfcheck.py").is_file():  # a tree from before the self-checks (to show this test failing there)
        checks, failure = [], None
    else:
        from policy_runtime.startup_checks import run_all_checks

        checks, failure = run_all_checks()
    out: dict = {"checks": checks, "failure": failure, "admission": [], "trials": []}
    if failure:
        return out
    settings = ServiceSettings(backend="mujoco", realtime=False, telemetry=False, rerun=False, runs_dir=runs_dir)
    m = TrialManager(settings)
    m.start()
    try:
        admitted = []
        for p, q in TARGETS:
            try:
                body, _ = m.submit(ReachRequest(p, q, dry_run=True), None)
                adm = body.get("admission", body)
                out["admission"].append({"admitted": True, "ik_solution_rad": adm.get("ik_solution_rad"),
                                         "controller": body.get("controller")})
                admitted.append((p, q))
            except (AdmissionError, ServiceError) as exc:
                out["admission"].append({"admitted": False, "error": exc.error})
        for p, q in admitted[:REACHES]:
            body, _ = m.submit(ReachRequest(p, q), None)
            rec = m.wait(body["trial_id"], 120.0).to_dict()
            res = rec.get("result") or {}
            out["trials"].append({"status": rec["status"], "outcome": res.get("outcome") or res.get("reason"),
                                  "ticks": res.get("ticks"), "energy_j": res.get("energy_j"),
                                  "final_position_error_m": res.get("final_position_error_m")})
    finally:
        m.close()
    return out


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1]), allow_nan=False))
