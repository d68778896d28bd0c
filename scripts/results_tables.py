"""Print the README's result tables (markdown) from results/*.json."""

from __future__ import annotations

import json
import sys
from pathlib import Path

R = Path(__file__).resolve().parents[1] / "results"
DEG = 57.29577951308232


def load(name):
    p = R / name
    return json.loads(p.read_text()) if p.exists() else None


def pm(d, scale=1.0, nd=2):
    if not d or d.get("mean") is None:
        return "–"
    return f"{d['mean'] * scale:.{nd}f} ± {d['std'] * scale:.{nd}f}"


def sim_table():
    both = load("policy_vs_minjerk_kinematic_seed2026.json")
    paper = load("paper21_kinematic_seed2026.json")
    if not both:
        return ""
    pol, mj = both["runs"]
    cols = [("ours: shipped actor", pol), ("ours: paper-faithful actor", paper), ("ours: min-jerk", mj)]
    rows = [
        ("Success rate (%)", lambda m: f"{100 * m['success_rate']:.1f}", "69.9", "100.0"),
        ("Energy, all episodes (J)", lambda m: pm(m["energy_j"]), "163.7 ± 838.3", "22.0 ± 9.6"),
        ("Energy, successes only (J)", lambda m: f"{m['energy_success_j']['mean']:.2f} (n={m['energy_success_j']['n']})"
         if m["energy_success_j"]["n"] else "–", "98.16 (n=699)", "21.95 (n=1000)"),
        ("Episode duration (s)", lambda m: pm(m["duration_s"], nd=3), "1.542 ± 1.049", "1.276 ± 0.357"),
        ("Final pos. error (cm)", lambda m: pm(m["final_position_error_m"], 100), "6.08 ± 7.32", "2.50 ± 0.96"),
        ("Final ori. error (deg)", lambda m: pm(m["final_orientation_error_rad"], DEG), "16.49 ± 24.47", "7.88 ± 0.93"),
        ("MSJ (rad² s⁻⁶)", lambda m: f"{m['msj_rad2_s6']:.3g}", "1.31e7", "2.00e2"),
        ("Action saturation (% steps)", lambda m: f"{100 * m['saturation_fraction']:.1f}", "24.6", "12.1"),
    ]
    out = ["| metric | " + " | ".join(c for c, m in cols if m) + " | paper RL | paper min-jerk |",
           "|---" * (sum(1 for _, m in cols if m) + 3) + "|"]
    for name, fn, p_rl, p_mj in rows:
        out.append(f"| {name} | " + " | ".join(fn(m) for _, m in cols if m) + f" | {p_rl} | {p_mj} |")
    terms = ["mechanical", "copper", "coulomb", "viscous", "interaction"]
    out.append("")
    out.append("| energy term, mean J (share) | " + " | ".join(c for c, m in cols if m) + " | paper RL |")
    out.append("|---" * (sum(1 for _, m in cols if m) + 2) + "|")
    paper_terms = {"mechanical": "11.66 (7.1 %)", "copper": "143.46 (87.6 %)", "coulomb": "2.42 (1.5 %)",
                   "viscous": "14.60 (8.9 %)", "interaction": "11.05 (6.8 %)"}
    for t in terms:
        out.append(f"| {t} | " + " | ".join(f"{m['energy_terms_j'][t]:.2f} ({m['energy_terms_share_pct'][t]:.1f} %)"
                                             for _, m in cols if m) + f" | {paper_terms[t]} |")
    return "\n".join(out)


