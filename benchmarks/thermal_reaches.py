"""100 reaches in a row on the emulator over Zenoh: predicted vs emulated winding
temperatures, and the service refusing before any joint reaches its stop level (issue 13).

Two processes (``g1reach sim`` and ``g1reach serve --backend zenoh``, the stack of
``tests.test_zenoh_service``), both with the same thermal parameters (the emulator plays
the service's model, so this measures the service's estimation: torque sampling at 100 Hz,
the open-loop model from the first measured temperatures, the admission's prediction from
the planned path, the wire's 1 degC resolution). A hot day: ambient ``--ambient-c``
(default 45 degC) in both, so that holding the arm out heats the shoulder towards its
warning level within the run.

Per attempt (JSON lines in ``--out``/reaches.jsonl, resumable: a finished run is not redone):
the admission's predicted winding after the planned path, the robot's measured winding and
the service's model right after the trial, the refusal if any. Summary and a plot in ``--out``.

    .venv/bin/python benchmarks/thermal_reaches.py --reaches 100 --out results/health/thermal_100
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from arm import load_arm_model  # noqa: E402
from tests.test_zenoh_service import START_TIMEOUT_S, Stack, _reach_body  # noqa: E402

#: Centre of the targets [rad]: the arm raised forward (shoulder pitch -0.8 rad: ~5 N m of
#: gravity torque on the shoulder, the load that heats it), hand ~0.3 m in front of the pelvis.
Q_FORWARD_RAD = np.array([-0.8, 0.3, 0.0, 0.45, 0.0, 0.0, 0.0])
#: Half-width of the uniform target box around it [rad] (wrist yaw fixed).
SPREAD_RAD = np.array([0.25, 0.2, 0.25, 0.25, 0.3, 0.3, 0.0])
ARM = load_arm_model()


def _target(rng) -> np.ndarray:
    """A joint target whose hand is inside the service's default envelope (0.1 <= x <= 0.55,
    -0.15 <= y <= 0.55, -0.05 <= z <= 0.55 m)."""
    while True:
        q = Q_FORWARD_RAD + rng.uniform(-1, 1, 7) * SPREAD_RAD
        p, _ = ARM.fk(q)
        if 0.12 <= p[0] <= 0.53 and -0.13 <= p[1] <= 0.53 and -0.03 <= p[2] <= 0.53:
            return q


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reaches", type=int, default=100)
    ap.add_argument("--ambient-c", type=float, default=45.0)
    ap.add_argument("--seed", type=int, default=13)
    ap.add_argument("--shoulder-start-c", type=float, default=80.0, help="initial shoulder pitch winding [degC]")
    ap.add_argument("--plant", type=Path, default=None,
                    help="plant specification TOML for the emulator (a foreign plant: payload, drivers, ...)")
    ap.add_argument("--out", type=Path, default=REPO / "results" / "health" / "thermal_100")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows_path = args.out / "reaches.jsonl"
    if rows_path.exists() and sum(1 for _ in rows_path.open()) >= args.reaches:
        print(f"{rows_path} has {args.reaches} attempts already: summarising")
        return summarise(args, [json.loads(l) for l in rows_path.open()])
    rng = np.random.default_rng(args.seed)
    import os

    os.environ["G1REACH_THERMAL_AMBIENT_C"] = str(args.ambient_c)
    emulator_args = ("--ambient-c", str(args.ambient_c),
                     "--temperature-c", f"left_shoulder_pitch_joint={args.shoulder_start_c}")
    if args.plant is not None:
        emulator_args += ("--plant", str(args.plant.resolve()))
    stack = Stack(Path(tempfile.mkdtemp(prefix="thermal_")), emulator_args)
    rows = []
    try:
        stack.wait_state_fresh(START_TIMEOUT_S)
        stack.ensure_ready(START_TIMEOUT_S)
        t_start = time.monotonic()
        with rows_path.open("w") as f:
            for k in range(args.reaches):
                q_goal = _target(rng)
                r = stack.post("/reach?wait=true", json=_reach_body(q_goal), timeout=60.0)
                body = r.json()
                state = stack.get("/state").json()
                joints = state["health"]["joints"]
                row = {"k": k, "t_s": time.monotonic() - t_start, "http": r.status_code,
                       "measured_winding_c": [j.get("measured_winding_c") for j in joints],
                       "model_winding_c": [j["model_winding_c"] for j in joints], "fault": state["fault"],
                       "cool_downs": (state.get("cool_down") or {}).get("started")}
                if r.status_code == 200:
                    thermal = (body.get("admission") or {}).get("thermal") or {}
                    row.update(status=body["status"], reason=body["reason"],
                               predicted_winding_c=thermal.get("predicted_winding_c"),
                               start_winding_c=thermal.get("start_winding_c"))
                else:
                    row.update(status="refused", reason=body.get("error"), refusal=body)
                    time.sleep(1.0)
                rows.append(row)
                f.write(json.dumps(row) + "\n")
                f.flush()
                print(f"{k:3d} {row['status']:9s} {row['reason']:16s} shoulder measured "
                      f"{row['measured_winding_c'][0]} model {row['model_winding_c'][0]:.1f}", flush=True)
                if state["fault"] == "stale_state":
                    stack.reset_after_gap(f"attempt {k}")  # this VM's pauses (tests.test_zenoh_service)
                elif state["fault"] is not None:
                    print(f"fault latched: {state['fault']}; an operator reset, then on")
                    if state["fault"] in ("motor_overheat", "winding_overheat"):
                        break  # the stop level: what this run must show never happens
                    stack.reset()
    finally:
        stack.close()
    return summarise(args, rows)


def summarise(args, rows: list[dict]) -> int:
    done = [r for r in rows if r["status"] != "refused"]
    model_err = [abs(m - w) for r in rows for m, w in zip(r["model_winding_c"], r["measured_winding_c"]) if w is not None]
    pred_err = [abs(p - w) for r in done if r.get("predicted_winding_c")
                for p, w in zip(r["predicted_winding_c"], r["measured_winding_c"]) if w is not None]
    peak = max(max(w for w in r["measured_winding_c"] if w is not None) for r in rows)
    first_refusal = next((r for r in rows if r["reason"] == "motor_hot"), None)
    summary = {"attempts": len(rows), "succeeded": sum(r["status"] == "succeeded" for r in rows),
               "refused": {e: sum(r["reason"] == e for r in rows if r["status"] == "refused")
                           for e in sorted({r["reason"] for r in rows if r["status"] == "refused"})},
               "faults": sorted({r["fault"] for r in rows if r["fault"]}),
               "cool_downs": max((r.get("cool_downs") or 0) for r in rows),
               "ambient_c": args.ambient_c, "shoulder_start_c": args.shoulder_start_c,
               "plant": None if args.plant is None else args.plant.name,
               "first_motor_hot": None if first_refusal is None else {
                   "attempt": first_refusal["k"], "t_s": first_refusal["t_s"],
                   "shoulder_measured_c": first_refusal["measured_winding_c"][0],
                   "refusal": first_refusal.get("refusal")}, "peak_measured_winding_c": peak, "winding_stop_c": 110.0,
               "model_vs_measured_c": {"max": max(model_err), "mean": float(np.mean(model_err))},
               "predicted_vs_measured_c": {"max": max(pred_err), "mean": float(np.mean(pred_err))} if pred_err else None,
               "resolution_c": 1.0, "note": "measured = MotorState_.temperature[1], an int16 [degC] on the wire"}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        t = [r["t_s"] for r in rows]
        fig, ax = plt.subplots(figsize=(8, 4))
        ax.plot(t, [r["measured_winding_c"][0] for r in rows], ".", label="shoulder pitch: robot (emulator)")
        ax.plot(t, [r["model_winding_c"][0] for r in rows], "-", label="shoulder pitch: service model")
        ax.plot([r["t_s"] for r in done if r.get("predicted_winding_c")],
                [r["predicted_winding_c"][0] for r in done if r.get("predicted_winding_c")], "x", label="admission prediction")
        ref = [r["t_s"] for r in rows if r["status"] == "refused"]
        if ref:
            ax.plot(ref, [90.0] * len(ref), "r|", ms=12, label="refused (motor_hot)")
        ax.axhline(90.0, color="orange", ls="--", lw=0.8, label="warning 90 degC")
        ax.axhline(110.0, color="red", ls="--", lw=0.8, label="stop 110 degC")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("winding temperature [degC]")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(args.out / "shoulder_winding.png", dpi=120)
    except ImportError:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
