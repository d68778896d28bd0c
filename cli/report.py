"""``g1reach report`` (a trial or a campaign) and ``g1reach campaign`` (the hardware protocol against a
running service): :mod:`analysis`, imported inside each command."""

from __future__ import annotations

import argparse
import sys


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


def add_report(sub) -> None:
    """``report``."""
    rp = sub.add_parser("report", help="trial report (fig:hw_trajectory) or campaign report (tab:hw_results, HTML)")
    rp.add_argument("trial", nargs="?", default=None, help="one trial archive (.mcap)")
    rp.add_argument("--campaign", default=None, help="directory of archives, campaign directory or GET /trials JSON")
    rp.add_argument("--archives", default=None, help="campaign: directory of <trial id>.mcap for JSON records")
    rp.add_argument("--reference", default=None, help="campaign: reference energy distribution (JSON)")
    rp.add_argument("--out", required=True, help="output directory")
    rp.set_defaults(func=_cmd_report)


def add_campaign(sub) -> None:
    """``campaign``."""
    cp = sub.add_parser("campaign", help="run the paper's hardware protocol against a service, then report it")
    cp.add_argument("--url", required=True, help="service base URL, e.g. http://127.0.0.1:8000")
    cp.add_argument("--batches", type=int, default=3, help="batches (paper: 3)")
    cp.add_argument("--targets", type=int, default=10, help="targets per batch (paper: 10)")
    cp.add_argument("--seed", type=int, default=0)
    cp.add_argument("--token", default=None, help="the service's bearer token")
    cp.add_argument("--controller", choices=["policy", "minjerk", "optimal", "min_energy"], default=None, help="default: the service's")
    cp.add_argument("--reference", default=None, help="reference energy distribution (JSON) for the report")
    cp.add_argument("--out", required=True, help="campaign directory (resumed when it exists)")
    cp.set_defaults(func=_cmd_campaign)
