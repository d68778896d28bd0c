"""Admission's IK with and without abandoning stalled starts, side by side on the same targets.

Per envelope target (``sample_envelope_targets(seed)``, from the arm's joint-range centre,
the service's home), ``solve_ik`` with the paper's solver (every start runs its 150
iterations) and with ``IKOptions(stall_window=...)`` (admission's,
``safety.admission.ADMISSION_IK_STALL_WINDOW``): how many converge, the residuals of those
that do not, whether admission would classify any target differently (its 0.02 m / 0.1 rad
limits), and the wall time (median, p95, mean).

    .venv/bin/python benchmarks/bench_ik.py [--targets 300] [--seed 2026]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=300)
    ap.add_argument("--seed", type=int, default=2026)
    args = ap.parse_args(argv)
    from arm import load_arm_model
    from arm.ik import IKMode, IKOptions, solve_ik
    from safety.admission import ADMISSION_IK_STALL_WINDOW, AdmissionLimits
    from training.targets import sample_envelope_targets

    arm = load_arm_model()
    targets, _ = sample_envelope_targets(arm, args.targets, args.seed)
    lim = AdmissionLimits()
    out = {}
    for name, opts in (("paper", IKOptions()), ("admission", IKOptions(stall_window=ADMISSION_IK_STALL_WINDOW))):
        rows = []
        for j in range(len(targets)):
            t0 = time.perf_counter()
            s = solve_ik(arm, targets.p_target_m[j], targets.R_target[j], IKMode.POSE, q_init_rad=arm.q_centre_rad,
                         seed=j, options=opts)
            wall = time.perf_counter() - t0
            cls = ("unreachable" if s.position_residual_m > lim.ik_position_limit_m else "unreachable_orientation"
                   if s.orientation_residual_rad > lim.ik_orientation_limit_rad else "ok")
            rows.append((wall, s.converged, s.position_residual_m, s.orientation_residual_rad, s.iterations, cls))
        w = np.array([r[0] for r in rows])
        unconv = [r for r in rows if not r[1]]
        out[name] = {"converged": int(sum(r[1] for r in rows)), "targets": len(rows),
                     "wall_s": {"median": float(np.median(w)), "p95": float(np.percentile(w, 95)), "mean": float(w.mean())},
                     "iterations_p95": float(np.percentile([r[4] for r in rows], 95)),
                     "unconverged_position_residual_mm_median": float(np.median([r[2] for r in unconv]) * 1e3) if unconv else None,
                     "classes": [r[5] for r in rows]}
    differ = sum(a != b for a, b in zip(out["paper"]["classes"], out["admission"]["classes"]))
    for v in out.values():
        v.pop("classes")
    out["admission_classes_differ"] = int(differ)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
