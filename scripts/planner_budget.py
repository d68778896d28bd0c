"""What the min_energy planner's iteration budget buys and costs, deterministically (issue 26).

Each of ``--targets`` envelope targets (seed ``--seed``) goes through admission as the
campaigns run it (``policy_runtime.admission.ReachAdmission`` in-process, the default
settings' margins and hand, the G1 body, the default IK options, the loop configuration of
``benchmarks/collision_campaign.py``) from the home posture at rest, with every plan variant's ``PlanOptions`` given ``--max-iter``
and ``--retry-max-iter`` (the defaults: the shipped ones). Per target it records the outcome,
the plan's energy (the planner's objective), its starts and iterations, the number of
objective evaluations (``MinEnergyProblem._evaluate``, the cost that does not depend on the
machine's speed) and of rollouts, and the wall time of the job; it prints the means and p95.

    .venv/bin/python scripts/planner_budget.py --targets 200 --max-iter 24 --retry-max-iter 12 \
        --out results/energy_service/planner_budget_i24_r12_n200.json [--force]

Compare two budgets on the targets admitted with a plan under both (the plans' mean energy).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    from policy_runtime.energy_plan.planner import PlanOptions

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=200)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--max-iter", type=int, default=PlanOptions().max_iter)
    ap.add_argument("--retry-max-iter", type=int, default=PlanOptions().retry_max_iter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--force", action="store_true", help="overwrite --out")
    args = ap.parse_args(argv)
    if args.out.exists() and not args.force:
        print(f"{args.out} exists (--force to overwrite)", file=sys.stderr)
        return 2

    import policy_runtime.admission as admission_module
    import policy_runtime.energy_plan.problem as problem_module
    from arm import load_arm_model
    from arm.kinematics import matrix_to_quat_wxyz
    from benchmarks.collision_campaign import _loop_config
    from safety.admission import AdmissionLimits
    from service.settings import ServiceSettings
    from training.targets import sample_envelope_targets

    variant_options = admission_module.variant_options
    admission_module.variant_options = lambda v: dataclasses.replace(
        variant_options(v), max_iter=args.max_iter, retry_max_iter=args.retry_max_iter)
    counts = {"evaluations": 0, "rollouts": 0}
    evaluate, rollout = problem_module.MinEnergyProblem._evaluate, admission_module.planned_path

    def counted_evaluate(self, z):
        counts["evaluations"] += 1
        return evaluate(self, z)

    def counted_rollout(*a, **k):
        counts["rollouts"] += 1
        return rollout(*a, **k)

    problem_module.MinEnergyProblem._evaluate = counted_evaluate
    admission_module.planned_path = counted_rollout

    settings = ServiceSettings()
    arm = load_arm_model()
    limits = AdmissionLimits(collision_margin_m=settings.collision_margin_m, guard_margin_m=settings.guard_margin_m,
                             guard_lookahead_s=settings.guard_lookahead_s)
    admission = admission_module.ReachAdmission.load(None, None, limits, 0.01, None, settings.hand_volume)
    admission.warm_up()
    config = _loop_config(settings)
    q_home = np.asarray(arm.q_centre_rad, float)  # the service benchmark's home (bench_energy_service.py)
    targets, _ = sample_envelope_targets(arm, args.targets, args.seed)
    rows = []
    for i in range(args.targets):
        counts["evaluations"] = counts["rollouts"] = 0
        t0 = time.perf_counter()
        res = admission.job(targets.p_target_m[i].tolist(), matrix_to_quat_wxyz(targets.R_target[i]).tolist(),
                            "pelvis", q_home.tolist(), "min_energy", config, [])
        me = res[1].get("min_energy") or {}
        rows.append({"index": i, "admitted": res[0] == "ok", "error": None if res[0] == "ok" else res[1]["error"],
                     "ran": me.get("ran"), "variant": me.get("variant"), "energy_j": me.get("energy_j"),
                     "duration_s": me.get("duration_s"), "status": me.get("status"), "starts": me.get("starts"),
                     "iterations": me.get("iterations"), "evaluations": counts["evaluations"],
                     "rollouts": counts["rollouts"], "job_s": time.perf_counter() - t0})
        if (i + 1) % 20 == 0:
            print(f"{i + 1}/{args.targets}", flush=True)

    ok = [r for r in rows if r["admitted"]]
    ev = np.array([r["evaluations"] for r in ok], float)
    planned = [r["energy_j"] for r in ok if r["ran"] == "plan" and r["energy_j"] is not None]
    out = {"targets": args.targets, "seed": args.seed, "max_iter": args.max_iter,
           "retry_max_iter": args.retry_max_iter, "start": "home at rest", "cpus": os.cpu_count(),
           "admitted": len(ok), "planned": len(planned), "plans_mean_energy_j": float(np.mean(planned)),
           "evaluations_mean": float(ev.mean()), "evaluations_p95": float(np.percentile(ev, 95)),
           "evaluations_max": int(ev.max()), "rollouts": int(sum(r["rollouts"] for r in ok)),
           "job_s_median": float(np.median([r["job_s"] for r in ok])),
           "job_s_p95": float(np.percentile([r["job_s"] for r in ok], 95)), "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print(json.dumps({k: v for k, v in out.items() if k != "rows"}, indent=1))
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
