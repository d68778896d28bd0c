"""Per-trial telemetry of the reach service: MCAP archive and live rerun, off the control loop.

The control loop hands one :class:`policy_runtime.loop.TickRecord` per tick to
:meth:`TelemetryHub.sink`, which only does ``queue.put_nowait`` (a full queue drops the
record and counts it; the 100 Hz loop never blocks). One background thread drains the
queue in batches, writes the trial's MCAP archive (:mod:`telemetry.archive`) and feeds
rerun with ``send_columns`` batches (:class:`RerunSink`, optional).

Trial life cycle, all queued in order with the ticks::

    hub.begin_trial(TrialMeta(...))   # opens runs/archives/<trial_id>.mcap
    loop = ControlLoop(..., sink=hub.sink)
    outcome = loop.run_trial(...)
    hub.end_trial(outcome.to_dict())  # writes /result and closes the file
    hub.close()                       # flushes and joins the thread

Safety events are taken from ``result["safety_events"]`` at :meth:`end_trial` (each a
``SafetyTrip.to_dict()`` plus ``tick``) and may also be sent as they happen with
:meth:`TelemetryHub.event`.

Caveat: the telemetry thread shares the GIL with the control loop. Its work per tick,
measured on a shared 2-core machine, is ~0.3 ms for the archive (JSON, protobuf, one FK
for the link frames) and ~0.5 ms with rerun, small against the 10 ms period; but a loop
thread may wait up to one interpreter switch interval (5 ms) for the GIL while a batch
is being written.
"""

from __future__ import annotations

import collections
import dataclasses
import queue
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from policy_runtime.tick_record import TickRecord
from telemetry.archive import (
    ARCHIVE_CHUNK_SIZE_BYTES,
    ARCHIVE_COMPRESSION,
    ARCHIVE_FLUSH_PERIOD_S,
    ArchiveError,
    TrialArchive,
    TrialMeta,
    dumps_json,
)
from telemetry.errors import (
    RerunPortTaken,
    TelemetryBackpressureError,
    TelemetryClosedError,
    TelemetryCloseTimeout,
    TelemetryError,
    TelemetryWriteError,
    TrialSequenceError,
)
from telemetry.sink import TelemetrySink
from telemetry.rerun_sink import (
    RERUN_BATCH_PERIOD_S,
    RERUN_GRPC_HOST,
    RERUN_GRPC_PORT,
    RERUN_SERVER_MEMORY_LIMIT,
    ArmGeometry,
    RerunSink,
    refuse_rerun,
)

if TYPE_CHECKING:
    from arm import ArmModel
    from power import PowerModel

#: Queue capacity [items]: 1024 ticks = 10.24 s of a 100 Hz trial (paper sec:mdp, dt 0.01 s)
#: of backlog before records are dropped.
TELEMETRY_QUEUE_SIZE = 1024
#: Most items the thread takes from the queue per batch [items] (1 s at 100 Hz).
TELEMETRY_BATCH_MAX = 100
#: How long the thread waits for an item before it flushes what it holds [s].
TELEMETRY_IDLE_S = 0.05
#: How long begin_trial / end_trial / close may wait for queue space [s] (they are not
#: called from the control loop's tick).
TELEMETRY_CONTROL_TIMEOUT_S = 2.0
#: Most recent telemetry errors kept for inspection [errors].
TELEMETRY_ERRORS_KEPT = 16
# -------------------------------------------------------------------------- items
@dataclass(frozen=True)
class _Begin:
    meta: TrialMeta


@dataclass(frozen=True)
class _End:
    result: dict


@dataclass(frozen=True)
class _Event:
    t_s: float | None
    level: str
    message: str


@dataclass(frozen=True)
class _Health:
    t_s: float
    sample: dict


@dataclass(frozen=True)
class _Barrier:
    done: threading.Event


_CLOSE = object()


