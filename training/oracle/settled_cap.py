"""``g1reach oracle --settled --max-duration S``: the default controller ``min_energy``
against the energy oracle, both to the IK goal at rest within the same cap (issue 26).

For each of N targets sampled by the paper's rule (``sample_target_set(seed)``), from the
target's initial state at rest to the IK goal at rest (the goal of the campaign's settled
variant, :mod:`training.oracle.campaign`):

- **oracle**: :class:`EndCondition.SETTLED` with the duration cap ``S - SETTLE_ALLOWANCE_S``
  (the cap the min_energy plan gets for a request's ``max_duration_s = S``); a solve that
  fails, exceeds a limit in the replay or ends above min-jerk falls back to min-jerk, as
  in the campaign (the oracle is never worse than min-jerk);
- **min_energy**: ``MinEnergyPlanner.plan(q_init, 0, q_ik, S)`` (no clearances: the oracle
  has no collision model either); no plan: min-jerk runs, as in the service
  (``service.admission_worker``), and the reason is kept;
- **min-jerk**: to the same goal (its own duration: the cap does not enter).

All three are sampled on the 100 Hz grid and replayed through :class:`BatchedReachEnv`
with :func:`training.oracle.campaign.replay` (one step holding the end), so every energy
is the kinematic environment's exact accounting. Energies are absolute arm energy to
the end of the motion (the arm is at rest there in the kinematic environment).

Solves and plans are checkpointed one line per target and kind (``<json>.partial.jsonl``):
a run resumes where it stopped. Each line carries its key: an oracle solve of another S,
seed, N or solver option is refused (never mixed in); a plan by another planner (its
options, warm-start library or source changed) at the same S, seed and N is superseded and
planned again (tens of milliseconds), the oracle's solves kept. The planner is the one this
process imported (:func:`planner_source_sha256`): the JSON's ``config.planner`` names it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from arm import load_arm_model
from policy_runtime.energy import build_power_model
from policy_runtime.energy_plan import SETTLE_ALLOWANCE_S
from policy_runtime.oracle.problem import (EndCondition, OracleOptions, OracleOptionsError, OracleProblem, Trajectory,
                                           min_jerk_guess)
from power import TERM_NAMES
from training.env import BatchedReachEnv
from training.oracle.campaign import (ABS_OPTIONS, LIMIT_RATIO_MAX, abs_terms, map_solves, metric_of, open_checkpoint,
                                     plan_table, replay, stats_of)
from training.executors import make_executor
from training.targets import sample_target_set

#: Keys of a result that are wall-clock timings (differ between two runs of the same key).
TIMING_KEYS = ("solve_s", "plan_solve_s", "solve_wall_s_this_run")


class CheckpointMismatch(ValueError):
    """The checkpoint beside the JSON was written for another run (another S, seed, N or
    options). Attributes: path, found (its key), expected (this run's)."""

    def __init__(self, path: Path, found, expected) -> None:
        self.path, self.found, self.expected = str(path), found, expected
        diff = {k: (found.get(k) if isinstance(found, dict) else None, v) for k, v in expected.items()
                if not isinstance(found, dict) or found.get(k) != v}
        super().__init__(f"{path} holds another run's solves (differs in {diff}); use another --json or remove it")


def plan_cap_s(max_duration_s: float) -> float:
    """The cap of the plan's own duration (and the oracle's) for a ``max_duration_s`` to settled [s]."""
    return float(max_duration_s) - SETTLE_ALLOWANCE_S


# ----------------------------------------------------------------- solving
_WORKER: dict = {}
#: The planner's source hash, taken once per process when the planner is first imported
#: (the code that runs: a file edited afterwards is not what this process plans with).
_PLANNER_SOURCE: list = []


def planner_source_sha256() -> str:
    """sha256 (16 hex) of the planner package's source (:mod:`policy_runtime.energy_plan`)
    as this process imported it."""
    if not _PLANNER_SOURCE:
        import policy_runtime.energy_plan as pkg

        h = hashlib.sha256()
        for f in sorted(Path(pkg.__file__).parent.glob("*.py")):
            h.update(f.name.encode() + b"\0" + f.read_bytes())
        import policy_runtime.energy_plan.planner  # noqa: F401  (imported now, right after the hash)

        _PLANNER_SOURCE.append(h.hexdigest()[:16])
    return _PLANNER_SOURCE[0]


def default_planner(arm, power):
    """The service's planner (default options and warm-start library) and its identity:
    options, the library's sha256 (None: none loaded) and the source hash."""
    source = planner_source_sha256()
    from policy_runtime.energy_plan.planner import MinEnergyPlanner

    pl = MinEnergyPlanner(arm, power)
    library = pl.library_for(False)  # these plans have no clearance rows (the oracle has no collision model)
    lib = None if library is None else {k: library.card.get(k) for k in ("sha256", "format")}
    return pl, json.loads(json.dumps({"options": dataclasses.asdict(pl.options), "warm_start_library": lib,
                                      "source_sha256": source}))


def _init_worker(options: OracleOptions) -> None:
    arm = load_arm_model()
    power = build_power_model(arm)
    _WORKER.update(options=options, problem=OracleProblem(arm, power, EndCondition.SETTLED, options))


def _solve_one(item: tuple) -> dict:
    """The capped oracle for one target (in a worker), JSON-ready."""
    j, q0, q_ik, key = item
    o: OracleOptions = _WORKER["options"]
    out = {"kind": "oracle", "key": key, "index": int(j)}
    try:
        sol = _WORKER["problem"].solve(q0, min_jerk_guess(q0, q_ik, o.intervals, float(o.mdp.dq_max_rad_s)),
                                       q_end_rad=q_ik)
        out["settled"] = {"status": sol.status, "solved": sol.solved, "iterations": sol.iterations,
                          "solve_s": sol.solve_s, "objective_j": sol.objective_j,
                          "trajectory": None if sol.trajectory is None else sol.trajectory.to_dict()}
    except Exception as exc:  # a solver crash is a failed solve: min-jerk stands in, the reason is kept
        out["settled"] = {"status": f"error: {type(exc).__name__}: {exc}", "solved": False, "iterations": 0,
                          "solve_s": float("nan"), "objective_j": float("nan"), "trajectory": None}
    return out


def _plan_one(planner, j: int, q0: np.ndarray, q_ik: np.ndarray, max_duration_s: float, key: dict) -> dict:
    """The min_energy plan for one target, JSON-ready."""
    out = {"kind": "plan", "key": key, "index": int(j)}
    try:
        p = planner.plan(q0, np.zeros_like(q0), q_ik, max_duration_s)
        out["min_energy"] = {"failure": p.failure, "status": p.status, "iterations": p.iterations, "starts": p.starts,
                             "solve_s": p.solve_s, "energy_j": p.energy_j, "duration_s": p.duration_s,
                             "trajectory": None if p.trajectory is None else p.trajectory.to_dict()}
    except Exception as exc:  # the planner promises a reason, never an exception: keep it if it breaks that
        out["min_energy"] = {"failure": f"error: {type(exc).__name__}: {exc}", "status": "error", "iterations": 0,
                             "starts": 0, "solve_s": float("nan"), "energy_j": float("nan"),
                             "duration_s": float("nan"), "trajectory": None}
    return out


def load_checkpoint(path: Path, oracle_key: dict, plan_key: dict) -> tuple[dict[int, dict], dict[int, dict], int]:
    """(oracle solves, plans, plans superseded) of ``path`` by target index. A solve of another
    oracle key (another S, seed, N or solver option) is refused; a plan of the same S, seed
    and N by another planner (options, library, source) is superseded: planned again."""
    solves: dict[int, dict] = {}
    plans: dict[int, dict] = {}
    stale = 0
    if not path.exists():
        return solves, plans, stale
    runs = {k: v for k, v in oracle_key.items() if k in plan_key}
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by a kill: solved again
        key = rec.get("key")
        if rec.get("kind") == "oracle" and key == oracle_key:
            solves[int(rec["index"])] = rec
        elif rec.get("kind") == "plan" and key == plan_key:
            plans[int(rec["index"])] = rec
        elif rec.get("kind") == "plan" and isinstance(key, dict) and {k: key.get(k) for k in runs} == runs:
            stale += 1
        else:
            raise CheckpointMismatch(path, key, oracle_key if rec.get("kind") != "plan" else plan_key)
    return solves, plans, stale


def solve_all(items: list[tuple], options: OracleOptions, checkpoint: Path, oracle_key: dict, plan_key: dict,
              planner, executor, progress: bool = True) -> tuple[dict[int, dict], dict[int, dict], int]:
    """Solve and plan every target (``items``: index, q0, q_ik, max_duration_s) not yet in
    ``checkpoint`` (JSON lines), appending as they finish: the oracle on ``executor``
    (``training.executors``), the plans (tens of milliseconds each) here, one after another."""
    solves, plans, stale = load_checkpoint(checkpoint, oracle_key, plan_key)
    todo = [it[:3] + (oracle_key,) for it in items if int(it[0]) not in solves]
    checkpoint.parent.mkdir(parents=True, exist_ok=True)
    with open_checkpoint(checkpoint) as fh:
        bar = tqdm(total=len(items), initial=len(items) - len(todo), desc="oracle", disable=not progress)
        try:
            for rec in map_solves(_solve_one, todo, _init_worker, (options,), executor):
                fh.write(json.dumps(rec) + "\n")
                fh.flush()
                solves[rec["index"]] = rec
                bar.update(1)
        finally:
            bar.close()
        for j, q0, q_ik, S in items:
            if int(j) not in plans:
                rec = _plan_one(planner, int(j), q0, q_ik, S, plan_key)
                fh.write(json.dumps(rec) + "\n")
                fh.flush()
                plans[int(j)] = rec
    return solves, plans, stale


# ----------------------------------------------------------------- the campaign
def goal_configurations(targets, arm, power, seed: int, policy_path=None) -> tuple[np.ndarray, dict]:
    """The IK goals of the campaign's settled variant: the shipped actor's environment (its
    card's IK options) reset with ``seed`` on ``targets`` (no episode is run). Returns
    (q_ik (M, 7) [rad], the actor's identity)."""
    from policy_runtime.actor import load_actor
    from training.config import env_config_from_card

    actor = load_actor(policy_path, arm=arm)
    env = BatchedReachEnv(len(targets), env_config_from_card(actor.card), seed=seed, arm=arm, power_model=power)
    env.reset(targets)
    return env.q_ik.copy(), {"path": str(actor.path), "sha256": actor.sha256, "name": actor.name}


def run_settled_cap(episodes: int, seed: int, max_duration_s: float, json_path: Path,
                    options: OracleOptions = OracleOptions(), policy_path: str | Path | None = None,
                    workers: int = 1, progress: bool = True, overwrite: bool = False,
                    ray_address: str | None = None) -> dict:
    """The whole comparison at one cap; writes ``json_path`` (refused if it exists, unless
    ``overwrite``) and returns its content (see the module doc). ``options.duration_max_s``
    is replaced by :func:`plan_cap_s` of ``max_duration_s``."""
    json_path = Path(json_path)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if json_path.exists() and not overwrite:
        raise FileExistsError(f"{json_path} exists (a committed result is never overwritten by default: "
                              f"--overwrite to replace it)")
    cap = plan_cap_s(max_duration_s)
    if not cap > options.duration_min_s:
        raise OracleOptionsError("max_duration_s", max_duration_s,
                                 f"leaves the plan {cap:.3f} s after the {SETTLE_ALLOWANCE_S} s settle allowance, "
                                 f"not above the shortest {options.duration_min_s} s")
    options = dataclasses.replace(options, duration_max_s=cap)
    arm = load_arm_model()
    power = build_power_model(arm)
    targets = sample_target_set(arm, episodes, seed)
    dt, dq_max = options.mdp.dt_s, float(options.mdp.dq_max_rad_s)
    baseline = power.baseline_w
    q_ik, policy = goal_configurations(targets, arm, power, seed, policy_path)
    planner, planner_id = default_planner(arm, power)
    o = options
    run = {"max_duration_s": float(max_duration_s), "episodes": episodes, "seed": seed,
           "policy_sha256": policy["sha256"]}
    oracle_key = json.loads(json.dumps({  # as it reads back from the checkpoint
        "mode": "settled_cap", **run, "plan_cap_s": cap, "metric": o.metric, "standby_w": o.standby_w,
        "intervals": o.intervals, "limit_margin": o.limit_margin, "duration_min_s": o.duration_min_s,
        "max_iter": o.max_iter, "hessian": o.hessian, "max_wall_time_s": o.max_wall_time_s}))
    plan_key = json.loads(json.dumps({**run, "planner": planner_id}))

    items = [(j, targets.q_init_rad[j], q_ik[j], float(max_duration_s)) for j in range(episodes)]
    t0 = time.monotonic()
    with make_executor(workers, ray_address) as executor:
        solves, plans, stale = solve_all(items, options, Path(str(json_path) + ".partial.jsonl"), oracle_key,
                                         plan_key, planner, executor, progress)
    wall_s = time.monotonic() - t0

    mj_tabs = [plan_table(targets.q_init_rad[j], q_ik[j], dt, dq_max) for j in range(episodes)]

    def table(tr, j):
        tab = tr.sample(dt)
        tab[0] = targets.q_init_rad[j]
        return np.clip(tab, arm.q_min_rad, arm.q_max_rad)

    from policy_runtime.energy_plan.spline import SplineTrajectory

    or_recs = [solves[j]["settled"] for j in range(episodes)]
    me_recs = [plans[j]["min_energy"] for j in range(episodes)]
    or_tabs = [mj_tabs[j] if r["trajectory"] is None else table(Trajectory.from_dict(r["trajectory"]), j)
               for j, r in enumerate(or_recs)]
    me_tabs = [mj_tabs[j] if r["trajectory"] is None else table(SplineTrajectory.from_dict(r["trajectory"]), j)
               for j, r in enumerate(me_recs)]
    mj = replay(arm, power, targets, mj_tabs, stop_at_success=False, hold_at_end=True)
    ora = replay(arm, power, targets, or_tabs, stop_at_success=False, hold_at_end=True)
    me = replay(arm, power, targets, me_tabs, stop_at_success=False, hold_at_end=True)

    def absolute(rp, j):
        return float(metric_of(rp.net_j[j], rp.steps[j], baseline, ABS_OPTIONS, dt))

    rows = []
    for j in range(episodes):
        rec, prec = or_recs[j], me_recs[j]
        e_mj = float(metric_of(mj.net_j[j], mj.steps[j], baseline, options, dt))
        e_or = float(metric_of(ora.net_j[j], ora.steps[j], baseline, options, dt))
        within = ora.tau_ratio[j] <= LIMIT_RATIO_MAX and ora.speed_ratio[j] <= LIMIT_RATIO_MAX
        if rec["trajectory"] is None or not rec["solved"]:
            why = f"solver: {rec['status']}"
        elif not within:
            why = f"replay: over a limit (torque x{ora.tau_ratio[j]:.3f}, speed x{ora.speed_ratio[j]:.3f})"
        elif e_or > e_mj:
            why = "above min-jerk"
        else:
            why = None
        src = mj if why is not None else ora
        me_fb = None if prec["trajectory"] is not None else f"no plan: {prec['failure']}"
        e = {"oracle": absolute(src, j), "min_energy": absolute(me, j), "minjerk": absolute(mj, j)}
        row = {"index": j, "q_init_rad": targets.q_init_rad[j].tolist(), "q_ik_rad": q_ik[j].tolist(),
               "p_target_m": targets.p_target_m[j].tolist(),
               "energy_abs_oracle_j": e["oracle"], "energy_abs_min_energy_j": e["min_energy"],
               "energy_abs_minjerk_j": e["minjerk"],
               "energy_net_oracle_j": float(src.net_j[j]), "energy_net_min_energy_j": float(me.net_j[j]),
               "energy_net_minjerk_j": float(mj.net_j[j]),
               "ratio_min_energy_to_oracle": e["min_energy"] / e["oracle"] if e["oracle"] > 0 else None,
               "ratio_minjerk_to_oracle": e["minjerk"] / e["oracle"] if e["oracle"] > 0 else None,
               "duration_oracle_s": float(src.steps[j]) * dt, "duration_min_energy_s": float(me.steps[j]) * dt,
               "duration_minjerk_s": float(mj.steps[j]) * dt,
               "oracle": {"solve_s": rec["solve_s"], "ipopt_status": rec["status"], "iterations": rec["iterations"],
                          "solver_objective_j": rec["objective_j"],
                          "solved_replay_j": e_or if rec["trajectory"] is not None else None,
                          "planned_duration_s": None if rec["trajectory"] is None
                          else Trajectory.from_dict(rec["trajectory"]).duration_s,
                          "fallback": why},
               "min_energy": {"plan_solve_s": prec["solve_s"], "status": prec["status"],
                              "iterations": prec["iterations"], "starts": prec["starts"],
                              "plan_energy_j": prec["energy_j"] if prec["trajectory"] is not None else None,
                              "planned_duration_s": prec["duration_s"] if prec["trajectory"] is not None else None,
                              "replay_tau_ratio": float(me.tau_ratio[j]),
                              "replay_speed_ratio": float(me.speed_ratio[j]),
                              "fallback": me_fb},
               "terms_abs_oracle_j": abs_terms(src.terms_j, src.steps, baseline, dt, j),
               "terms_abs_min_energy_j": abs_terms(me.terms_j, me.steps, baseline, dt, j),
               "terms_abs_minjerk_j": abs_terms(mj.terms_j, mj.steps, baseline, dt, j)}
        rows.append(row)

    def count(reasons):  # by reason, without the per-target numbers in parentheses
        out = {}
        for r in reasons:
            if r:
                k = r.split(" (")[0]
                out[k] = out.get(k, 0) + 1
        return out

    genuine = [r for r in rows if r["oracle"]["fallback"] is None and r["min_energy"]["fallback"] is None]
    summary = {
        "ratio_min_energy_to_oracle": stats_of([r["ratio_min_energy_to_oracle"] for r in rows]),
        "ratio_minjerk_to_oracle": stats_of([r["ratio_minjerk_to_oracle"] for r in rows]),
        # the same ratios on the targets where neither the oracle nor the plan fell back to min-jerk
        "ratio_min_energy_to_oracle_genuine": stats_of([r["ratio_min_energy_to_oracle"] for r in genuine]),
        "ratio_minjerk_to_oracle_genuine": stats_of([r["ratio_minjerk_to_oracle"] for r in genuine]),
        "energy_abs_oracle_j": stats_of([r["energy_abs_oracle_j"] for r in rows]),
        "energy_abs_min_energy_j": stats_of([r["energy_abs_min_energy_j"] for r in rows]),
        "energy_abs_minjerk_j": stats_of([r["energy_abs_minjerk_j"] for r in rows]),
        "duration_oracle_s": stats_of([r["duration_oracle_s"] for r in rows]),
        "duration_min_energy_s": stats_of([r["duration_min_energy_s"] for r in rows]),
        "duration_minjerk_s": stats_of([r["duration_minjerk_s"] for r in rows]),
        "oracle_fallbacks": count(r["oracle"]["fallback"] for r in rows),
        "oracle_fallbacks_n": sum(r["oracle"]["fallback"] is not None for r in rows),
        "min_energy_fallbacks": count(r["min_energy"]["fallback"] for r in rows),
        "min_energy_fallbacks_n": sum(r["min_energy"]["fallback"] is not None for r in rows),
        "genuine_n": len(genuine),
        "min_energy_below_oracle_n": sum(r["energy_abs_min_energy_j"] < r["energy_abs_oracle_j"] for r in rows),
        "min_energy_replay_over_limit_n": sum(r["min_energy"]["replay_tau_ratio"] > LIMIT_RATIO_MAX
                                              or r["min_energy"]["replay_speed_ratio"] > LIMIT_RATIO_MAX
                                              for r in rows),
        "oracle_at_duration_cap": sum(r["oracle"]["fallback"] is None and r["duration_oracle_s"] >= cap - 1.5 * dt
                                      for r in rows),
        "min_energy_at_duration_cap": sum(r["min_energy"]["planned_duration_s"] is not None
                                          and r["min_energy"]["planned_duration_s"] >= cap - 1e-6 for r in rows),
        "solve_s": stats_of([r["oracle"]["solve_s"] for r in rows]),
        "plan_solve_s": stats_of([r["min_energy"]["plan_solve_s"] for r in rows]),
        "plan_iterations": stats_of([r["min_energy"]["iterations"] for r in rows]),
        "gap_min_energy_minus_oracle_by_term_j": {
            k: stats_of([r["terms_abs_min_energy_j"][k] - r["terms_abs_oracle_j"][k] for r in rows])["mean"]
            for k in TERM_NAMES},
    }
    out = {"config": {**oracle_key, "planner": planner_id, "baseline_w": baseline,
                      "settle_allowance_s": SETTLE_ALLOWANCE_S, "policy": policy, "workers": workers,
                      "plans_superseded_in_checkpoint": stale, "solve_wall_s_this_run": wall_s},
           "summary": summary, "targets": rows}
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(out, indent=1))
    return out


def strip_timings(doc):
    """``doc`` without its wall-clock timings (:data:`TIMING_KEYS`): what two runs of one key share."""
    if isinstance(doc, dict):
        return {k: strip_timings(v) for k, v in doc.items() if k not in TIMING_KEYS}
    if isinstance(doc, list):
        return [strip_timings(v) for v in doc]
    return doc
