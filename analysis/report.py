"""The one-trial report and the campaign report (tab:hw_results, tab:hw_perjoint, fig:hw_ee_error, fig:energy_distribution, a self-contained ``report.html``)."""

from __future__ import annotations

import base64
import html
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from arm.model import JOINT_NAMES, ArmModel
from telemetry.archive import dumps_json
from telemetry.archive_schemas import POWER_TERMS
from analysis.constants import (
    CM_PER_M,
    DEG_PER_RAD,
    ENERGY_PERCENTILES,
    ORIENTATION_TOLERANCE_RAD,
    POSITION_TOLERANCE_M,
    STD_DDOF,
)
from analysis.errors import CampaignSourceError, TrialArchiveContentError, TrialArchiveReadError
from analysis.figures import (
    energy_breakdown_figure,
    energy_percentile_figure,
    error_boxplot_figure,
    joint_labels,
    robot_energy_figure,
    save_figure,
    trajectory_figure,
)
from analysis.mcap_reader import TrialSeries, load_trial_archive, rows_array
from analysis.sources import collect_entries, load_energy_reference
from analysis.stats import (
    absolute_energy_j,
    as_float,
    finite_values,
    nan_stat,
    robot_comparison,
    summary_stats,
    trial_metrics,
)


# ----------------------------------------------------------------- one-trial report
@dataclass(frozen=True)
class TrialReport:
    """Files written by :func:`trial_report` and the summary (also in ``summary_json``)."""

    trajectory_png: Path
    energy_png: Path
    summary_json: Path
    summary: dict


