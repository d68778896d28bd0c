"""The telemetry hand-off in the control process: in-process hub vs telemetry process (issue 14).

Three variants, one after the other in one run, each configured like the service
(link frames, the power model, a serving rerun on a free port unless ``--no-rerun``):

- ``none``: no telemetry (the busy thread's own jitter on this machine; its "sink" is a
  Python call that does nothing: the floor of the sink column);
- ``hub``: :class:`telemetry.hub.TelemetryHub` (``queue.put_nowait`` of a row copy; a
  thread of this process encodes, runs FK, writes MCAP and rerun);
- ``process``: :class:`telemetry.process.TelemetryProcess` (the row's bytes into a
  shared-memory ring; the child process does the rest).

A "control" thread wakes every ``1 / --busy-hz`` s (1 kHz), runs a fixed GIL-holding
workload (:data:`WORK_S` of pure Python, calibrated at start) and records its wake-up
lateness and the workload's duration; every ``--busy-hz / --row-hz`` wake-ups (100 Hz)
it fills a reused :class:`policy_runtime.tick_record.TickRow` (as the loop does; not
timed) and times ``sink(row.record)``. The workload's duration grows when another thread
of the process holds the GIL (the in-process hub's encoder); that is what the telemetry
process removes. Output: per variant sink cost p50/p99/max [us], lateness and workload
p50/p99/max [ms]; then the ratios hub / process.

    .venv/bin/python benchmarks/bench_telemetry.py [--rows 5000] [--row-hz 100] [--busy-hz 1000]
        [--no-rerun] [--variants none,hub,process] [--json PATH]

At the defaults a variant takes ``rows / row_hz`` = 50 s.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

#: GIL-holding work per busy-thread wake-up [s] (chosen: 0.3 ms, the order of the Python
#: part of the service's tick; 30 % of a 1 kHz period).
WORK_S = 3e-4
#: Distinct synthetic ticks cycled through [rows] (5 s at 100 Hz; values only matter to
#: the encoders' work, which is the same for every tick).
N_DISTINCT_ROWS = 500
#: GIL switch interval, as the service sets it (``service.trials.GIL_SWITCH_INTERVAL_S``) [s].
GIL_SWITCH_INTERVAL_S = 0.0005
#: Wait for the telemetry to finish after the last row [s].
IDLE_TIMEOUT_S = 120.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _calibrate(work_s: float) -> int:
    """Iterations of the workload loop that take ``work_s`` here (median of 20 tries)."""
    n = 1000
    while True:
        t = [_work(n) for _ in range(5)]
        if np.median(t) > 1e-3:
            break
        n *= 2
    per_iter = np.median([_work(n) for _ in range(20)]) / n
    return max(1, int(work_s / per_iter))


def _work(n: int) -> float:
    t0 = time.perf_counter()
    acc = 0
    for i in range(n):
        acc += i * i
    return time.perf_counter() - t0


def _null_sink(record) -> bool:
    """The ``none`` variant's sink: a Python call that does nothing (the timer's and a cold
    call's own cost in this loop: what the other variants' sink times include)."""
    return True


def _synthetic_rows(arm, n: int) -> np.ndarray:
    from policy_runtime.tick_record import new_rows
    from tests.telemetry_helpers import synthetic_record

    rows = new_rows(n)
    e = 0.0
    for k in range(n):
        r = synthetic_record(arm, k, energy_j=e)
        e = r.energy_j
        rows[k] = r.to_row()[0]
    return rows


def _make(variant: str, arm, power, rerun: bool):
    from telemetry.hub import TelemetryHub
    from telemetry.process import TelemetryProcess

    if variant == "hub":
        return TelemetryHub(arm, power=power, rerun=rerun, rerun_grpc_port=_free_port())
    if variant == "process":
        return TelemetryProcess(arm, power=power, rerun=rerun, rerun_grpc_port=_free_port())
    return None


def run_variant(variant: str, arm, power, rows: np.ndarray, n_rows: int, row_hz: float, busy_hz: float,
                work_iters: int, rerun: bool, out_dir: Path) -> dict:
    from policy_runtime.tick_record import TickRow
    from tests.telemetry_helpers import synthetic_meta

    tel = _make(variant, arm, power, rerun)
    sink = tel.sink if tel is not None else _null_sink
    row = TickRow()
    every = max(1, int(round(busy_hz / row_hz)))
    n_wakes = n_rows * every
    period_s = 1.0 / busy_hz
    late = np.empty(n_wakes)
    work = np.empty(n_wakes)
    sink_s = np.empty(n_rows)
    accepted = 0
    if tel is not None:
        tel.begin_trial(synthetic_meta(f"bench-{variant}", out_dir / f"{variant}.mcap"))
        tel.wait_idle(30.0)

    def control() -> None:
        nonlocal accepted
        t_next = time.perf_counter()
        k = 0
        for j in range(n_wakes):
            t_next += period_s
            delay = t_next - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            t0 = time.perf_counter()
            late[j] = max(0.0, t0 - t_next)
            acc = 0
            for i in range(work_iters):
                acc += i * i
            t1 = time.perf_counter()
            work[j] = t1 - t0
            if j % every == 0:
                row.row[0] = rows[k % len(rows)]  # the tick writes its row (not timed)
                row.tick[...] = k
                row.t_s[...] = k / row_hz
                t2 = time.perf_counter()
                accepted += bool(sink(row.record))
                sink_s[k] = time.perf_counter() - t2
                k += 1
            if t1 - t_next > 10 * period_s:  # far behind (a pause): start the schedule again
                t_next = time.perf_counter()

    th = threading.Thread(target=control, name="control")
    th.start()
    th.join()
    stats = None
    if tel is not None:
        tel.end_trial({"status": "succeeded", "reason": "success"})
        tel.wait_idle(IDLE_TIMEOUT_S)
        stats = tel.close()

    def q(a: np.ndarray, scale: float) -> dict:
        return {"p50": float(np.percentile(a, 50) * scale), "p99": float(np.percentile(a, 99) * scale),
                "max": float(a.max() * scale)}

    return {"variant": variant, "rows": n_rows, "accepted": accepted,
            "dropped": stats.dropped_records if stats else 0,
            "written_messages": stats.written_messages if stats else 0,
            "sink_us": q(sink_s, 1e6), "lateness_ms": q(late, 1e3), "work_ms": q(work, 1e3)}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=5000, help="rows per variant [rows]")
    ap.add_argument("--row-hz", type=float, default=100.0, help="row rate [Hz] (the loop's 100 Hz)")
    ap.add_argument("--busy-hz", type=float, default=1000.0, help="busy thread wake-up rate [Hz]")
    ap.add_argument("--no-rerun", action="store_true", help="telemetry without the rerun server")
    ap.add_argument("--variants", default="none,hub,process")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args(argv)

    from arm import load_arm_model
    from policy_runtime.energy import build_power_model

    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    arm = load_arm_model()
    power = build_power_model(arm)
    rows = _synthetic_rows(arm, N_DISTINCT_ROWS)
    iters = _calibrate(WORK_S)
    results = {}
    with tempfile.TemporaryDirectory(prefix="bench_telemetry_") as tmp:
        for v in args.variants.split(","):
            results[v] = run_variant(v, arm, power, rows, args.rows, args.row_hz, args.busy_hz, iters,
                                     not args.no_rerun, Path(tmp))
    rerun = "off" if args.no_rerun else "on"
    print(f"telemetry hand-off, {args.rows} rows at {args.row_hz:g} Hz, busy thread {args.busy_hz:g} Hz with "
          f"{WORK_S * 1e3:.1f} ms of Python per wake-up, rerun {rerun}")
    print(f"{'variant':<9} {'sink us p50':>11} {'p99':>8} {'max':>8} | {'work ms p50':>11} {'p99':>7} {'max':>7} | "
          f"{'late ms p50':>11} {'p99':>7} {'max':>7} | dropped")
    for v, r in results.items():
        s, w, la = r["sink_us"], r["work_ms"], r["lateness_ms"]
        print(f"{v:<9} {s['p50']:>11.2f} {s['p99']:>8.2f} {s['max']:>8.1f} | {w['p50']:>11.3f} {w['p99']:>7.3f} "
              f"{w['max']:>7.2f} | {la['p50']:>11.3f} {la['p99']:>7.3f} {la['max']:>7.2f} | {r['dropped']}")
    if "hub" in results and "process" in results:
        h, p = results["hub"], results["process"]
        ratios = {"sink_p50": h["sink_us"]["p50"] / p["sink_us"]["p50"],
                  "sink_p99": h["sink_us"]["p99"] / p["sink_us"]["p99"],
                  "work_p99": h["work_ms"]["p99"] / p["work_ms"]["p99"],
                  "lateness_p99": h["lateness_ms"]["p99"] / max(p["lateness_ms"]["p99"], 1e-9)}
        results["ratio_hub_over_process"] = ratios
        print("ratio hub / process: " + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items()))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
