"""Issue 26's acceptance through the service: the default (min_energy) reach against
min-jerk, as the harvesting stack would compare them.

In-process service (``TrialManager`` + the FastAPI app over the ASGI test client, MuJoCo
backend, lock-step, collisions on, the G1's body in the plant), per admitted envelope target
(the apple-picking box, ``sample_envelope_targets(seed)``), every reach from the same home
posture (the arm's joint-range centre: its pose with that posture named, ``ik_seed_rad``,
reached with the default controller, min-jerk where that is refused; each line keeps the
largest joint difference from it, ``home_error_rad``):

1. dry-run admission latency of ``policy``, ``minjerk`` and the default, side by side;
2. ``POST /reach?wait=true`` with the default controller (its own default ``max_duration_s``);
3. back home, then ``"controller": "minjerk"`` (its own duration);
4. back home, then the default with ``max_duration_s`` = min-jerk's actual time to settled
   (the saving at min-jerk's duration).

Per target one line in ``<out>.partial.jsonl`` (resumable: a rerun skips what is done);
the summary (settled rate, mean energies and ratios, admission p50/p95, durations, the
default's fallbacks) goes to ``<out>`` and is printed. The start state and the admission's
IK goal of every default reach are kept, so the oracle can be solved on the same reaches
(``scripts/oracle_on_service_reaches.py``).

    .venv/bin/python benchmarks/bench_energy_service.py --targets 200 --out results/energy_service/nominal_n200.json
        [--plant results/collision/foreign_plant.toml] [--seed 2026] [--no-goal-posture]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _settled(rec: dict) -> dict:
    res = rec.get("result") or {}
    s = res.get("settled") or {}
    return {"status": rec["status"], "reason": rec.get("reason") or rec.get("error"),
            "energy_abs_j": (s.get("energy") or {}).get("absolute_j"), "settled_s": s.get("duration_s"),
            "duration": res.get("duration"), "min_energy": res.get("min_energy"),
            "drift_m": (res.get("hold") or {}).get("drift_m") if isinstance(res.get("hold"), dict) else None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=200)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--plant", default=None, help="plant TOML (default: the nominal MuJoCo plant)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--baseline", default="minjerk", choices=["minjerk", "optimal", "policy"],
                    help="the controller the default is compared with (optimal: the IPOPT oracle's plan, solved "
                         "at admission with --optimal-budget-s and 20 compiled intervals)")
    ap.add_argument("--optimal-budget-s", type=float, default=25.0)
    ap.add_argument("--skip-cap-run", action="store_true", help="no run at the baseline's duration")
    ap.add_argument("--no-goal-posture", action="store_true",
                    help="min_energy_goal_posture = false: the default ends in the IK's posture (the choice's effect)")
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
    part = Path(str(args.out) + ".partial.jsonl")
    done = {}
    if part.exists():
        for line in part.read_text().splitlines():
            d = json.loads(line)
            done[d["index"]] = d
    # more targets than needed: some are refused at admission (the summary counts them)
    targets, _ = sample_envelope_targets(arm, args.targets, args.seed)
    p_home, R_home = arm.fk(arm.q_centre_rad)
    # the home posture named (ik_seed_rad): a default reach ends in the cheapest posture of its
    # pose's self-motion, and a pose reach home from there would end in the home pose's posture
    # nearest it (measured: without the seed the home drifted up to 1 rad per joint over 170
    # targets, and the reaches compared started from different homes)
    # planned around the body (a min-jerk reach stopped by the guard left the arm by the hip,
    # and min-jerk's straight path home from there tripped it again: the next measured reach
    # found a fault latched); min-jerk where that is refused
    home = {"position": p_home.tolist(), "orientation": matrix_to_quat_wxyz(R_home).tolist(),
            "controller": "min_energy", "ik_seed_rad": arm.q_centre_rad.tolist()}
    extra = {"plant_path": args.plant} if args.plant else {}
    if args.no_goal_posture:
        extra["min_energy_goal_posture"] = False
    if args.baseline == "optimal":
        from policy_runtime.oracle.problem import DEFAULT_COMPILE_DIR

        extra.update(optimal_budget_s=args.optimal_budget_s, optimal_intervals=20,
                     oracle_compile_dir=str(Path(DEFAULT_COMPILE_DIR).expanduser()))
    with tempfile.TemporaryDirectory() as tmp:
        m = TrialManager(load_settings(runs_dir=Path(tmp) / "runs", realtime=False, telemetry=False, rerun=False,
                                       **extra))
        m.start()
        try:
            client = TestClient(create_app(m))

            def reach(body: dict) -> dict:
                r = client.post("/reach?wait=true", json=body)
                if r.status_code != 200:
                    return {"status": "rejected", "http": r.status_code, "error": r.json().get("error"),
                            "body": r.json()}
                rec = r.json()
                if rec.get("status") != "succeeded" and (client.get("/state").json() or {}).get("fault"):
                    client.post("/reset")  # a guard trip latched a fault: the next reach starts clean
                    client.post("/engage")
                return rec

            def go_home() -> float:
                """Home; the largest joint difference from the home posture then [rad]."""
                rec = reach(home)
                if rec.get("status") != "succeeded":
                    client.post("/reset")
                    client.post("/engage")
                    reach({**home, "controller": "minjerk"})
                if (client.get("/state").json() or {}).get("fault"):  # every reach measured starts clean
                    client.post("/reset")
                    client.post("/engage")
                    reach(home)
                q = np.asarray(client.get("/state").json()["q_rad"], float)
                return float(np.max(np.abs(q - arm.q_centre_rad)))

            for j in range(len(targets)):
                if j in done:
                    continue
                body = {"position": targets.p_target_m[j].tolist(),
                        "orientation": matrix_to_quat_wxyz(targets.R_target[j]).tolist()}
                home_err = go_home()
                line = {"index": j, "position_m": body["position"], "orientation_wxyz": body["orientation"],
                        "home_error_rad": home_err}
                lat = {}
                for c in ("policy", "minjerk", None) if args.baseline != "optimal" else (None,):
                    t0 = time.perf_counter()
                    r = client.post("/reach", json={**body, "dry_run": True, **({"controller": c} if c else {})})
                    lat[c or "default"] = time.perf_counter() - t0
                    if c is None:
                        line["admitted"] = r.status_code == 200
                        line["admission"] = r.json().get("admission") if r.status_code == 200 else r.json()
                line["admission_s"] = lat
                if not line["admitted"]:
                    done[j] = line
                    with part.open("a") as f:
                        f.write(json.dumps(line) + "\n")
                    print(f"{j + 1}/{len(targets)} refused: {line['admission'].get('error')}", flush=True)
                    continue
                rec = reach(body)
                line["default"] = _settled(rec)
                adm = rec.get("admission") or {}
                line["q_start_rad"] = adm.get("start_q_rad")
                line["q_ik_rad"] = adm.get("ik_solution_rad")
                line["plan"] = adm.get("min_energy")
                line["home_error_rad_baseline"] = go_home()
                rec_b = reach({**body, "controller": args.baseline})
                line["minjerk"] = _settled(rec_b)  # the baseline's (min-jerk unless --baseline)
                line["baseline"] = args.baseline
                if args.baseline == "optimal":
                    line["optimal"] = (rec_b.get("admission") or {}).get("optimal")
                mj_s = line["minjerk"]["settled_s"]
                if mj_s is not None and not args.skip_cap_run:
                    go_home()
                    line["default_at_minjerk_duration"] = _settled(reach({**body, "max_duration_s": max(0.5, mj_s)}))
                done[j] = line
                with part.open("a") as f:
                    f.write(json.dumps(line) + "\n")
                d, mj = line["default"], line["minjerk"]
                print(f"{j + 1}/{len(targets)}: default {d['status']} {d['energy_abs_j']} J in {d['settled_s']} s, "
                      f"min-jerk {mj['status']} {mj['energy_abs_j']} J in {mj['settled_s']} s; "
                      f"admission {lat['default']:.3f} s", flush=True)
        finally:
            m.close()
    summary = summarise([done[j] for j in sorted(done)])
    summary.update({"targets": args.targets, "seed": args.seed, "plant": args.plant or "nominal",
                    "baseline": args.baseline, "goal_posture": not args.no_goal_posture,
                    "cpus": os.cpu_count(), "cpu": _cpu_name(),
                    "rows": [done[j] for j in sorted(done)]})  # per target (the partial file is only a checkpoint)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps({k: v for k, v in summary.items() if k not in ("fallbacks", "rows")}, indent=2))
    return 0


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def summarise(lines: list[dict]) -> dict:
    """The acceptance numbers from the per-target lines."""
    def st(x):
        x = np.asarray([v for v in x if v is not None], float)
        if not len(x):
            return {"n": 0}
        return {"n": int(len(x)), "mean": float(x.mean()), "median": float(np.median(x)),
                "p95": float(np.percentile(x, 95)), "max": float(x.max())}

    adm = [ln for ln in lines if ln.get("admitted")]
    both = [ln for ln in adm if ln["default"]["energy_abs_j"] is not None and ln["minjerk"]["energy_abs_j"] is not None]
    at_mj = [ln for ln in both if (ln.get("default_at_minjerk_duration") or {}).get("energy_abs_j") is not None]
    e_def = np.array([ln["default"]["energy_abs_j"] for ln in both])
    e_mj = np.array([ln["minjerk"]["energy_abs_j"] for ln in both])
    fallbacks: dict = {}
    for ln in adm:
        fb = (ln.get("plan") or {}).get("fallback") or "plan ran"
        fallbacks[fb[:120]] = fallbacks.get(fb[:120], 0) + 1
    return {
        "targets_drawn": len(lines), "admitted": len(adm),
        "refused": {e: sum(1 for ln in lines if not ln.get("admitted") and ln["admission"].get("error") == e)
                    for e in {ln["admission"].get("error") for ln in lines if not ln.get("admitted")}},
        "settled_pct_default": 100.0 * sum(ln["default"]["status"] == "succeeded" for ln in adm) / max(1, len(adm)),
        "settled_pct_minjerk": 100.0 * sum(ln["minjerk"]["status"] == "succeeded" for ln in adm) / max(1, len(adm)),
        "energy_abs_default_j": st(e_def), "energy_abs_minjerk_j": st(e_mj),
        "ratio_of_means_default_to_minjerk": float(e_def.mean() / e_mj.mean()) if len(both) else None,
        "energy_abs_default_at_minjerk_duration_j": st([ln["default_at_minjerk_duration"]["energy_abs_j"] for ln in at_mj]),
        "ratio_of_means_at_minjerk_duration": (float(np.mean([ln["default_at_minjerk_duration"]["energy_abs_j"] for ln in at_mj])
                                               / np.mean([ln["minjerk"]["energy_abs_j"] for ln in at_mj])) if at_mj else None),
        "settled_s_default": st([ln["default"]["settled_s"] for ln in adm]),
        "settled_s_minjerk": st([ln["minjerk"]["settled_s"] for ln in adm]),
        "planned_settled_s_default": st([(ln["default"]["duration"] or {}).get("planned_settled_s") for ln in adm]),
        "admission_s": {c: st([ln["admission_s"].get(c) for ln in lines]) for c in ("policy", "minjerk", "default")},
        "plan_solve_s": st([(ln.get("plan") or {}).get("solve_s") for ln in adm]),
        "fallbacks": fallbacks,
    }


if __name__ == "__main__":
    sys.exit(main())
