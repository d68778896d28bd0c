"""``g1reach power identify`` and ``power synth``: the power model (eq:power) from measured trials."""

from __future__ import annotations

import argparse
from pathlib import Path

from cli.report import add_fleet_options

# Trial loaders for `g1reach power identify`: format -> "module:function" taking a path and
# returning list[power.trial_data.TrialData]; add a loader here (e.g. MCAP archives).
POWER_TRIAL_LOADERS = {"npz": "power.trial_data:load_npz_trials", "mcap": "analysis.power_data:load_mcap_trials"}


#: Default trial format of a folder source (an s3:// source is always MCAP archives).
DEFAULT_TRIAL_FORMAT = "npz"


def robots_json_path(out: Path) -> Path:
    """Where a fleet identification writes its per-robot fits: beside ``out``, ``<stem>.robots.json``."""
    return out.with_name(out.stem + ".robots.json")


def _print_robot_fits(per_robot: dict) -> None:
    """Per-robot parameters and their spread across robots, one row per parameter."""
    robots = list(per_robot["robots"])
    fitted = [r for r in robots if "parameters" in per_robot["robots"][r]]
    for r in robots:
        fit = per_robot["robots"][r]
        if "error" in fit:
            print(f"  robot {r}: {fit['n_trials']} trials, not identified ({fit['error']})")
        else:
            hold = "" if fit["holdout_r2"] is None else f", hold-out R^2 = {fit['holdout_r2']:.4f}"
            print(f"  robot {r}: {fit['n_trials']} trials, {fit['n_windows']} windows, R^2 = {fit['r2']:.4f}, "
                  f"RMSE = {fit['rmse_w']:.3f} W{hold}")
    if not fitted:
        return
    print(f"  {'param':8s} " + " ".join(f"{r[:12]:>12s}" for r in fitted)
          + f" {'mean':>10s} {'std':>9s} {'min':>9s} {'max':>9s}")
    for name, st in per_robot["spread"].items():
        vals = [per_robot["robots"][r]["parameters"].get(name) for r in fitted]
        print(f"  {name:8s} " + " ".join(f"{'-' if v is None else f'{v:.4f}':>12s}" for v in vals)
              + f" {st['mean']:10.4f} {st['std']:9.4f} {st['min']:9.4f} {st['max']:9.4f}")


def _fleet_trials(args: argparse.Namespace):
    """(trials, per-robot trials, provenance) of an s3:// source; None on a reported failure."""
    from analysis.errors import FleetError, FleetFilterError
    from analysis.fleet_power import load_fleet_trials
    from cli.report import fleet_failure, fleet_selection
    from telemetry.bucket import BucketError

    try:
        if args.format not in (None, "mcap"):
            raise FleetFilterError("--format", args.format, "an s3:// source holds MCAP archives (--format mcap)")
        ft = load_fleet_trials(args.trials, fleet_selection(args, args.trials), endpoint_url=args.endpoint_url,
                               profile=args.profile, cache_dir=args.cache)
    except (FleetError, BucketError) as exc:
        fleet_failure("power identify", exc)
        return None
    print(f"{ft.provenance['n_selected']} of {ft.provenance['n_indexed']} indexed archives selected from "
          f"{ft.provenance['bucket']}; {sum(len(v) for v in ft.by_robot.values())} with measured power "
          f"({', '.join(f'{r} {len(v)}' for r, v in sorted(ft.by_robot.items()))})")
    return ft


def _cmd_power_identify(args: argparse.Namespace) -> int:
    import importlib

    from arm import load_arm_model
    from power.identify import identify
    from power.regressor import parse_pairs
    from telemetry.bucket import is_bucket_url

    out = Path(args.out)
    fleet = None
    if is_bucket_url(args.trials):
        if (out.exists() or robots_json_path(out).exists()) and not args.force:
            raise FileExistsError(f"{out} or {robots_json_path(out)} exists (use --force to overwrite)")
        fleet = _fleet_trials(args)
        if fleet is None:
            return 2
        trials = fleet.all_trials
    else:
        from analysis.errors import FleetError
        from cli.report import fleet_failure, fleet_selection

        try:
            fleet_selection(args, args.trials)
        except FleetError as exc:
            return fleet_failure("power identify", exc)
        module, func = POWER_TRIAL_LOADERS[args.format or DEFAULT_TRIAL_FORMAT].split(":")
        trials = getattr(importlib.import_module(module), func)(Path(args.trials))
    if out.exists() and not args.force:
        raise FileExistsError(f"{out} exists (use --force to overwrite)")
    arm = load_arm_model()
    fit_kw = dict(pairs=parse_pairs(args.pairs), nonneg=args.nonneg, holdout_fraction=args.holdout, seed=args.seed,
                  ridge=args.ridge, fix_a=args.fix_a)
    r = identify(trials, arm.tau0_nm(), **fit_kw)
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
    source = f"g1reach power identify {args.trials}" + (f" ({fleet_text(args)})" if fleet is not None else "")
    params = r.to_params(arm.joint_names, name=args.name or out.stem, meta={"source": source})
    out.parent.mkdir(parents=True, exist_ok=True)
    if fleet is not None:
        import json

        from analysis.fleet_power import fit_summary, identify_by_robot
        from telemetry.archive import dumps_json

        per_robot = identify_by_robot(fleet.by_robot, arm.tau0_nm(), **fit_kw)
        print(f"per robot ({per_robot['n_robots_identified']} of {len(per_robot['robots'])} identified; spread: "
              "population std over the robots):")
        _print_robot_fits(per_robot)
        doc = {"format": "g1reach.fleet-power/1", "fleet": fleet.provenance, "all_robots": fit_summary(r),
               "without_power": [list(x) for x in fleet.without_power], **per_robot}
        robots_json_path(out).write_text(json.dumps(json.loads(dumps_json(doc)), indent=2))
        print(f"wrote {robots_json_path(out)}")
    out.write_text(params.to_toml())
    print(f"wrote {out}")
    return 0


def fleet_text(args: argparse.Namespace) -> str:
    """The filters of a fleet identification in words (for the parameter file's source)."""
    parts = [f"robot={','.join(args.robot)}" if args.robot else "", f"since={args.since}" if args.since else "",
             f"until={args.until}" if args.until else "",
             f"controller={','.join(args.controller)}" if args.controller else ""]
    return " ".join(p for p in parts if p) or "every trial"


def _cmd_power_synth(args: argparse.Namespace) -> int:
    import numpy as np

    from arm import load_arm_model
    from power import load_power_params
    from power.synthetic import synthesize_trials
    from power.trial_data import save_npz_trial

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


def add_power(sub) -> None:
    """``power identify``, ``power synth``."""
    pw = sub.add_parser("power", help="identify the power model (eq:power) from measured trials")
    pwsub = pw.add_subparsers(dest="power_command", required=True)
    pi = pwsub.add_parser("identify", help="fit eq:power to trials; print the fit and write a parameter file")
    pi.add_argument("trials", help="directory of trial files (.npz: power.trial_data.load_npz_trial; mcap: archives), "
                                   "or the fleet archive s3://bucket[/prefix] (MCAP; also fitted per robot)")
    pi.add_argument("--format", choices=sorted(POWER_TRIAL_LOADERS), default=None,
                    help=f"trial input format (default: {DEFAULT_TRIAL_FORMAT}; mcap for an s3:// source)")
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
    add_fleet_options(pi)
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
