"""The min_energy planner's speed and quality, side by side in one run (issue 26).

On ``--n`` reaches of the warm-start library's distribution with another seed
(``training.energy_plan_library.pairs``: goals with the hand in the apple-picking box,
starts at home, at another goal or random), all from rest, cap 3.6 s to settled:

- ``default``: the shipped planner (warm-start library, 12 SQP iterations per start);
- ``cold``: the same without the library (the straight min-jerk-shaped start);
- ``converged``: no library, 80 iterations (the reference energy);
- with ``--clearances``: the default with the body's clearance rows (admission's margins);
- with ``--oracle``: the IPOPT oracle at the same cap (20 compiled intervals), its solve time.

Prints per variant the solve time (median, p95, max) and the energy over the converged
plan's (mean, p95, max), and writes ``results/energy_plan/bench_<date>.json``.

    .venv/bin/python benchmarks/bench_energy_plan.py [--n 100] [--clearances] [--oracle]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=99)
    ap.add_argument("--clearances", action="store_true")
    ap.add_argument("--oracle", action="store_true")
    ap.add_argument("--out", type=Path, default=REPO / "results" / "energy_plan")
    args = ap.parse_args(argv)

    from arm import load_arm_model
    from arm.collision import CollisionModel
    from policy_runtime.energy import build_power_model
    from policy_runtime.energy_plan import DEFAULT_MAX_DURATION_S, SETTLE_ALLOWANCE_S
    from policy_runtime.energy_plan.planner import Clearances, MinEnergyPlanner, PlanOptions
    from safety.admission import AdmissionLimits
    from training.energy_plan_library import pairs

    arm = load_arm_model()
    power = build_power_model(arm)
    q0s, q1s = pairs(args.n, args.seed)
    cap_s = DEFAULT_MAX_DURATION_S - SETTLE_ALLOWANCE_S
    lim = AdmissionLimits()
    variants = {"default": (MinEnergyPlanner(arm, power), None),
                "cold": (MinEnergyPlanner(arm, power, library=None), None),
                "converged": (MinEnergyPlanner(arm, power, PlanOptions(max_iter=80), library=None), None)}
    if args.clearances:
        variants["default_with_clearances"] = (MinEnergyPlanner(arm, power),
                                               Clearances.of_admission(CollisionModel(arm), lim))
    res: dict[str, dict] = {k: {"solve_s": [], "energy_j": [], "failed": 0} for k in variants}
    for i in range(args.n):  # interleaved: every variant sees the same machine load
        for name, (pl, cl) in variants.items():
            p = pl.plan_within(q0s[i], np.zeros(7), q1s[i], cap_s, cl)
            res[name]["solve_s"].append(p.solve_s)
            res[name]["energy_j"].append(p.energy_j if p.trajectory is not None else np.nan)
            res[name]["failed"] += int(p.trajectory is None)
    if args.oracle:
        from policy_runtime.oracle.problem import (DEFAULT_COMPILE_DIR, EndCondition, OracleOptions, OracleProblem,
                                                   min_jerk_guess)

        opts = OracleOptions(duration_max_s=cap_s, compile_dir=DEFAULT_COMPILE_DIR)
        prob = OracleProblem(arm, power, EndCondition.SETTLED, opts)
        res["oracle_ipopt"] = {"solve_s": [], "energy_j": [], "failed": 0}
        for i in range(args.n):
            sol = prob.solve(q0s[i], min_jerk_guess(q0s[i], q1s[i], opts.intervals, 2.5), q_end_rad=q1s[i])
            res["oracle_ipopt"]["solve_s"].append(sol.solve_s)
            res["oracle_ipopt"]["energy_j"].append(sol.objective_j if sol.solved else np.nan)
            res["oracle_ipopt"]["failed"] += int(not sol.solved)
    ref = np.array(res["converged"]["energy_j"])
    out = {"n": args.n, "seed": args.seed, "cap_s": cap_s, "cpus": os.cpu_count(), "variants": {}}
    print(f"# min_energy planner, {args.n} reaches, plan cap {cap_s:.1f} s, this machine ({os.cpu_count()} CPUs)")
    for name, r in res.items():
        t = np.asarray(r["solve_s"], float)
        ratio = np.asarray(r["energy_j"], float) / ref
        ok = np.isfinite(ratio)
        row = {"solve_median_s": float(np.median(t)), "solve_p95_s": float(np.percentile(t, 95)),
               "solve_max_s": float(t.max()), "failed": r["failed"],
               "energy_over_converged_mean": float(ratio[ok].mean()) if ok.any() else None,
               "energy_over_converged_p95": float(np.percentile(ratio[ok], 95)) if ok.any() else None,
               "energy_over_converged_max": float(ratio[ok].max()) if ok.any() else None}
        out["variants"][name] = row
        print(f"{name:24s} solve median {row['solve_median_s']:.3f} s p95 {row['solve_p95_s']:.3f} s "
              f"max {row['solve_max_s']:.3f} s; energy / converged mean {row['energy_over_converged_mean']:.3f} "
              f"p95 {row['energy_over_converged_p95']:.3f}; failed {r['failed']}")
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"bench_{time.strftime('%Y%m%d-%H%M%S')}.json"
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"written {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
