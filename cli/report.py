"""``g1reach report`` (a trial or a campaign) and ``g1reach campaign`` (the hardware protocol against a
running service): :mod:`analysis`, imported inside each command."""

from __future__ import annotations

import argparse
import sys


def add_fleet_options(parser: argparse.ArgumentParser) -> None:
    """The options of a bucket source (``s3://bucket[/prefix]``): filters, endpoint, cache."""
    g = parser.add_argument_group("fleet archive (an s3://bucket[/prefix] source)")
    g.add_argument("--robot", action="append", default=[], metavar="ROBOT_ID", help="only this robot (repeatable)")
    g.add_argument("--since", default=None, metavar="DATE", help="trials started on or after (ISO date, UTC; or date-time)")
    g.add_argument("--until", default=None, metavar="DATE", help="trials started on or before (ISO date, UTC: the whole day)")
    g.add_argument("--controller", action="append", default=[], metavar="NAME",
                   help="only trials of this controller (repeatable)")
    g.add_argument("--endpoint-url", default=None, help="S3 endpoint of a non-AWS store (default: AWS_ENDPOINT_URL, "
                                                       "boto3's config)")
    g.add_argument("--profile", default=None, help="boto3 profile (default: AWS_PROFILE, boto3's chain)")
    g.add_argument("--cache", default=None, metavar="DIR", help="keep downloaded archives here (default: a temporary "
                                                                "folder)")


def fleet_selection(args: argparse.Namespace, source: str):
    """The :class:`analysis.fleet.FleetSelection` of ``args``; refused (FleetFilterError) for a
    folder source given fleet options."""
    from analysis.errors import FleetFilterError
    from analysis.fleet import FleetSelection
    from telemetry.bucket import is_bucket_url

    if not is_bucket_url(source):
        for name in ("robot", "since", "until", "controller", "endpoint_url", "profile", "cache"):
            if getattr(args, name):
                raise FleetFilterError(f"--{name.replace('_', '-')}", getattr(args, name),
                                       f"only with an s3://bucket[/prefix] source, not {source}")
        return None
    return FleetSelection(tuple(args.robot), args.since, args.until, tuple(args.controller))


def fleet_failure(command: str, exc: Exception) -> int:
    """A fleet source's failure (bad URL, filter, robot, empty selection, store) as one line on
    stderr and exit status 2 (no traceback; messages hold no credential)."""
    print(f"g1reach {command}: error: {exc}", file=sys.stderr)
    return 2


def print_robot_table(robots: dict) -> None:
    """The robot comparison of a fleet report as a text table (energy per reach [J])."""
    p = f"p{robots['percentile']}"

    def f(v) -> str:
        return "-" if v is None else f"{v:.2f}"

    print(f"{'robot':20s} {'n':>4s}  {'net mean':>9s} {'median':>8s} {p:>8s}   {'abs mean':>9s} {'median':>8s} "
          f"{p:>8s}  [J]")
    for name, r in [*robots["robots"].items(), ("all robots", robots["all"])]:
        n, a = r["energy_net_j"], r["energy_absolute_j"]
        print(f"{name:20s} {r['n_reaches']:4d}  {f(n['mean']):>9s} {f(n['median']):>8s} {f(n[p]):>8s}   "
              f"{f(a['mean']):>9s} {f(a['median']):>8s} {f(a[p]):>8s}")
    sp = robots["spread_of_robot_means"]
    print(f"spread of the {robots['n_robots']} robots' means: net std {f(sp['energy_net_j']['std'])} J "
          f"[{f(sp['energy_net_j']['min'])}, {f(sp['energy_net_j']['max'])}], absolute std "
          f"{f(sp['energy_absolute_j']['std'])} J [{f(sp['energy_absolute_j']['min'])}, "
          f"{f(sp['energy_absolute_j']['max'])}]")


def _cmd_report(args: argparse.Namespace) -> int:
    from analysis.errors import FleetError
    from analysis.report import campaign_report, trial_report
    from telemetry.bucket import BucketError

    if bool(args.trial) == bool(args.campaign):
        raise ValueError("give either TRIAL.mcap or --campaign DIR_OR_TRIALS_JSON")
    try:
        selection = fleet_selection(args, args.campaign or args.trial)
    except FleetError as exc:
        return fleet_failure("report", exc)
    if args.trial:
        r = trial_report(args.trial, args.out)
        print(f"wrote {r.trajectory_png}, {r.energy_png} and {r.summary_json}")
        return 0
    if selection is not None:
        from analysis.fleet import fleet_report

        try:
            c = fleet_report(args.campaign, args.out, selection, endpoint_url=args.endpoint_url,
                             profile=args.profile, cache_dir=args.cache, reference=args.reference).report
        except (FleetError, BucketError) as exc:
            return fleet_failure("report", exc)
        print(f"{c.data['fleet']['n_selected']} of {c.data['fleet']['n_indexed']} indexed archives selected from "
              f"{c.data['fleet']['bucket']} ({selection})")
        print_robot_table(c.data["robots"])
    else:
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
    rp.add_argument("--campaign", default=None, help="directory of archives, campaign directory, GET /trials JSON, or "
                                                     "the fleet archive s3://bucket[/prefix] (robots compared)")
    rp.add_argument("--archives", default=None, help="campaign: directory of <trial id>.mcap for JSON records")
    rp.add_argument("--reference", default=None, help="campaign: reference energy distribution (JSON)")
    rp.add_argument("--out", required=True, help="output directory")
    add_fleet_options(rp)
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
