"""``g1reach check`` (the start-up self-checks with their margins) and ``g1reach model path``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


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


def add_check(sub) -> None:
    """``check``."""
    ck = sub.add_parser("check", help="run the start-up self-checks (arm kinematics, each shipped actor) and print their margins")
    ck.add_argument("--policy", action="append", default=[], help="an actor .pt/.npz to check (repeatable; default: the shipped ones)")
    ck.add_argument("--no-torch", action="store_true", help="skip the checks against the .pt even where torch is installed")
    ck.add_argument("--json", default=None, help="also write the results and the machine's facts here")
    ck.set_defaults(func=_cmd_check)


def add_model(sub) -> None:
    """``model path``."""
    model = sub.add_parser("model", help="the embedded arm model")
    msub = model.add_subparsers(dest="model_command", required=True)
    msub.add_parser("path", help="print the absolute path of the embedded MJCF file").set_defaults(func=_cmd_model_path)
