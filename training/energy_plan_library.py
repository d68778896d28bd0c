"""``g1reach plan-library``: build the min_energy planner's warm-start library
(:mod:`policy_runtime.energy_plan.warm_start`) by solving reaches to convergence.

Reaches as the service sees them: goals are arm configurations with the hand in the
apple-picking box (``safety.envelope.WorkspaceBox``) clear of the body, starts are the home pose (the arm's joint-range centre), another such goal
(a reach after a reach) or a random initial state (the paper's), in equal parts; every plan
is solved from rest with the planner's options and ``max_iter`` raised to converge, with the
clearance rows admission adds for the G1's body (``clearances``, the default; the scene's
obstacles are added per reach at admission) or without a collision model. Progress is
shown; the partial result is checkpointed every ``checkpoint_every`` plans and a run resumes
from it; an existing library is never overwritten unless asked.
"""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from arm import load_arm_model
from policy_runtime.energy import build_power_model
from policy_runtime.energy_plan import DEFAULT_MAX_DURATION_S, SETTLE_ALLOWANCE_S
from policy_runtime.energy_plan.planner import Clearances, MinEnergyPlanner, PlanOptions
from policy_runtime.energy_plan.warm_start import save_library
from training.executors import make_executor

#: SQP iterations per library plan [-] (chosen: 80, past where the energy stops changing by
#: 1e-3 J on the reaches measured while building the first library).
LIBRARY_MAX_ITER = 80

_P: dict = {}


def _init(options: PlanOptions, clearances: bool = False) -> None:
    arm = load_arm_model()
    _P["planner"] = MinEnergyPlanner(arm, build_power_model(arm),
                                     replace(options, max_iter=LIBRARY_MAX_ITER, retry_max_iter=LIBRARY_MAX_ITER),
                                     library=None)
    from arm.collision import CollisionModel

    # what admission's plans keep from the G1's body (no scene): the default limits
    _P["clearances"] = Clearances.of_admission(CollisionModel(arm)) if clearances else None


def _solve(item):
    i, q0, q1 = item
    pl = _P["planner"]
    p = pl.plan_within(q0, np.zeros(7), q1, DEFAULT_MAX_DURATION_S - SETTLE_ALLOWANCE_S, _P["clearances"])
    if p.trajectory is None:
        return i, None
    X = p.trajectory.ctrl_rad[3:-3]
    from policy_runtime.energy_plan.problem import Boundary

    dX = X - pl.straight_start(Boundary(q0, np.zeros(7), q1))
    return i, (dX, p.duration_s, p.energy_j)


def pairs(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(q0 (n, 7), q1 (n, 7)) [rad]: see the module docstring. Goals are drawn uniformly in
    the joint limits and kept where the hand lies in the apple-picking box and the arm is
    clear of the body by the admission margin (FK and the collision model: no IK, so a
    thousand goals take seconds, not the 30-restart IK's minutes)."""
    from arm.collision import CollisionModel
    from safety.admission import COLLISION_MARGIN_M
    from safety.envelope import WorkspaceBox
    from training.targets import sample_initial_states

    arm = load_arm_model()
    col, box = CollisionModel(arm), WorkspaceBox()
    rng = np.random.default_rng(seed)
    goals: list[np.ndarray] = []
    while len(goals) < n:
        q = rng.uniform(arm.q_min_rad, arm.q_max_rad)
        p, _ = arm.fk(q)
        if box.contains(p) and col.clearance(q).distance_m >= COLLISION_MARGIN_M:
            goals.append(q)
    q1 = np.array(goals)
    kind = np.arange(n) % 3
    q0 = np.where((kind == 0)[:, None], arm.q_centre_rad[None, :],
                  np.where((kind == 1)[:, None], q1[rng.permutation(n)], sample_initial_states(arm, n, rng)))
    return q0, q1


def build_library(out: Path, n: int, seed: int, workers: int = 1, options: PlanOptions = PlanOptions(),
                  checkpoint_every: int = 100, overwrite: bool = False, ray_address: str | None = None,
                  clearances: bool = True) -> dict:
    """Solve the ``n`` reaches of ``seed`` (in ``workers`` processes, 1: here, or as Ray tasks
    on the cluster at ``ray_address``: ``training.executors``) and write the library;
    ``clearances``: with the body's clearance rows (``Clearances.of_admission``: the default
    admission limits, no scene), else none. A reach with no plan is left out (counted in the
    card's ``failed``)."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists: pass overwrite to replace it")
    q0, q1 = pairs(n, seed)
    part = Path(str(out) + ".partial.npz")
    done: dict[int, tuple] = {}
    if part.exists():
        with np.load(part, allow_pickle=False) as z:
            for i, dX, T, E in zip(z["index"], z["dX"], z["T"], z["E"]):
                done[int(i)] = (dX, float(T), float(E))
    todo = [(i, q0[i], q1[i]) for i in range(n) if i not in done]

    def checkpoint():
        idx = np.array(sorted(done), dtype=int)
        np.savez(part, index=idx, dX=np.array([done[i][0] for i in idx]).reshape(len(idx), -1, 7),
                 T=np.array([done[i][1] for i in idx]), E=np.array([done[i][2] for i in idx]))

    failed = 0
    with make_executor(workers, ray_address) as executor:
        results = executor.map_unordered("plan library", _solve, todo, [f"reach {it[0]}" for it in todo], _init,
                                         (options, clearances))
        for k, (_, (i, r)) in enumerate(tqdm(results, total=len(todo), desc="plan library")):
            if r is None:
                failed += 1
                continue
            done[i] = r
            if (k + 1) % checkpoint_every == 0:
                checkpoint()
    checkpoint()
    idx = np.array(sorted(done), dtype=int)
    card = {"n_ctrl": options.n_ctrl, "options": asdict(options), "library_max_iter": LIBRARY_MAX_ITER,
            "reaches": int(len(idx)), "failed": failed, "seed": seed,
            "clearances": (None if not clearances else
                           {"collision_model": "arm.collision.CollisionModel (the G1 body, no scene)",
                            "limits": "safety.admission.AdmissionLimits() defaults"}),
            "max_plan_s": DEFAULT_MAX_DURATION_S - SETTLE_ALLOWANCE_S,
            "source": "training/energy_plan_library.py (envelope goals; starts: home, another goal, random)",
            "energy_j_mean": float(np.mean([done[i][2] for i in idx]))}
    save_library(out, q0[idx], q1[idx], np.array([done[i][0] for i in idx]), np.array([done[i][1] for i in idx]),
                 card)
    part.unlink(missing_ok=True)
    return card


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="default: the shipped library's path "
                    "(policy_runtime/models/energy_plan_library.npz, with --no-clearances "
                    "energy_plan_library_arm_alone.npz)")
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=2027)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--ray", default=None, metavar="auto|ADDRESS",
                    help="solve as Ray tasks on this cluster (auto: the one `ray start --head` started)")
    ap.add_argument("--overwrite", action="store_true")
    ap.add_argument("--no-clearances", dest="clearances", action="store_false",
                    help="solve without the body's clearance rows (the library before 2026-12-21)")
    a = ap.parse_args()
    if a.out is None:
        a.out = ("policy_runtime/models/energy_plan_library.npz" if a.clearances else
                 "policy_runtime/models/energy_plan_library_arm_alone.npz")
    print(json.dumps(build_library(Path(a.out), a.n, a.seed, a.workers, overwrite=a.overwrite, ray_address=a.ray,
                                   clearances=a.clearances), indent=2))
