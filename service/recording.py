"""Record keeping off the control thread: the recorder thread, per-trial events for SSE,
the lateness histogram and the telemetry that records nothing."""

from __future__ import annotations

import logging
import queue
import threading

import numpy as np

from telemetry.sink import TelemetrySink

log = logging.getLogger("g1reach.trials")


class NullTelemetry(TelemetrySink):
    """Telemetry that records nothing (``telemetry = false``); the :class:`TelemetrySink` protocol."""

    dropped = 0

    def begin_trial(self, meta) -> None: ...

    def sink(self, record) -> None: ...

    def end_trial(self, result: dict) -> None: ...

    def close(self) -> None: ...


class TrialEvents:
    """Per-trial progress events for SSE: an append-only list and a condition."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._events: dict[str, list[dict]] = {}

    def publish(self, trial_id: str, event: dict) -> None:
        with self._cond:
            self._events.setdefault(trial_id, []).append(event)
            self._cond.notify_all()

    def since(self, trial_id: str, index: int) -> list[dict]:
        with self._cond:
            return list(self._events.get(trial_id, [])[index:])

    def wait_end(self, trial_id: str, timeout_s: float) -> bool:
        """Block until the trial's ``end`` event is published or ``timeout_s`` passes."""
        with self._cond:
            return self._cond.wait_for(
                lambda: any(e.get("event") == "end" for e in self._events.get(trial_id, ())), timeout_s)

    def forget(self, keep: int = 64) -> None:
        with self._cond:
            for k in list(self._events)[:-keep]:
                del self._events[k]


class LatenessHistogram:
    """Cumulative histogram of trial ticks' lateness [s] (fixed buckets, since start-up).

    Bucket edges [s]: 0.5, 1, 2, 5, 10, 20, 30 (the stale-state limit), 50, 100 ms.
    """

    edges_s = np.array([0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.1])

    def __init__(self) -> None:
        self.counts = np.zeros(len(self.edges_s) + 1, dtype=np.int64)
        self.count = 0
        self.sum_s = 0.0

    def add(self, lateness_s: np.ndarray) -> None:
        x = np.asarray(lateness_s, float)
        if x.size:
            self.counts += np.bincount(np.searchsorted(self.edges_s, x, side="left"), minlength=len(self.counts))
            self.count += int(x.size)
            self.sum_s += float(x.sum())

    def cumulative(self) -> np.ndarray:
        return np.cumsum(self.counts)[:-1]


class Recorder:
    """Record keeping off the control thread: SQLite writes, archive-close waits and events
    run here, in posting order, so nothing the worker records can delay a tick.

    ``post(fn)`` never blocks (an unbounded queue of small closures, a few per trial);
    a failing closure is counted in :attr:`errors` and logged, the thread goes on.
    """

    def __init__(self) -> None:
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.errors = 0
        self.last_error: str | None = None
        self._thread = threading.Thread(target=self._run, name="g1reach-records", daemon=True)
        self._thread.start()

    def post(self, fn) -> None:
        self._q.put(fn)

    def _run(self) -> None:
        while True:
            fn = self._q.get()
            if fn is None:
                return
            try:
                fn()
            except Exception as exc:  # a record that failed must not stop the others
                self.errors += 1
                self.last_error = repr(exc)
                log.error("record_failed", extra={"error": repr(exc)})

    def flush(self, timeout_s: float = 30.0) -> bool:
        """Wait until everything posted so far has run; False on timeout."""
        done = threading.Event()
        self.post(done.set)
        return done.wait(timeout_s)

    def close(self, timeout_s: float = 30.0) -> None:
        self.post(None)
        self._thread.join(timeout_s)
