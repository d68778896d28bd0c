"""``g1reach``: the command line of the product, at the top of the import graph.

One module per command group (:mod:`cli.check`, :mod:`cli.evaluation`, :mod:`cli.train`,
:mod:`cli.serve`, :mod:`cli.power`, :mod:`cli.sim`, :mod:`cli.archive` (with ``sync``), :mod:`cli.report`);
each imports its heavy dependencies (the service, ``training``, ``analysis``, torch) inside
the command, so ``g1reach --help`` and the service's commands never load the training
companion.
"""

from __future__ import annotations

import argparse
import sys

from cli import archive, check, evaluation, power, report, serve, sim, train
from cli.common import EXTRA_OF_MODULE


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="g1reach", description="Energy-aware reaching for the Unitree G1 left arm")
    sub = p.add_subparsers(dest="command", required=True)
    check.add_check(sub)
    check.add_model(sub)
    evaluation.add_eval(sub)
    evaluation.add_oracle(sub)
    train.add_train(sub)
    train.add_curves(sub)
    train.add_export(sub)
    serve.add_serve(sub)
    evaluation.add_robustness(sub)
    evaluation.add_sweep_gains(sub)
    evaluation.add_reachability(sub)
    power.add_power(sub)
    sim.add_sim(sub)
    archive.add_archive(sub)
    archive.add_sync(sub)
    report.add_report(sub)
    report.add_campaign(sub)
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
