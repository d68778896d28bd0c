"""Collision campaign (issue 12): random envelope targets through the service's admission,
every admitted one executed in the MuJoCo plant with the G1's body geoms.

For each target (``training.robustness.reachable_targets``: envelope points the arm can
reach, with their orientation) the service's own admission runs
(``policy_runtime.admission.ReachAdmission``, as in the service's admission worker: target
point, IK clear of the body, the chosen controller's rollout in the kinematic model checked
at every step), from where the arm is. An admitted target is then reached in the MuJoCo plant (``sim_backend.mujoco_backend``, body collision
geoms on, optionally a foreign ``--plant``) by the same loop, controller, safety pipeline
(proximity guard included) and loop configuration as ``g1reach serve``'s defaults; the next
target starts where this one ended. Recorded per target: the admission decision and its
reason (pair, distance, where), the trial's outcome, the plant's contact substeps between
the left arm and anything, and the smallest clearance of the measured arm (collision model).

Acceptance (issue 12): zero contacts over every admitted target; every refusal for a
collision carries a pair and a distance.

Resumable: ``OUT/targets.jsonl`` is appended one line per target; a rerun with the same
``--out`` continues after the last line. Progress every 25 targets.

Each target starts where the one before it ended, so one campaign is one chain and runs
in one process. ``--chains K`` cuts the n targets into K contiguous chains, each from the
zero pose, that run side by side on ``--workers`` processes or as Ray tasks (``--ray
auto|ADDRESS``): the records are the same wherever the chains run (``admission_s`` is
wall-clock), lines are written in target order, and a run resumes with the same ``--chains``.

    .venv/bin/python benchmarks/collision_campaign.py --n 1000 --out results/collision/nominal
    .venv/bin/python benchmarks/collision_campaign.py --analyse results/collision/nominal
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _loop_config(settings):
    """The loop configuration of a default reach of ``g1reach serve`` (TrialManager's)."""
    from policy_runtime.gravity_estimate import GravityEstimateConfig
    from policy_runtime.loop import LoopConfig
    from policy_runtime.settle import IntegralConfig, SettleConfig

    dt = 0.01
    return LoopConfig(kp_nm_per_rad=settings.kp_nm_per_rad, kd_nm_s_per_rad=settings.kd_nm_s_per_rad,
                      gravity_feedforward=settings.gravity_feedforward,
                      integral=IntegralConfig(gain_nm_per_rad_s=settings.integral_gain_nm_per_rad_s),
                      gravity_estimate=GravityEstimateConfig(enabled=settings.gravity_estimate),
                      max_ticks=int(round(settings.default_timeout_s / dt)),
                      success_position_m=settings.default_position_tolerance_m,
                      success_orientation_rad=settings.default_orientation_tolerance_rad,
                      settle=SettleConfig(enabled=settings.settle, position_m=settings.settle_position_tolerance_m,
                                          orientation_rad=settings.settle_orientation_tolerance_rad,
                                          timeout_ticks=int(round(settings.settle_timeout_s / dt))))


def _context(controller: str, plant_path: str | None) -> dict:
    """Everything a chain of reaches needs, built afresh (the admission worker's state too:
    a chain's records never depend on what ran before it in the same process)."""
    from arm import load_arm_model
    from arm.collision import CollisionModel
    from policy_runtime.actor import load_actor
    from policy_runtime.energy import build_power_model
    from policy_runtime.admission import ReachAdmission
    from safety.admission import AdmissionLimits
    from service.settings import ServiceSettings
    from sim_backend.mujoco_backend import MujocoBackend
    from sim_backend.plant import load_plant

    settings = ServiceSettings()
    arm = load_arm_model()
    actor = load_actor(None, arm)
    limits = AdmissionLimits(collision_margin_m=settings.collision_margin_m, guard_margin_m=settings.guard_margin_m,
                             guard_lookahead_s=settings.guard_lookahead_s)
    admission = ReachAdmission.load(None, None, limits, 0.01, actor, settings.hand_volume)
    plant = load_plant(plant_path) if plant_path else None
    return {"settings": settings, "arm": arm, "power": build_power_model(arm), "actor": actor,
            "config": _loop_config(settings), "cm": CollisionModel(arm), "be": MujocoBackend(plant=plant),
            "controller": controller, "admission": admission}


def _reach(ctx: dict, i: int, p: np.ndarray, R: np.ndarray) -> dict:
    """Target i from where the arm is: admission, then (admitted) the reach and a 0.2 s hold."""
    from arm.kinematics import matrix_to_quat_wxyz
    from policy_runtime.controllers import MinJerkController, PolicyController, ReachTarget
    from policy_runtime.driver import run_reach
    from policy_runtime.loop import ControlLoop, SimulatedClock
    from safety.pipeline import FaultLatch, SafetyPipeline

    settings, arm, be, cm, config = ctx["settings"], ctx["arm"], ctx["be"], ctx["cm"], ctx["config"]
    quat = matrix_to_quat_wxyz(R)
    q_now = be.read_state().q_rad.copy()
    t_adm = time.perf_counter()
    res = ctx["admission"].job(p.tolist(), quat.tolist(), "pelvis", q_now, ctx["controller"], config, [])
    rec = {"i": i, "position_m": p.tolist(), "admission_s": time.perf_counter() - t_adm,
           "q_start_rad": q_now.tolist(), "q_end_rad": None}
    if res[0] == "rejected":
        err = res[1]
        rec.update(admitted=False, error=err["error"], pair=err.get("pair"), distance_m=err.get("distance_m"),
                   where=err.get("where"), rule=err.get("rule"))
        return rec
    _, report, p_t, R_t, q_ik, _plan = res
    latch = FaultLatch()
    safety = SafetyPipeline.for_arm(arm, collision=cm.copy(), collision_margin_m=settings.guard_margin_m,
                                    collision_lookahead_s=settings.guard_lookahead_s)
    clear = []
    loop = ControlLoop(be, arm, safety, latch, ctx["power"], config, SimulatedClock(),
                       sink=lambda r: clear.append(cm.clearance(r.q_rad).distance_m))
    before_sub, before_pairs = be.contact_substeps, dict(be.contact_pairs)
    ctl = PolicyController(ctx["actor"]) if ctx["controller"] == "policy" else \
        MinJerkController(float(arm.dq_max_rad_s[0]), config.dt_s)
    outcome = run_reach(loop, ctl, ReachTarget(p_t, R_t, q_ik))
    for _ in range(20):  # hold 0.2 s where it ended (the service's holding state)
        s = be.read_state()
        be.write_command(loop.hold_command(s) if not latch.active else loop.fault_hold_command(s.q_rad))
        clear.append(cm.clearance(be.read_state().q_rad).distance_m)
    pairs = {f"{a}|{b}": n - before_pairs.get((a, b), 0) for (a, b), n in be.contact_pairs.items()
             if n - before_pairs.get((a, b), 0) > 0}
    rec.update(admitted=True, planned_min_clearance_m=report.get("planned_path", {}).get("min_clearance_m"),
               status=outcome.status, reason=outcome.reason,
               contact_substeps=be.contact_substeps - before_sub, contact_pairs=pairs,
               min_clearance_m=float(min(clear)) if clear else None,
               q_end_rad=be.read_state().q_rad.tolist(),
               guard_trip=outcome.safety_events[0] if outcome.safety_events else None)
    return rec


def run_chain(job: tuple) -> list[dict]:
    """One chain of targets (a task of ``--chains``/``--ray``): (first index, positions (k, 3)
    [m], rotations (k, 3, 3), start configuration [rad], controller, plant TOML or None)."""
    start, P, Rs, q_start, controller, plant_path = job
    ctx = _context(controller, plant_path)
    ctx["be"].reset(np.asarray(q_start, dtype=float))
    return [_reach(ctx, start + k, P[k], Rs[k]) for k in range(len(P))]


def _resume_state(log: Path) -> tuple[int, list[dict]]:
    """(targets done, their records) of ``OUT/targets.jsonl`` (a prefix in target order)."""
    recs = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    return len(recs), recs


def run(args: argparse.Namespace) -> Path:
    from training.robustness import reachable_targets

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "targets.jsonl"
    done, recs = _resume_state(log)
    cfg_path = out / "config.json"
    if done and cfg_path.exists() and json.loads(cfg_path.read_text()).get("chains", 1) != args.chains:
        raise SystemExit(f"collision campaign: {out} was run with --chains "
                         f"{json.loads(cfg_path.read_text()).get('chains', 1)}; resume it with the same")
    cfg = {"n": args.n, "seed": args.seed, "controller": args.controller, "plant": args.plant}
    if args.chains != 1:
        cfg["chains"] = args.chains
    cfg_path.write_text(json.dumps(cfg, indent=1))
    targets = reachable_targets(args.n, args.seed)
    if args.chains == 1 and args.ray is None and args.workers == 1:
        _run_serial(args, log, done, recs, targets)
    else:
        _run_chains(args, log, done, recs, targets)
    return out


def _run_serial(args, log: Path, done: int, recs: list[dict], targets) -> None:
    """One chain here, a line per target as it finishes (the campaign as it always ran)."""
    ctx = _context(args.controller, args.plant)
    q_now = np.zeros(7)
    for rec in recs:  # resume where the last executed target left the arm
        if rec.get("q_end_rad") is not None:
            q_now = np.array(rec["q_end_rad"])
    ctx["be"].reset(q_now)
    t0 = time.monotonic()
    with log.open("a") as f:
        for i in range(done, args.n):
            f.write(json.dumps(_reach(ctx, i, targets.p_target_m[i], targets.R_target[i])) + "\n")
            f.flush()
            if (i + 1) % 25 == 0:
                el = time.monotonic() - t0
                print(f"collision campaign: {i + 1}/{args.n} targets, {el:.0f} s "
                      f"({el / (i + 1 - done):.2f} s each)", flush=True)


def _run_chains(args, log: Path, done: int, recs: list[dict], targets) -> None:
    """``--chains K`` contiguous chains, each from the zero pose (target i's chain: i // ceil(n / K)),
    on ``--workers`` processes or Ray tasks (``training.executors``); the lines are written in
    target order as the chains before them finish, so the file stays the resumable prefix."""
    from training.executors import make_executor

    size = max(1, math.ceil(args.n / args.chains))
    jobs = []
    for c0 in range(0, args.n, size):
        c1 = min(c0 + size, args.n)
        if c1 <= done:
            continue
        first = max(c0, done)
        q_start = np.zeros(7)
        for rec in recs[c0:first]:  # a chain stopped part-way: on from where its last reach left the arm
            if rec.get("q_end_rad") is not None:
                q_start = np.array(rec["q_end_rad"])
        jobs.append((first, targets.p_target_m[first:c1], targets.R_target[first:c1], q_start, args.controller,
                     args.plant))
    labels = [f"targets {j[0]}..{j[0] + len(j[1]) - 1}" for j in jobs]
    arrived: dict[int, list[dict]] = {}
    t0 = time.monotonic()
    with make_executor(args.workers, args.ray) as ex, log.open("a") as f:
        nxt = 0
        for k, chain in ex.map_unordered("collision campaign", run_chain, jobs, labels):
            arrived[k] = chain
            while nxt in arrived:
                for rec in arrived.pop(nxt):
                    f.write(json.dumps(rec) + "\n")
                f.flush()
                nxt += 1
            print(f"collision campaign: {sum(len(j[1]) for j in jobs[:nxt]) + done}/{args.n} targets written, "
                  f"{time.monotonic() - t0:.0f} s", flush=True)


def analyse(out: Path) -> dict:
    recs = [json.loads(line) for line in (out / "targets.jsonl").read_text().splitlines()]
    adm = [r for r in recs if r["admitted"]]
    ref = [r for r in recs if not r["admitted"]]
    coll = [r for r in ref if r["error"] in ("self_collision", "obstacle_collision")]
    contacts = sum(r["contact_substeps"] for r in adm)
    summary = {
        "targets": len(recs), "admitted": len(adm), "refused": len(ref),
        "refusals_by_error": dict(Counter(r["error"] for r in ref)),
        "collision_refusals_by_where": dict(Counter(f"{r['where']}/{r.get('rule') or '-'}" for r in coll)),
        "collision_refusals_by_pair": dict(Counter("|".join(r["pair"]) for r in coll).most_common(8)),
        "admitted_outcomes": dict(Counter(f"{r['status']}:{r['reason']}" for r in adm)),
        "contact_substeps_admitted": contacts,
        "contact_pairs": dict(Counter(k for r in adm for k in r["contact_pairs"])),
        "min_clearance_admitted_m": min((r["min_clearance_m"] for r in adm if r["min_clearance_m"] is not None),
                                        default=None),
        "admission_s_median": float(np.median([r["admission_s"] for r in recs])),
        "admission_s_p90": float(np.percentile([r["admission_s"] for r in recs], 90)),
        "acceptance": {
            "zero_contacts_over_admitted": contacts == 0,
            "every_collision_refusal_has_pair_and_distance": all(
                r["pair"] and r["distance_m"] is not None for r in coll),
        },
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    _plot(out, recs)
    return summary


def _plot(out: Path, recs: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = {
        "admitted, executed": ([r for r in recs if r["admitted"] and not r["contact_substeps"]], "tab:green", "o"),
        "admitted, contact": ([r for r in recs if r["admitted"] and r["contact_substeps"]], "red", "X"),
        "refused: self_collision": ([r for r in recs if not r["admitted"] and r["error"] == "self_collision"],
                                    "tab:orange", "s"),
        "refused: other": ([r for r in recs if not r["admitted"] and r["error"] != "self_collision"], "tab:gray", "."),
    }
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    for ax, (i, j, a, b) in zip(axes, ((0, 1, "x [m]", "y [m]"), (0, 2, "x [m]", "z [m]"))):
        for label, (rs, color, marker) in groups.items():
            if rs:
                P = np.array([r["position_m"] for r in rs])
                ax.scatter(P[:, i], P[:, j], s=12, c=color, marker=marker, label=f"{label} ({len(rs)})")
        ax.set_xlabel(a)
        ax.set_ylabel(b)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    fig.suptitle("Collision campaign: targets (pelvis frame) by admission decision and plant contacts")
    fig.tight_layout()
    fig.savefig(out / "campaign.png", dpi=110)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=1000, help="targets")
    p.add_argument("--seed", type=int, default=12, help="target sampling seed")
    p.add_argument("--controller", choices=("policy", "minjerk"), default="policy")
    p.add_argument("--plant", help="a plant TOML (sim_backend.plant): a foreign plant")
    p.add_argument("--out", default=str(REPO / "results" / "collision" / "nominal"))
    p.add_argument("--chains", type=int, default=1,
                   help="independent chains of targets, each from the zero pose (1: one chain, the campaign as "
                        "it always ran); the chains run on --workers processes or --ray tasks")
    p.add_argument("--workers", type=int, default=1, help="processes running the chains (1: here)")
    p.add_argument("--ray", default=None, metavar="auto|ADDRESS",
                   help="run the chains as Ray tasks on this cluster (training.executors); the records are the "
                        "serial run's with the same --chains (admission_s is wall-clock)")
    p.add_argument("--analyse", help="only summarise an existing OUT")
    args = p.parse_args()
    out = Path(args.analyse) if args.analyse else run(args)
    print(json.dumps(analyse(out), indent=1))


if __name__ == "__main__":
    main()