def trial_report(mcap_path: str | Path | TrialSeries, out_dir: str | Path, arm: ArmModel | None = None) -> TrialReport:
    """One-trial report: ``<id>_trajectory.png`` (fig:hw_trajectory), ``<id>_energy.png``
    (energy by term and joint) and ``<id>_summary.json`` in ``out_dir``.

    Raises: as :func:`load_trial_archive`; TrialArchiveContentError when the archive has no tick.
    """
    s = mcap_path if isinstance(mcap_path, TrialSeries) else load_trial_archive(mcap_path, arm)
    if s.n_ticks == 0:
        raise TrialArchiveContentError(s.path, "control ticks (nothing to plot)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    traj = save_figure(trajectory_figure(s), out / f"{s.trial_id}_trajectory.png")
    energy = save_figure(energy_breakdown_figure(s), out / f"{s.trial_id}_energy.png")
    m = trial_metrics(s)
    summary = {
        "trial_id": s.trial_id, "archive": str(s.path), "status": s.status, "reason": (s.result or {}).get("reason"),
        "controller": s.controller, "target_p_m": s.target_p_m, "target_quat_wxyz": s.target_quat_wxyz,
        "ticks": s.n_ticks, "dt_s": s.dt_s, "duration_s": m["duration_s"],
        "final_position_error_m": m["position_error_m"], "final_orientation_error_rad": m["orientation_error_rad"],
        "ik_position_residual_m": m["ik_position_residual_m"], "energy_j": m["energy_j"],
        "energy_terms_j": m["energy_terms_j"], "energy_terms_share_pct": m["energy_terms_share_pct"],
        "energy_per_joint_j": m["energy_per_joint_j"], "mean_power_w": m["mean_power_w"],
        "measured_power": ({"mean_w": as_float(np.nanmean(s.measured_power_w)), "energy_j": m["measured_energy_j"]}
                           if s.measured_power_w is not None else None),
        "peak_torque_nm": m["per_joint"]["tau_abs_max_nm"], "peak_velocity_rad_s": m["per_joint"]["dq_abs_max_rad_s"],
        "excursion_abs_max": m["per_joint"]["excursion_abs_max"], "excursion_abs_mean": m["excursion_abs_mean"],
        "clamp_fraction": float(s.clamped.any(axis=1).mean()), "joint_names": list(s.joint_names),
        "model_source": s.model_source, "files": {"trajectory_png": traj.name, "energy_png": energy.name},
    }
    path = out / f"{s.trial_id}_summary.json"
    path.write_text(json.dumps(json.loads(dumps_json(summary)), indent=2))
    return TrialReport(traj, energy, path, json.loads(dumps_json(summary)))


# ----------------------------------------------------------------- campaign report
#: tab:hw_results rows: (key in campaign.json, label, unit, per-trial metric, scale to the unit).
RESULT_ROWS: tuple[tuple[str, str, str, str, float], ...] = (
    ("position_error_cm", "Pos. error", "cm", "position_error_m", CM_PER_M),
    ("orientation_error_deg", "Ori. error", "deg", "orientation_error_rad", DEG_PER_RAD),
    ("ik_residual_cm", "IK residual", "cm", "ik_position_residual_m", CM_PER_M),
    ("energy_j", "Energy", "J", "energy_j", 1.0),
    ("duration_s", "Duration", "s", "duration_s", 1.0),
    ("mean_power_w", "Mean power", "W", "mean_power_w", 1.0),
    ("dq_abs_mean_rad_s", "Mean |dq|", "rad/s", "dq_abs_mean_rad_s", 1.0),
    ("dq_abs_max_rad_s", "Max |dq|", "rad/s", "dq_abs_max_rad_s", 1.0),
    ("tau_abs_mean_nm", "Mean |tau|", "N m", "tau_abs_mean_nm", 1.0),
    ("tau_abs_max_nm", "Max |tau|", "N m", "tau_abs_max_nm", 1.0),
    ("steps", "Steps per episode", "-", "steps", 1.0),
    ("excursion_mean", "Mean excursion", "-", "excursion_abs_mean", 1.0),
)
#: Decimals shown per row of tab:hw_results (as the paper's table).
_ROW_DECIMALS = {"position_error_cm": 2, "orientation_error_deg": 2, "ik_residual_cm": 2, "energy_j": 1,
                 "duration_s": 3, "mean_power_w": 1, "dq_abs_mean_rad_s": 2, "dq_abs_max_rad_s": 2,
                 "tau_abs_mean_nm": 2, "tau_abs_max_nm": 1, "steps": 1, "excursion_mean": 3}


@dataclass(frozen=True)
class CampaignReport:
    """Files written by :func:`campaign_report` and every number (``data`` = campaign.json)."""

    campaign_json: Path
    report_html: Path
    figures: dict
    data: dict


def _per_joint(trials: list[dict], n_joints: int) -> dict:
    def col(key: str) -> np.ndarray:
        rows = [t["per_joint"][key] for t in trials if (t.get("per_joint") or {}).get(key)]
        return rows_array(rows, n_joints) if rows else np.full((0, n_joints), np.nan)

    out = {}
    for key, how in (("dq_abs_mean_rad_s", "mean"), ("dq_abs_max_rad_s", "max"), ("tau_abs_mean_nm", "mean"),
                     ("tau_abs_max_nm", "max"), ("excursion_abs_mean", "mean"), ("excursion_abs_max", "max")):
        a = col(key)
        red = nan_stat(np.nanmean if how == "mean" else np.nanmax, a, 0) if a.size else np.full(n_joints, np.nan)
        out[key] = [as_float(v) for v in red]
        out[f"{key}_n"] = int(a.shape[0])
    ej = rows_array([t["energy_per_joint_j"] for t in trials if t.get("energy_per_joint_j")], n_joints)
    sj = rows_array([t["energy_per_joint_share_pct"] for t in trials if t.get("energy_per_joint_share_pct")], n_joints)
    out["energy_mean_j"] = [as_float(v) for v in nan_stat(np.nanmean, ej, 0)] if ej.size else [None] * n_joints
    out["energy_share_pct_mean"] = [as_float(v) for v in nan_stat(np.nanmean, sj, 0)] if sj.size else [None] * n_joints
    out["energy_share_pct_std"] = ([as_float(v) for v in nan_stat(lambda a, axis: np.nanstd(a, axis=axis, ddof=STD_DDOF),
                                                            sj, 0)] if sj.size else [None] * n_joints)
    out["energy_n"] = int(ej.shape[0])
    return out


def _b64_png(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def _fmt(v: Any, decimals: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "&ndash;"
    return f"{v:.{decimals}f}"


_CSS = """body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;max-width:1150px;
color:#222;padding:0 1em}h1{font-size:1.5em}h2{font-size:1.2em;margin-top:1.8em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.6em 0;font-size:.9em}th,td{border:1px solid #ccc;padding:.25em .6em;
text-align:right}th:first-child,td:first-child{text-align:left}thead th{background:#f2f2f2}
img{max-width:100%;border:1px solid #ddd;margin:.4em 0}.note{color:#666;font-size:.85em}.warn{color:#a40}"""


def _html_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _robots_html(robots: Mapping[str, Any], figure_paths: Mapping[str, Path]) -> str:
    """The robot comparison of a fleet report: energy per reach per robot, and the spread."""
    esc, p = html.escape, f"p{robots['percentile']}"
    rows = []
    for name, r in [*robots["robots"].items(), ("all robots", robots["all"])]:
        net, ab = r["energy_net_j"], r["energy_absolute_j"]
        rows.append([esc(name), str(r["n_reaches"]), esc(", ".join(f"{k} {v}" for k, v in r["status_counts"].items())),
                     esc(", ".join(f"{k} {v}" for k, v in r["controllers"].items()))]
                    + [_fmt(st[k], 2) for st in (net, ab) for k in ("mean", "median", p)])
    sp = robots["spread_of_robot_means"]
    rows.append(["spread of the robots' means (std, range)", str(robots["n_robots"]), "", ""]
                + [f"{_fmt(sp[m]['std'], 2)} [{_fmt(sp[m]['min'], 2)}, {_fmt(sp[m]['max'], 2)}]" if k == "mean" else ""
                   for m in ("energy_net_j", "energy_absolute_j") for k in ("mean", "median", p)])
    out = ["<h2>Robots compared (energy per reach)</h2><p class='note'>net: the report's energy (eq:power); "
           "absolute: net + the idle baseline x duration (the result's energy.absolute_j).</p>",
           _html_table(["Robot", "n", "Status", "Controllers", "Net mean (J)", "Net median (J)", f"Net {p} (J)",
                        "Abs. mean (J)", "Abs. median (J)", f"Abs. {p} (J)"], rows)]
    if "energy_per_robot" in figure_paths:
        out.append(f"<img alt='energy per robot' src='{_b64_png(figure_paths['energy_per_robot'])}'>")
    return "\n".join(out)


def _render_html(data: dict, figure_paths: dict[str, Path]) -> str:
    esc = html.escape
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{esc(data['title'])}</title>"
             f"<style>{_CSS}</style></head><body>", f"<h1>{esc(data['title'])}</h1>"]
    counts = ", ".join(f"{esc(k)} {v}" for k, v in data["status_counts"].items())
    tol = data["tolerances"]
    parts.append(f"<p>{esc(data['source'])}: n = {data['n_trials']} trials ({counts}); tolerances "
                 f"{tol['position_m'] * CM_PER_M:g} cm / {tol['orientation_rad'] * DEG_PER_RAD:.1f} deg; "
                 f"{data['n_within_tolerance']} of {data['n_trials']} within both. "
                 f"<span class='note'>Generated {esc(data['generated_utc'])} by g1reach "
                 f"{esc(data['software_version'])}; std is the population std (ddof {STD_DDOF}).</span></p>")
    if data["skipped"]:
        parts.append("<p class='warn'>Skipped: " + "; ".join(esc(f"{s['trial_id']}: {s['reason']}")
                                                           for s in data["skipped"]) + "</p>")
    parts.append("<h2>Results (tab:hw_results)</h2>")
    rows = []
    for key, label, unit, _m, _s in RESULT_ROWS:
        st, dec = data["table"][key], _ROW_DECIMALS[key]
        rows.append([esc(f"{label} ({unit})" if unit != "-" else label),
                     f"{_fmt(st['mean'], dec)} &plusmn; {_fmt(st['std'], dec)}", _fmt(st["median"], dec),
                     f"[{_fmt(st['min'], dec)}, {_fmt(st['max'], dec)}]", str(st["n"])])
    parts.append(_html_table(["Metric", "Mean ± std", "Median", "Range", "n"], rows))
    pj = data["per_joint"]
    parts.append("<h2>Per joint (tab:hw_perjoint)</h2><p class='note'>|dq|, |tau|, excursion: mean over trials of "
                 "the per-trial mean, max over all steps; energy: mean over trials, share of each trial's energy "
                 "averaged over trials (pair terms split equally between their joints).</p>")
    rows = []
    for j, lab in enumerate(data["joint_labels"]):
        rows.append([esc(lab)] + [_fmt(pj[k][j], d) for k, d in (
            ("dq_abs_mean_rad_s", 2), ("dq_abs_max_rad_s", 2), ("tau_abs_mean_nm", 2), ("tau_abs_max_nm", 2),
            ("excursion_abs_mean", 3), ("excursion_abs_max", 3), ("energy_mean_j", 2))]
            + [f"{_fmt(pj['energy_share_pct_mean'][j], 1)} &plusmn; {_fmt(pj['energy_share_pct_std'][j], 1)}"])
    parts.append(_html_table(["Joint", "|dq| mean (rad/s)", "|dq| max", "|tau| mean (N m)", "|tau| max (N m)",
                              "Exc. mean", "Exc. max", "Energy mean (J)", "Energy share (%)"], rows))
    shares = data["energy_term_shares_pct"]
    terms = list(shares)
    parts.append(_html_table(["Energy term"] + terms, [
        ["Share (%)"] + [f"{_fmt(shares[t]['mean'], 1)} &plusmn; {_fmt(shares[t]['std'], 1)}" for t in terms],
        ["Mean energy (J)"] + [_fmt(data["energy_terms_mean_j"][t], 2) for t in terms]]))
    if data.get("robots"):
        parts.append(_robots_html(data["robots"], figure_paths))
    parts.append("<h2>Final end-effector error (fig:hw_ee_error)</h2>")
    if "ee_error" in figure_paths:
        parts.append(f"<img alt='final error box plot' src='{_b64_png(figure_paths['ee_error'])}'>")
    parts.append("<h2>Episode-energy percentiles (fig:energy_distribution)</h2>")
    ref = data.get("reference")
    header = ["Percentile", "campaign (J)"] + ([f"{ref['label']} (J)"] if ref else [])
    rows = [[f"{p}th", _fmt(data["energy_percentiles_j"][f"p{p}"], 1)]
            + ([_fmt(ref["percentiles_j"].get(f"p{p}"), 1)] if ref else []) for p in ENERGY_PERCENTILES]
    parts.append(_html_table(header, rows))
    if "energy_distribution" in figure_paths:
        parts.append(f"<img alt='energy percentiles' src='{_b64_png(figure_paths['energy_distribution'])}'>")
    if data.get("batches"):
        parts.append("<h2>Batches</h2>")
        parts.append(_html_table(["Batch", "n", "Pos. error mean (cm)", "Ori. error mean (deg)", "Energy mean (J)"], [
            [str(b["batch"]), str(b["n"]), _fmt(b["position_error_cm_mean"]), _fmt(b["orientation_error_deg_mean"]),
             _fmt(b["energy_j_mean"], 1)] for b in data["batches"]]))
    parts.append("<h2>Trials</h2>")
    parts.append(_html_table(["Trial", "Batch", "Status", "Pos. error (cm)", "Ori. error (deg)", "IK res. (cm)",
                              "Energy (J)", "Steps", "Max |tau| (N m)"], [
        [esc(t["trial_id"]), "" if t.get("batch") is None else str(t["batch"]), esc(str(t["status"])),
         _fmt(None if t["position_error_m"] is None else t["position_error_m"] * CM_PER_M),
         _fmt(None if t["orientation_error_rad"] is None else t["orientation_error_rad"] * DEG_PER_RAD),
         _fmt(None if t["ik_position_residual_m"] is None else t["ik_position_residual_m"] * CM_PER_M),
         _fmt(t["energy_j"], 1), "" if t["steps"] is None else str(t["steps"]), _fmt(t["tau_abs_max_nm"])]
        for t in data["trials"]]))
    parts.append("</body></html>")
    return "\n".join(parts)


def campaign_report(source: str | Path | Sequence[Mapping[str, Any]], out_dir: str | Path, *,
                    reference: Any = None, reference_label: str | None = None,
                    archives_dir: str | Path | None = None, statuses: Sequence[str] | None = None,
                    position_tolerance_m: float = POSITION_TOLERANCE_M,
                    orientation_tolerance_rad: float = ORIENTATION_TOLERANCE_RAD,
                    title: str = "G1 left-arm reaching campaign", arm: ArmModel | None = None,
                    groups: Mapping[str, str] | None = None, fleet: Mapping[str, Any] | None = None,
                    source_label: str | None = None, archive_labels: Mapping[str, str] | None = None
                    ) -> CampaignReport:
    """Campaign report: tab:hw_results, tab:hw_perjoint + energy-term shares, fig:hw_ee_error,
    fig:energy_distribution; writes ``ee_error.png``, ``energy_distribution.png``,
    ``campaign.json`` (every number) and a self-contained ``report.html`` to ``out_dir``.

    Args:
        source: a directory of ``*.mcap`` archives (or with an ``archives/`` folder), a
            :func:`run_campaign` directory (``campaign_trials.jsonl``), a JSON file with the
            service's ``GET /trials`` list, or that list itself. Records get their archive
            from ``archives_dir/<id>.mcap`` (default: ``archives/`` beside a JSON file) or
            their ``archive_path`` when it exists here; without an archive only the
            record's numbers count (no mean |dq|, |tau| or excursion).
        out_dir: output directory (created).
        reference: optional reference energy distribution (:func:`load_energy_reference`).
        statuses: keep only trials with these statuses (default: every trial with a result).
        position_tolerance_m, orientation_tolerance_rad: normalisation of fig:hw_ee_error.
        groups: archive path (``str``) -> robot id: each trial gets ``robot_id`` and
            ``energy_absolute_j``, ``data["robots"]`` compares the robots
            (:func:`analysis.stats.robot_comparison`), with its HTML table and
            ``energy_per_robot.png`` (a fleet report, :func:`analysis.fleet.fleet_report`).
        fleet: stored as ``data["fleet"]`` (where a fleet report's archives came from).
        source_label: the source's description (default: from the source).
        archive_labels: archive path (``str``) -> how the trials name it (e.g. its ``s3://`` URL
            when the file is a temporary download); default: the path.
    Raises:
        CampaignSourceError: no usable trial; FileNotFoundError: a missing source;
        ReferenceDistributionError: an unusable reference.
    """
    entries, skipped, description = collect_entries(source, archives_dir)
    ref = load_energy_reference(reference, reference_label) if reference is not None else None
    trials: list[dict] = []
    seen: set[str] = set()
    joint_names: tuple = JOINT_NAMES
    for e in entries:
        series = None
        if e.archive is not None:
            try:
                series = load_trial_archive(e.archive, arm)
                joint_names = series.joint_names
            except (TrialArchiveReadError, TrialArchiveContentError) as exc:
                if e.record is None:
                    skipped.append({"trial_id": e.trial_id, "reason": str(exc)})
                    continue
                skipped.append({"trial_id": e.trial_id, "reason": f"archive unreadable, record numbers only: {exc}"})
        camp = e.campaign or {}
        m = trial_metrics(series, e.record, camp.get("ik_position_residual_m"))
        if m["trial_id"] in seen:
            skipped.append({"trial_id": m["trial_id"], "reason": f"duplicate ({e.archive})"})
            continue
        if m["energy_j"] is None and m["steps"] is None:
            skipped.append({"trial_id": m["trial_id"], "reason": "no result and no ticks"})
            continue
        if statuses is not None and m["status"] not in statuses:
            skipped.append({"trial_id": m["trial_id"], "reason": f"status {m['status']} not selected"})
            continue
        seen.add(m["trial_id"])
        if groups is not None:
            m["robot_id"] = groups.get(str(e.archive)) if e.archive is not None else None
            m["energy_absolute_j"] = absolute_energy_j(series, e.record)
        if archive_labels is not None and m.get("archive") in archive_labels:
            m["archive"] = archive_labels[m["archive"]]
        m["batch"] = camp.get("batch")
        m["index"] = camp.get("index")
        trials.append(m)
    if not trials:
        raise CampaignSourceError(source, f"no trial with a result ({len(skipped)} skipped: "
                                          f"{[s['reason'] for s in skipped][:3]})")
    n_j = len(joint_names)
    table = {}
    for key, label, unit, metric, scale in RESULT_ROWS:
        vals = [None if t.get(metric) is None else t[metric] * scale for t in trials]
        table[key] = {"label": label, "unit": unit, **summary_stats(vals)}
    term_names = list(POWER_TERMS) + sorted({k for t in trials for k in (t["energy_terms_j"] or {})} - set(POWER_TERMS))
    shares = {k: summary_stats([(t["energy_terms_share_pct"] or {}).get(k) for t in trials]) for k in term_names}
    terms_mean = {k: summary_stats([t["energy_terms_j"].get(k) for t in trials])["mean"] for k in term_names}
    energies = finite_values(t["energy_j"] for t in trials)
    pct = {f"p{p}": (float(np.percentile(energies, p)) if energies.size else None) for p in ENERGY_PERCENTILES}
    pe = [t["position_error_m"] for t in trials]
    oe = [t["orientation_error_rad"] for t in trials]
    within = sum(1 for a, b in zip(pe, oe) if a is not None and b is not None
                 and a < position_tolerance_m and b < orientation_tolerance_rad)
    status_counts: dict[str, int] = {}
    for t in trials:
        status_counts[t["status"]] = status_counts.get(t["status"], 0) + 1
    batches = []
    for b in sorted({t["batch"] for t in trials if t.get("batch") is not None}):
        bt = [t for t in trials if t.get("batch") == b]
        pe_b = summary_stats([t["position_error_m"] for t in bt])["mean"]
        oe_b = summary_stats([t["orientation_error_rad"] for t in bt])["mean"]
        batches.append({"batch": b, "n": len(bt),
                        "position_error_cm_mean": None if pe_b is None else pe_b * CM_PER_M,
                        "orientation_error_deg_mean": None if oe_b is None else oe_b * DEG_PER_RAD,
                        "energy_j_mean": summary_stats([t["energy_j"] for t in bt])["mean"]})
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = {"ee_error": save_figure(error_boxplot_figure(pe, oe, position_tolerance_m, orientation_tolerance_rad),
                                 out / "ee_error.png"),
               "energy_distribution": save_figure(energy_percentile_figure(pct, "campaign", ref),
                                            out / "energy_distribution.png")}
    robots = robot_comparison(trials) if groups is not None else None
    if robots is not None:
        figures["energy_per_robot"] = save_figure(robot_energy_figure(
            {r: [t["energy_j"] for t in trials if t.get("robot_id") == r] for r in robots["robots"]},
            {r: [t["energy_absolute_j"] for t in trials if t.get("robot_id") == r] for r in robots["robots"]}),
            out / "energy_per_robot.png")
    from telemetry.archive import software_version

    data = {
        "format": "g1reach.campaign-report/1", "title": title, "source": source_label or description,
        "generated_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "software_version": software_version(),
        "n_trials": len(trials), "status_counts": status_counts, "n_within_tolerance": within,
        "tolerances": {"position_m": position_tolerance_m, "orientation_rad": orientation_tolerance_rad},
        "std_ddof": STD_DDOF, "table": table, "joint_names": list(joint_names),
        "joint_labels": joint_labels(joint_names), "per_joint": _per_joint(trials, n_j),
        "energy_term_shares_pct": shares, "energy_terms_mean_j": terms_mean,
        "energy_percentiles_j": pct, "reference": ref, "batches": batches,
        "normalised_errors": {"position": [None if v is None else v / position_tolerance_m for v in pe],
                              "orientation": [None if v is None else v / orientation_tolerance_rad for v in oe]},
        "figures": {k: v.name for k, v in figures.items()}, "skipped": skipped, "trials": trials,
    }
    if robots is not None:
        data["robots"] = robots
    if fleet is not None:
        data["fleet"] = dict(fleet)
    data = json.loads(dumps_json(data))
    json_path = out / "campaign.json"
    json_path.write_text(json.dumps(data, indent=2))
    html_path = out / "report.html"
    html_path.write_text(_render_html(data, figures), encoding="utf-8")
    return CampaignReport(json_path, html_path, figures, data)
