"""``g1reach robustness``: settle-and-hold on plants that are not the controller's model.

Every condition runs the service's own loop (gravity feed-forward, integral action,
settling, the safety pipeline) on the MuJoCo backend with a plant that differs from the
embedded MJCF along one axis, or along all of them at once (the combined randomised plant
of issue 10), on the same n reachable-envelope targets: the target position is the FK of a
reachable joint configuration (position IK residual < 2 cm, then the exact reachable
pose), so a settle tolerance of a few mm is attainable. After each reach the loop holds
for ``hold_s`` (the service's idle hold) and the *true* EE motion (plant state, no sensor
noise) is measured.

Reported per condition: first-entry success (the paper's metric) and energy, settled
success and energy, settled within the acceptance bound (1 cm / 3 deg), settled errors,
the EE drift over the hold (95th percentile, max), energy vs the nominal plant. One JSON
per condition in ``out_dir/conditions/`` (a finished condition is not run again: the run
resumes), then ``robustness.json`` and ``robustness.png``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from arm import load_arm_model
from policy_runtime.settle import IntegralConfig
from sim_backend.plant import PlantSpec, Randomization
from training.dynamics_eval import run_loop_episodes
from training.executors import make_executor
from training.targets import TargetSet, sample_envelope_targets

#: Acceptance bound of a settled reach (issue 10): 1 cm, 3 deg.
ACCEPT_POSITION_M = 0.01
ACCEPT_ORIENTATION_RAD = math.radians(3.0)

#: The combined randomised plant (issue 10 acceptance).
COMBINED_RANGES = {
    "payload_kg": (0.0, 0.5), "payload_com_radius_m": (0.0, 0.05), "link_mass_scale": (0.85, 1.15),
    "damping_scale": (0.5, 3.0), "frictionloss_scale": (0.5, 3.0), "torque_scale": (0.9, 1.0),
    "kp_scale": (0.8, 1.2), "kd_scale": (0.8, 1.2), "command_delay_ticks": (0, 2),
    "q_noise_rad": (0.001, 0.001), "dq_noise_rad_s": (0.05, 0.05),
}


def conditions(seed: int) -> dict[str, PlantSpec]:
    """One perturbation axis at a time (at the combined plant's worst end) plus the combined plant."""
    return {
        "nominal": PlantSpec(),
        "payload": PlantSpec(payload_kg=0.5, payload_com_m=(0.05, 0.0, 0.0)),
        "link_mass": PlantSpec(link_mass_scale=1.15),
        "friction": PlantSpec(damping_scale=3.0, frictionloss_scale=3.0),
        "weak_motors": PlantSpec(torque_scale=0.9),
        "driver_gains": PlantSpec(kp_scale=0.8, kd_scale=0.8),
        "delay": PlantSpec(command_delay_ticks=2),
        "noise": PlantSpec(q_noise_rad=0.001, dq_noise_rad_s=0.05),
        "combined": PlantSpec(randomize=Randomization(COMBINED_RANGES, seed)),
    }


#: Ablations: a condition's plant with a loop setting changed (not run by default).
ABLATIONS = {"combined_no_integral": ("combined", {"integral": IntegralConfig(gain_nm_per_rad_s=0.0)})}


def _without_gravity_error(seed: int) -> PlantSpec:
    """The combined plant with gravity as the model knows it: no payload, link masses as modelled."""
    ranges = {k: v for k, v in COMBINED_RANGES.items()
              if k not in ("payload_kg", "payload_com_radius_m", "link_mass_scale")}
    return PlantSpec(randomize=Randomization(ranges, seed))


#: Plant ablations: a plant with one cost taken away, to attribute an energy ratio between
#: controllers to what the plant makes both pay (not run by default; issue 26's attribution,
#: ``analysis.controller_ratio``): ``frictionless`` is the nominal plant without the joints'
#: viscous damping (0.05 N m s/rad) and dry friction (0.1 N m) of ``arm/models/g1_left_arm.xml``;
#: ``combined_known_gravity`` the combined plant without the payload and link-mass ranges (the
#: model's gravity exact; the other draws of an episode differ from ``combined``'s).
PLANT_ABLATIONS = {
    "frictionless": lambda seed: PlantSpec(damping_scale=0.0, frictionloss_scale=0.0),
    "combined_known_gravity": _without_gravity_error,
}


def _known(seed: int) -> list[str]:
    """Every condition name: the defaults, then the loop and the plant ablations."""
    return list(conditions(seed)) + list(ABLATIONS) + list(PLANT_ABLATIONS)


def _condition(name: str, seed: int) -> tuple[PlantSpec, dict]:
    if name in PLANT_ABLATIONS:
        return PLANT_ABLATIONS[name](seed), {}
    if name in ABLATIONS:
        base, overrides = ABLATIONS[name]
        return conditions(seed)[base], overrides
    return conditions(seed)[name], {}


#: With admission, the loop holds each start this long before the target is admitted (from
#: the state it then measures) and reached [s]: the service admits reaches to an arm that
#: holds, and an episode's plant is new at its start (the integral has learnt nothing). Chosen
#: by measurement: the combined plant's first 40 starts, engaged and held 3 s, sag up to 27 mm
#: (p95 20 mm) under payloads the model does not know and come within 0.5 mm of where they end
#: after a median 1.3 s, p95 2.3 s (this 2-core Xeon, 2026-12-21). Without it, 2 of 208 reaches
#: through admission stopped for ``collision_imminent`` in their first 0.2 s, one of them a start
#: 21 mm from the hip sagging 6 mm toward it.
PRE_HOLD_S = 2.5

#: Most redraws of one start configuration that is not clear of the body [-] (at the
#: measured rate, ~10 % of the paper's starts within the margin, 50 redraws all but never fail).
MAX_START_REDRAWS = 50


def reachable_targets(n: int, seed: int, clear_starts: bool = False) -> TargetSet:
    """n reachable-envelope targets: envelope points whose position IK converged, with the
    target position moved onto the reachable FK of the IK solution (a pose the arm can reach).

    ``clear_starts``: a start configuration closer to the G1's body than admission's margin
    (``safety.admission.COLLISION_MARGIN_M``) is drawn again from the same distribution
    (seeded by the seed and its index): the robot never stands in its own body, since
    every reach it made was admitted clear of it. The targets are the same either way."""
    from arm.collision import CollisionModel
    from safety.admission import COLLISION_MARGIN_M
    from arm.sampling import sample_initial_states

    arm = load_arm_model()
    t, _ = sample_envelope_targets(arm, n, seed)
    t.p_target_m[:] = np.array([arm.fk(q)[0] for q in t.q_goal_rad])
    if clear_starts:
        body = CollisionModel(arm)
        for i in range(n):
            rng = np.random.default_rng([seed, i])
            for _ in range(MAX_START_REDRAWS):
                if body.clearance(t.q_init_rad[i]).distance_m >= COLLISION_MARGIN_M:
                    break
                t.q_init_rad[i] = sample_initial_states(arm, 1, rng)[0]
            else:
                raise RuntimeError(f"no start clear of the body for target {i} in {MAX_START_REDRAWS} draws")
    return t


@dataclass(frozen=True)
class _Job:
    condition: str
    plant: PlantSpec
    targets: TargetSet
    start: int
    hold_ticks: int
    controller: str
    policy_path: str | None
    loop_overrides: dict
    collisions: bool
    admission: bool
    pre_hold_ticks: int = 0


def _run_chunk(job: _Job) -> dict:
    m = run_loop_episodes(job.controller, job.targets, "mujoco", job.policy_path, plant=job.plant, hold_ticks=job.hold_ticks,
                          progress=False, episode_offset=job.start, keep_rows=True, loop_overrides=job.loop_overrides,
                          collisions=job.collisions, admission=job.admission, pre_hold_ticks=job.pre_hold_ticks)
    refused = m["admission"]["refused_episodes"] if job.admission else []
    return {"condition": job.condition, "start": job.start, "size": len(job.targets), "rows": m["rows"],
            "refused": refused, "reasons": m["reasons"]}


def summarise(condition: str, rows: list[dict], nominal_energy_j: float | None = None,
              refused: list[dict] | None = None) -> dict:
    """The table row of one condition from its per-episode rows (the admitted ones when the
    campaign ran admission; ``refused``: the refused targets, counted by reason)."""
    n = len(rows)
    entered = [r for r in rows if r["entered"]]
    settled = [r for r in rows if r["settled"]]
    within = [r for r in settled if r["settle_position_error_m"] < ACCEPT_POSITION_M
              and r["settle_orientation_error_rad"] < ACCEPT_ORIENTATION_RAD]
    drift = np.array([r["hold_drift_m"] for r in rows if r.get("hold_drift_m") is not None])
    e_entry = float(np.mean([r["entry_energy_j"] for r in entered])) if entered else float("nan")
    e_settled = float(np.mean([r["settle_energy_j"] for r in settled])) if settled else float("nan")
    pct = lambda x: 100.0 * len(x) / n if n else float("nan")  # noqa: E731
    row = {
        "condition": condition, "n": n,
        "entry_success_pct": pct(entered), "settled_success_pct": pct(settled),
        "settled_within_acceptance_pct": pct(within),
        "settled_position_error_mm_median": 1e3 * float(np.median([r["settle_position_error_m"] for r in settled]))
        if settled else float("nan"),
        "settled_position_error_mm_p95": 1e3 * float(np.percentile([r["settle_position_error_m"] for r in settled], 95))
        if settled else float("nan"),
        "settled_orientation_error_deg_p95": math.degrees(float(np.percentile(
            [r["settle_orientation_error_rad"] for r in settled], 95))) if settled else float("nan"),
        "settle_time_s_median": 0.01 * float(np.median([r["settle_ticks"] for r in settled])) if settled else float("nan"),
        "hold_drift_p95_mm": 1e3 * float(np.percentile(drift, 95)) if drift.size else float("nan"),
        "hold_drift_max_mm": 1e3 * float(drift.max()) if drift.size else float("nan"),
        "hold_final_position_error_mm_p95": 1e3 * float(np.percentile(
            [r["hold_final_position_error_m"] for r in rows if r.get("hold_final_position_error_m") is not None], 95))
        if drift.size else float("nan"),
        "hold_trips": sum(1 for r in rows if r.get("hold_trip")),
        "entry_energy_j": e_entry, "settled_energy_j": e_settled,
        "reasons": {k: sum(1 for r in rows if r["reason"] == k) for k in sorted({r["reason"] for r in rows})},
        # the plant's contacts between the left arm and the G1's body (None: rows without the count)
        "episodes_with_contact": sum(1 for r in rows if (r.get("contact_substeps") or 0) > 0)
        if any("contact_substeps" in r for r in rows) else None,
    }
    if refused is not None:
        row["admission"] = {"targets": n + len(refused), "admitted": n,
                            "refused": {e: sum(r["error"] == e for r in refused) for e in sorted({r["error"] for r in refused})},
                            # admitted = held: a hold that tripped before admission is an admitted (failed) episode
                            "pre_hold_trips": int(sum(r.get("phase") == "pre_hold" for r in rows))}
    if nominal_energy_j:
        row["entry_energy_vs_nominal"] = e_entry / nominal_energy_j
    return row


def run_robustness(out_dir: str | Path, episodes: int = 200, seed: int = 2026, hold_s: float = 10.0,
                   conditions: list[str] | None = None, controller: str = "policy", policy_path: str | None = None,
                   workers: int = 2, progress: bool = True, collisions: bool = True,
                   ray_address: str | None = None, admission: bool | None = None,
                   pre_hold_s: float | None = None) -> dict:
    """Run (or resume) every condition; writes JSON per condition, the summary and the plot.
    ``collisions``: the G1's body in the plant and the proximity guard (as the service);
    False: the arm alone (the paper's tables, and this table before the body model).
    ``admission`` (default: ``collisions``): every target first through the service's
    admission from a start clear of the body, as ``POST /reach`` would; a refused target
    is counted by its reason and not run, and the table is over the admitted ones.
    ``pre_hold_s`` (with admission; default :data:`PRE_HOLD_S`, 0 without admission): each
    start is held this long first and admitted from the state then measured (0: from the start
    at rest, the reach at the episode's first tick, as the runs before 2026-12-21).
    Episode chunks run in ``workers`` processes (1: here), or as Ray tasks on the cluster at
    ``ray_address`` (``training.executors``); the result is the same either way."""
    from tqdm import tqdm

    out = Path(out_dir)
    (out / "conditions").mkdir(parents=True, exist_ok=True)
    defaults = list(globals()["conditions"](seed))
    names = defaults if not conditions else conditions
    known = _known(seed)
    unknown = [c for c in names if c not in known]
    if unknown:
        raise ValueError(f"unknown conditions {unknown}; known: {known}")
    all_conditions = {c: _condition(c, seed) for c in names}
    hold_ticks = int(round(hold_s / 0.01))
    admission = collisions if admission is None else admission
    if pre_hold_s is None:
        pre_hold_s = PRE_HOLD_S if admission else 0.0
    if not (math.isfinite(pre_hold_s) and pre_hold_s >= 0):
        raise ValueError(f"pre_hold_s must be a non-negative number of seconds, got {pre_hold_s!r}")
    if pre_hold_s and not admission:
        raise ValueError("pre_hold_s needs admission (the hold's measured state is what admission plans from)")
    pre_hold_ticks = int(round(pre_hold_s / 0.01))
    todo = [c for c in names if not _done(out, c, episodes, hold_ticks, controller, collisions, admission,
                                          pre_hold_ticks)]
    targets = reachable_targets(episodes, seed, clear_starts=admission and collisions) if todo else None
    rows: dict[str, dict[int, list]] = {}
    if todo:
        with make_executor(workers, ray_address) as executor:
            # chunks: a few per process (the result does not depend on them: every episode is
            # seeded by its index, ``episode_offset``)
            chunk = max(1, math.ceil(episodes / max(1, 4 * executor.parallelism)))
            jobs = [_Job(c, all_conditions[c][0], targets.subset(np.arange(s, min(s + chunk, episodes))), s,
                         hold_ticks, controller, policy_path, all_conditions[c][1], collisions, admission,
                         pre_hold_ticks)
                    for c in todo for s in range(0, episodes, chunk)]
            labels = [f"condition {j.condition}, episodes {j.start}..{j.start + len(j.targets) - 1}" for j in jobs]
            for _, r in tqdm(executor.map_unordered("robustness", _run_chunk, jobs, labels), total=len(jobs),
                             desc="robustness", disable=not progress):
                rows.setdefault(r["condition"], {})[r["start"]] = r
                got = rows[r["condition"]]
                if sum(v["size"] for v in got.values()) == episodes:
                    ordered = [row for s in sorted(got) for row in got[s]["rows"]]
                    refused = [x for s in sorted(got) for x in got[s]["refused"]]
                    doc = {"condition": r["condition"], "episodes": episodes, "seed": seed, "hold_ticks": hold_ticks,
                           "controller": controller, "collisions": collisions, "admission": admission,
                           "pre_hold_ticks": pre_hold_ticks, "refused": refused,
                           "plant": all_conditions[r["condition"]][0].to_dict(),
                           "loop_overrides": {k: dataclasses.asdict(v) for k, v in
                                              all_conditions[r["condition"]][1].items()},
                           "rows": ordered}
                    (out / "conditions" / f"{r['condition']}.json").write_text(json.dumps(doc))
    table = []
    nominal = None
    names = [c for c in known if (out / "conditions" / f"{c}.json").is_file()]
    if (out / "conditions" / "nominal.json").is_file():
        nominal = summarise("nominal", json.loads((out / "conditions" / "nominal.json").read_text())["rows"])[
            "entry_energy_j"]
    for c in names:
        doc = json.loads((out / "conditions" / f"{c}.json").read_text())
        row = summarise(c, doc["rows"], nominal, doc.get("refused") if doc.get("admission") else None)
        row["plant"] = doc["plant"]
        table.append(row)
    result = {"episodes": episodes, "seed": seed, "hold_s": hold_s, "controller": controller, "collisions": collisions,
              "admission": admission, "pre_hold_s": pre_hold_ticks * 0.01,
              "acceptance": {"position_m": ACCEPT_POSITION_M, "orientation_rad": ACCEPT_ORIENTATION_RAD},
              "rows": table}
    (out / "robustness.json").write_text(json.dumps(result, indent=2))
    plot_robustness(result, out / "robustness.png")
    return result


def _done(out: Path, condition: str, episodes: int, hold_ticks: int, controller: str, collisions: bool,
          admission: bool, pre_hold_ticks: int = 0) -> bool:
    p = out / "conditions" / f"{condition}.json"
    if not p.is_file():
        return False
    doc = json.loads(p.read_text())
    # a condition file from before the body model ran without it
    return (doc.get("episodes") == episodes and doc.get("hold_ticks") == hold_ticks
            and doc.get("controller") == controller and doc.get("collisions", False) == collisions
            and doc.get("admission", False) == admission and doc.get("pre_hold_ticks", 0) == pre_hold_ticks)


def plot_robustness(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    names = [r["condition"] for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    ax[0].bar(x - 0.2, [r["entry_success_pct"] for r in rows], 0.4, label="first entry (4 cm / 8.6°)")
    ax[0].bar(x + 0.2, [r["settled_within_acceptance_pct"] for r in rows], 0.4, label="settled within 1 cm / 3°")
    ax[0].set_ylim(min(90, min(r["settled_within_acceptance_pct"] for r in rows) - 5), 100.5)
    ax[0].set_ylabel("success [%]")
    ax[0].legend(loc="lower left", fontsize=8)
    ax[1].bar(x - 0.2, [r["hold_drift_p95_mm"] for r in rows], 0.4, label="p95")
    ax[1].bar(x + 0.2, [r["hold_drift_max_mm"] for r in rows], 0.4, label="max")
    ax[1].axhline(3.0, color="k", lw=0.8, ls="--", label="3 mm")
    ax[1].set_ylabel(f"EE drift over a {result['hold_s']:g} s hold [mm]")
    ax[1].legend(fontsize=8)
    ax[2].bar(x - 0.2, [r["entry_energy_j"] for r in rows], 0.4, label="to first entry")
    ax[2].bar(x + 0.2, [r["settled_energy_j"] for r in rows], 0.4, label="to settled")
    ax[2].set_ylabel("energy per reach [J] (paper eq:power)")
    ax[2].legend(fontsize=8)
    for a in ax:
        a.set_xticks(x, names, rotation=35, ha="right", fontsize=8)
        a.grid(axis="y", alpha=0.3)
    fig.suptitle(f"Settle and hold on foreign plants, n = {result['episodes']} reachable-envelope targets per "
                 f"condition, seed {result['seed']} ({result['controller']})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
