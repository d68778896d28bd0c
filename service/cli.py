"""``g1reach``: the command line of the product.

Subcommands that belong to the training companion import it lazily, so the service
itself never depends on SB3.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


#: Optional dependencies and the extra that installs them (pyproject.toml).
EXTRA_OF_MODULE = {"torch": "train", "stable_baselines3": "train", "tensorboard": "train"}
#: Longest wait for ``git ls-files`` when checking a results folder [s] (chosen: it answers in
#: milliseconds; a hung git must not hang the command).
GIT_LS_FILES_TIMEOUT_S = 10.0


def _tracked_files(path: Path) -> list[str]:
    """Files under ``path`` that git tracks (none: ``path`` does not exist, is not in a git
    work tree, or git is not installed)."""
    if not path.exists():
        return []
    import subprocess

    where = path if path.is_dir() else path.parent
    try:
        r = subprocess.run(["git", "ls-files", "--", "." if path.is_dir() else path.name], cwd=where,
                           capture_output=True, text=True, timeout=GIT_LS_FILES_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired):
        return []
    return r.stdout.split() if r.returncode == 0 else []


def _results_out(args: argparse.Namespace, default: str) -> str:
    """The output folder of a results command: ``--out``, else ``default``; refused while it
    holds committed (git-tracked) results, unless ``--force``: a run writes over them."""
    out = Path(args.out if args.out is not None else default)
    tracked = [] if args.force else _tracked_files(out)
    if tracked:
        raise SystemExit(f"g1reach {args.command}: {out} holds {len(tracked)} committed file(s) (git-tracked, e.g. "
                         f"{tracked[0]}) that this run would overwrite; pass --out DIR for a new folder, or --force "
                         "to overwrite the committed results")
    return str(out)


def _cmd_check(args: argparse.Namespace) -> int:
    """The start-up self-checks with their margins (README: checking a new machine)."""
    from policy_runtime.selfcheck import machine_facts
    from policy_runtime.startup_checks import run_all_checks

    facts = machine_facts()
    results, failure = run_all_checks(args.policy or None, torch_check=False if args.no_torch else None)
    print(f"machine: {facts['machine']}, {facts['cpu']}; Python {facts['python']}; numpy {facts['numpy']} "
          f"({facts['blas'].get('name')} {facts['blas'].get('version')}, {'/'.join(facts['simd']) or '-'}); "
          f"torch {facts['torch'] or 'not installed (the .pt is not checked)'}"
          + (f"; {facts['kernel_env']}" if facts["kernel_env"] else ""))
    last = None
    for r in results:
        if r["artifact"] != last:
            print(f"{r['artifact']}:")
            last = r["artifact"]
        if "max_abs_diff" in r:
            margin = "inf" if r["margin"] is None else f"{r['margin']:.3g}"
            print(f"  {'ok  ' if r['passed'] else 'FAIL'} {r['name']:32s} max|diff| {r['max_abs_diff']:9.3g}  "
                  f"tolerance {r['tolerance']:9.3g}  margin {margin:>7s}")
        else:
            print(f"  FAIL {r['name']}: {r['hint']}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"machine": facts, "checks": results, "passed": failure is None},
                                              indent=2, allow_nan=False))
        print(f"wrote {args.json}")
    if failure:
        print(f"g1reach check: {failure}", file=sys.stderr)
        return 1
    print("all self-checks passed (margin: the smallest tolerance / difference over the compared elements)")
    return 0


def _cmd_model_path(args: argparse.Namespace) -> int:
    from arm import embedded_model_path

    print(embedded_model_path())
    return 0


def _print_metrics(metrics: list[dict]) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    t = Table(title=f"{metrics[0].get('backend', 'kinematic')} evaluation, n = {metrics[0]['episodes']}, "
                    f"seed {metrics[0]['seed']}, targets {metrics[0].get('targets', 'joint')}")
    t.add_column("Metric")
    for m in metrics:
        t.add_column(m["controller"], justify="right")

    def pm(d, scale=1.0, fmt="{:.3f}"):
        if d is None or d.get("mean") is None:
            return "-"
        return f"{fmt.format(d['mean'] * scale)} ± {fmt.format(d['std'] * scale)}"

    rows = [
        ("Success rate (%)", lambda m: f"{100 * m['success_rate']:.1f}"),
        ("Energy, all episodes (J)", lambda m: pm(m["energy_j"], fmt="{:.2f}")),
        ("Energy, successes (J)", lambda m: f"{m['energy_success_j']['mean']:.2f} (n={m['energy_success_j']['n']})"
         if m["energy_success_j"]["n"] else "-"),
        ("Energy, absolute (J)", lambda m: pm(m.get("energy_absolute_j"), fmt="{:.2f}")),
        ("Energy, battery (J)", lambda m: pm(m.get("energy_battery_j"), fmt="{:.2f}")
         + (f" (+{m['standby_w']:g} W)" if m.get("standby_w") else "") if m.get("energy_battery_j") else "-"),
        ("Episode duration (s)", lambda m: pm(m["duration_s"])),
        ("Planned duration (s)", lambda m: pm(m.get("planned_duration_s"))),
        ("Final pos. error (cm)", lambda m: pm(m["final_position_error_m"], 100.0, "{:.2f}")),
        ("Final ori. error (deg)", lambda m: pm(m["final_orientation_error_rad"], 57.29577951308232, "{:.2f}")),
        ("MSJ (rad^2 s^-6)", lambda m: f"{m['msj_rad2_s6']:.3g}"),
        ("Action saturation (% steps)", lambda m: f"{100 * m['saturation_fraction']:.1f}"),
        ("Actuator saturation (% substeps)", lambda m: f"{100 * m['actuator_saturation_fraction']:.1f}"
         if m.get("actuator_saturation_fraction") is not None else "-"),
        ("Torque clamp (% ticks)", lambda m: f"{100 * m['clamp_fraction']:.1f}" if "clamp_fraction" in m else "-"),
        ("Settled (%)", lambda m: f"{100 * m['settled_success_rate']:.1f}" if "settled_success_rate" in m else "-"),
        ("Energy to settled (J)", lambda m: pm(m.get("settled_energy_j"), fmt="{:.2f}")),
        ("Time to settled (s)", lambda m: pm(m.get("settled_duration_s"))),
        ("Settled pos. error (mm)", lambda m: pm(m.get("settled_position_error_m"), 1000.0, "{:.2f}")),
        ("Settled ori. error (deg)", lambda m: pm(m.get("settled_orientation_error_rad"), 57.29577951308232, "{:.2f}")),
        ("Episodes with body contact", lambda m: f"{m['contacts']['episodes_with_contact']} / {m['contacts']['episodes']}"
         if m.get("contacts", {}).get("counted") else "-"),
        ("Proximity-guard stops", lambda m: str(m.get("reasons", {}).get("collision_imminent", 0))),
    ]
    for name, fn in rows:
        t.add_row(name, *[fn(m) for m in metrics])
    for term in ("mechanical", "copper", "coulomb", "viscous", "interaction"):
        t.add_row(f"Energy: {term} (J, %)", *[
            f"{m['energy_terms_j'][term]:.2f} ({m['energy_terms_share_pct'][term]:.1f}%)" for m in metrics])
    console.print(t)
    for m in metrics:
        pj = m["per_joint"]
        jt = Table(title=f"Per joint: {m['controller']}")
        for col in ("joint", "|dq| mean", "|dq| max", "sat %", "|tau| mean", "|tau| max", "energy J"):
            jt.add_column(col, justify="right")
        for i, j in enumerate(pj["joint"]):
            jt.add_row(j.replace("left_", "").replace("_joint", ""), f"{pj['dq_abs_mean_rad_s'][i]:.2f}",
                       f"{pj['dq_abs_max_rad_s'][i]:.2f}", f"{pj['saturation_pct'][i]:.1f}",
                       f"{pj['tau_abs_mean_nm'][i]:.2f}", f"{pj['tau_abs_max_nm'][i]:.2f}",
                       f"{pj['energy_mean_j'][i]:.2f}")
        console.print(jt)


def _cmd_oracle(args: argparse.Namespace) -> int:
    from pathlib import Path

    from training.oracle.campaign import run_oracle
    from policy_runtime.oracle.problem import OracleOptions, OracleOptionsError

    try:
        options = OracleOptions(intervals=args.intervals, metric=args.metric, standby_w=args.standby_w,
                                compile_dir=None if args.no_compile else args.compile_dir)
    except OracleOptionsError as exc:
        raise SystemExit(f"g1reach oracle: {exc}")
    if args.episodes < 1 or args.workers < 1:
        raise SystemExit("g1reach oracle: --episodes and --workers must be >= 1")
    out = run_oracle(args.episodes, args.seed, Path(args.json), options, args.policy, args.workers)
    for end in ("region", "settled"):
        s = out["summary"][end]
        r, m = s["ratio_policy_to_oracle"], s["ratio_minjerk_to_oracle"]
        print(f"{end:8s} absolute energy: oracle {s['energy_abs_oracle_j']['mean']:.2f} J, policy "
              f"{(s['energy_abs_policy_j']['mean'] or float('nan')):.2f} J, min-jerk {s['energy_abs_minjerk_j']['mean']:.2f} J; "
              f"policy/oracle mean {(r['mean'] or float('nan')):.3f} median {(r['median'] or float('nan')):.3f} "
              f"(n={r['n']}); min-jerk/oracle mean {m['mean']:.3f}; solved below min-jerk "
              f"{s['solved_below_minjerk_pct']:.1f} %, fallbacks {s['fallbacks']}")
    if args.plot:
        from training.oracle.report import plot_oracle

        plot_oracle(out, Path(args.plot))
    print(f"written {args.json}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    if args.backend != "mujoco" and (args.plant or args.paper):
        raise SystemExit("g1reach eval: --plant and --paper need --backend mujoco")
    if args.backend == "kinematic" and "optimal" in (args.controller, args.compare):
        raise SystemExit("g1reach eval: the optimal controller runs in the loop (--backend mujoco or kinematic-loop); "
                         "g1reach oracle compares it in the kinematic environment")
    if args.backend == "kinematic":
        from training.evaluation import evaluate, write_json

        runs = [evaluate(args.controller, args.episodes, args.seed, args.policy, args.targets)]
        if args.compare:
            runs.append(evaluate(args.compare, args.episodes, args.seed, args.policy, args.targets))
    else:
        from training.dynamics_eval import evaluate_dynamics

        plant = None
        if args.plant:
            from sim_backend.plant import load_plant

            plant = load_plant(args.plant)
        backend = "kinematic" if args.backend == "kinematic-loop" else args.backend
        runs = [evaluate_dynamics(args.controller, args.episodes, args.seed, args.policy, args.targets,
                                  kp=args.kp, kd=args.kd, backend=backend, gravity_feedforward=args.gravity_ff,
                                  paper=args.paper, plant=plant, collisions=args.collisions)]
        if args.compare:
            runs.append(evaluate_dynamics(args.compare, args.episodes, args.seed, args.policy, args.targets,
                                          kp=args.kp, kd=args.kd, backend=backend,
                                          gravity_feedforward=args.gravity_ff, paper=args.paper, plant=plant,
                                          collisions=args.collisions))
    _print_metrics(runs)
    if args.json:
        from training.evaluation import write_json

        write_json(runs[0] if len(runs) == 1 else {"runs": runs}, args.json)
        print(f"wrote {args.json}")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from training.config import load_config
    from training.sac import train

    cfg = load_config(args.config, total_steps=args.steps)
    state = train(cfg, args.out if not args.resume else args.resume, seed=args.seed, resume=bool(args.resume))
    print(json.dumps(state.__dict__, indent=2))
    return 0


def _cmd_curves(args: argparse.Namespace) -> int:
    from training.curves import plot_learning_curves

    runs = []
    for spec in args.run:
        label, sep, path = spec.partition("=")
        if not sep or not label or not path:
            raise SystemExit(f"--run wants LABEL=PATH/progress.csv, got {spec!r}")
        runs.append((label, path))
    print(plot_learning_curves(runs, args.out, None if args.no_paper else args.paper_success))
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from training.export import export_run

    card = export_run(args.run_dir, args.out, name=args.name, checkpoint=args.checkpoint,
                      eval_episodes=args.eval_episodes, eval_seed=args.eval_seed)
    print(f"wrote {args.out} and its card (sha256 {card['weights_sha256'][:12]})")
    return 0


def _cmd_sweep_gains(args: argparse.Namespace) -> int:
    from training.validation import sweep_gains

    args.out = _results_out(args, "results/kp_sweep")
    r = sweep_gains(tuple(args.kp), args.episodes, args.seed, args.policy, args.out)
    for row in r["rows"]:
        print(f"kp={row['kp']:6.1f} kd={row['kd']:5.2f}  kin={row['kinematic_success_pct']:5.1f}%  "
              f"dyn={row['dynamic_success_pct']:5.1f}%  sat(act)={row['action_saturation_pct']:5.1f}%  "
              f"sat(motor)={row['actuator_saturation_pct']:5.1f}%  E={row['energy_j']:7.1f} J  "
              f"ori={row['orientation_error_deg']:5.1f} deg")
    print(f"wrote {args.out}/kp_sweep.json and kp_sweep.png")
    return 0


def _cmd_reachability(args: argparse.Namespace) -> int:
    from training.validation import reachability

    args.out = _results_out(args, "results/reachability")
    r = reachability(args.points, args.seed, tuple(args.screening), args.policy, out_dir=args.out)
    print(f"reachable within 2 cm: {r['reachable']}/{r['n_points']} ({r['reachable_pct']:.1f} %); misses: "
          f"median {r['miss_median_m']:.3f} m, p90 {r['miss_p90_m']:.3f} m, max {r['miss_max_m']:.3f} m")
    for s in r["screening"]:
        print(f"envelope screening n={s['n']}: success {s['success_pct']:.1f} %, pos err median "
              f"{s['position_error_cm_median']:.2f} cm, ori err median {s['orientation_error_deg_median']:.2f} deg")
    print(f"wrote {args.out}/reachability.json and reachability.png")
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    from service.server import serve

    return serve(args.config, backend=args.backend, host=args.host, port=args.port,
                 zenoh_listen=args.zenoh_listen, zenoh_connect=args.zenoh_connect, plant_path=args.plant)


def _cmd_robustness(args: argparse.Namespace) -> int:
    from training.robustness import run_robustness

    args.out = _results_out(args, "results/robustness")
    r = run_robustness(args.out, args.episodes, args.seed, hold_s=args.hold_s, conditions=args.conditions,
                       controller=args.controller, policy_path=args.policy, workers=args.workers,
                       collisions=args.collisions)
    for row in r["rows"]:
        print(f"{row['condition']:16s} entry {row['entry_success_pct']:5.1f} %  settled {row['settled_success_pct']:5.1f} %  "
              f"within 1 cm/3 deg {row['settled_within_acceptance_pct']:5.1f} %  drift p95 {row['hold_drift_p95_mm']:5.2f} mm  "
              f"E entry {row['entry_energy_j']:6.2f} J  settled {row['settled_energy_j']:6.2f} J")
    print(f"wrote {args.out}/robustness.json and robustness.png")
    return 0


# Trial loaders for `g1reach power identify`: format -> "module:function" taking a path and
# returning list[power.identify.TrialData]; add a loader here (e.g. MCAP archives).
_POWER_TRIAL_LOADERS = {"npz": "power.identify:load_npz_trials", "mcap": "analysis.power_data:load_mcap_trials"}


def _cmd_power_identify(args: argparse.Namespace) -> int:
    import importlib

    from arm import load_arm_model
    from power.identify import identify, parse_pairs

    module, func = _POWER_TRIAL_LOADERS[args.format].split(":")
    trials = getattr(importlib.import_module(module), func)(Path(args.trials))
    out = Path(args.out)
    if out.exists() and not args.force:
        raise FileExistsError(f"{out} exists (use --force to overwrite)")
    arm = load_arm_model()
    r = identify(trials, arm.tau0_nm(), pairs=parse_pairs(args.pairs), nonneg=args.nonneg,
                 holdout_fraction=args.holdout, seed=args.seed, ridge=args.ridge, fix_a=args.fix_a)
    print(f"{r.n_trials} trials ({len(r.holdout_trial_ids)} held out), {r.n_windows} training windows, "
          f"{len(r.names)} parameters ({r.method}), condition number {r.condition_number:.3g}")
    print(f"R^2 = {r.r2:.4f}, RMSE = {r.rmse_w:.3f} W (training)")
    if r.holdout_r2 is not None:
        print(f"hold-out R^2 = {r.holdout_r2:.4f}, RMSE = {r.holdout_rmse_w:.3f} W ({r.n_holdout_windows} windows)")
    short = [j.replace("left_", "").replace("_joint", "") for j in arm.joint_names]
    if r.fix_a is not None:
        print(f"a_i fixed at {r.fix_a:g}")
    for name, value, se, at_bound in r.table():
        idx = [int(v) for v in name[2:-1].split(",")]
        label = "/".join(short[i] for i in idx)
        print(f"  {name:8s} {label:32s} {value:9.4f} " + ("(held at bound 0)" if at_bound else f"± {se:.4f}"))
    params = r.to_params(arm.joint_names, name=args.name or out.stem,
                         meta={"source": f"g1reach power identify {args.trials}"})
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(params.to_toml())
    print(f"wrote {out}")
    return 0


def _cmd_power_synth(args: argparse.Namespace) -> int:
    import numpy as np

    from arm import load_arm_model
    from power import load_power_params
    from power.identify import save_npz_trial, synthesize_trials

    out = Path(args.out)
    if out.is_dir() and any(out.glob("*.npz")):
        raise FileExistsError(f"{out} already holds .npz trials; choose an empty directory")
    out.mkdir(parents=True, exist_ok=True)
    trials = synthesize_trials(load_power_params(args.params), load_arm_model().tau0_nm(), args.trials,
                               np.random.default_rng(args.seed), noise_w=args.noise_w, power_rate_hz=args.rate_hz,
                               duration_s=args.duration_s, motion=args.motion)
    for tr in trials:
        save_npz_trial(tr, out / f"{tr.trial_id}.npz")
    print(f"wrote {len(trials)} trials of {args.duration_s:g} s to {out}")
    return 0


def _cmd_sim(args: argparse.Namespace) -> int:
    from sim_backend.robot_emulator import main as sim_main

    return sim_main(args.sim_args)


def _cmd_archive_recover(args: argparse.Namespace) -> int:
    from telemetry.recovery import recover_archive

    r = recover_archive(args.file, args.out)
    state = "complete" if r.complete else f"truncated ({r.stop_reason})"
    last = f", last message at t = {r.last_t_s:.2f} s" if r.last_t_s is not None else ""
    print(f"{r.source}: {state}; wrote {r.output}: {r.messages} messages on {r.channels} channels, "
          f"{r.attachments} attachments, {r.metadata} metadata records{last}")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from analysis.report import campaign_report, trial_report

    if bool(args.trial) == bool(args.campaign):
        raise ValueError("give either TRIAL.mcap or --campaign DIR_OR_TRIALS_JSON")
    if args.trial:
        r = trial_report(args.trial, args.out)
        print(f"wrote {r.trajectory_png}, {r.energy_png} and {r.summary_json}")
        return 0
    c = campaign_report(args.campaign, args.out, reference=args.reference, archives_dir=args.archives)
    t = c.data["table"]
    print(f"{c.data['n_trials']} trials ({c.data['status_counts']}): energy {t['energy_j']['mean']:.1f} ± "
          f"{t['energy_j']['std']:.1f} J, position error {t['position_error_cm']['mean']:.2f} cm, orientation error "
          f"{t['orientation_error_deg']['mean']:.2f} deg; {len(c.data['skipped'])} skipped")
    print(f"wrote {c.report_html} and {c.campaign_json}")
    return 0


def _cmd_campaign(args: argparse.Namespace) -> int:
    import httpx

    from analysis.campaign_client import run_campaign
    from analysis.errors import CampaignError

    try:
        c = run_campaign(args.url, args.batches, args.targets, args.seed, args.token, args.out,
                         controller=args.controller, reference=args.reference)
    except CampaignError as exc:
        print(f"g1reach campaign: {exc}", file=sys.stderr)
        return 1
    except httpx.HTTPError as exc:
        print(f"g1reach campaign: cannot talk to {args.url}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    print(f"{c.data['n_trials']} trials ({c.data['status_counts']}); wrote {c.report_html}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="g1reach", description="Energy-aware reaching for the Unitree G1 left arm")
    sub = p.add_subparsers(dest="command", required=True)

    ck = sub.add_parser("check", help="run the start-up self-checks (arm kinematics, each shipped actor) and print their margins")
    ck.add_argument("--policy", action="append", default=[], help="an actor .pt/.npz to check (repeatable; default: the shipped ones)")
    ck.add_argument("--no-torch", action="store_true", help="skip the checks against the .pt even where torch is installed")
    ck.add_argument("--json", default=None, help="also write the results and the machine's facts here")
    ck.set_defaults(func=_cmd_check)
    model = sub.add_parser("model", help="the embedded arm model")
    msub = model.add_subparsers(dest="model_command", required=True)
    msub.add_parser("path", help="print the absolute path of the embedded MJCF file").set_defaults(func=_cmd_model_path)

    ev = sub.add_parser("eval", help="evaluate a controller (paper tab:sim_results metrics)")
    ev.add_argument("--controller", choices=["minjerk", "policy", "optimal"], default="policy",
                    help="optimal: the energy oracle's plan tracked by the loop (--backend mujoco or kinematic-loop)")
    ev.add_argument("--compare", choices=["minjerk", "policy", "optimal"], default=None,
                    help="second controller, same targets")
    ev.add_argument("--policy", default=None, help="policy artifact (.pt); default: the shipped policy")
    ev.add_argument("--backend", choices=["kinematic", "mujoco", "kinematic-loop"], default="kinematic",
                    help="kinematic: the training environment (batched, stops at the first entry); mujoco: the "
                         "service's loop on MuJoCo; kinematic-loop: the service's loop (settle) on the perfect tracker")
    ev.add_argument("--targets", choices=["joint", "envelope"], default="joint",
                    help="joint: the paper's joint-space sampling; envelope: reachable apple-picking envelope")
    ev.add_argument("--episodes", type=int, default=1000)
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--kp", type=float, default=50.0, help="MuJoCo PD gain k_p [N m/rad] (paper: 50)")
    ev.add_argument("--kd", type=float, default=1.5, help="MuJoCo PD gain k_d [N m s/rad] (paper: 1.5)")
    ev.add_argument("--gravity-ff", action=argparse.BooleanOptionalAction, default=None,
                    help="MuJoCo: the model gravity torque as feed-forward (default: on, as the service; "
                         "--paper turns it off)")
    ev.add_argument("--paper", action="store_true",
                    help="MuJoCo: the paper's loop (no gravity feed-forward, no integral action, stop at the first "
                         "entry); default: the service's loop (settle and hold)")
    ev.add_argument("--plant", default=None, metavar="FILE",
                    help="MuJoCo: plant specification TOML (payload, model error, driver, delay, noise)")
    ev.add_argument("--collisions", action=argparse.BooleanOptionalAction, default=True,
                    help="MuJoCo: the G1's body collision geoms in the plant (contacts counted and reported) and the "
                         "runtime proximity guard (default: on; --no-collisions: the arm alone, as the paper's tables)")
    ev.add_argument("--json", default=None, help="write the metrics as JSON here")
    ev.set_defaults(func=_cmd_eval)

    oc = sub.add_parser("oracle", help="minimum-energy reach per target (CasADi + IPOPT) against the actor and "
                                       "min-jerk, replayed through the kinematic environment")
    oc.add_argument("--episodes", type=int, default=200)
    oc.add_argument("--seed", type=int, default=2026, help="target seed (default: the report seed)")
    oc.add_argument("--json", required=True, help="write per-target results and the summary here (resumes from "
                                                  "<json>.partial.jsonl)")
    oc.add_argument("--metric", choices=["absolute", "battery"], default="absolute")
    oc.add_argument("--standby-w", type=float, default=0.0, help="battery metric: rest-of-robot power [W]")
    oc.add_argument("--intervals", type=int, default=20, help="shooting intervals per reach")
    oc.add_argument("--workers", type=int, default=1)
    oc.add_argument("--policy", default=None, help="policy artifact (.pt); default: the shipped policy")
    oc.add_argument("--compile-dir", default="~/.cache/g1reach/oracle",  # policy_runtime.oracle.problem.DEFAULT_COMPILE_DIR
                    help="compile the solver's functions once and keep them here (a C compiler; ~3 min per end "
                         "condition the first time)")
    oc.add_argument("--no-compile", action="store_true", help="CasADi's virtual machine instead (slower solves)")
    oc.add_argument("--plot", default=None, help="also write the figure (PNG) here")
    oc.set_defaults(func=_cmd_oracle)

    tr = sub.add_parser("train", help="train the SAC actor (training companion)")
    tr.add_argument("--config", default=None, help="TOML overriding the paper's defaults")
    tr.add_argument("--steps", type=int, default=None, help="total environment steps")
    tr.add_argument("--seed", type=int, default=0)
    g = tr.add_mutually_exclusive_group(required=True)
    g.add_argument("--out", help="new run directory")
    g.add_argument("--resume", help="continue the run in this directory (with its replay buffer)")
    tr.set_defaults(func=_cmd_train)

    cu = sub.add_parser("curves", help="learning curves of training runs side by side (progress.csv files)")
    cu.add_argument("--run", action="append", required=True, help="LABEL=PATH to a run's progress.csv (repeat)")
    cu.add_argument("--out", required=True, help="PNG to write")
    cu.add_argument("--paper-success", type=float, default=0.699, help="reference line [-] (paper tab:sim_results)")
    cu.add_argument("--no-paper", action="store_true", help="no reference line")
    cu.set_defaults(func=_cmd_curves)

    ex = sub.add_parser("export", help="export a run's actor as a torch-only artifact with its card")
    ex.add_argument("run_dir")
    ex.add_argument("--out", required=True, help="artifact path, e.g. policy_runtime/models/NAME.pt")
    ex.add_argument("--name", default=None)
    ex.add_argument("--checkpoint", default="best", help="best, last, or a checkpoint .zip")
    ex.add_argument("--eval-episodes", type=int, default=1000)
    ex.add_argument("--eval-seed", type=int, default=2026, help="report seed (never a training/selection seed)")
    ex.set_defaults(func=_cmd_export)
    sv = sub.add_parser("serve", help="run the reach service (HTTP API, trials, telemetry)")
    sv.add_argument("--backend", choices=["mujoco", "kinematic", "zenoh"], default=None)
    sv.add_argument("--host", default=None)
    sv.add_argument("--port", type=int, default=None)
    sv.add_argument("--config", default=None, help="TOML settings file (G1REACH_* environment variables override it)")
    sv.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                    help="zenoh backend: endpoint to listen on (repeatable)")
    sv.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                    help="zenoh backend: endpoint to connect to (repeatable; default tcp/127.0.0.1:7447)")
    sv.add_argument("--plant", default=None, metavar="FILE",
                    help="MuJoCo backend: plant specification TOML (the robot differs from the controller's model)")
    sv.set_defaults(func=_cmd_serve)

    rb = sub.add_parser("robustness", help="settle-and-hold on plants that are not the model (one axis at a time "
                                           "and the combined randomised plant)")
    rb.add_argument("--episodes", type=int, default=200, help="reachable-envelope targets per condition")
    rb.add_argument("--seed", type=int, default=2026, help="target and plant seed")
    rb.add_argument("--hold-s", type=float, default=10.0, help="hold after each reach [s]")
    rb.add_argument("--conditions", nargs="*", default=None, help="subset of the conditions (default: all)")
    rb.add_argument("--controller", choices=["policy", "minjerk", "optimal"], default="policy")
    rb.add_argument("--policy", default=None)
    rb.add_argument("--workers", type=int, default=2, help="processes")
    rb.add_argument("--out", default=None, help="folder to write (default results/robustness, refused while it "
                    "holds committed results)")
    rb.add_argument("--force", action="store_true", help="write over committed results in the output folder")
    rb.add_argument("--collisions", action=argparse.BooleanOptionalAction, default=True,
                    help="the G1's body in the plant and the proximity guard (default, as the service); "
                         "--no-collisions: the arm alone")
    rb.set_defaults(func=_cmd_robustness)

    sg = sub.add_parser("sweep-gains", help="MuJoCo PD-gain sweep (paper tab:kp_sweep)")
    sg.add_argument("--kp", type=float, nargs="+", default=[30.0, 50.0, 100.0, 400.0], help="k_p values [N m/rad]; k_d = k_p/20")
    sg.add_argument("--episodes", type=int, default=100)
    sg.add_argument("--seed", type=int, default=0)
    sg.add_argument("--policy", default=None)
    sg.add_argument("--out", default=None, help="folder to write (default results/kp_sweep, refused while it "
                    "holds committed results)")
    sg.add_argument("--force", action="store_true", help="write over committed results in the output folder")
    sg.set_defaults(func=_cmd_sweep_gains)

    rc = sub.add_parser("reachability", help="workspace reachability and envelope screening (paper tab:reachability)")
    rc.add_argument("--points", type=int, default=80)
    rc.add_argument("--screening", type=int, nargs="*", default=[20, 200], help="envelope screening sizes")
    rc.add_argument("--seed", type=int, default=0)
    rc.add_argument("--policy", default=None)
    rc.add_argument("--out", default=None, help="folder to write (default results/reachability, refused while "
                    "it holds committed results)")
    rc.add_argument("--force", action="store_true", help="write over committed results in the output folder")
    rc.set_defaults(func=_cmd_reachability)

    pw = sub.add_parser("power", help="identify the power model (eq:power) from measured trials")
    pwsub = pw.add_subparsers(dest="power_command", required=True)
    pi = pwsub.add_parser("identify", help="fit eq:power to trials; print the fit and write a parameter file")
    pi.add_argument("trials", help="directory of trial files (.npz: power.identify.load_npz_trial; mcap: archives)")
    pi.add_argument("--format", choices=sorted(_POWER_TRIAL_LOADERS), default="npz", help="trial input format")
    pi.add_argument("--pairs", default="paper", help="pair terms e_ij: paper, all, none, or i-j,i-j (e.g. 0-3,1-3)")
    pi.add_argument("--nonneg", action="store_true", help="non-negative least squares")
    pi.add_argument("--holdout", type=float, default=0.3, help="share of trials held out (split by trial); 0: none")
    pi.add_argument("--fix-a", type=float, nargs="?", const=1.0, default=None, metavar="VALUE",
                    help="hold every a_i at VALUE (default 1.0, as paper tab:energy_params) instead of fitting "
                         "it; give it after the trial directory")
    pi.add_argument("--ridge", type=float, default=0.0, help="ridge weight on the column-scaled problem")
    pi.add_argument("--seed", type=int, default=0, help="seed of the hold-out split")
    pi.add_argument("--name", default=None, help="parameter set name (default: the output file stem)")
    pi.add_argument("--out", required=True, help="parameter file to write (.toml)")
    pi.add_argument("--force", action="store_true", help="overwrite --out")
    pi.set_defaults(func=_cmd_power_identify)
    ps = pwsub.add_parser("synth", help="write synthetic .npz trials from a parameter file (demo)")
    ps.add_argument("--out", required=True, help="directory for the .npz trials")
    ps.add_argument("--trials", type=int, default=20)
    ps.add_argument("--duration-s", type=float, default=120.0, help="length of each trial [s]")
    ps.add_argument("--rate-hz", type=float, default=1.0, help="power sample rate [Hz] (G1: 1 Hz)")
    ps.add_argument("--noise-w", type=float, default=1.0, help="power noise std [W] (paper RMSE: 1.07 W)")
    ps.add_argument("--motion", choices=["sines", "minjerk", "mixed"], default="mixed")
    ps.add_argument("--params", default=None, help="parameter file (default: the shipped paper parameters)")
    ps.add_argument("--seed", type=int, default=0)
    ps.set_defaults(func=_cmd_power_synth)

    # Every argument goes to the emulator's own parser (g1reach sim --help lists them).
    sm = sub.add_parser("sim", help="MuJoCo robot emulator speaking unitree_hg over Zenoh", add_help=False,
                        prefix_chars="\x00")
    sm.add_argument("sim_args", nargs=argparse.REMAINDER)
    sm.set_defaults(func=_cmd_sim)

    ar = sub.add_parser("archive", help="per-trial MCAP archives")
    asub = ar.add_subparsers(dest="archive_command", required=True)
    arr = asub.add_parser("recover", help="rewrite a truncated MCAP archive (e.g. after a crash) into a valid one")
    arr.add_argument("file")
    arr.add_argument("--out", default=None, help="output MCAP; default FILE's stem + .recovered.mcap")
    arr.set_defaults(func=_cmd_archive_recover)

    rp = sub.add_parser("report", help="trial report (fig:hw_trajectory) or campaign report (tab:hw_results, HTML)")
    rp.add_argument("trial", nargs="?", default=None, help="one trial archive (.mcap)")
    rp.add_argument("--campaign", default=None, help="directory of archives, campaign directory or GET /trials JSON")
    rp.add_argument("--archives", default=None, help="campaign: directory of <trial id>.mcap for JSON records")
    rp.add_argument("--reference", default=None, help="campaign: reference energy distribution (JSON)")
    rp.add_argument("--out", required=True, help="output directory")
    rp.set_defaults(func=_cmd_report)

    cp = sub.add_parser("campaign", help="run the paper's hardware protocol against a service, then report it")
    cp.add_argument("--url", required=True, help="service base URL, e.g. http://127.0.0.1:8000")
    cp.add_argument("--batches", type=int, default=3, help="batches (paper: 3)")
    cp.add_argument("--targets", type=int, default=10, help="targets per batch (paper: 10)")
    cp.add_argument("--seed", type=int, default=0)
    cp.add_argument("--token", default=None, help="the service's bearer token")
    cp.add_argument("--controller", choices=["policy", "minjerk", "optimal"], default=None, help="default: the service's")
    cp.add_argument("--reference", default=None, help="reference energy distribution (JSON) for the report")
    cp.add_argument("--out", required=True, help="campaign directory (resumed when it exists)")
    cp.set_defaults(func=_cmd_campaign)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ModuleNotFoundError as exc:
        root = (exc.name or "").split(".")[0]
        if root not in EXTRA_OF_MODULE:
            raise
        print(f"g1reach {args.command}: needs {root}, which the '{EXTRA_OF_MODULE[root]}' extra installs: "
              f"pip install 'g1reach[{EXTRA_OF_MODULE[root]}]'", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, FileExistsError) as exc:
        print(f"g1reach: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
