"""Two controllers' energy to settled on the same episodes, condition by condition (issue 26).

Reads two ``g1reach robustness`` output folders (the same seed, episodes and options, one
controller each) and compares, per condition both hold, the episodes where *both* settled:

- the mean absolute energy to settled of each, ``net + baseline_w x time to settled``
  (:func:`power.metrics.energy_metric_arrays`; ``baseline_w`` the shipped power model's,
  3.30 W), and the ratio of the means A / B (issue 26's acceptance compares them so);
- the same for the net energy, and the split at the first entry: the energy to the first
  entry and from it to settled (net), and the times [s].

An ablation plant that takes one cost away from both (``training.robustness.PLANT_ABLATIONS``)
shows what that cost does to the ratio: a cost both pay alike moves a ratio below 1 toward 1.
With ``--service`` it splits the service benchmark's reaches at the end of the planned motion
(:class:`ServiceSplit`).

    .venv/bin/python -m analysis.controller_ratio results/energy_service/attribution_n240_min_energy \\
        results/energy_service/attribution_n240_minjerk [--out FILE.json]
    .venv/bin/python -m analysis.controller_ratio --service results/energy_service/nominal_n200_v6.json
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from power.metrics import energy_metric_arrays

#: Control period of the robustness campaigns [s] (``policy_runtime.loop``: 100 Hz).
DT_S = 0.01


class RatioInputError(ValueError):
    """Two campaigns that cannot be compared: what differs, and the two values."""

    def __init__(self, what: str, a, b) -> None:
        super().__init__(f"the campaigns differ in {what}: {a!r} vs {b!r}")
        self.what, self.a, self.b = what, a, b


@dataclass(frozen=True)
class ConditionRatio:
    """One condition, the episodes both controllers settled (units in the names)."""

    condition: str
    n_both_settled: int
    n_a: int
    n_b: int
    settled_pct_a: float
    settled_pct_b: float
    absolute_a_j: float
    absolute_b_j: float
    ratio_absolute: float
    net_a_j: float
    net_b_j: float
    ratio_net: float
    entry_net_a_j: float
    entry_net_b_j: float
    entry_to_settled_net_a_j: float
    entry_to_settled_net_b_j: float
    entry_a_s: float
    entry_b_s: float
    settled_a_s: float
    settled_b_s: float


def _key(doc: dict) -> tuple:
    return (doc["episodes"], doc["seed"], doc["hold_ticks"], doc["collisions"], doc["admission"],
            doc.get("pre_hold_ticks", 0))


def compare_condition(doc_a: dict, doc_b: dict, baseline_w: float, dt_s: float = DT_S) -> ConditionRatio:
    """Compare one condition's two documents (``<out>/conditions/<name>.json``)."""
    if doc_a["condition"] != doc_b["condition"]:
        raise RatioInputError("condition", doc_a["condition"], doc_b["condition"])
    if _key(doc_a) != _key(doc_b):
        raise RatioInputError("campaign (episodes, seed, hold, collisions, admission, pre-hold)",
                              _key(doc_a), _key(doc_b))
    rows_b = {r["episode"]: r for r in doc_b["rows"]}
    both = [(r, rows_b[r["episode"]]) for r in doc_a["rows"]
            if r["settled"] and r["episode"] in rows_b and rows_b[r["episode"]]["settled"]]
    if not both:
        raise RatioInputError(f"settled episodes of {doc_a['condition']!r} (none in common)",
                              len(doc_a["rows"]), len(doc_b["rows"]))

    def side(i: int) -> dict:
        rows = [p[i] for p in both]
        net = np.array([r["settle_energy_j"] for r in rows], float)
        t_s = np.array([r["settle_ticks"] for r in rows], float) * dt_s
        entry = np.array([r["entry_energy_j"] for r in rows], float)
        absolute, _ = energy_metric_arrays(net, t_s, baseline_w)
        return {"abs": float(np.mean(absolute)), "net": float(net.mean()), "entry": float(entry.mean()),
                "after": float((net - entry).mean()), "entry_s": float(np.mean([r["entry_ticks"] for r in rows]) * dt_s),
                "settled_s": float(t_s.mean())}

    a, b = side(0), side(1)

    def pct(doc: dict) -> float:
        return 100.0 * sum(1 for r in doc["rows"] if r["settled"]) / max(1, len(doc["rows"]))

    return ConditionRatio(doc_a["condition"], len(both), len(doc_a["rows"]), len(doc_b["rows"]), pct(doc_a), pct(doc_b),
                          a["abs"], b["abs"], a["abs"] / b["abs"], a["net"], b["net"], a["net"] / b["net"],
                          a["entry"], b["entry"], a["after"], b["after"], a["entry_s"], b["entry_s"],
                          a["settled_s"], b["settled_s"])


def compare_campaigns(dir_a: Path, dir_b: Path, baseline_w: float) -> list[ConditionRatio]:
    """Every condition both folders hold, in folder A's order of names (sorted)."""
    names_a = {p.stem for p in (Path(dir_a) / "conditions").glob("*.json")}
    names_b = {p.stem for p in (Path(dir_b) / "conditions").glob("*.json")}
    common = sorted(names_a & names_b)
    if not common:
        raise RatioInputError("conditions (none in common)", sorted(names_a), sorted(names_b))
    out = []
    for name in common:
        docs = [json.loads((Path(d) / "conditions" / f"{name}.json").read_text()) for d in (dir_a, dir_b)]
        out.append(compare_condition(docs[0], docs[1], baseline_w))
    return out


