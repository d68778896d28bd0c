"""Issue 26, a lever measured (not in the product): the 7-DOF arm reaches a 6-D pose with a
one-parameter family of postures (its self-motion manifold); admission plans to the IK's
posture nearest the start. How much would choosing the posture on that family save?

For each service-benchmark reach whose plan ran (``results/energy_service/nominal_n200_v4.json``:
home start, the IK's goal), walk the manifold from the IK's posture both ways
(``arm.self_motion``: steps of ``STEP_RAD`` along the Jacobian's null vector, each projected
back onto the pose), keep the
postures within the joint limits less ``LIMIT_MARGIN_RAD`` and clear of the body by the
admission margin, plan to every ``--stride``-th with the default planner (the body's clearance
rows, the default cap), and score plan energy + ``TAIL_S`` x the absolute holding power at
the goal (what both controllers pay from the plan's end to settled). Planner energies, not
service measurements: a lever's size, not a result. Each row also has the product's own choice
(``policy_runtime.energy_plan.goal_posture.choose_goal_posture``, as admission runs it: one
plan to the chosen posture, the IK's where that has none), scored the same way.

    .venv/bin/python scripts/goal_posture_lever.py --n 60 --stride 2 --out results/energy_service/goal_posture_lever_n60.json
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

#: manifold step [rad, joint-space norm] (chosen: 0.05, 1/40 of the ~2 rad the walk covers)
STEP_RAD = 0.05
#: steps each way [-] (ours: +-2 rad of joint-space travel)
MAX_STEPS = 40
#: joint-limit margin of a candidate posture [rad] (chosen: 0.02, the IK's bounds' scale)
LIMIT_MARGIN_RAD = 0.02
#: plan end to settled [s]: measured, the default's mean on the service benchmark
#: (nominal_n200_v4 + seed2027_n60_v4, 213 reaches: 0.32 s; docs/energy.md)
TAIL_S = 0.32
#: projection tolerances onto the pose [m], [rad] (the IK's own: 1 mm / 0.01 rad, 5x tighter)
PROJECT_TOL_M, PROJECT_TOL_RAD = 2e-4, 2e-3


def main(argv: list[str] | None = None) -> int:
    from arm import load_arm_model
    from arm.collision import CollisionModel
    from arm.kinematics import quat_wxyz_to_matrix
    from arm.self_motion import SelfMotionOptions, self_motion_postures
    from policy_runtime.energy import build_power_model
    from policy_runtime.energy_plan import DEFAULT_MAX_DURATION_S
    from policy_runtime.energy_plan import SETTLE_ALLOWANCE_S
    from policy_runtime.energy_plan.goal_posture import GoalPostureOptions, choose_goal_posture
    from policy_runtime.energy_plan.planner import Clearances, MinEnergyPlanner
    from safety.admission import AdmissionLimits

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench", type=Path, default=REPO / "results/energy_service/nominal_n200_v4.json")
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--stride", type=int, default=2)
    ap.add_argument("--min-saving", type=float, default=None,
                    help="the choice's margin (default: GoalPostureOptions.min_saving, 0.02)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    if args.n < 1 or args.stride < 1:
        print(f"error: --n and --stride must be >= 1, got {args.n}, {args.stride}", file=sys.stderr)
        return 2
    if not args.bench.resolve().is_relative_to(REPO) or not args.bench.is_file():
        print(f"error: --bench must be a service benchmark file in the repository, got {args.bench}", file=sys.stderr)
        return 2
    args.bench = args.bench.resolve()
    if args.out.exists():
        print(f"error: {args.out} exists (results are not overwritten)", file=sys.stderr)
        return 2
    arm = load_arm_model()
    power = build_power_model(arm)
    cm, lim = CollisionModel(arm), AdmissionLimits()
    clear = Clearances.of_admission(cm, lim)
    planner = MinEnergyPlanner(arm, power)
    clear_goal_m = lim.collision_margin_m + planner.options.clearance_extra_m  # admission's goal rule
    choice_options = GoalPostureOptions() if args.min_saving is None else GoalPostureOptions(min_saving=args.min_saving)
    b = power.params.b

    def hold_w(q):  # absolute holding power [W]: sum b g(q)^2 (eq:power at rest)
        g = arm.gravity_torque(q)
        return float(np.sum(b * g * g))

    walk_options = SelfMotionOptions(step_rad=STEP_RAD, max_travel_rad=MAX_STEPS * STEP_RAD,
                                     project_tol_m=PROJECT_TOL_M, project_tol_rad=PROJECT_TOL_RAD)

    def manifold(q_star, p_t, R_t):
        return self_motion_postures(arm, q_star, p_t, R_t, lambda q: arm.within_limits(q, LIMIT_MARGIN_RAD) and
                                    cm.clearance(q).distance_m >= lim.collision_margin_m, walk_options)

    bench = json.loads(args.bench.read_text())
    rows = [r for r in bench["rows"] if r.get("admitted") and (r["admission"].get("min_energy") or {}).get("ran") == "plan"]
    out_rows = []
    t0 = time.time()
    for r in rows[:args.n]:
        a = r["admission"]
        q0, q_ik = np.array(a["start_q_rad"]), np.array(a["ik_solution_rad"])
        p_t, R_t = np.array(r["position_m"]), quat_wxyz_to_matrix(np.array(r["orientation_wxyz"]))
        base = planner.plan(q0, np.zeros(7), q_ik, DEFAULT_MAX_DURATION_S, clear)
        if base.trajectory is None:
            continue
        cands = manifold(q_ik, p_t, R_t)
        best = {"s_rad": 0.0, "plan_j": base.energy_j, "hold_w": hold_w(q_ik),
                "score_j": base.energy_j + TAIL_S * hold_w(q_ik)}
        base_score = best["score_j"]
        plans = 0
        for s, q in cands[::args.stride]:
            if s == 0.0:
                continue
            ep = planner.plan(q0, np.zeros(7), q, DEFAULT_MAX_DURATION_S, clear)
            plans += 1
            if ep.trajectory is not None and ep.energy_j + TAIL_S * hold_w(q) < best["score_j"]:
                best = {"s_rad": s, "plan_j": ep.energy_j, "hold_w": hold_w(q),
                        "score_j": ep.energy_j + TAIL_S * hold_w(q)}
        choice = choose_goal_posture(planner, q0, np.zeros(7), q_ik, p_t, R_t,
                                     DEFAULT_MAX_DURATION_S - SETTLE_ALLOWANCE_S,
                                     lambda q: cm.clearance(q).distance_m, clear_goal_m, choice_options)
        chosen = {"s_rad": 0.0, "plan_j": base.energy_j, "hold_w": hold_w(q_ik), "score_j": base_score,
                  "solve_s": choice.solve_s, "postures": choice.postures}
        if choice.moved:
            ep = planner.plan(q0, np.zeros(7), choice.q_rad, DEFAULT_MAX_DURATION_S, clear)
            if ep.trajectory is not None:
                chosen.update(s_rad=choice.self_motion_rad, plan_j=ep.energy_j, hold_w=hold_w(choice.q_rad),
                              score_j=ep.energy_j + TAIL_S * hold_w(choice.q_rad))
        out_rows.append({"index": r["index"], "ik": {"plan_j": base.energy_j, "hold_w": hold_w(q_ik),
                                                      "score_j": base_score},
                         "best": best, "chosen": chosen, "manifold_postures": len(cands), "plans": plans})
        print(f"{len(out_rows):3d} {base_score:6.2f} -> {best['score_j']:6.2f} J ({best['score_j'] / base_score:.3f}), "
              f"chosen {chosen['score_j']:6.2f} J "
              f"[{time.time() - t0:.0f} s]", file=sys.stderr, flush=True)
    ik = np.array([x["ik"]["score_j"] for x in out_rows])
    bst = np.array([x["best"]["score_j"] for x in out_rows])
    ratio = bst / ik
    cho = np.array([x["chosen"]["score_j"] for x in out_rows])
    summary = {"reaches": len(out_rows), "ratio_of_means": float(bst.mean() / ik.mean()),
               "median_ratio": float(np.median(ratio)), "share_saving_5pct": float(np.mean(ratio <= 0.95)),
               "share_no_saving": float(np.mean(ratio >= 0.9995)),
               "chosen_ratio_of_means": float(cho.mean() / ik.mean()), "chosen_min_saving": choice_options.min_saving,
               "chosen_moved": int(sum(x["chosen"]["s_rad"] != 0.0 for x in out_rows)),
               "chosen_worse_than_ik": int(np.sum(cho > ik * (1 + 1e-9))),
               "chosen_solve_s_p95": float(np.percentile([x["chosen"]["solve_s"] for x in out_rows], 95)),
               "hold_w_ik_mean": float(np.mean([x["ik"]["hold_w"] for x in out_rows])),
               "hold_w_best_mean": float(np.mean([x["best"]["hold_w"] for x in out_rows])),
               "tail_s": TAIL_S, "step_rad": STEP_RAD, "stride": args.stride, "bench": str(args.bench.relative_to(REPO)),
               "plant": "planner energies (the arm model and the identified power model), no plant"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"summary": summary, "rows": out_rows}, indent=1))
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
