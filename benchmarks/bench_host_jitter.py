"""Scheduling pauses of this host, the budget the 30 ms stale-state watchdog works in.

A thread that wakes every 1 ms (sleeping, or spinning on the clock) records the gap
between consecutive wake-ups; gaps far above 1 ms are times the process was not run.
On a robot PC every gap must stay well below the watchdog's 30 ms
(``safety.guards.STALE_STATE_MAX_AGE_S``): each gap over it aborts a trial with
``stale_state``. The modes run side by side in one run:

- ``sleep``: ``time.sleep(1 ms)``, as the control loop and the emulator wait;
- ``spin``: busy-waiting on ``time.monotonic()`` (no sleep: tells host pauses of the
  vCPU from timer wake-up latency);
- ``sleep+fifo``: ``sleep`` under ``SCHED_FIFO`` priority 50 (``chrt -f 50``), when the
  process may use it (root or ``CAP_SYS_NICE``), as the RUNBOOK suggests on the robot PC.

Usage: ``python benchmarks/bench_host_jitter.py [seconds per mode]`` (default 10 s).
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

#: Wake-up period of the probe [s].
PERIOD_S = 0.001
#: Gap thresholds reported [ms]; 30 ms is the stale-state watchdog's limit.
THRESHOLDS_MS = (5, 10, 20, 30, 40)
#: SCHED_FIFO priority of the ``sleep+fifo`` mode [-] (1..99).
FIFO_PRIORITY = 50


def measure_gaps_s(duration_s: float, spin: bool) -> np.ndarray:
    """Gaps between consecutive wake-ups over ``duration_s`` [s]."""
    gaps = []
    last = time.monotonic()
    end = last + duration_s
    while last < end:
        if spin:
            t_wake = last + PERIOD_S
            while time.monotonic() < t_wake:
                pass
        else:
            time.sleep(PERIOD_S)
        now = time.monotonic()
        gaps.append(now - last)
        last = now
    return np.asarray(gaps)


def _row(name: str, gaps_s: np.ndarray, duration_s: float) -> str:
    g_ms = gaps_s * 1e3
    per_min = {th: (g_ms > th).sum() * 60.0 / duration_s for th in THRESHOLDS_MS}
    counts = "  ".join(f">{th} ms: {per_min[th]:6.1f}/min" for th in THRESHOLDS_MS)
    return (f"host_jitter[{name:10s}] gap p50 = {np.median(g_ms):.3f} ms  p99.9 = {np.percentile(g_ms, 99.9):6.2f} ms"
            f"  max = {g_ms.max():6.2f} ms  {counts}")


def main() -> None:
    duration_s = float(sys.argv[1]) if len(sys.argv) > 1 else 10.0
    print(f"{os.cpu_count()} CPUs; {duration_s:.0f} s per mode; load average {os.getloadavg()[0]:.2f}")
    for name, spin in (("sleep", False), ("spin", True)):
        print(_row(name, measure_gaps_s(duration_s, spin), duration_s), flush=True)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
    except (PermissionError, OSError, AttributeError) as exc:
        print(f"host_jitter[sleep+fifo] not measured: SCHED_FIFO refused ({exc})")
        return
    try:
        print(_row("sleep+fifo", measure_gaps_s(duration_s, False), duration_s), flush=True)
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


if __name__ == "__main__":
    main()
