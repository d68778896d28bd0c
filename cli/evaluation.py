"""``g1reach eval``, ``oracle``, ``robustness``, ``sweep-gains``, ``reachability``: the simulation
and paper tables (``training`` imported inside each command)."""

from __future__ import annotations

import argparse

from cli.common import results_out

#: ``--ray``'s help (training.executors: Ray is imported only when it is given).
RAY_HELP = ("run the episodes as Ray tasks on a cluster: auto (RAY_ADDRESS, else the cluster `ray start --head` "
            "started on this machine) or the head's HOST:PORT; results as the serial run's; needs the ray extra "
            "(pip install 'g1reach[ray]')")


class campaign_errors:  # noqa: N801  (used as ``with campaign_errors("oracle"):``)
    """A missing Ray, an unreachable cluster or a failed task as ``g1reach <command>: <why>``."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __enter__(self) -> "campaign_errors":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc is None:
            return False
        from training.executors import CampaignTaskError, RayConnectError, RayNotInstalled, WorkersInvalid

        if isinstance(exc, (RayNotInstalled, RayConnectError, CampaignTaskError, WorkersInvalid)):
            raise SystemExit(f"g1reach {self.command}: {exc}") from exc
        return False


def print_metrics(metrics: list[dict]) -> None:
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
        # a per-joint mean over no samples (no episode ticked) is None: printed as "-"
        none = [None] * len(pj["joint"])
        dq_mean, tau_mean = pj["dq_abs_mean_rad_s"] or none, pj["tau_abs_mean_nm"] or none
        for i, j in enumerate(pj["joint"]):
            jt.add_row(j.replace("left_", "").replace("_joint", ""), _fmt(dq_mean[i], 2),
                       f"{pj['dq_abs_max_rad_s'][i]:.2f}", f"{pj['saturation_pct'][i]:.1f}",
                       _fmt(tau_mean[i], 2), f"{pj['tau_abs_max_nm'][i]:.2f}",
                       f"{pj['energy_mean_j'][i]:.2f}")
        console.print(jt)


def _fmt(v: float | None, digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def _cmd_oracle(args: argparse.Namespace) -> int:
    from pathlib import Path

    from policy_runtime.oracle.problem import OracleOptions, OracleOptionsError

    if args.max_duration is not None and not args.settled:
        raise SystemExit("g1reach oracle: --max-duration needs --settled")
    try:
        options = OracleOptions(intervals=args.intervals, metric=args.metric, standby_w=args.standby_w,
                                compile_dir=None if args.no_compile else args.compile_dir)
    except OracleOptionsError as exc:
        raise SystemExit(f"g1reach oracle: {exc}")
    if args.episodes < 1 or args.workers < 1:
        raise SystemExit("g1reach oracle: --episodes and --workers must be >= 1")
    if Path(args.json).exists() and not args.overwrite:
        raise SystemExit(f"g1reach oracle: {args.json} exists (never overwritten by default: --overwrite to replace it)")
    if args.settled:
        return _cmd_oracle_settled(args, options)
    from training.oracle.campaign import run_oracle

    with campaign_errors("oracle"):
        out = run_oracle(args.episodes, args.seed, Path(args.json), options, args.policy, args.workers,
                         ray_address=args.ray)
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


def _cmd_oracle_settled(args: argparse.Namespace, options) -> int:
    """``oracle --settled``: min_energy and min-jerk against the oracle at one cap to settled."""
    from pathlib import Path

    from policy_runtime.energy_plan import DEFAULT_MAX_DURATION_S
    from policy_runtime.oracle.problem import OracleOptionsError
    from training.oracle.settled_cap import CheckpointMismatch, run_settled_cap

    S = DEFAULT_MAX_DURATION_S if args.max_duration is None else args.max_duration
    try:
        with campaign_errors("oracle"):
            out = run_settled_cap(args.episodes, args.seed, S, Path(args.json), options, args.policy, args.workers,
                                  overwrite=args.overwrite, ray_address=args.ray)
    except (OracleOptionsError, CheckpointMismatch, FileExistsError) as exc:
        raise SystemExit(f"g1reach oracle: {exc}")
    s, c = out["summary"], out["config"]

    def line(name, st, fmt=".3f"):
        return (f"{name}: mean {st['mean']:{fmt}} median {st['median']:{fmt}} p90 {st['p90']:{fmt}} (n={st['n']})"
                if st["n"] else f"{name}: none")

    print(f"settled within {S:g} s (plan and oracle capped at {c['plan_cap_s']:g} s), {args.episodes} targets, "
          f"seed {args.seed}")
    print(f"absolute energy [J]: oracle {s['energy_abs_oracle_j']['mean']:.2f}, min_energy "
          f"{s['energy_abs_min_energy_j']['mean']:.2f}, min-jerk {s['energy_abs_minjerk_j']['mean']:.2f}")
    for name in ("ratio_min_energy_to_oracle", "ratio_minjerk_to_oracle", "ratio_min_energy_to_oracle_genuine",
                 "duration_oracle_s", "duration_min_energy_s", "duration_minjerk_s", "plan_solve_s", "solve_s"):
        print("  " + line(name, s[name]))
    print(f"oracle fallbacks {s['oracle_fallbacks_n']} {s['oracle_fallbacks']}; min_energy fallbacks "
          f"{s['min_energy_fallbacks_n']} {s['min_energy_fallbacks']}; at the cap: oracle {s['oracle_at_duration_cap']}, "
          f"min_energy {s['min_energy_at_duration_cap']}")
    if args.plot:
        from training.oracle.report import plot_settled_cap

        plot_settled_cap(out, Path(args.plot))
    print(f"written {args.json}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    if args.backend != "mujoco" and (args.plant or args.paper):
        raise SystemExit("g1reach eval: --plant and --paper need --backend mujoco")
    if args.backend == "kinematic" and ({"optimal", "min_energy"} & {args.controller, args.compare}):
        raise SystemExit("g1reach eval: the optimal controller runs in the loop (--backend mujoco or kinematic-loop); "
                         "g1reach oracle compares it in the kinematic environment")
    if args.backend == "kinematic" and (args.ray is not None or args.workers != 1):
        raise SystemExit("g1reach eval: --ray and --workers fan out the loop's episodes (--backend mujoco or "
                         "kinematic-loop); the kinematic environment runs every episode in one batch")
    if args.workers < 1:
        raise SystemExit("g1reach eval: --workers must be >= 1")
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
        kwargs = dict(kp=args.kp, kd=args.kd, backend=backend, gravity_feedforward=args.gravity_ff, paper=args.paper,
                      plant=plant, collisions=args.collisions, workers=args.workers, ray_address=args.ray)
        with campaign_errors("eval"):
            runs = [evaluate_dynamics(args.controller, args.episodes, args.seed, args.policy, args.targets, **kwargs)]
            if args.compare:
                runs.append(evaluate_dynamics(args.compare, args.episodes, args.seed, args.policy, args.targets,
                                              **kwargs))
    print_metrics(runs)
    if args.json:
        from training.evaluation import write_json

        write_json(runs[0] if len(runs) == 1 else {"runs": runs}, args.json)
        print(f"wrote {args.json}")
    return 0


def _cmd_sweep_gains(args: argparse.Namespace) -> int:
    from training.validation import sweep_gains

    args.out = results_out(args, "results/kp_sweep")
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

    args.out = results_out(args, "results/reachability")
    r = reachability(args.points, args.seed, tuple(args.screening), args.policy, out_dir=args.out)
    print(f"reachable within 2 cm: {r['reachable']}/{r['n_points']} ({r['reachable_pct']:.1f} %); misses: "
          f"median {r['miss_median_m']:.3f} m, p90 {r['miss_p90_m']:.3f} m, max {r['miss_max_m']:.3f} m")
    for s in r["screening"]:
        print(f"envelope screening n={s['n']}: success {s['success_pct']:.1f} %, pos err median "
              f"{s['position_error_cm_median']:.2f} cm, ori err median {s['orientation_error_deg_median']:.2f} deg")
    print(f"wrote {args.out}/reachability.json and reachability.png")
    return 0


def _cmd_robustness(args: argparse.Namespace) -> int:
    from training.robustness import run_robustness

    args.out = results_out(args, "results/robustness")
    with campaign_errors("robustness"):
        r = run_robustness(args.out, args.episodes, args.seed, hold_s=args.hold_s, conditions=args.conditions,
                           controller=args.controller, policy_path=args.policy, workers=args.workers,
                           collisions=args.collisions, ray_address=args.ray, admission=args.admission,
                           pre_hold_s=args.pre_hold_s)
    for row in r["rows"]:
        if row.get("admission"):
            a = row["admission"]
            print(f"{row['condition']:16s} admitted {a['admitted']} of {a['targets']} (refused: {a['refused']})")
        print(f"{row['condition']:16s} entry {row['entry_success_pct']:5.1f} %  settled {row['settled_success_pct']:5.1f} %  "
              f"within 1 cm/3 deg {row['settled_within_acceptance_pct']:5.1f} %  drift p95 {row['hold_drift_p95_mm']:5.2f} mm  "
              f"E entry {row['entry_energy_j']:6.2f} J  settled {row['settled_energy_j']:6.2f} J")
    print(f"wrote {args.out}/robustness.json and robustness.png")
    return 0


def add_eval(sub) -> None:
    """``eval``."""
    ev = sub.add_parser("eval", help="evaluate a controller (paper tab:sim_results metrics)")
    ev.add_argument("--controller", choices=["minjerk", "policy", "optimal", "min_energy"], default="policy",
                    help="optimal: the energy oracle's plan tracked by the loop (--backend mujoco or kinematic-loop)")
    ev.add_argument("--compare", choices=["minjerk", "policy", "optimal", "min_energy"], default=None,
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
    ev.add_argument("--workers", type=int, default=1,
                    help="loop backends: processes running the episodes (1: here)")
    ev.add_argument("--ray", default=None, metavar="auto|ADDRESS", help="loop backends: " + RAY_HELP)
    ev.add_argument("--json", default=None, help="write the metrics as JSON here")
    ev.set_defaults(func=_cmd_eval)


def add_oracle(sub) -> None:
    """``oracle``."""
    oc = sub.add_parser("oracle", help="minimum-energy reach per target (CasADi + IPOPT) against the actor and "
                                       "min-jerk, replayed through the kinematic environment")
    oc.add_argument("--episodes", type=int, default=200)
    oc.add_argument("--seed", type=int, default=2026, help="target seed (default: the report seed)")
    oc.add_argument("--json", required=True, help="write per-target results and the summary here (resumes from "
                                                  "<json>.partial.jsonl)")
    oc.add_argument("--metric", choices=["absolute", "battery"], default="absolute")
    oc.add_argument("--standby-w", type=float, default=0.0, help="battery metric: rest-of-robot power [W]")
    oc.add_argument("--intervals", type=int, default=20, help="shooting intervals per reach")
    oc.add_argument("--workers", type=int, default=1, help="processes solving (1: here)")
    oc.add_argument("--ray", default=None, metavar="auto|ADDRESS", help="solve as Ray tasks; " + RAY_HELP)
    oc.add_argument("--policy", default=None, help="policy artifact (.pt); default: the shipped policy")
    oc.add_argument("--compile-dir", default="~/.cache/g1reach/oracle",  # policy_runtime.oracle.problem.DEFAULT_COMPILE_DIR
                    help="compile the solver's functions once and keep them here (a C compiler; ~3 min per end "
                         "condition the first time)")
    oc.add_argument("--no-compile", action="store_true", help="CasADi's virtual machine instead (slower solves)")
    oc.add_argument("--plot", default=None, help="also write the figure (PNG) here")
    oc.add_argument("--settled", action="store_true",
                    help="only the settled end condition, capped: the default controller min_energy and min-jerk "
                         "against the oracle (training.oracle.settled_cap); no actor episode runs")
    oc.add_argument("--max-duration", type=float, default=None, metavar="S",
                    help="--settled: the request's max_duration_s to settled [s] (default: the service's); the "
                         "oracle and the plan are capped at S less the settle allowance (0.3 s)")
    oc.add_argument("--overwrite", action="store_true", help="replace an existing --json (refused by default)")
    oc.set_defaults(func=_cmd_oracle)


def add_robustness(sub) -> None:
    """``robustness``."""
    rb = sub.add_parser("robustness", help="settle-and-hold on plants that are not the model (one axis at a time "
                                           "and the combined randomised plant)")
    rb.add_argument("--episodes", type=int, default=200, help="reachable-envelope targets per condition")
    rb.add_argument("--seed", type=int, default=2026, help="target and plant seed")
    rb.add_argument("--hold-s", type=float, default=10.0, help="hold after each reach [s]")
    rb.add_argument("--conditions", nargs="*", default=None, help="subset of the conditions (default: all)")
    rb.add_argument("--controller", choices=["policy", "minjerk", "optimal", "min_energy"], default="policy")
    rb.add_argument("--policy", default=None)
    rb.add_argument("--workers", type=int, default=2, help="processes (1: here)")
    rb.add_argument("--ray", default=None, metavar="auto|ADDRESS", help=RAY_HELP)
    rb.add_argument("--out", default=None, help="folder to write (default results/robustness, refused while it "
                    "holds committed results)")
    rb.add_argument("--force", action="store_true", help="write over committed results in the output folder")
    rb.add_argument("--collisions", action=argparse.BooleanOptionalAction, default=True,
                    help="the G1's body in the plant and the proximity guard (default, as the service); "
                         "--no-collisions: the arm alone")
    rb.add_argument("--admission", action=argparse.BooleanOptionalAction, default=None,
                    help="every target first through the service's admission, from a start clear of the body "
                         "(default: with --collisions); refused targets are counted by reason, not run")
    rb.add_argument("--pre-hold-s", type=float, default=None,
                    help="with admission: hold each start this long first and admit from the state then measured, "
                         "as the service admits to a holding arm (default 2.5 s, training.robustness.PRE_HOLD_S; "
                         "0: admitted at rest, reached at once, as the runs before 2026-12-21)")
    rb.set_defaults(func=_cmd_robustness)


def add_sweep_gains(sub) -> None:
    """``sweep-gains``."""
    sg = sub.add_parser("sweep-gains", help="MuJoCo PD-gain sweep (paper tab:kp_sweep)")
    sg.add_argument("--kp", type=float, nargs="+", default=[30.0, 50.0, 100.0, 400.0], help="k_p values [N m/rad]; k_d = k_p/20")
    sg.add_argument("--episodes", type=int, default=100)
    sg.add_argument("--seed", type=int, default=0)
    sg.add_argument("--policy", default=None)
    sg.add_argument("--out", default=None, help="folder to write (default results/kp_sweep, refused while it "
                    "holds committed results)")
    sg.add_argument("--force", action="store_true", help="write over committed results in the output folder")
    sg.set_defaults(func=_cmd_sweep_gains)


def add_reachability(sub) -> None:
    """``reachability``."""
    rc = sub.add_parser("reachability", help="workspace reachability and envelope screening (paper tab:reachability)")
    rc.add_argument("--points", type=int, default=80)
    rc.add_argument("--screening", type=int, nargs="*", default=[20, 200], help="envelope screening sizes")
    rc.add_argument("--seed", type=int, default=0)
    rc.add_argument("--policy", default=None)
    rc.add_argument("--out", default=None, help="folder to write (default results/reachability, refused while "
                    "it holds committed results)")
    rc.add_argument("--force", action="store_true", help="write over committed results in the output folder")
    rc.set_defaults(func=_cmd_reachability)
