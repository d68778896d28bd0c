"""``g1reach power identify`` and ``power synth``: the power model (eq:power) from measured trials."""

from __future__ import annotations

import argparse
from pathlib import Path

# Trial loaders for `g1reach power identify`: format -> "module:function" taking a path and
# returning list[power.trial_data.TrialData]; add a loader here (e.g. MCAP archives).
POWER_TRIAL_LOADERS = {"npz": "power.trial_data:load_npz_trials", "mcap": "analysis.power_data:load_mcap_trials"}


def _cmd_power_identify(args: argparse.Namespace) -> int:
    import importlib

    from arm import load_arm_model
    from power.identify import identify
    from power.regressor import parse_pairs

    module, func = POWER_TRIAL_LOADERS[args.format].split(":")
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
    pi.add_argument("trials", help="directory of trial files (.npz: power.trial_data.load_npz_trial; mcap: archives)")
    pi.add_argument("--format", choices=sorted(POWER_TRIAL_LOADERS), default="npz", help="trial input format")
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
