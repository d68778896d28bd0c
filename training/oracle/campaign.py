"""``g1reach oracle``: per target, the minimum-energy reach against the shipped actor and
min-jerk, every energy measured the same way (issue 15).

For each of N targets sampled by the paper's rule (``sample_target_set(seed)``):

- **region**: the oracle to the paper's success region (:class:`EndCondition.REGION`)
  against the actor's and min-jerk's episodes in the kinematic environment, which end at
  the first entry into that region (the tables' numbers);
- **settled**: the oracle to the IK goal at rest (:class:`EndCondition.SETTLED`) against
  min-jerk to the same goal and the actor run until it has settled there (within
  :data:`SETTLE_Q_TOL_RAD` and :data:`SETTLE_DQ_TOL_RAD_S` for the rest of the 300 steps).

Every energy is the exact metric of the kinematic environment: the oracle's continuous
trajectory is sampled on the 100 Hz grid and replayed through :class:`BatchedReachEnv`
(a = (q_{k+1} - q_k) / (dt dq_max), the min-jerk baseline's own way), so the RNEA torque,
eq:power and the success test are the ones the actor is scored by. A solve that fails,
misses the region in the replay, exceeds a limit there, or ends above min-jerk in the
chosen metric falls back to min-jerk (and says why): the oracle is never worse than min-jerk.

Solves are checkpointed one line per target (``<json>.partial.jsonl``): a run that is
stopped resumes where it was.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from arm import ArmModel, load_arm_model
from policy_runtime.energy import build_power_model
from policy_runtime.minjerk import plan_min_jerk
from power import TERM_NAMES, PowerModel
from training.env import BatchedReachEnv, ReachEnvConfig
from training.executors import Executor, make_executor
from training.evaluation import ActorBatchController, MinJerkBatchController, run_kinematic_episodes
from policy_runtime.oracle.problem import EndCondition, OracleOptions, OracleProblem, Trajectory, min_jerk_guess
from training.targets import TargetSet, sample_target_set

#: The actor counts as settled from the step after which it stays within this of its IK
#: goal [rad] (the service's per-joint settle tolerance, ``policy_runtime.settle``: 2e-3 rad;
#: half of it here, where nothing is foreign to the controller) ...
SETTLE_Q_TOL_RAD = 1e-3
#: ... and below this joint speed [rad/s] (chosen: 1 % of the speed limit of 2.5 rad/s,
#: tab:joint_limits, at which a step moves 0.1 mrad).
SETTLE_DQ_TOL_RAD_S = 0.025
#: A replay is within the limits when the largest |tau| / tau_max and |a_eff| stay at or
#: below this [-] (exact limits; the solver keeps ``limit_margin`` free for the sampling).
LIMIT_RATIO_MAX = 1.0 + 1e-9


@dataclass(frozen=True)
class Replay:
    """Trajectories replayed through the kinematic environment (one entry per target).

    Attributes:
        net_j: the paper's energy (eq:power with eq:delta_tau) [J], (M,).
        terms_j: each of the five terms [J], net (copper with the baseline subtracted).
        steps: control steps counted [-], (M,).
        success: entered the success region [-], (M,) bool.
        tau_ratio: largest |tau_i| / tau_max_i over the counted steps [-], (M,).
        speed_ratio: largest |a_eff| (1 = the speed limit) before the environment's clip [-].
    """

    net_j: np.ndarray
    terms_j: dict
    steps: np.ndarray
    success: np.ndarray
    tau_ratio: np.ndarray
    speed_ratio: np.ndarray


def replay(arm: ArmModel, power: PowerModel, targets: TargetSet, tables: list[np.ndarray], *,
           stop_at_success: bool, hold_at_end: bool) -> Replay:
    """Replay position tables (K_j + 1, 7) [rad] on the 100 Hz grid, each starting at its
    target's initial state, through one :class:`BatchedReachEnv`. ``stop_at_success``:
    count steps up to the first entry into the success region (the episode's end);
    ``hold_at_end``: one more step holding the last position (the arm comes to rest)."""
    M = len(targets)
    if len(tables) != M:
        raise ValueError(f"{len(tables)} tables for {M} targets")
    for j, tab in enumerate(tables):
        if tab.ndim != 2 or tab.shape[1] != 7 or not np.allclose(tab[0], targets.q_init_rad[j], atol=1e-9):
            raise ValueError(f"table {j} must be (K + 1, 7) and start at the target's initial state")
    env = BatchedReachEnv(M, ReachEnvConfig(), arm=arm, power_model=power)
    env.reset(targets)
    dt, dq_max = env.config.mdp.dt_s, env.config.mdp.dq_max_rad_s
    K = np.array([len(t) - 1 for t in tables]) + int(hold_at_end)
    padded = np.stack([np.vstack([t, np.repeat(t[-1:], K.max() + 1 - len(t), axis=0)]) for t in tables])
    net, steps = np.zeros(M), np.zeros(M, dtype=int)
    terms = {k: np.zeros(M) for k in TERM_NAMES}
    success, active = np.zeros(M, bool), np.ones(M, bool)
    tau_ratio, speed_ratio = np.zeros(M), np.zeros(M)
    for k in range(int(K.max())):
        active &= k < K
        if not active.any():
            break
        a = (padded[:, k + 1] - env.q) / (dt * dq_max)
        speed_ratio[active] = np.maximum(speed_ratio[active], np.abs(a[active]).max(axis=1))
        res = env.step_effective(a)
        info = res.info
        net[active] += info["power_w"][active] * dt
        for name, v in info["power_terms_w"].items():
            terms[name][active] += v[active] * dt
        steps[active] += 1
        tau_ratio[active] = np.maximum(tau_ratio[active],
                                       (np.abs(info["tau_nm"][active]) / arm.torque_limit_nm).max(axis=1))
        success |= active & res.terminated
        if stop_at_success:
            active &= ~res.terminated
    return Replay(net, terms, steps, success, tau_ratio, speed_ratio)


def plan_table(q0: np.ndarray, q1: np.ndarray, dt_s: float, dq_max: float) -> np.ndarray:
    """Min-jerk from q0 to q1 at rest, on the control grid (K + 1, 7), K = ceil(T / dt)."""
    plan = plan_min_jerk(q0, q1, dq_max)
    T = float(plan.duration_s[0])
    K = max(1, int(math.ceil(T / dt_s - 1e-9)))
    return np.stack([plan.position(min(k * dt_s, T))[0] for k in range(K + 1)])


# ----------------------------------------------------------------- solving (workers)
_WORKER: dict = {}


def _init_worker(options: OracleOptions) -> None:
    arm = load_arm_model()
    power = build_power_model(arm)
    _WORKER.update(arm=arm, options=options,
                   problems={e: OracleProblem(arm, power, e, options) for e in EndCondition})


def _solve_one(item: tuple) -> dict:
    """Both end conditions for one target (in a worker): solver outcomes, JSON-ready."""
    j, q0, q_goal, q_ik, p_t, R_t = item
    o: OracleOptions = _WORKER["options"]
    dq_max = float(o.mdp.dq_max_rad_s)
    out = {"index": int(j)}
    for end, goal in ((EndCondition.REGION, q_goal), (EndCondition.SETTLED, q_ik)):
        prob: OracleProblem = _WORKER["problems"][end]
        try:
            sol = prob.solve(q0, min_jerk_guess(q0, goal, o.intervals, dq_max), q_end_rad=q_ik, p_target_m=p_t, R_target=R_t)
            out[end.value] = {"status": sol.status, "solved": sol.solved, "iterations": sol.iterations,
                              "solve_s": sol.solve_s, "objective_j": sol.objective_j,
                              "trajectory": None if sol.trajectory is None else sol.trajectory.to_dict()}
        except Exception as exc:  # a solver crash is a failed solve: min-jerk stands in, the reason is kept
            out[end.value] = {"status": f"error: {type(exc).__name__}: {exc}", "solved": False, "iterations": 0,
                              "solve_s": float("nan"), "objective_j": float("nan"), "trajectory": None}
    return out


def solve_all(items: list[tuple], options: OracleOptions, checkpoint: Path, executor: Executor,
              progress: bool = True) -> dict[int, dict]:
    """Solve every item not yet in ``checkpoint`` (JSON lines), appending as they finish."""
    done: dict[int, dict] = {}
    if checkpoint.exists():
        for line in checkpoint.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a kill: solved again
            done[int(rec["index"])] = rec
    todo = [it for it in items if int(it[0]) not in done]
    checkpoint.parent.mkdir(parents=True, exist_ok=True)
    bar = tqdm(total=len(items), initial=len(items) - len(todo), desc="oracle solves", disable=not progress)
    with open_checkpoint(checkpoint) as fh:
        try:
            for rec in map_solves(_solve_one, todo, _init_worker, (options,), executor):
                fh.write(json.dumps(rec) + "\n")
                fh.flush()
                done[rec["index"]] = rec
                bar.update(1)
        finally:
            bar.close()
    return done


def open_checkpoint(path: Path):
    """``path`` opened to append JSON lines; a last line cut by a kill is ended first, so
    the next record starts a line of its own (the cut line stays unreadable: solved again)."""
    if path.exists() and path.stat().st_size:
        with path.open("rb") as fh:
            fh.seek(-1, 2)
            cut = fh.read(1) != b"\n"
        if cut:
            with path.open("a") as fh:
                fh.write("\n")
    return path.open("a")


def map_solves(fn, todo: list, initializer, initargs: tuple, executor: Executor):
    """``fn(item)`` for every item of ``todo`` (``item[0]``: the target's index), as they
    finish, on ``executor`` (``training.executors``: here, a local pool of spawned
    processes terminated when the consumer stops, e.g. on Ctrl-C, or Ray tasks cancelled
    then; the checkpoint keeps what finished). A failure names its target."""
    labels = [f"target {int(it[0])}" for it in todo]
    for _, rec in executor.map_unordered("oracle", fn, todo, labels, initializer, initargs):
        yield rec


# ----------------------------------------------------------------- the actor, settled
def actor_until_settled(actor, targets: TargetSet, arm: ArmModel, power: PowerModel, seed: int) -> dict:
    """Run the actor the whole horizon (no stop at success) and cut each episode where it
    has settled at its IK goal: net energy [J], terms [J] and steps up to there (steps = -1:
    not settled within the horizon). The environment and its IK seed are the table's."""
    from training.config import env_config_from_card

    config = env_config_from_card(actor.card)
    env = BatchedReachEnv(len(targets), config, seed=seed, arm=arm, power_model=power)
    obs = env.reset(targets)
    T, M, dt = config.mdp.horizon_steps, len(targets), config.mdp.dt_s
    p = np.zeros((T, M)); tm = {k: np.zeros((T, M)) for k in TERM_NAMES}
    bad = np.zeros((T, M), bool)
    for k in range(T):
        res = env.step(actor.act(obs))
        obs = res.obs
        p[k] = res.info["power_w"]
        for name, v in res.info["power_terms_w"].items():
            tm[name][k] = v
        bad[k] = (np.abs(env.q - env.q_ik).max(axis=1) > SETTLE_Q_TOL_RAD) | \
                 (np.abs(env.dq).max(axis=1) > SETTLE_DQ_TOL_RAD_S)
    # settled after step s: no violation at or after s (steps 0..s-1 counted: s steps)
    last_bad = np.where(bad.any(axis=0), T - 1 - np.argmax(bad[::-1], axis=0), -1)
    steps = last_bad + 1
    settled = ~bad[-1]
    mask = np.arange(T)[:, None] < steps[None, :]
    return {"net_j": (p * mask).sum(axis=0) * dt, "terms_j": {k: (v * mask).sum(axis=0) * dt for k, v in tm.items()},
            "steps": np.where(settled, steps, -1), "q_ik_rad": env.q_ik.copy()}


# ----------------------------------------------------------------- the campaign
def metric_of(net_j, steps, baseline_w: float, options: OracleOptions, dt_s: float):
    """The chosen metric [J] from net energies and step counts."""
    dur = np.asarray(steps, float) * dt_s
    return np.asarray(net_j, float) + (baseline_w + (options.standby_w if options.metric == "battery" else 0.0)) * dur


def abs_terms(terms: dict, steps, baseline_w: float, dt_s: float, j: int) -> dict:
    """One target's five terms [J] in the absolute metric (copper without the baseline)."""
    out = {k: float(v[j]) for k, v in terms.items()}
    out["copper"] += baseline_w * float(steps[j]) * dt_s
    return out


def stats_of(x) -> dict:
    x = np.asarray([v for v in x if v is not None and math.isfinite(v)], float)
    if x.size == 0:
        return {"n": 0, "mean": None, "median": None, "p90": None, "min": None, "max": None}
    return {"n": int(x.size), "mean": float(x.mean()), "median": float(np.median(x)),
            "p90": float(np.percentile(x, 90)), "min": float(x.min()), "max": float(x.max())}


def run_oracle(episodes: int, seed: int, json_path: Path, options: OracleOptions = OracleOptions(),
               policy_path: str | Path | None = None, workers: int = 1, progress: bool = True,
               ray_address: str | None = None) -> dict:
    """The whole campaign; writes ``json_path`` and returns its content (see the module doc).
    The solves run in ``workers`` processes (1: here) or as Ray tasks on the cluster at
    ``ray_address`` (``training.executors``); each is the same wherever it runs."""
    from policy_runtime.actor import load_actor
    from training.config import env_config_from_card

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    arm = load_arm_model()
    power = build_power_model(arm)
    targets = sample_target_set(arm, episodes, seed)
    dt, dq_max = options.mdp.dt_s, float(options.mdp.dq_max_rad_s)
    baseline = power.baseline_w

    actor = load_actor(policy_path, arm=arm)
    pol_metrics, pol = run_kinematic_episodes(ActorBatchController(actor), targets, env_config_from_card(actor.card),
                                              arm, progress=False, seed=seed)
    _, mj = run_kinematic_episodes(MinJerkBatchController(), targets, ReachEnvConfig(), arm, progress=False, seed=seed)
    pol_settled = actor_until_settled(actor, targets, arm, power, seed)
    q_ik = pol_settled["q_ik_rad"]
    mj_settled = replay(arm, power, targets, [plan_table(targets.q_init_rad[j], q_ik[j], dt, dq_max)
                                              for j in range(episodes)], stop_at_success=False, hold_at_end=True)

    items = [(j, targets.q_init_rad[j], targets.q_goal_rad[j], q_ik[j], targets.p_target_m[j], targets.R_target[j])
             for j in range(episodes)]
    t0 = time.monotonic()
    with make_executor(workers, ray_address) as executor:
        solved = solve_all(items, options, Path(str(json_path) + ".partial.jsonl"), executor, progress)
    wall_s = time.monotonic() - t0

    def oracle_tables(end: EndCondition, fallback_tables):
        tabs, recs = [], []
        for j in range(episodes):
            rec = solved[j][end.value]
            tr = None if rec["trajectory"] is None else Trajectory.from_dict(rec["trajectory"])
            if tr is not None:
                tab = tr.sample(dt)
                tab[0] = targets.q_init_rad[j]
                tab = np.clip(tab, arm.q_min_rad, arm.q_max_rad)
            tabs.append(tab if tr is not None else fallback_tables[j]); recs.append(rec)
        return tabs, recs

    mj_region_tabs = [plan_table(targets.q_init_rad[j], targets.q_goal_rad[j], dt, dq_max) for j in range(episodes)]
    mj_settled_tabs = [plan_table(targets.q_init_rad[j], q_ik[j], dt, dq_max) for j in range(episodes)]
    reg_tabs, reg_recs = oracle_tables(EndCondition.REGION, mj_region_tabs)
    set_tabs, set_recs = oracle_tables(EndCondition.SETTLED, mj_settled_tabs)
    reg = replay(arm, power, targets, reg_tabs, stop_at_success=True, hold_at_end=False)
    sett = replay(arm, power, targets, set_tabs, stop_at_success=False, hold_at_end=True)

    rows = []
    for j in range(episodes):
        row = {"index": j, "q_init_rad": targets.q_init_rad[j].tolist(), "q_goal_rad": targets.q_goal_rad[j].tolist(),
               "q_ik_rad": q_ik[j].tolist(), "p_target_m": targets.p_target_m[j].tolist()}
        for end, rp, recs, policy, minjerk in (
                (EndCondition.REGION, reg, reg_recs,
                 {"net_j": pol.energy_j, "steps": pol.steps, "terms_j": pol.terms_j, "ok": pol.success},
                 {"net_j": mj.energy_j, "steps": mj.steps, "terms_j": mj.terms_j, "ok": mj.success}),
                (EndCondition.SETTLED, sett, set_recs,
                 {"net_j": pol_settled["net_j"], "steps": pol_settled["steps"], "terms_j": pol_settled["terms_j"],
                  "ok": pol_settled["steps"] >= 0},
                 {"net_j": mj_settled.net_j, "steps": mj_settled.steps, "terms_j": mj_settled.terms_j,
                  "ok": np.ones(episodes, bool)})):
            rec = recs[j]
            e_mj = float(metric_of(minjerk["net_j"][j], minjerk["steps"][j], baseline, options, dt))
            e_or = float(metric_of(rp.net_j[j], rp.steps[j], baseline, options, dt))
            reached = bool(rp.success[j]) if end is EndCondition.REGION else True
            within = rp.tau_ratio[j] <= LIMIT_RATIO_MAX and rp.speed_ratio[j] <= LIMIT_RATIO_MAX
            if rec["trajectory"] is None or not rec["solved"]:
                why = f"solver: {rec['status']}"
            elif not reached:
                why = "replay: missed the success region"
            elif not within:
                why = f"replay: over a limit (torque x{rp.tau_ratio[j]:.3f}, speed x{rp.speed_ratio[j]:.3f})"
            elif e_or > e_mj:
                why = "above min-jerk"
            else:
                why = None
            fb = why is not None
            src_net, src_steps, src_terms = ((minjerk["net_j"], minjerk["steps"], minjerk["terms_j"]) if fb
                                             else (rp.net_j, rp.steps, rp.terms_j))
            pol_ok = bool(policy["ok"][j])
            d = {
                "energy_abs_oracle_j": float(metric_of(src_net[j], src_steps[j], baseline, ABS_OPTIONS, dt)),
                "energy_abs_policy_j": float(metric_of(policy["net_j"][j], policy["steps"][j], baseline, ABS_OPTIONS, dt))
                if pol_ok else None,
                "energy_abs_minjerk_j": float(metric_of(minjerk["net_j"][j], minjerk["steps"][j], baseline, ABS_OPTIONS, dt)),
                "energy_net_oracle_j": float(src_net[j]),
                "energy_net_policy_j": float(policy["net_j"][j]) if pol_ok else None,
                "energy_net_minjerk_j": float(minjerk["net_j"][j]),
                "energy_metric_oracle_j": e_mj if fb else e_or,
                "duration_oracle_s": float(src_steps[j]) * dt,
                "duration_policy_s": float(policy["steps"][j]) * dt if pol_ok else None,
                "duration_minjerk_s": float(minjerk["steps"][j]) * dt,
                "solve_s": rec["solve_s"], "ipopt_status": rec["status"], "iterations": rec["iterations"],
                "solver_objective_j": rec["objective_j"],
                "solved_replay_j": e_or if rec["trajectory"] is not None else None,
                "fallback": why,
                "terms_abs_oracle_j": abs_terms(src_terms, src_steps, baseline, dt, j),
                "terms_abs_policy_j": abs_terms(policy["terms_j"], policy["steps"], baseline, dt, j) if pol_ok else None,
                "terms_abs_minjerk_j": abs_terms(minjerk["terms_j"], minjerk["steps"], baseline, dt, j),
            }
            row[end.value] = d
        row.update({k: row["region"][k] for k in _TOP_KEYS})  # the spec's keys: the region variant
        rows.append(row)

    def summary_of(end: str) -> dict:
        r = [row[end] for row in rows]
        ratio = [x["energy_abs_policy_j"] / x["energy_abs_oracle_j"] for x in r
                 if x["energy_abs_policy_j"] is not None and x["energy_abs_oracle_j"] > 0]
        ratio_mj = [x["energy_abs_minjerk_j"] / x["energy_abs_oracle_j"] for x in r if x["energy_abs_oracle_j"] > 0]
        e_metric_mj = [float(metric_of(x["energy_net_minjerk_j"], round(x["duration_minjerk_s"] / dt), baseline, options, dt))
                       for x in r]
        fb = {}
        for x in r:
            if x["fallback"]:
                key = x["fallback"].split(" (")[0] if not x["fallback"].startswith("solver") else x["fallback"]
                fb[key] = fb.get(key, 0) + 1
        gap = {k: stats_of([x["terms_abs_policy_j"][k] - x["terms_abs_oracle_j"][k] for x in r
                          if x["terms_abs_policy_j"] is not None])["mean"] for k in TERM_NAMES}
        return {
            "ratio_policy_to_oracle": stats_of(ratio), "ratio_minjerk_to_oracle": stats_of(ratio_mj),
            "oracle_at_or_below_minjerk_pct": 100.0 * float(np.mean(
                [x["energy_metric_oracle_j"] <= m + 1e-9 for x, m in zip(r, e_metric_mj)])),
            "solved_below_minjerk_pct": 100.0 * float(np.mean([x["fallback"] is None for x in r])),
            "fallbacks": fb,
            "energy_abs_oracle_j": stats_of([x["energy_abs_oracle_j"] for x in r]),
            "energy_abs_policy_j": stats_of([x["energy_abs_policy_j"] for x in r]),
            "energy_abs_minjerk_j": stats_of([x["energy_abs_minjerk_j"] for x in r]),
            "energy_net_oracle_j": stats_of([x["energy_net_oracle_j"] for x in r]),
            "energy_net_policy_j": stats_of([x["energy_net_policy_j"] for x in r]),
            "energy_net_minjerk_j": stats_of([x["energy_net_minjerk_j"] for x in r]),
            "duration_oracle_s": stats_of([x["duration_oracle_s"] for x in r]),
            "duration_policy_s": stats_of([x["duration_policy_s"] for x in r]),
            "duration_minjerk_s": stats_of([x["duration_minjerk_s"] for x in r]),
            "oracle_at_duration_cap": int(sum(x["fallback"] is None and
                                              x["duration_oracle_s"] >= options.duration_max_s - 1.5 * dt for x in r)),
            "policy_not_settled": int(sum(x["energy_abs_policy_j"] is None for x in r)),
            "solve_s": stats_of([x["solve_s"] for x in r]),
            "gap_policy_minus_oracle_by_term_j": gap,
        }

    out = {
        "config": {"episodes": episodes, "seed": seed, "metric": options.metric, "standby_w": options.standby_w,
                   "intervals": options.intervals, "limit_margin": options.limit_margin,
                   "duration_max_s": options.duration_max_s, "baseline_w": baseline,
                   "policy": {"path": str(actor.path), "sha256": actor.sha256, "name": actor.name},
                   "policy_success_rate": pol_metrics["success_rate"], "workers": workers,
                   "solve_wall_s_this_run": wall_s},
        "summary": {**{k: summary_of("region")[k] for k in ("ratio_policy_to_oracle",)},
                    "region": summary_of("region"), "settled": summary_of("settled")},
        "targets": rows,
    }
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(out, indent=1))
    return out


#: The absolute metric (for the abs_* fields, whatever the chosen metric).
ABS_OPTIONS = OracleOptions()
#: Per-target keys the issue names, copied to the top level of each target from "region".
_TOP_KEYS = ("energy_abs_oracle_j", "energy_abs_policy_j", "energy_abs_minjerk_j", "energy_net_oracle_j",
             "energy_net_policy_j", "energy_net_minjerk_j", "duration_oracle_s", "duration_policy_s",
             "duration_minjerk_s", "solve_s")
