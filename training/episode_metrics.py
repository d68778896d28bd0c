"""The metrics of loop episodes (:func:`training.dynamics_eval.run_loop_episodes`) from their
outcomes and rows: the paper's at the first entry, the settled ones beside them, the hold's,
per joint, and the plant's contacts. Plain functions of the episodes' data: no loop runs here.
"""

from __future__ import annotations

import numpy as np

from arm import JOINT_NAMES
from power.metrics import energy_metric_arrays
from training.evaluation import summary_stats


def contacts_summary(rows: list[dict], counted: bool) -> dict:
    """The plant's contacts between the left arm and anything (body geoms on), per episode."""
    if not counted:
        return {"counted": False}
    pairs: dict[str, int] = {}
    for r in rows:
        for k, v in (r.get("contact_pairs") or {}).items():
            pairs[k] = pairs.get(k, 0) + v
    n = [r["contact_substeps"] or 0 for r in rows]
    return {"counted": True, "episodes_with_contact": int(sum(x > 0 for x in n)), "episodes": len(rows),
            "contact_substeps": int(sum(n)),
            "pairs": dict(sorted(pairs.items(), key=lambda kv: -kv[1])[:8])}


def loop_metrics(rows_out: list, rows: list[dict], sat: list[float], dt: float, baseline_w: float) -> dict:
    """Paper metrics at the first entry (episodes that never entered: the whole trial) and
    the settled metrics beside them."""
    entered = np.array([r["entered"] for r in rows])
    settled = np.array([r["settled"] for r in rows])
    entry_energy = np.array([r["entry_energy_j"] if r["entered"] else r["energy_j"] for r in rows])
    entry_steps = np.array([max(r["entry_ticks"] if r["entered"] else r["ticks"], 1) for r in rows])
    entry_absolute, entry_battery = energy_metric_arrays(entry_energy, entry_steps * dt, baseline_w)
    entry_pos = [o.first_entry["position_error_m"] if o.first_entry else o.final_position_error_m for o in rows_out]
    entry_ori = [o.first_entry["orientation_error_rad"] if o.first_entry else o.final_orientation_error_rad
                 for o in rows_out]
    msj = []
    for o in rows_out:
        dq = o.trace.get("dq")
        stop = o.first_entry["tick"] if o.first_entry else len(dq) if dq is not None else 0
        if dq is not None and stop >= 3:
            jerk = np.diff(dq[:stop], 2, axis=0) / dt**2
            msj.append(float(np.mean(jerk**2)))
    term_rows = [o.first_entry["energy_terms_j"] if o.first_entry else o.energy_terms_j for o in rows_out]
    terms = {k: float(np.mean([t[k] for t in term_rows])) for k in term_rows[0]}
    total = sum(terms.values())
    traces = [o for o in rows_out if len(o.trace["dq"])]
    m = {
        "success_rate": float(entered.mean()),
        "energy_j": summary_stats(entry_energy), "energy_success_j": summary_stats(entry_energy[entered]),
        "energy_absolute_j": summary_stats(entry_absolute), "energy_battery_j": summary_stats(entry_battery), "standby_w": 0.0,
        "duration_s": summary_stats(entry_steps * dt), "steps": summary_stats(entry_steps),
        "final_position_error_m": summary_stats(entry_pos),
        "final_orientation_error_rad": summary_stats(entry_ori),
        "msj_rad2_s6": float(np.mean(msj)) if msj else None,
        "saturation_fraction": float(np.mean([o.action_saturation_fraction for o in rows_out])),
        "actuator_saturation_fraction": float(np.nanmean(sat)) if np.any(np.isfinite(sat)) else None,
        "clamp_fraction": float(np.mean([o.clamp_fraction for o in rows_out])),
        "energy_terms_j": terms,
        "energy_terms_share_pct": {k: (100.0 * v / total if total else 0.0) for k, v in terms.items()},
        "reasons": {r: int(sum(o.reason == r for o in rows_out)) for r in sorted({o.reason for o in rows_out})},
        "lateness_p99_s": float(np.max([o.lateness_s["p99"] or 0 for o in rows_out])),
        "settled_success_rate": float(settled.mean()),
        "settled_energy_j": summary_stats([r["settle_energy_j"] for r in rows if r["settled"]]),
        "settled_energy_absolute_j": summary_stats([r["settle_energy_j"] + baseline_w * r["settle_ticks"] * dt
                                             for r in rows if r["settled"]]),
        "settled_duration_s": summary_stats([r["settle_ticks"] * dt for r in rows if r["settled"]]),
        "settled_position_error_m": summary_stats([r["settle_position_error_m"] for r in rows if r["settled"]]),
        "settled_orientation_error_rad": summary_stats([r["settle_orientation_error_rad"] for r in rows if r["settled"]]),
        "trial_energy_j": summary_stats([r["energy_j"] for r in rows]),
        "per_joint": {
            "joint": list(JOINT_NAMES),
            "dq_abs_mean_rad_s": _per_joint_abs_mean(traces, "dq"),
            "dq_abs_max_rad_s": np.max([o.peak_velocity_rad_s for o in rows_out], axis=0).tolist(),
            "saturation_pct": [float("nan")] * 7,
            "tau_abs_mean_nm": _per_joint_abs_mean(traces, "tau"),
            "tau_abs_max_nm": np.max([o.peak_torque_nm for o in rows_out], axis=0).tolist(),
            "energy_mean_j": np.mean([o.energy_per_joint_j for o in rows_out], axis=0).tolist(),
        },
    }
    if any("hold_drift_m" in r for r in rows):
        held = [r for r in rows if r.get("hold_drift_m") is not None]
        drift = np.array([r["hold_drift_m"] for r in held])
        m["hold"] = {"n": len(held), "drift_m": summary_stats(drift),
                     "drift_p95_m": float(np.percentile(drift, 95)) if len(drift) else None,
                     "drift_max_m": float(drift.max()) if len(drift) else None,
                     "final_position_error_m": summary_stats([r["hold_final_position_error_m"] for r in held]),
                     "final_orientation_error_rad": summary_stats([r["hold_final_orientation_error_rad"] for r in held]),
                     "trips": sum(r["hold_trip"] is not None for r in held)}
    return m


def _per_joint_abs_mean(traces, key: str) -> list[float] | None:
    """Per joint, the mean over episodes of each episode's mean |trace[key]| (the trace's unit);
    an episode that never ticked (a trip before its reach) has no samples and is left out;
    ``None`` where no episode has any."""
    means = [np.abs(o.trace[key]).mean(axis=0) for o in traces if len(o.trace[key])]
    return np.mean(means, axis=0).tolist() if means else None
