"""A witness of process pauses for the real-time end-to-end tests.

This CI machine is a 2-core VM whose vCPUs are paused by the host for up to ~50 ms a few
times a minute (``benchmarks/bench_host_jitter.py``); such a pause stops every process,
so a test that measures a 30 ms watchdog over real time cannot tell a correct trip
delayed by a pause from a late trip. The witness is a thread that wakes every
:data:`WITNESS_PERIOD_S` and records each gap longer than :data:`PAUSE_MIN_S`; a test
repeats an attempt whose measurement window overlaps a recorded pause, and asserts its
bound on every other attempt. The witness does not look at what the test measures.
"""

from __future__ import annotations

import os
import sys
import threading
import time

#: Wake-up period of the witness thread [s].
WITNESS_PERIOD_S = 0.001
#: A gap between two wake-ups longer than this is a pause [s] (a wake-up normally comes
#: 0.1 ms late here; 2 ms is far beyond timer and GIL latency).
PAUSE_MIN_S = 0.002
#: GIL switch interval while a witness runs [s] (the service's own value, see
#: ``service.trials``): no Python thread holds the GIL long enough to fake a pause.
SWITCH_INTERVAL_S = 0.0005


class PauseWitness:
    """Records pauses of this process as ``(start_s, end_s)`` on ``time.monotonic()``."""

    def __init__(self, pause_min_s: float = PAUSE_MIN_S) -> None:
        self.pause_min_s = pause_min_s
        self._lock = threading.Lock()
        self._pauses: list[tuple[float, float]] = []
        self._stop = threading.Event()
        self._switch_interval_s = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self._thread = threading.Thread(target=self._run, name="pause-witness", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            time.sleep(WITNESS_PERIOD_S)
            now = time.monotonic()
            if now - last > self.pause_min_s:
                with self._lock:
                    self._pauses.append((last, now))
            last = now

    def paused_between(self, t_start_s: float, t_end_s: float, min_s: float | None = None) -> list[tuple[float, float]]:
        """Pauses of at least ``min_s`` (default: the witness's threshold) overlapping
        ``[t_start_s, t_end_s]`` [s]. Waits until ``t_end_s`` has passed by a few witness
        periods (a pause is recorded when it ends)."""
        min_s = self.pause_min_s if min_s is None else min_s
        time.sleep(max(0.0, t_end_s + 5 * WITNESS_PERIOD_S - time.monotonic()))
        with self._lock:
            return [(a, b) for a, b in self._pauses if a < t_end_s and b > t_start_s and b - a >= min_s]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        sys.setswitchinterval(self._switch_interval_s)

    def __enter__(self) -> "PauseWitness":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: Scheduling priority of the real-time processes in the tests [nice], as deployed
#: (``deploy/g1reach.service``: ``Nice=-5``): the emulator and the service compete with
#: the test process (and anything else on this 2-core machine) for the CPUs.
DEPLOY_NICE = -5


def raise_priority() -> None:
    """``preexec_fn`` of the emulator and service processes: the deployed priority, when
    this user may raise it (root or CAP_SYS_NICE), else unchanged."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, DEPLOY_NICE)
    except (PermissionError, OSError):
        pass


def child_pids(pid: int) -> list[int]:
    """Pids of the direct children of ``pid`` (from /proc)."""
    from pathlib import Path

    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # exited meanwhile
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def wait_until(predicate, timeout_s: float = 5.0, poll_s: float = 0.005) -> bool:
    """Poll ``predicate()`` every ``poll_s`` [s] until it holds (True) or ``timeout_s`` [s]
    has passed (False): the tests' wait for a state another thread produces."""
    t_end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > t_end:
            return False
        time.sleep(poll_s)
    return True