@dataclass(frozen=True)
class ServiceSplit:
    """The service benchmark's reaches (``benchmarks/bench_energy_service.py``) where both
    settled, split at the end of the planned motion: the motion as planned (the default's plan,
    min-jerk's admission prediction: the model's absolute energy of the path) and the rest to
    settled (measured less planned), means [J] and the time from the motion's end to settled [s]."""

    n_both_settled: int
    default_settled_j: float
    minjerk_settled_j: float
    default_motion_j: float
    minjerk_motion_j: float
    default_after_motion_j: float
    minjerk_after_motion_j: float
    default_after_motion_s: float
    minjerk_after_motion_s: float
    ratio_settled: float
    ratio_motion: float


def service_split(doc: dict) -> ServiceSplit:
    """:class:`ServiceSplit` of a service benchmark's summary document (its ``rows``)."""
    a, b, pa, pb, ta, tb = ([] for _ in range(6))
    for r in doc["rows"]:
        A, B = r.get("default") or {}, r.get("minjerk") or {}
        if not (r.get("admitted") and A.get("status") == "succeeded" and B.get("status") == "succeeded"):
            continue
        pred = (r["admission"].get("predicted_minjerk") or {}).get("energy") or {}
        if (r.get("plan") or {}).get("energy_j") is None or pred.get("absolute_j") is None:
            continue
        a.append(A["energy_abs_j"]), b.append(B["energy_abs_j"])
        pa.append(r["plan"]["energy_j"]), pb.append(pred["absolute_j"])
        ta.append(A["settled_s"] - A["duration"]["planned_motion_s"])
        tb.append(B["settled_s"] - B["duration"]["planned_motion_s"])
    if not a:
        raise RatioInputError("service reaches both settled with a plan and a prediction (none)", 0, len(doc["rows"]))
    m = {k: float(np.mean(v)) for k, v in (("a", a), ("b", b), ("pa", pa), ("pb", pb), ("ta", ta), ("tb", tb))}
    return ServiceSplit(len(a), m["a"], m["b"], m["pa"], m["pb"], m["a"] - m["pa"], m["b"] - m["pb"], m["ta"], m["tb"],
                        m["a"] / m["b"], m["pa"] / m["pb"])


def markdown_table(rows: list[ConditionRatio], label_a: str, label_b: str) -> str:
    head = (f"| condition | both settled | {label_a} abs J | {label_b} abs J | ratio abs | ratio net | "
            f"{label_a} entry / after J | {label_b} entry / after J | settled s ({label_a} / {label_b}) |\n"
            "|---|---|---|---|---|---|---|---|---|\n")
    return head + "".join(
        f"| {r.condition} | {r.n_both_settled} | {r.absolute_a_j:.2f} | {r.absolute_b_j:.2f} | {r.ratio_absolute:.3f} | "
        f"{r.ratio_net:.3f} | {r.entry_net_a_j:.2f} / {r.entry_to_settled_net_a_j:.2f} | "
        f"{r.entry_net_b_j:.2f} / {r.entry_to_settled_net_b_j:.2f} | {r.settled_a_s:.2f} / {r.settled_b_s:.2f} |\n"
        for r in rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="robustness folder of controller A (the numerator); with --service, "
                                         "the service benchmark's summary JSON")
    ap.add_argument("b", type=Path, nargs="?", default=None, help="robustness folder of controller B")
    ap.add_argument("--service", action="store_true", help="split a service benchmark's reaches at the motion's end")
    ap.add_argument("--out", type=Path, default=None, help="JSON to write (refused if it exists, unless --force)")
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)
    if args.out is not None and args.out.exists() and not args.force:
        print(f"{args.out} exists (committed results are not overwritten; --force)", file=sys.stderr)
        return 2
    if args.service:
        try:
            split = service_split(json.loads(args.a.read_text()))
        except (RatioInputError, FileNotFoundError, KeyError) as e:
            print(f"cannot split: {e}", file=sys.stderr)
            return 2
        print(json.dumps(asdict(split), indent=1))
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps({"service": str(args.a), **asdict(split)}, indent=1))
        return 0
    if args.b is None:
        ap.error("two robustness folders are needed (or --service FILE)")
    from arm import load_arm_model
    from policy_runtime.energy import build_power_model

    baseline_w = build_power_model(load_arm_model()).baseline_w
    try:
        rows = compare_campaigns(args.a, args.b, baseline_w)
    except (RatioInputError, FileNotFoundError, KeyError) as e:
        print(f"cannot compare: {e}", file=sys.stderr)
        return 2
    ctrl = [json.loads(next((Path(d) / "conditions").glob("*.json")).read_text())["controller"] for d in (args.a, args.b)]
    print(markdown_table(rows, ctrl[0], ctrl[1]), end="")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"a": str(args.a), "b": str(args.b), "controllers": ctrl, "baseline_w": baseline_w,
                                        "dt_s": DT_S, "conditions": [asdict(r) for r in rows]}, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
