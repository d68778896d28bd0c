"""Issue 26, "around, not refused": the envelope targets that admission refuses today
because the controller's path crosses the body (``where: path``, rule ``clearance`` or
``approach``), reached by the default controller's plan that goes around.

In-process service (``TrialManager`` + the FastAPI app, MuJoCo lock-step, collisions on);
from the home posture (the joint-range centre, named with ``ik_seed_rad``, reached with
min-jerk), per drawn envelope
target: a dry-run admission with ``"controller": "policy"`` (the default until issue 26)
and with ``"minjerk"``; every target refused for its path by either is then requested with
the default controller (``POST /reach?wait=true``). Prints and writes how many of them are
admitted and settled, and why the others are refused.

``--start chain``: as the harvesting stack picks, from wherever the last reach ended
instead of home: each drawn target the dry runs do not refuse is reached with min-jerk
(the next start), so the starts spread over the box and paths cross the body more often
(from home, 6 of 400 drawn targets were path-refused).

    .venv/bin/python benchmarks/bench_around_body.py --draw 400 --out results/energy_service/around_body.json
        [--start home|chain]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draw", type=int, default=400)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--start", choices=["home", "chain"], default="home",
                    help="home: every target from the home pose; chain: from where the last reach ended")
    args = ap.parse_args(argv)

    import warnings

    warnings.filterwarnings("ignore", category=DeprecationWarning)
    from fastapi.testclient import TestClient

    from arm import load_arm_model
    from arm.kinematics import matrix_to_quat_wxyz
    from service.api import create_app
    from service.settings import load_settings
    from service.trials import TrialManager
    from training.targets import sample_envelope_targets

    arm = load_arm_model()
    targets, _ = sample_envelope_targets(arm, args.draw, args.seed)
    p_home, R_home = arm.fk(arm.q_centre_rad)
    # the home posture named (ik_seed_rad): a default reach ends in the cheapest posture of its
    # pose's self-motion, from where a pose reach home ends in the home pose's nearest posture
    home = {"position": p_home.tolist(), "orientation": matrix_to_quat_wxyz(R_home).tolist(), "controller": "minjerk",
            "ik_seed_rad": arm.q_centre_rad.tolist()}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        m = TrialManager(load_settings(runs_dir=Path(tmp) / "runs", realtime=False, telemetry=False, rerun=False))
        m.start()
        try:
            c = TestClient(create_app(m))
            c.post("/reach?wait=true", json=home)
            for j in range(len(targets)):
                body = {"position": targets.p_target_m[j].tolist(),
                        "orientation": matrix_to_quat_wxyz(targets.R_target[j]).tolist()}
                refused = {}
                for ctl in ("policy", "minjerk"):
                    r = c.post("/reach", json={**body, "controller": ctl, "dry_run": True})
                    if r.status_code == 422 and r.json().get("where") == "path":
                        refused[ctl] = {"error": r.json()["error"], "rule": r.json().get("rule"),
                                        "pair": r.json().get("pair")}
                if not refused:
                    if args.start == "chain":  # the next start: this target, reached by min-jerk
                        rr = c.post("/reach?wait=true", json={**body, "controller": "minjerk"})
                        if rr.status_code != 200 or rr.json().get("status") != "succeeded":
                            c.post("/reset")
                            c.post("/engage")
                    continue
                r = c.post("/reach?wait=true", json=body)
                rec = r.json()
                row = {"index": j, "refused_before": refused, "http": r.status_code}
                if r.status_code == 200:
                    plan = rec["admission"].get("min_energy") or {}
                    row.update(status=rec["status"], reason=rec.get("reason"), ran=plan.get("ran"),
                               detour=plan.get("detour"), min_clearance_m=plan.get("min_clearance_m"),
                               solve_s=plan.get("solve_s"), fallback=plan.get("fallback"))
                else:
                    row.update(status="refused", error=rec.get("error"), message=rec.get("message"),
                               min_energy=rec.get("min_energy"))
                rows.append(row)
                print(f"{j + 1}/{len(targets)}: refused before by {sorted(refused)} -> {row['status']} "
                      f"({row.get('ran') or row.get('error')})", flush=True)
                if args.start == "chain" and r.status_code == 200 and row["status"] == "succeeded":
                    continue  # the chain goes on from here
                rr = c.post("/reach?wait=true", json=home)
                if rr.status_code != 200 or rr.json().get("status") != "succeeded":
                    c.post("/reset")
                    c.post("/engage")
                    c.post("/reach?wait=true", json=home)
        finally:
            m.close()
    n = len(rows)
    reached = sum(r["status"] == "succeeded" for r in rows)
    by_policy = [r for r in rows if "policy" in r["refused_before"]]
    out = {"drawn": args.draw, "seed": args.seed, "start": args.start, "refused_for_path_before": n,
           "refused_by_policy": len(by_policy), "refused_by_minjerk": sum("minjerk" in r["refused_before"] for r in rows),
           "admitted_and_settled": reached, "admitted_and_settled_pct": 100.0 * reached / max(1, n),
           "of_policy_refusals_settled_pct": 100.0 * sum(r["status"] == "succeeded" for r in by_policy) / max(1, len(by_policy)),
           "ran_plan": sum(r.get("ran") == "plan" for r in rows), "detours": sum(bool(r.get("detour")) for r in rows),
           "cpus": os.cpu_count(), "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps({k: v for k, v in out.items() if k != "rows"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
