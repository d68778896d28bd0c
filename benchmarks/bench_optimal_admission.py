"""Admission latency of the controllers side by side on the same targets (issues 15, 26):
``min_energy`` (the default: its plan in the admission worker, tens of ms) and ``optimal``
(IPOPT, ``optimal_budget_s``) plan, ``policy`` and ``minjerk`` only roll out.

In-process service (``TrialManager`` + the FastAPI app, MuJoCo backend, lock-step), dry-run
``POST /reach`` to ``--targets`` reachable envelope targets (the apple-picking box of
sec:workspace) per controller, interleaved target by target. Prints the latency per
controller (median, p90, max) and how often the optimal plan fell back to min-jerk, and
writes ``results/oracle/admission_<date>.json``.

    .venv/bin/python benchmarks/bench_optimal_admission.py [--targets 20] [--intervals 12]
        [--compile-dir DIR]   # the settings' oracle_compile_dir (default: none, CasADi's VM)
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

CONTROLLERS = ("policy", "minjerk", "optimal", "min_energy")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=20)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--intervals", type=int, default=None, help="optimal_intervals (default: the setting's)")
    ap.add_argument("--budget-s", type=float, default=None, help="optimal_budget_s (default: the setting's)")
    ap.add_argument("--compile-dir", default=None)
    ap.add_argument("--out", type=Path, default=REPO / "results" / "oracle")
    ap.add_argument("--controllers", nargs="*", default=list(CONTROLLERS), choices=CONTROLLERS,
                    help="controllers to time, interleaved target by target (default: all)")
    args = ap.parse_args(argv)
    controllers = tuple(args.controllers)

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
    targets, _ = sample_envelope_targets(arm, args.targets, args.seed)
    extra = {k: v for k, v in (("optimal_intervals", args.intervals), ("optimal_budget_s", args.budget_s),
                               ("oracle_compile_dir", args.compile_dir)) if v is not None}
    with tempfile.TemporaryDirectory() as tmp:
        m = TrialManager(load_settings(runs_dir=Path(tmp) / "runs", realtime=False, telemetry=False, rerun=False,
                                       **extra))
        m.start()
        try:
            client = TestClient(create_app(m))
            lat = {c: [] for c in controllers}
            status = {c: {} for c in controllers}
            fallbacks, solve_s = {}, []
            for j in range(len(targets)):
                body = {"position": targets.p_target_m[j].tolist(),
                        "orientation": matrix_to_quat_wxyz(targets.R_target[j]).tolist(), "dry_run": True}
                for c in controllers:
                    t0 = time.perf_counter()
                    r = client.post("/reach", json={**body, "controller": c})
                    lat[c].append(time.perf_counter() - t0)
                    key = str(r.status_code) if r.status_code != 200 else "admitted"
                    status[c][key] = status[c].get(key, 0) + 1
                    if c == "optimal" and r.status_code == 200:
                        opt = r.json()["admission"]["optimal"]
                        solve_s.append(opt["solve_s"])
                        fb = opt["fallback"] or "planned"
                        fallbacks[fb] = fallbacks.get(fb, 0) + 1
                print(f"target {j + 1}/{len(targets)}: " + ", ".join(f"{c} {lat[c][-1]:.2f} s" for c in controllers),
                      flush=True)
            settings = {k: getattr(m.settings, k) for k in ("optimal_intervals", "optimal_budget_s")}
            settings["oracle_compile_dir"] = str(m.settings.oracle_compile_dir)
        finally:
            m.close()

    def st(x):
        x = np.asarray(x, float)
        if not x.size:
            return {"n": 0}
        return {"median_s": float(np.median(x)), "p90_s": float(np.percentile(x, 90)),
                "p95_s": float(np.percentile(x, 95)), "max_s": float(x.max()), "n": int(x.size)}

    out = {"targets": args.targets, "seed": args.seed, "settings": settings, "cpus": os.cpu_count(),
           "latency": {c: st(lat[c]) for c in controllers}, "status": status, "optimal_outcome": fallbacks,
           "optimal_solve_s": st([s for s in solve_s if s == s])}
    print(f"\n# dry-run admission latency, {args.targets} envelope targets, this machine ({os.cpu_count()} CPUs)")
    for c in controllers:
        s = out["latency"][c]
        print(f"{c:10s} median {s['median_s']:.3f} s  p90 {s['p90_s']:.3f} s  p95 {s['p95_s']:.3f} s  "
              f"max {s['max_s']:.3f} s  {status[c]}")
    print(f"optimal plans: {fallbacks}")
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"admission_{time.strftime('%Y%m%d-%H%M%S')}.json"
    path.write_text(json.dumps(out, indent=2))
    print(f"written {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
