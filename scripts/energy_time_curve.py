"""The energy-duration curve of the default controller ``min_energy`` (issue 26): for each
cap S on a reach's duration to settled, the mean absolute arm energy of the min_energy
plan, of the energy oracle at the same cap (both capped at S - SETTLE_ALLOWANCE_S) and of
min-jerk (one duration: a point at its mean), every energy the kinematic environment's
100 Hz replay (:mod:`training.oracle.settled_cap`).

Resumable: each cap's dataset is ``<out>/caps/settled_cap<S>_seed<seed>_n<N>.json`` (its
solves checkpointed beside it in ``.partial.jsonl``); a cap whose JSON exists is read, not
solved again, unless another planner made it (then only its plans are made again): every
point of the curve is the same planner's. Writes ``<out>/curve_seed<seed>_n<N>.json`` and ``.png``.

    python scripts/energy_time_curve.py                  # the issue's caps, 40 targets, seed 2026
    python scripts/energy_time_curve.py --caps 1.0 3.6   # a subset
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

CAPS_S = (1.0, 1.5, 2.0, 2.5, 3.0, 3.6, 4.5)
#: A reach counts as "at the minimum" within this of the uncapped mean energy [-].
WITHIN = 0.01


def cap_path(out: Path, S: float, seed: int, n: int) -> Path:
    return out / "caps" / f"settled_cap{S:g}_seed{seed}_n{n}.json"


def cap_dataset(S: float, args, planner_id: dict) -> dict:
    """One cap's dataset: read where it exists and was planned by this planner (``planner_id``),
    else (re)made, overwriting a dataset of another planner (its oracle solves kept)."""
    path = cap_path(Path(args.out), S, args.seed, args.episodes)
    if path.exists():
        doc = json.loads(path.read_text())
        if doc["config"].get("planner") == planner_id:
            return doc
        print(f"S={S:g}: {path} was planned by another planner: planned again", flush=True)
    from policy_runtime.oracle.problem import OracleOptions
    from training.oracle.settled_cap import run_settled_cap

    options = OracleOptions(intervals=args.intervals, compile_dir=None if args.no_compile else args.compile_dir)
    return run_settled_cap(args.episodes, args.seed, S, path, options, workers=args.workers, progress=args.progress,
                           overwrite=True)


def _mean(x) -> float | None:
    x = [v for v in x if v is not None and math.isfinite(v)]
    return float(np.mean(x)) if x else None


def curve_row(doc: dict) -> dict:
    """One cap's point: means over all targets (a fallback counts as what runs: min-jerk) and
    over the targets where neither the oracle nor the plan fell back ("genuine")."""
    s, c, t = doc["summary"], doc["config"], doc["targets"]
    g = [r for r in t if r["oracle"]["fallback"] is None and r["min_energy"]["fallback"] is None]
    return {
        "max_duration_s": c["max_duration_s"], "plan_cap_s": c["plan_cap_s"], "n": len(t),
        "energy_abs_min_energy_j": s["energy_abs_min_energy_j"]["mean"],
        "energy_abs_oracle_j": s["energy_abs_oracle_j"]["mean"],
        "energy_abs_minjerk_j": s["energy_abs_minjerk_j"]["mean"],
        "duration_min_energy_s": s["duration_min_energy_s"]["mean"],
        "duration_oracle_s": s["duration_oracle_s"]["mean"],
        "duration_minjerk_s": s["duration_minjerk_s"]["mean"],
        "ratio_min_energy_to_oracle": s["ratio_min_energy_to_oracle"]["mean"],
        "ratio_min_energy_to_oracle_median": s["ratio_min_energy_to_oracle"]["median"],
        "ratio_minjerk_to_oracle": s["ratio_minjerk_to_oracle"]["mean"],
        "min_energy_fallbacks_n": s["min_energy_fallbacks_n"], "oracle_fallbacks_n": s["oracle_fallbacks_n"],
        "oracle_fallbacks": s["oracle_fallbacks"],
        "min_energy_at_duration_cap": s["min_energy_at_duration_cap"],
        "oracle_at_duration_cap": s["oracle_at_duration_cap"],
        "genuine_n": len(g),
        "genuine_energy_abs_min_energy_j": _mean([r["energy_abs_min_energy_j"] for r in g]),
        "genuine_energy_abs_oracle_j": _mean([r["energy_abs_oracle_j"] for r in g]),
        "genuine_ratio_min_energy_to_oracle": _mean([r["ratio_min_energy_to_oracle"] for r in g]),
        "plan_solve_s_mean": s["plan_solve_s"]["mean"], "plan_solve_s_p90": s["plan_solve_s"]["p90"],
        "plan_solve_s_max": s["plan_solve_s"]["max"], "oracle_solve_s_mean": s["solve_s"]["mean"],
    }


def _genuine(r: dict) -> bool:
    return r["oracle"]["fallback"] is None and r["min_energy"]["fallback"] is None


def common_set(docs: list[dict], from_s: float) -> list[int]:
    """Targets where neither the oracle nor the plan falls back at any cap >= ``from_s``: one
    set of reaches along the curve (the per-cap "genuine" sets differ from cap to cap)."""
    docs = [d for d in docs if d["config"]["max_duration_s"] >= from_s]
    if not docs:
        return []
    return [j for j in range(len(docs[0]["targets"])) if all(_genuine(d["targets"][j]) for d in docs)]


def common_means(doc: dict, common: list[int] | None) -> dict:
    t = [doc["targets"][j] for j in common] if common is not None else []
    return {"common_n": len(t),
            "common_energy_abs_min_energy_j": _mean([r["energy_abs_min_energy_j"] for r in t]),
            "common_energy_abs_oracle_j": _mean([r["energy_abs_oracle_j"] for r in t]),
            "common_energy_abs_minjerk_j": _mean([r["energy_abs_minjerk_j"] for r in t]),
            "common_ratio_min_energy_to_oracle": _mean([r["ratio_min_energy_to_oracle"] for r in t])}


def recommend(rows: list[dict]) -> dict:
    """The smallest cap whose mean energy is within :data:`WITHIN` of the least over the caps
    (the longest caps: effectively uncapped where few plans sit at their cap), for min_energy
    and for the oracle, on all targets and on the common set (``common_*``)."""
    out = {}
    for who, pre in (("min_energy", ""), ("oracle", ""), ("min_energy", "common_"), ("oracle", "common_")):
        use = [r for r in rows if r.get(f"{pre}energy_abs_{who}_j") is not None]
        if not use:
            continue
        e = np.array([r[f"{pre}energy_abs_{who}_j"] for r in use])
        best = float(e.min())
        ok = [r["max_duration_s"] for r, v in zip(use, e) if v <= best * (1 + WITHIN)]
        out[pre + who] = {"least_mean_energy_j": best, "at_max_duration_s": use[int(e.argmin())]["max_duration_s"],
                          "smallest_max_duration_within_s": min(ok), "within": WITHIN,
                          "excess_by_cap_pct": {f"{r['max_duration_s']:g}": 100.0 * (v / best - 1)
                                                for r, v in zip(use, e)}}
    return out


def plot(curve: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = curve["caps"]
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    ax = axes[0]
    for who, mk in (("min_energy", "o-"), ("oracle", "s--")):
        x = [r[f"duration_{who}_s"] for r in rows]
        y = [r[f"energy_abs_{who}_j"] for r in rows]
        ax.plot(x, y, mk, label=who if who != "oracle" else "oracle (same cap)")
        if who == "min_energy":  # one label per distinct point (caps above the plans' durations coincide)
            groups: list[list[int]] = []
            for i in range(len(rows)):
                if groups and abs(x[i] - x[groups[-1][0]]) < 0.02 and abs(y[i] - y[groups[-1][0]]) < 0.02:
                    groups[-1].append(i)
                else:
                    groups.append([i])
            for k, g in enumerate(groups):
                r0, r1 = rows[g[0]], rows[g[-1]]
                name = f"S={r0['max_duration_s']:g}" + (f"-{r1['max_duration_s']:g}" if len(g) > 1 else "")
                fb = r0["min_energy_fallbacks_n"]
                ax.annotate(name + (f" ({fb} fb)" if fb else ""), (x[g[0]], y[g[0]]), textcoords="offset points",
                            xytext=(5, 5) if k % 2 == 0 else (5, -12), fontsize=7)
    mj = curve["minjerk"]
    ax.plot([mj["duration_s"]], [mj["energy_abs_j"]], "k^", ms=9, label="min-jerk")
    ax.set_xlabel("mean duration of the motion [s] (kinematic replay)")
    ax.set_ylabel("mean absolute arm energy [J]")
    ax.set_title("energy against duration (fallbacks: min-jerk runs)")
    ax.legend(fontsize=8); ax.grid(alpha=0.3)
    ax = axes[1]
    S = [r["max_duration_s"] for r in rows]
    ax.plot(S, [r["energy_abs_min_energy_j"] for r in rows], "o-", label="min_energy (all targets)")
    ax.plot(S, [r["energy_abs_oracle_j"] for r in rows], "s--", label="oracle (all targets)")
    cr = [r for r in rows if r["common_n"]]
    if cr:
        n = cr[0]["common_n"]
        ax.plot([r["max_duration_s"] for r in cr], [r["common_energy_abs_min_energy_j"] for r in cr], "o:", alpha=0.6,
                label=f"min_energy (common set, n={n})")
        ax.plot([r["max_duration_s"] for r in cr], [r["common_energy_abs_oracle_j"] for r in cr], "s:", alpha=0.6,
                label=f"oracle (common set, n={n})")
    ax.axhline(mj["energy_abs_j"], color="k", lw=0.8, ls="-.", label="min-jerk")
    rec = curve["recommendation"]["min_energy"]
    ax.axvline(rec["smallest_max_duration_within_s"], color="g", lw=0.8,
               label=f"smallest S within {100 * rec['within']:g} % of the least")
    ax.set_xlabel("max_duration_s S, to settled [s] (plan cap S - 0.3 s)")
    ax.set_ylabel("mean absolute arm energy [J]")
    ax.set_title("energy against the cap")
    ax.legend(fontsize=8); ax.grid(alpha=0.3)
    cfg = curve["config"]
    fig.suptitle(f"Energy-duration curve: {cfg['episodes']} targets, seed {cfg['seed']}, to the IK goal at rest")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--caps", type=float, nargs="+", default=list(CAPS_S), help="max_duration_s to settled [s]")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--out", default="results/energy_time")
    ap.add_argument("--intervals", type=int, default=20)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--compile-dir", default="~/.cache/g1reach/oracle")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--no-progress", dest="progress", action="store_false")
    ap.add_argument("--common-from", type=float, default=2.0,
                    help="the common set: targets where nothing falls back at any cap from this one [s]")
    args = ap.parse_args(argv)
    from arm import load_arm_model
    from policy_runtime.energy import build_power_model
    from training.oracle.settled_cap import default_planner

    arm = load_arm_model()
    _, planner_id = default_planner(arm, build_power_model(arm))
    rows, docs = [], []
    for S in sorted(args.caps):
        doc = cap_dataset(S, args, planner_id)
        if doc["config"]["planner"] != planner_id:
            raise SystemExit(f"S={S:g}: the planner changed during this run (its library or source): run again")
        docs.append(doc)
        rows.append(curve_row(doc))
        r = rows[-1]
        print(f"S={S:g}: min_energy {r['energy_abs_min_energy_j']:.3f} J in {r['duration_min_energy_s']:.2f} s "
              f"({r['min_energy_fallbacks_n']} fallbacks), oracle {r['energy_abs_oracle_j']:.3f} J in "
              f"{r['duration_oracle_s']:.2f} s ({r['oracle_fallbacks_n']} fallbacks), ratio "
              f"{r['ratio_min_energy_to_oracle']:.3f}", flush=True)
    common = common_set(docs, args.common_from)
    for r, d in zip(rows, docs):
        r.update(common_means(d, common if r["max_duration_s"] >= args.common_from else None))
    mj_e = {round(d["summary"]["energy_abs_minjerk_j"]["mean"], 9) for d in docs}
    if len(mj_e) != 1:
        raise SystemExit(f"min-jerk differs between the caps' datasets ({mj_e}): not the same targets")
    out = Path(args.out)
    curve = {
        "config": {"episodes": args.episodes, "seed": args.seed, "intervals": args.intervals,
                   "caps_max_duration_s": sorted(args.caps), "common_from_s": args.common_from,
                   "common_targets": common,
                   "datasets": [str(cap_path(out, S, args.seed, args.episodes)) for S in sorted(args.caps)],
                   "settle_allowance_s": docs[0]["config"]["settle_allowance_s"],
                   "planner": planner_id,
                   "energy": "absolute arm energy [J], kinematic 100 Hz replay, to the end of the motion at the "
                             "IK goal at rest; a fallback counts as min-jerk (what runs)"},
        "minjerk": {"energy_abs_j": rows[0]["energy_abs_minjerk_j"], "duration_s": rows[0]["duration_minjerk_s"]},
        "caps": rows,
        "recommendation": recommend(rows),
    }
    json_path = out / f"curve_seed{args.seed}_n{args.episodes}.json"
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(curve, indent=1))
    plot(curve, json_path.with_suffix(".png"))
    rec = curve["recommendation"]
    for who in rec:
        print(f"{who}: least mean energy {rec[who]['least_mean_energy_j']:.3f} J "
              f"(S={rec[who]['at_max_duration_s']:g}); "
              f"smallest S within {100 * WITHIN:g} %: {rec[who]['smallest_max_duration_within_s']:g} s")
    print(f"written {json_path} and {json_path.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