@dataclass(frozen=True)
class TelemetryStats:
    """Counters of a :class:`TelemetryHub`.

    Attributes:
        queued_records: tick records accepted by :meth:`TelemetryHub.sink`.
        dropped_records: tick records dropped because the queue was full (or the hub closed).
        orphan_records: records that arrived with no trial open (not written).
        written_messages: MCAP messages written, all trials.
        trials_started, trials_finished: trials begun / ended with a result.
        rerun_rows: tick rows sent to rerun.
        write_errors: archive or rerun failures (details in :attr:`TelemetryHub.errors`).
        pending_items: items in the queue now.
    """

    queued_records: int
    dropped_records: int
    orphan_records: int
    written_messages: int
    trials_started: int
    trials_finished: int
    rerun_rows: int
    write_errors: int
    pending_items: int


# -------------------------------------------------------------------------- hub
class TelemetryHub(TelemetrySink):
    """Bounded queue + one background thread writing MCAP archives and feeding rerun.

    Args:
        arm: arm model for the link frames (``/tf``, rerun arm geometry); None: the
            embedded model (:func:`arm.load_arm_model`). Pass the model the loop uses.
        link_frames: write ``/tf`` link frames and the rerun arm (one FK per tick on the
            telemetry thread); False: EE pose only.
        rerun: a :class:`RerunSink`; True: a serving one on ``rerun_grpc_host:rerun_grpc_port``
            (:attr:`rerun_url` is its connect string; when that address is taken, no rerun,
            logged ``rerun_port_taken`` and said in :attr:`rerun_refused`); None/False: no
            rerun (the default).
        rerun_grpc_host: address of the rerun server when ``rerun`` is True (the service's host).
        rerun_grpc_port: port of the rerun server when ``rerun`` is True [TCP port].
        rerun_memory_limit: the live server's buffer when ``rerun`` is True (rerun syntax).
        queue_size: queue capacity [items] (:data:`TELEMETRY_QUEUE_SIZE`).
        flush_period_s: archive flush period [s] (:data:`telemetry.archive.ARCHIVE_FLUSH_PERIOD_S`).
        chunk_size_bytes: archive chunk bound [bytes].
        compression: archive chunk compression (``zstd`` | ``lz4`` | ``none``).
        fsync: fsync the archive at every flush.
        rerun_batch_period_s: rerun batch period [s].
        control_timeout_s: how long begin/end/close wait for queue space [s].
    """

    def __init__(self, arm: "ArmModel | None" = None, *, power: "PowerModel | None" = None, link_frames: bool = True,
                 rerun: RerunSink | bool | None = None, rerun_grpc_port: int = RERUN_GRPC_PORT,
                 rerun_memory_limit: str = RERUN_SERVER_MEMORY_LIMIT, rerun_grpc_host: str = RERUN_GRPC_HOST,
                 queue_size: int = TELEMETRY_QUEUE_SIZE, flush_period_s: float = ARCHIVE_FLUSH_PERIOD_S,
                 chunk_size_bytes: int = ARCHIVE_CHUNK_SIZE_BYTES, compression: str = ARCHIVE_COMPRESSION,
                 fsync: bool = False, rerun_batch_period_s: float = RERUN_BATCH_PERIOD_S,
                 control_timeout_s: float = TELEMETRY_CONTROL_TIMEOUT_S) -> None:
        if queue_size < 1:
            raise ValueError(f"queue_size {queue_size} must be >= 1")
        if link_frames:
            if arm is None:
                from arm import load_arm_model

                arm = load_arm_model()
            self._arm: "ArmModel | None" = arm.copy()  # own pin.Data: used on the thread only
        else:
            self._arm = None
        self._geom = ArmGeometry.from_arm(self._arm) if self._arm is not None else None
        self._power = power  # eq:power of each row's torque and speed (the loop leaves it to telemetry)
        self._energy_j = 0.0  # the open trial's energy integrated from its rows [J]
        self.rerun_refused: dict | None = None  # why a requested rerun server is not there
        if rerun is True:
            try:
                rerun = RerunSink(serve=True, grpc_host=rerun_grpc_host, grpc_port=rerun_grpc_port,
                                  server_memory_limit=rerun_memory_limit)
            except RerunPortTaken as exc:
                rerun = None
                self.rerun_refused = refuse_rerun(exc)
        self._rerun: RerunSink | None = rerun or None
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._archive_kw = dict(chunk_size_bytes=chunk_size_bytes, flush_period_s=flush_period_s,
                                compression=compression, fsync=fsync)
        self._rerun_period_s = rerun_batch_period_s
        self._control_timeout_s = control_timeout_s
        self._drop_lock = threading.Lock()
        self._closed = False
        # counters (each written by one thread only, except dropped under _drop_lock)
        self._queued = 0
        self._dropped = 0
        self._orphans = 0
        self._written_done = 0
        self._started = 0
        self._finished = 0
        self._errors_total = 0
        self.errors: collections.deque = collections.deque(maxlen=TELEMETRY_ERRORS_KEPT)
        # thread state
        self._archive: TrialArchive | None = None
        self._meta: TrialMeta | None = None
        self._rerun_open = False
        self._rr_buf: list = []
        self._rr_poses: list = []
        self._rr_last = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="telemetry", daemon=True)
        self._thread.start()

    # ----------------------------------------------------------- producers
    def sink(self, record: "TickRecord | np.record") -> bool:
        """Queue one tick without blocking; a full queue drops it (counted). Returns True if
        queued. ``record``: a :data:`policy_runtime.tick_record.TICK_DTYPE` row (copied
        here: the control loop reuses it) or a :class:`TickRecord`."""
        if not self._closed:
            try:
                self._q.put_nowait(record if isinstance(record, TickRecord) else record.copy())
                self._queued += 1
                return True
            except queue.Full:
                pass
        with self._drop_lock:
            self._dropped += 1
        return False

    def _put_control(self, item: Any, operation: str) -> None:
        if self._closed:
            raise TelemetryClosedError(operation)
        try:
            self._q.put(item, timeout=self._control_timeout_s)
        except queue.Full as exc:
            raise TelemetryBackpressureError(operation, self._q.maxsize, self._control_timeout_s) from exc

    def begin_trial(self, meta: TrialMeta | Mapping[str, Any]) -> None:
        """Queue the start of a trial: the thread opens ``meta.archive_path`` (and a rerun recording).

        ``meta`` may be a dict (see :meth:`TrialMeta.from_mapping`); it is validated here,
        in the caller's thread (raises :class:`telemetry.archive.TrialMetaError`).
        """
        if not isinstance(meta, TrialMeta):
            meta = TrialMeta.from_mapping(meta)
        self._put_control(_Begin(meta), "begin_trial")

    def end_trial(self, result: Mapping[str, Any]) -> None:
        """Queue the end of the trial: safety events and ``/result`` are written and the file closed."""
        self._put_control(_End(dict(result)), "end_trial")

    def event(self, message: str, level: str = "warning", t_s: float | None = None) -> bool:
        """Queue a text event (``/events``, rerun TextLog) without blocking; True if queued.

        Args:
            message: the text.
            level: debug | info | warning | error | fatal.
            t_s: trial time [s]; None: the time of the last tick written.
        """
        if self._closed:
            return False
        try:
            self._q.put_nowait(_Event(t_s, level, message))
            return True
        except queue.Full:
            with self._drop_lock:
                self._dropped += 1
            return False

    def health(self, t_s: float, sample: dict) -> bool:
        """Queue a health sample (``/health``: temperatures, motor errors, robot type, waist,
        IMU, battery; see ``TrialArchive.write_health``) without blocking; True if queued."""
        if self._closed:
            return False
        try:
            self._q.put_nowait(_Health(t_s, sample))
            return True
        except queue.Full:
            with self._drop_lock:
                self._dropped += 1
            return False

    def barrier(self) -> threading.Event:
        """Queue a barrier without waiting: the event is set once everything queued before
        it is processed (e.g. the trial's archive closed). For a thread that must not block."""
        done = threading.Event()
        self._put_control(_Barrier(done), "barrier")
        return done

    def wait_idle(self, timeout_s: float = 5.0) -> bool:
        """Block until everything queued so far is processed; False on timeout."""
        return self.barrier().wait(timeout_s)

    def close(self, timeout_s: float = 10.0) -> TelemetryStats:
        """Process everything queued, close an open trial (without result), stop the thread."""
        if not self._closed:
            self._put_control(_CLOSE, "close")
            self._closed = True
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise TelemetryCloseTimeout(timeout_s, self._q.qsize())
        return self.stats

    def __enter__(self) -> "TelemetryHub":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------ counters
    @property
    def dropped_records(self) -> int:
        return self._dropped

    dropped = dropped_records  # the trial manager's NullTelemetry name

    @property
    def written_messages(self) -> int:
        a = self._archive
        return self._written_done + (a.messages_written if a is not None else 0)

    @property
    def rerun_url(self) -> str | None:
        """The rerun gRPC connect string, when a serving :class:`RerunSink` is attached."""
        return self._rerun.url if self._rerun is not None else None

    @property
    def stats(self) -> TelemetryStats:
        return TelemetryStats(self._queued, self._dropped, self._orphans, self.written_messages, self._started,
                              self._finished, self._rerun.rows_sent if self._rerun is not None else 0,
                              self._errors_total, self._q.qsize())

    # -------------------------------------------------------------- thread
    def _error(self, err: TelemetryError) -> None:
        self._errors_total += 1
        self.errors.append(err)

    def _run(self) -> None:
        q = self._q
        while True:
            try:
                items = [q.get(timeout=TELEMETRY_IDLE_S)]
            except queue.Empty:
                self._flush_all(rerun_now=True)
                continue
            try:
                while len(items) < TELEMETRY_BATCH_MAX:
                    items.append(q.get_nowait())
            except queue.Empty:
                pass
            for item in items:
                if item is _CLOSE:
                    self._shutdown()
                    return
                self._handle(item)
            self._flush_all(rerun_now=False)

    def _handle(self, item: Any) -> None:
        if isinstance(item, _Begin):
            self._begin(item.meta)
        elif isinstance(item, _End):
            self._end(item.result)
        elif isinstance(item, _Event):
            self._event(item)
        elif isinstance(item, _Health):
            if self._archive is not None:
                try:
                    self._archive.write_health(item.t_s, item.sample)
                except (OSError, ArchiveError, ValueError, TypeError) as exc:
                    self._archive_failed("write_health", exc)
        elif isinstance(item, _Barrier):
            self._flush_all(rerun_now=True)
            item.done.set()
        else:
            self._tick(item if isinstance(item, TickRecord) else self._from_row(item))

    def _from_row(self, row) -> TickRecord:
        """A loop row as a record; with a power model, its eq:power terms [W] and the trial's
        energy through it [J] (integrated here, at the trial's dt)."""
        rec = TickRecord.from_row(row)
        if self._power is None:
            return rec
        t = self._power.terms(rec.tau_nm[None], rec.dq_rad_s[None])
        p_w = float(t.total_w[0])
        dt = self._meta.dt_s if self._meta is not None else 0.0
        self._energy_j += p_w * dt
        return dataclasses.replace(rec, power_terms_w={n: float(v[0]) for n, v in t.by_term_w().items()},
                                   power_w=p_w, energy_j=self._energy_j)

    def _link_quats(self, q_rad: np.ndarray) -> dict | None:
        """body -> (p [m], quat (x, y, z, w)) in the pelvis frame (``ArmModel.link_poses_xyzw``)."""
        if self._arm is None:
            return None
        return self._arm.link_poses_xyzw(q_rad)

    def _begin(self, meta: TrialMeta) -> None:
        if self._meta is not None:
            self._error(TrialSequenceError(f"begin_trial {meta.trial_id}", self._meta.trial_id))
            self._close_trial(None, "superseded by trial " + meta.trial_id)
        self._meta = meta
        self._archive = None
        self._energy_j = 0.0
        self._started += 1
        if meta.archive_path is not None:
            try:
                self._archive = TrialArchive(meta, **self._archive_kw)
            except (OSError, ArchiveError, ValueError, TypeError) as exc:
                self._error(TelemetryWriteError("archive", meta.trial_id, "open", exc))
        if self._rerun is not None:
            try:
                self._rerun.begin_trial(meta, self._geom)
                self._rerun_open = True
            except Exception as exc:  # rerun raises bare Rust exceptions; rerun is optional
                self._rerun_open = False
                self._error(TelemetryWriteError("rerun", meta.trial_id, "begin_trial", exc))
        self._rr_last = time.monotonic()

    def _tick(self, rec: "TickRecord") -> None:
        if self._archive is None and not self._rerun_open:
            self._orphans += 1
            return
        poses = self._link_quats(rec.q_rad)
        if self._archive is not None:
            try:
                self._archive.write_tick(rec, poses)
            except (OSError, ArchiveError, ValueError, TypeError) as exc:
                self._archive_failed("write_tick", exc)
        if self._rerun_open:
            self._rr_buf.append(rec)
            self._rr_poses.append(poses)

    def _event(self, ev: _Event) -> None:
        t = ev.t_s if ev.t_s is not None else (self._archive.last_t_s if self._archive is not None else 0.0)
        if self._archive is not None:
            try:
                self._archive.write_event(t, ev.level, ev.message)
            except (OSError, ArchiveError, ValueError, TypeError) as exc:
                self._archive_failed("write_event", exc)
        if self._rerun_open:
            self._send_rerun()
            self._rerun_call("log_event", t, ev.level, ev.message)

    def _end(self, result: dict) -> None:
        if self._meta is None:
            self._error(TrialSequenceError("end_trial", None))
            return
        dt = self._meta.dt_s
        for e in result.get("safety_events", None) or []:
            e = dict(e)
            t = float(e.get("tick", 0)) * dt
            level = "warning" if e.get("reason") in ("cancelled", "stopped") else "error"
            self._event(_Event(t, level, f"{e.get('reason', 'event')}: {dumps_json(e)}"))
        measured = result.get("measured_energy") or {}
        if self._archive is not None and measured.get("samples_t_v_a_soc"):
            try:
                self._archive.write_battery(measured["samples_t_v_a_soc"])
            except (OSError, ArchiveError, ValueError, TypeError) as exc:
                self._archive_failed("write_battery", exc)
        self._close_trial(result, None)

    def _close_trial(self, result: dict | None, note: str | None) -> None:
        meta, a = self._meta, self._archive
        status = (f"trial {meta.trial_id} ended: {result.get('status')} ({result.get('reason')})"
                  if result is not None else f"trial {meta.trial_id} closed without result: {note}")
        if a is not None:
            self._archive = None
            try:
                a.write_event(a.last_t_s, "info" if result is not None else "warning", status, name="g1reach.trial")
                a.close(result)
            except (OSError, ArchiveError, ValueError, TypeError) as exc:
                self._error(TelemetryWriteError("archive", meta.trial_id, "close", exc))
                a.abandon()
            self._written_done += a.messages_written
        if result is not None:
            self._finished += 1
        if self._rerun_open:
            self._send_rerun()
            self._rerun_call("log_event", a.last_t_s if a is not None else 0.0,
                             "info" if result is not None else "warning", status)
            self._rerun_call("end_trial")
        self._archive, self._meta, self._rerun_open = None, None, False
        self._rr_buf, self._rr_poses = [], []

    def _archive_failed(self, operation: str, exc: BaseException) -> None:
        a, self._archive = self._archive, None
        self._error(TelemetryWriteError("archive", self._meta.trial_id if self._meta else None, operation, exc))
        if a is not None:
            self._written_done += a.messages_written
            a.abandon()

    def _rerun_call(self, name: str, *args: Any) -> None:
        try:
            getattr(self._rerun, name)(*args)
        except Exception as exc:  # rerun raises bare Rust exceptions; rerun is optional
            self._rerun_open = False
            self._rr_buf, self._rr_poses = [], []
            self._error(TelemetryWriteError("rerun", self._meta.trial_id if self._meta else None, name, exc))

    def _send_rerun(self) -> None:
        if self._rr_buf and self._rerun_open:
            buf, poses = self._rr_buf, self._rr_poses
            self._rr_buf, self._rr_poses = [], []
            self._rerun_call("log_ticks", buf, poses)
        self._rr_last = time.monotonic()

    def _flush_all(self, rerun_now: bool) -> None:
        if self._archive is not None:
            try:
                self._archive.maybe_flush()
            except (OSError, ArchiveError, ValueError) as exc:
                self._archive_failed("flush", exc)
        if self._rr_buf and (rerun_now or time.monotonic() - self._rr_last >= self._rerun_period_s):
            self._send_rerun()

    def _shutdown(self) -> None:
        if self._meta is not None:
            self._close_trial(None, "telemetry closed before end_trial")
        if self._rerun is not None:
            try:
                self._rerun.close()
            except Exception as exc:  # rerun raises bare Rust exceptions
                self._error(TelemetryWriteError("rerun", None, "close", exc))
