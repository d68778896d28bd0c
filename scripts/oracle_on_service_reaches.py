"""The energy oracle on the service benchmark's own reaches (issue 26's yardstick there).

``benchmarks/bench_energy_service.py`` keeps, per admitted target, the default reach's start
``q_start_rad`` and the admission's IK goal ``q_ik_rad``. This solves, on the first N of
them, the settled energy oracle (IPOPT, ``EndCondition.SETTLED``, capped at the request's
``max_duration_s`` less the settle allowance, no collision model: a lower bound), the
min_energy plan (with and without the body's clearance) and min-jerk, all replayed on the
100 Hz grid in the kinematic model, energies absolute to the end of the motion:

    .venv/bin/python scripts/oracle_on_service_reaches.py results/energy_service/nominal_n200.json \
        --n 40 --out results/energy_service/oracle_on_service_n40.json

Resumable: one line per solved reach in ``<out>.partial.jsonl``. ``--replan``: the plans of
the reaches already there made again by the planner this process imports (the oracle's
solves kept), e.g. after a change of the planner.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bench_json", type=Path, help="bench_energy_service.py's output (its rows; an older one's .partial.jsonl)")
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--max-duration", type=float, default=3.6, help="max_duration_s [s] (to settled)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--replan", action="store_true", help="plan the checkpointed reaches again (oracle kept)")
    args = ap.parse_args(argv)

    import warnings

    warnings.filterwarnings("ignore", category=DeprecationWarning)
    from arm import load_arm_model
    from arm.collision import CollisionModel
    from policy_runtime.energy import build_power_model
    from policy_runtime.energy_plan import SETTLE_ALLOWANCE_S
    from policy_runtime.energy_plan.planner import Clearances, MinEnergyPlanner
    from policy_runtime.minjerk import plan_min_jerk
    from policy_runtime.oracle.problem import DEFAULT_COMPILE_DIR, EndCondition, OracleOptions, OracleProblem, min_jerk_guess
    from service.settings import load_settings

    arm = load_arm_model()
    power = build_power_model(arm)
    s = load_settings()
    clear = Clearances(CollisionModel(arm), s.collision_margin_m, s.guard_margin_m, s.guard_lookahead_s)
    planner = MinEnergyPlanner(arm, power)
    cap = args.max_duration - SETTLE_ALLOWANCE_S
    o = dataclasses.replace(OracleOptions(compile_dir=DEFAULT_COMPILE_DIR), duration_max_s=cap)
    oracle = OracleProblem(arm, power, EndCondition.SETTLED, o)
    dt = 0.01
    dq_max = float(arm.dq_max_rad_s[0])

    bench = json.loads(args.bench_json.read_text())
    if "rows" in bench:  # the benchmark's per-target lines
        rows = bench["rows"]
    else:  # an older benchmark output: its checkpoint holds them
        rows = [json.loads(line) for line in Path(str(args.bench_json) + ".partial.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r.get("admitted") and r.get("q_start_rad") is not None][: args.n]
    part = Path(str(args.out) + ".partial.jsonl")
    done = {}
    if part.exists():
        for line in part.read_text().splitlines():
            try:
                d = json.loads(line)
            except json.JSONDecodeError:
                continue
            done[d["index"]] = d

    def replay_energy(q_tab: np.ndarray) -> float:
        """Absolute energy [J] (net + baseline x duration) of a 100 Hz joint table (q at t = k dt, arm at rest at both ends):
        speeds and accelerations by central differences, torques by RNEA, eq:power."""
        q = np.vstack([q_tab[:1], q_tab, q_tab[-1:]])
        dq = (q[2:] - q[:-2]) / (2 * dt)
        ddq = (q[2:] - 2 * q[1:-1] + q[:-2]) / dt ** 2
        tau = np.array([arm.rnea(q_tab[k], dq[k], ddq[k]) for k in range(len(q_tab))])
        return float((np.sum(power.power_w(tau, dq)) + power.baseline_w * len(q_tab)) * dt)

    def replan(rec: dict, q0: np.ndarray, qg: np.ndarray) -> None:
        for name, cl in (("min_energy_clear", clear), ("min_energy_free", None)):
            p = planner.plan(q0, np.zeros(7), qg, args.max_duration, cl)
            rec[name] = {"energy_j": p.energy_j, "duration_s": p.duration_s}
            if p.trajectory is not None:
                tab = np.clip(p.trajectory.sample(dt), arm.q_min_rad, arm.q_max_rad)
                tab[0] = q0
                rec[name]["energy_abs_replay_j"] = replay_energy(tab)
                rec[name]["min_clearance_m"] = float(min(np.min(clear.collision.distances(q)) for q in tab))

    if args.replan and done:
        by_index = {int(r["index"]): r for r in rows}
        for j, rec in done.items():
            if j in by_index:
                replan(rec, np.asarray(by_index[j]["q_start_rad"]), np.asarray(by_index[j]["q_ik_rad"]))
        part.write_text("".join(json.dumps(done[j]) + "\n" for j in sorted(done)))
    with part.open("a") as fh:
        for r in rows:
            j = int(r["index"])
            if j in done:
                continue
            q0, qg = np.asarray(r["q_start_rad"]), np.asarray(r["q_ik_rad"])
            t0 = time.perf_counter()
            sol = oracle.solve(q0, min_jerk_guess(q0, qg, o.intervals, dq_max), q_end_rad=qg)
            oracle_s = time.perf_counter() - t0
            p_clear = planner.plan(q0, np.zeros(7), qg, args.max_duration, clear)
            p_free = planner.plan(q0, np.zeros(7), qg, args.max_duration, None)
            mj = plan_min_jerk(q0, qg, dq_max)
            rec = {"index": j, "oracle": {"status": sol.status, "solved": bool(sol.solved), "solve_s": oracle_s,
                                          "objective_j": float(sol.objective_j),
                                          "duration_s": None if sol.trajectory is None else float(sol.trajectory.duration_s)},
                   "min_energy_clear": {"energy_j": p_clear.energy_j, "duration_s": p_clear.duration_s},
                   "min_energy_free": {"energy_j": p_free.energy_j, "duration_s": p_free.duration_s},
                   "minjerk": {"duration_s": float(mj.duration_s[0])}}
            for name, traj in (("oracle", sol.trajectory), ("min_energy_clear", p_clear.trajectory),
                               ("min_energy_free", p_free.trajectory)):
                if traj is not None:
                    tab = traj.sample(dt)
                    tab[0] = q0
                    tab = np.clip(tab, arm.q_min_rad, arm.q_max_rad)
                    rec[name]["energy_abs_replay_j"] = replay_energy(tab)
                    rec[name]["min_clearance_m"] = float(min(np.min(clear.collision.distances(q)) for q in tab))
            n_mj = int(np.ceil(float(mj.duration_s[0]) / dt))
            rec["minjerk"]["energy_abs_replay_j"] = replay_energy(np.array([mj.position(k * dt)[0] for k in range(n_mj + 1)]))
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
            done[j] = rec
            print(j, {k: round(v.get("energy_abs_replay_j", float("nan")), 2) for k, v in rec.items() if isinstance(v, dict)},
                  flush=True)
    recs = [done[int(r["index"])] for r in rows if int(r["index"]) in done]
    compared = ("oracle", "min_energy_clear", "min_energy_free", "minjerk")
    # the reaches where the oracle solved and every plan exists (a plan may have none: it says why)
    ok = [d for d in recs if d["oracle"]["solved"] and all("energy_abs_replay_j" in d[k] for k in compared)]

    def mean(key, sub="energy_abs_replay_j"):
        return float(np.mean([d[key][sub] for d in ok]))

    summary = {"n": len(recs), "oracle_solved": len(ok), "max_duration_s": args.max_duration, "plan_cap_s": cap,
               "mean_abs_j": {k: mean(k) for k in compared},
               "no_plan": {k: [int(d["index"]) for d in recs if "energy_abs_replay_j" not in d[k]] for k in compared},
               "note": "kinematic 100 Hz replay, absolute energy to the end of the motion (no settle tail); the oracle "
                       "has no collision model", "rows": recs}
    m = summary["mean_abs_j"]
    clear_ok = [d for d in ok if d["oracle"]["min_clearance_m"] >= s.collision_margin_m]
    summary["oracle_path_clear"] = {
        "n": len(clear_ok), "why": f"the oracle's 100 Hz path keeps the admission margin {s.collision_margin_m} m",
        "mean_abs_j": {k: float(np.mean([d[k]["energy_abs_replay_j"] for d in clear_ok])) if clear_ok else None
                       for k in ("oracle", "min_energy_clear", "minjerk")}}
    summary["ratios"] = {"min_energy_clear_to_oracle": m["min_energy_clear"] / m["oracle"],
                         "min_energy_free_to_oracle": m["min_energy_free"] / m["oracle"],
                         "oracle_to_minjerk": m["oracle"] / m["minjerk"],
                         "min_energy_clear_to_minjerk": m["min_energy_clear"] / m["minjerk"]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps({k: v for k, v in summary.items() if k != "rows"}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