def mujoco_table():
    rows = [("shipped actor, joint targets, paper gains", "policy_mujoco_joint_n100.json", "44 % (n=100)"),
            ("shipped actor, joint targets, + gravity feed-forward", "policy_mujoco_joint_n100_gff.json", "–"),
            ("paper-faithful actor, joint targets", "paper21_mujoco_joint_n100.json", "44 % (n=100)"),
            ("min-jerk (oracle goal), joint targets", "minjerk_mujoco_joint_n100.json", "–"),
            ("shipped actor, reachable envelope", "policy_mujoco_envelope_n200.json", "95 % (n=20)"),
            ("shipped actor, reachable envelope, + gravity ff", "policy_mujoco_envelope_n200_gff.json", "–"),
            ("paper-faithful actor, reachable envelope", "paper21_mujoco_envelope_n200.json", "95 % (n=20)")]
    out = ["| MuJoCo, k_p 50, k_d 1.5 | n | success | energy all (J) | pos. err (cm) | ori. err (deg) | motor sat. (%) | clamp (%) | end reasons | paper |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for name, f, paper in rows:
        m = load(f)
        if not m:
            continue
        out.append(f"| {name} | {m['episodes']} | {100 * m['success_rate']:.1f} % | {pm(m['energy_j'], nd=1)} | "
                   f"{pm(m['final_position_error_m'], 100)} | {pm(m['final_orientation_error_rad'], DEG, 1)} | "
                   f"{100 * (m.get('actuator_saturation_fraction') or 0):.1f} | {100 * m['clamp_fraction']:.1f} | "
                   f"{', '.join(f'{k} {v}' for k, v in m['reasons'].items())} | {paper} |")
    return "\n".join(out)


def sweep_table(name="kp_sweep"):
    m = load(f"{name}/kp_sweep.json")
    if not m:
        return ""
    paper = {30.0: ("72", "42", "11.8", "231", "11.0"), 50.0: ("72", "44", "35.0", "351", "11.2"),
             100.0: ("72", "55", "61.7", "660", "11.8"), 400.0: ("72", "56", "95.5", "1025", "13.4")}
    out = [f"policy `{m['policy']['name']}`, n = {m['episodes']}, seed {m['seed']}", "",
           "| k_p | kin. succ. (%) | dyn. succ. (%) | action sat. (%) | motor sat. (%) | energy (J) | ori. err (deg) | paper: kin / dyn / sat / energy / ori |",
           "|---|---|---|---|---|---|---|---|"]
    for r in m["rows"]:
        p = paper.get(r["kp"], ("–",) * 5)
        out.append(f"| {r['kp']:.0f} | {r['kinematic_success_pct']:.0f} | {r['dynamic_success_pct']:.0f} | "
                   f"{r['action_saturation_pct']:.1f} | {r['actuator_saturation_pct']:.1f} | {r['energy_j']:.1f} | "
                   f"{r['orientation_error_deg']:.1f} | {' / '.join(p)} |")
    return "\n".join(out)


def reach_table():
    m = load("reachability/reachability.json")
    if not m:
        return ""
    out = ["| | ours | paper |", "|---|---|---|",
           f"| reachable within 2 cm (n = {m['n_points']}) | {m['reachable']}/{m['n_points']} ({m['reachable_pct']:.1f} %) | 24/80 (30 %) |",
           f"| median miss (unreachable) | {100 * m['miss_median_m']:.1f} cm | ~10 cm |",
           f"| 90th percentile miss | {100 * m['miss_p90_m']:.1f} cm | ~31 cm |",
           f"| maximum miss | {100 * m['miss_max_m']:.1f} cm | ~41 cm |"]
    for s in m["screening"]:
        paper = "19/20 (95 %), 3.0 cm, 7.0°" if s["n"] == 20 else "–"
        out.append(f"| envelope screening n = {s['n']}: success, median pos./ori. error | {s['success_pct']:.1f} %, "
                   f"{s['position_error_cm_median']:.1f} cm, {s['orientation_error_deg_median']:.1f}° | {paper} |")
    return "\n".join(out)


def _best(csv_path):
    import csv

    rows = list(csv.DictReader(open(csv_path)))
    if not rows:
        return None
    best = max(rows, key=lambda r: (float(r["success_rate"]), -float(r["energy_success_j"])))
    last = rows[-1]
    return best, last


def ablation_table():
    A = R / "ablation"
    runs = [
        ("paper-faithful: `paper21`, incremental, α = 0 (`configs/paper21_gs1.toml`, gradient steps 1)", "paper21_gs1_progress.csv"),
        ("attractor gain, α = 0.5 J⁻¹, γ = 0.99 (`configs/attractor_gain_energy.toml`)", "attractor_gain_alpha0.5_progress.csv"),
        ("attractor gain, α = 5 J⁻¹, γ = 0.99 (`configs/attractor_gain_alpha5.toml`)", "attractor_gain_alpha5_progress.csv"),
        ("**attractor gain, α = 50 J⁻¹, γ = 0.999** (`configs/attractor_gain_energy_first.toml`, shipped at 450k)", "attractor_gain_energy_first_progress.csv"),
    ]
    out = ["| run | steps | wall-clock | best held-out success (at steps) | energy on successes at best (J) | last eval: success, energy |",
           "|---|---|---|---|---|---|"]
    for name, f in runs:
        p = A / f
        if not p.exists():
            continue
        best, last = _best(p)
        e = float(best["energy_success_j"])
        e_last = float(last["energy_success_j"])
        e_txt = "–" if e == float("inf") else f"{e:.2f}"
        e_last_txt = "–" if e_last == float("inf") else f"{e_last:.2f} J"
        out.append(f"| {name} | {int(last['steps']):,} | {float(last['wall_clock_s']) / 60:.0f} min | "
                   f"{100 * float(best['success_rate']):.1f} % ({int(best['steps']):,}) | {e_txt} | "
                   f"{100 * float(last['success_rate']):.1f} %, {e_last_txt} |")
    out += [
        "| additive residual on the attractor, s = 0.5, α = 1 J⁻¹ | 150,000 | ≈ 8 min | 0.5 % (100k) | – | 0.0 % (killed) |",
        "| additive residual, s = 0.25, zero-initialised mean, α = 0.5 J⁻¹ | 100,000 | ≈ 5 min | 0.5 % (100k) | – | killed |",
        "| additive residual, s = 0.25, zero mean, log σ₀ = −2, 2k warm-up, α = 0.2 J⁻¹ | 50,000 | ≈ 3 min | 0.0 % | – | killed |",
        "| no learning: attractor, constant a = 0 (ω = 5 rad/s) | 0 | 0 | 100 % | 20.69 | – |",
        "| no learning: attractor, constant a = −0.5 (ω = 3.5 rad/s) | 0 | 0 | 100 % | 19.03 | – |",
        "| no learning: attractor, constant a = −1 (ω = 2.5 rad/s) | 0 | 0 | 100 % | 18.57 | – |",
    ]
    return "\n".join(out)


def robustness_table():
    r = load("robustness/robustness.json")
    if not r:
        return ""
    head = ("| plant (n = {n} each) | first entry (%) | settled (%) | settled within 1 cm / 3° (%) | settled pos. err "
            "median / p95 (mm) | settled ori. err p95 (°) | time to settled, median (s) | drift over {h:g} s hold "
            "p95 / max (mm) | energy to first entry (J) | vs nominal | energy to settled (J) |").format(
        n=r["episodes"], h=r["hold_s"])
    out = [head, "|" + "---|" * 11]
    for row in r["rows"]:
        out.append(f"| {row['condition']} | {row['entry_success_pct']:.1f} | {row['settled_success_pct']:.1f} | "
                   f"{row['settled_within_acceptance_pct']:.1f} | {row['settled_position_error_mm_median']:.2f} / "
                   f"{row['settled_position_error_mm_p95']:.2f} | {row['settled_orientation_error_deg_p95']:.2f} | "
                   f"{row['settle_time_s_median']:.2f} | {row['hold_drift_p95_mm']:.2f} / {row['hold_drift_max_mm']:.2f} | "
                   f"{row['entry_energy_j']:.2f} | {row.get('entry_energy_vs_nominal', 1.0):.2f} | "
                   f"{row['settled_energy_j']:.2f} |")
    return "\n".join(out)


if __name__ == "__main__":
    which = sys.argv[1] if len(sys.argv) > 1 else "all"
    for name, fn in (("sim", sim_table), ("mujoco", mujoco_table), ("sweep", sweep_table), ("reach", reach_table),
                     ("ablation", ablation_table), ("robustness", robustness_table)):
        if which in ("all", name):
            print(f"<!-- {name} -->\n{fn()}\n")


