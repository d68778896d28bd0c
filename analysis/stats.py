"""Per-trial metrics and the statistics helpers of the reports ("std": population, ddof 0)."""

from __future__ import annotations

import math
import warnings
from typing import Any, Iterable, Mapping

import numpy as np


from analysis.constants import ROBOT_ENERGY_PERCENTILE, STD_DDOF
from analysis.mcap_reader import TrialSeries


# ----------------------------------------------------------------------- statistics
def finite_values(values: Iterable[Any]) -> np.ndarray:
    a = np.array([np.nan if v is None else v for v in values], dtype=float)
    return a[np.isfinite(a)]


def summary_stats(values: Iterable[Any]) -> dict:
    """mean, std (ddof :data:`STD_DDOF`), median, min, max, n of the finite values (None when n = 0)."""
    a = finite_values(values)
    if a.size == 0:
        return {"mean": None, "std": None, "median": None, "min": None, "max": None, "n": 0}
    return {"mean": float(a.mean()), "std": float(a.std(ddof=STD_DDOF)), "median": float(np.median(a)),
            "min": float(a.min()), "max": float(a.max()), "n": int(a.size)}


def as_float(x: Any) -> float | None:
    if x is None:
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def nan_stat(fn, a: np.ndarray, axis=None):
    """nan-aware reduction that returns nan (not a warning) for empty/all-nan input."""
    a = np.asarray(a, dtype=float)
    if a.size == 0 or not np.isfinite(a).any():
        return np.full(a.shape[1], np.nan) if (axis == 0 and a.ndim == 2) else math.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return fn(a, axis=axis)


def trial_metrics(series: TrialSeries | None = None, record: Mapping[str, Any] | None = None,
                  campaign_ik_residual_m: float | None = None) -> dict:
    """Per-trial numbers of tab:hw_results / tab:hw_perjoint, SI units in the key names.

    From the archive when given (time-series metrics need it), else from the service's
    trial record (``GET /trials``): energy, errors, duration, mean power, peaks and steps only.

    IK residual (the paper's "IK residual", sec:hardware protocol): the campaign's
    position-IK residual when known, else the admission's full-pose IK residual from the
    record, else recomputed from the archive's recorded IK solution (``ik_residual_source``).
    """
    rec = dict(record or {})
    res = dict(series.result or {}) if series is not None and series.result else dict(rec.get("result") or {})
    adm = rec.get("admission") or {}
    out: dict[str, Any] = {
        "trial_id": series.trial_id if series is not None else str(rec.get("id") or rec.get("trial_id")),
        "status": (rec.get("status") or (series.status if series is not None else res.get("status")) or "unknown"),
        "reason": rec.get("reason") or res.get("reason"),
        "controller": series.controller if series is not None else rec.get("controller"),
        "archive": str(series.path) if series is not None else None,
        "has_time_series": series is not None,
    }
    if campaign_ik_residual_m is not None:
        out["ik_position_residual_m"], out["ik_residual_source"] = float(campaign_ik_residual_m), "campaign_position_ik"
    elif as_float(adm.get("ik_position_residual_m")) is not None:
        out["ik_position_residual_m"], out["ik_residual_source"] = float(adm["ik_position_residual_m"]), "admission"
    elif series is not None and series.ik_position_residual_m is not None:
        out["ik_position_residual_m"], out["ik_residual_source"] = series.ik_position_residual_m, "archive_q_ik"
    else:
        out["ik_position_residual_m"], out["ik_residual_source"] = None, None
    if series is not None:
        s = series
        adq, atau, aexc = np.abs(s.dq_rad_s), np.abs(s.tau_nm), np.abs(s.excursion)
        per_joint_e = s.energy_per_joint_j
        out.update(
            position_error_m=as_float(s.final_position_error_m), orientation_error_rad=as_float(s.final_orientation_error_rad),
            energy_j=as_float(s.energy_total_j), duration_s=as_float(s.duration_s),
            mean_power_w=as_float(s.result_float("mean_power_w")
                            or (s.energy_total_j / s.duration_s if s.duration_s > 0 else None)),
            steps=int(s.result_float("ticks") or s.n_ticks),
            dq_abs_mean_rad_s=as_float(nan_stat(np.nanmean, adq)), dq_abs_max_rad_s=as_float(nan_stat(np.nanmax, adq)),
            tau_abs_mean_nm=as_float(nan_stat(np.nanmean, atau)), tau_abs_max_nm=as_float(nan_stat(np.nanmax, atau)),
            excursion_abs_mean=as_float(nan_stat(np.nanmean, aexc)),
            per_joint={
                "dq_abs_mean_rad_s": [as_float(v) for v in nan_stat(np.nanmean, adq, 0)],
                "dq_abs_max_rad_s": [as_float(v) for v in nan_stat(np.nanmax, adq, 0)],
                "tau_abs_mean_nm": [as_float(v) for v in nan_stat(np.nanmean, atau, 0)],
                "tau_abs_max_nm": [as_float(v) for v in nan_stat(np.nanmax, atau, 0)],
                "excursion_abs_mean": [as_float(v) for v in nan_stat(np.nanmean, aexc, 0)],
                "excursion_abs_max": [as_float(v) for v in nan_stat(np.nanmax, aexc, 0)],
            },
            energy_terms_j={k: as_float(v) for k, v in s.energy_terms_j.items()},
            energy_per_joint_j=None if per_joint_e is None else [as_float(v) for v in per_joint_e],
            measured_energy_j=(as_float(np.nansum(s.measured_power_w) * s.dt_s) if s.measured_power_w is not None
                               else None),
        )
    else:
        peaks_dq, peaks_tau = res.get("peak_velocity_rad_s"), res.get("peak_torque_nm")
        out.update(
            position_error_m=as_float(res.get("final_position_error_m")),
            orientation_error_rad=as_float(res.get("final_orientation_error_rad")),
            energy_j=as_float(res.get("energy_j")), duration_s=as_float(res.get("duration_s")),
            mean_power_w=as_float(res.get("mean_power_w")),
            steps=int(res["ticks"]) if res.get("ticks") is not None else None,
            dq_abs_mean_rad_s=None, dq_abs_max_rad_s=as_float(max(finite_values(peaks_dq), default=None)) if peaks_dq else None,
            tau_abs_mean_nm=None, tau_abs_max_nm=as_float(max(finite_values(peaks_tau), default=None)) if peaks_tau else None,
            excursion_abs_mean=None,
            per_joint={"dq_abs_max_rad_s": [as_float(v) for v in peaks_dq] if peaks_dq else None,
                       "tau_abs_max_nm": [as_float(v) for v in peaks_tau] if peaks_tau else None},
            energy_terms_j={str(k): as_float(v) for k, v in (res.get("energy_terms_j") or {}).items()},
            energy_per_joint_j=[as_float(v) for v in res["energy_per_joint_j"]] if res.get("energy_per_joint_j") else None,
            measured_energy_j=None,
        )
    e = out["energy_j"]
    out["energy_terms_share_pct"] = ({k: 100.0 * v / e for k, v in out["energy_terms_j"].items() if v is not None}
                                     if e else None)
    out["energy_per_joint_share_pct"] = ([None if v is None else 100.0 * v / e for v in out["energy_per_joint_j"]]
                                         if e and out["energy_per_joint_j"] else None)
    return out


