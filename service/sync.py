"""The service's background uploader of the fleet archive (issue 28, ``sync_enabled``).

:mod:`telemetry.sync`'s passes run in a process of their own (spawned, niced by
:data:`UPLOADER_NICE`), never on the control thread and never holding the service's GIL:
hashing, boto3's request signing and XML parsing are Python work that a thread of the
control process would interleave with the ticks. The process reads the archive folder and
writes only the sync state (``runs/archives/.g1reach-sync.json``) and the bucket; it tells
the service after each pass over a pipe, and the service's recorder thread then runs
retention (:meth:`service.trial_records.TrialRecords._retain`), which deletes only
archives that the state holds as verified.

A dead uploader process is logged (``sync_process_died``) and started again after
``sync_interval_s``; the files wait meanwhile. Credentials reach the process only through
its inherited environment / profile (boto3's chain), never through these settings.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import threading
from typing import Any, Callable

from telemetry.sync import SYNC_STATE_FILE, SyncConfig

log = logging.getLogger("g1reach.sync")

#: Niceness increment of the uploader process [-] (nice(2): 0 normal .. 19 lowest), where
#: SCHED_IDLE is not available: 10 is what background work such as logrotate and
#: unattended-upgrades usually runs at.
UPLOADER_NICE = 10
#: Longest wait for the uploader process to stop at shutdown [s] before it is terminated
#: (a pass checks the stop between files; a file mid-upload is simply uploaded again).
SYNC_JOIN_S = 5.0
#: How often the supervisor thread looks at the pipe and the process [s].
SUPERVISE_POLL_S = 0.5


def sync_config(settings) -> SyncConfig:
    """The :class:`telemetry.sync.SyncConfig` of the service's settings."""
    archives = settings.runs_dir / "archives"
    return SyncConfig(bucket_url=settings.sync_bucket_url, robot_id=settings.robot_id, archive_dir=archives,
                      state_path=archives / SYNC_STATE_FILE, endpoint_url=settings.sync_endpoint_url,
                      region=settings.sync_region, profile=settings.sync_profile,
                      interval_s=settings.sync_interval_s, backoff_max_s=settings.sync_backoff_max_s,
                      multipart_threshold_bytes=settings.sync_multipart_threshold_bytes,
                      multipart_chunk_bytes=settings.sync_multipart_chunk_bytes)


def lower_priority() -> str:
    """Put this process (and the threads it starts after: boto3's transfer threads) in
    Linux's SCHED_IDLE class: it runs only when no other task wants the CPU, and a waking
    control or telemetry thread preempts it at once. A nice value is only a smaller share:
    measured on this 2-core VM with the uploader at nice 10 (and the test store beside it),
    the tick lateness p99 rose from 0.32 to 1.99 ms while it caught up
    (``results/fleet/sync_upload_2026-12-21_bounded_state.json``). Falls back to nice
    :data:`UPLOADER_NICE` where SCHED_IDLE is refused or missing. Returns the class used."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return "SCHED_IDLE"
    except (AttributeError, OSError):
        pass
    try:
        os.nice(UPLOADER_NICE)
        return f"nice {UPLOADER_NICE}"
    except OSError:  # not permitted: normal priority, said once
        log.warning("sync_nice_refused", extra={"nice": UPLOADER_NICE})
        return "normal"


def uploader_main(config: SyncConfig, stop, conn, log_level: str = "INFO") -> None:
    """The uploader process: SCHED_IDLE (else niced), JSON logs on stderr, passes until ``stop``; each pass's
    report goes to ``conn``."""
    from service.logs import configure_logging
    from telemetry.sync import run_forever

    listener = configure_logging(log_level)
    lower_priority()
    try:
        run_forever(config, stop, on_pass=lambda report: conn.send(report.to_dict()))
    finally:
        listener.stop()


class SyncSupervisor:
    """Starts, watches and stops the uploader process; ``on_pass(report)`` (a dict, on the
    supervisor's thread) after each pass. :attr:`counters`: passes, uploaded, present,
    failed, offline passes, restarts; :attr:`last_report`: the latest pass."""

    def __init__(self, config: SyncConfig, on_pass: Callable[[dict], Any] | None = None,
                 log_level: str = "INFO") -> None:
        self.config = config
        self.on_pass = on_pass
        self.log_level = log_level
        self.counters = {"passes": 0, "uploaded": 0, "present": 0, "deleted": 0, "failed": 0, "offline_passes": 0,
                         "restarts": 0}
        self.last_report: dict | None = None
        self._ctx = mp.get_context("spawn")
        self._stop = threading.Event()
        self._proc_stop = self._ctx.Event()
        self._proc = None
        self._conn = None
        self._thread: threading.Thread | None = None

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def start(self) -> None:
        if self._thread is not None:
            return
        self._spawn()
        self._thread = threading.Thread(target=self._watch, name="g1reach-sync-supervisor", daemon=True)
        self._thread.start()
        log.info("sync_started", extra={"bucket_url": self.config.bucket_url, "robot_id": self.config.robot_id,
                                        "endpoint_url": self.config.endpoint_url, "pid": self._proc.pid})

    def _spawn(self) -> None:
        parent, child = self._ctx.Pipe(duplex=False)
        self._conn = parent
        self._proc = self._ctx.Process(target=uploader_main, args=(self.config, self._proc_stop, child,
                                                                   self.log_level),
                                       name="g1reach-sync", daemon=True)
        self._proc.start()
        child.close()

    def _receive(self, report: dict) -> None:
        self.last_report = report
        c = self.counters
        c["passes"] += 1
        c["uploaded"] += len(report.get("uploaded") or ())
        c["present"] += len(report.get("present") or ())
        c["deleted"] += len(report.get("deleted") or ())
        c["failed"] += len(report.get("failed") or {})
        c["offline_passes"] += report.get("offline") is not None
        if self.on_pass is not None:
            try:
                self.on_pass(report)
            except Exception as exc:  # the supervisor goes on
                log.error("sync_on_pass_failed", extra={"error": repr(exc)})

    def _watch(self) -> None:
        while not self._stop.is_set():
            try:
                if self._conn.poll(SUPERVISE_POLL_S):
                    self._receive(self._conn.recv())
                    continue
            except (EOFError, OSError):  # the process closed its end: it died (or is dying)
                self._stop.wait(SUPERVISE_POLL_S)
            if self._stop.is_set() or self._proc.is_alive():
                continue
            log.error("sync_process_died", extra={"exitcode": self._proc.exitcode,
                                                  "restart_in_s": self.config.interval_s})
            if self._stop.wait(self.config.interval_s):
                return
            self.counters["restarts"] += 1
            self._spawn()

    def close(self) -> None:
        """Stop the uploader (between two files; a file mid-upload is uploaded again next time)."""
        self._stop.set()
        self._proc_stop.set()
        if self._proc is not None:
            self._proc.join(SYNC_JOIN_S)
            if self._proc.is_alive():
                log.warning("sync_process_terminated", extra={"waited_s": SYNC_JOIN_S})
                self._proc.terminate()
                self._proc.join(SYNC_JOIN_S)
        if self._thread is not None:
            self._thread.join(SYNC_JOIN_S)


def build_sync(settings) -> SyncSupervisor | None:
    """The uploader the settings ask for (not started), or None (``sync_enabled`` false)."""
    return SyncSupervisor(sync_config(settings)) if settings.sync_enabled else None