# ------------------------------------------------------------------ robots compared
def absolute_energy_j(series: TrialSeries | None, record: Mapping[str, Any] | None = None) -> float | None:
    """A trial's absolute energy [J] (net + the idle baseline x duration; the result's
    ``energy.absolute_j``, power.metrics), from the archive's result, else the record's; None without one."""
    res = (series.result if series is not None and series.result else (record or {}).get("result")) or {}
    v = (res.get("energy") or {}).get("absolute_j") if isinstance(res.get("energy"), Mapping) else None
    return as_float(v) if isinstance(v, (int, float)) else None


def energy_per_reach(values: Iterable[Any]) -> dict:
    """mean, median, p95 (:data:`ROBOT_ENERGY_PERCENTILE`), std, min, max, n of the finite
    energies [J] (None when n = 0)."""
    values = list(values)
    s = summary_stats(values)
    a = finite_values(values)
    s[f"p{ROBOT_ENERGY_PERCENTILE}"] = float(np.percentile(a, ROBOT_ENERGY_PERCENTILE)) if a.size else None
    return s


def _robot_row(trials: list[dict]) -> dict:
    status: dict[str, int] = {}
    ctl: dict[str, int] = {}
    for t in trials:
        status[str(t["status"])] = status.get(str(t["status"]), 0) + 1
        ctl[str(t.get("controller"))] = ctl.get(str(t.get("controller")), 0) + 1
    return {"n_reaches": len(trials), "status_counts": status, "controllers": ctl,
            "energy_net_j": energy_per_reach([t.get("energy_j") for t in trials]),
            "energy_absolute_j": energy_per_reach([t.get("energy_absolute_j") for t in trials])}


def robot_comparison(trials: list[dict], key: str = "robot_id") -> dict:
    """The robots of a fleet report compared: per robot (``trials``' ``key``) the reaches, their
    statuses and controllers, and the energy per reach, net (the report's ``energy_j``) and
    absolute (``energy_absolute_j``), as :func:`energy_per_reach`; the same over all robots;
    and the spread of the robots' mean energies (:func:`summary_stats` over the robots)."""
    robots = sorted({str(t[key]) for t in trials if t.get(key) is not None})
    per = {r: _robot_row([t for t in trials if str(t.get(key)) == r]) for r in robots}
    spread = {m: summary_stats([per[r][m]["mean"] for r in robots]) for m in ("energy_net_j", "energy_absolute_j")}
    return {"percentile": ROBOT_ENERGY_PERCENTILE, "n_robots": len(robots), "robots": per,
            "all": _robot_row(trials), "spread_of_robot_means": spread}
