"""Telemetry in its own process: the control process only copies a fixed-size row.

Four modules: this one (the parent: :class:`TelemetryProcess` and its control channel),
:mod:`telemetry.supervisor` (the feeder thread, the child's handles, spawn and restarts),
:mod:`telemetry.ring` (the shared-memory ring and its check words) and
:mod:`telemetry.child` (the child: its settings and the consumer loop).

:class:`TelemetryProcess` has the public API of :class:`telemetry.hub.TelemetryHub`
as the service uses it (``sink``, ``begin_trial``, ``end_trial``, ``event``, ``health``,
``barrier``/``wait_idle``, ``close``, ``stats``, ``dropped``/``dropped_records``,
``written_messages``, ``rerun_url``, ``errors``). A child process (``spawn``) runs an
ordinary :class:`TelemetryHub`: the FK of every link, JSON/protobuf encoding, the MCAP
archive and rerun all run there, under their own GIL, so they cannot slow the tick (the
in-process hub's thread raised the service's tick compute p50 3.38 ms vs 2.75 ms and p99
14 ms vs 5.6 ms without it, issue 14).

Channels::

    control process                               telemetry process
    sink(row) ── shared-memory ring (TICK_DTYPE rows) ──► consumer ─► TelemetryHub
    begin/end/event/health/barrier/close                   (thread: archive, rerun)
        ── feeder thread, pipe; each item stamped ──►
           with the ring's write counter
    supervisor thread ◄── pipe: ready, barrier done, errors, closed; process sentinel

Hot path: :meth:`TelemetryProcess.sink` checks one flag, copies the row's bytes into the
next slot (one ``memoryview`` slice assignment), stores the slot's check word and the
write counter: no pickling, no lock, no system call; the loop's reused row is viewed
once, not converted. Measured (``benchmarks/bench_telemetry.py``, shared 2-core x86 VM,
rows at 100 Hz beside a 1 kHz busy thread): p50 43 us / p99 122 us, of which a do-nothing
call costs 6 / 25 us there (cold caches after each sleep; ~5 us flat out), against 173 /
5542 us for the in-process hub's ``put_nowait`` of a row copy. A full ring drops the row
(counted) and never blocks. It must be called from one thread (the control thread): single
producer, single consumer.

Ring (one ``multiprocessing.shared_memory`` segment, :class:`TickRing`): a header of
64-bit counters, each writer's on its own cache line (write counter: the producer's;
read counter, control items applied and the child's statistics: the consumer's), one
64-bit check word per slot, and ``capacity`` rows of :data:`TICK_DTYPE`. Counters only
increase; row ``k`` lives in slot ``k % capacity``; the producer writes row ``w`` only
when ``w - read < capacity``; the consumer reads rows ``read .. write - 1``.

Memory ordering. The producer stores (1) the row, (2) the slot's check word (low half:
``crc32(row bytes, seed = w mod 2**32)``; high half: the control items posted before the
row, see below; one aligned 8-byte store, single-copy atomic on x86-64 and AArch64),
(3) the write counter ``w + 1``; the consumer
loads the write counter, then the rows and check words, and verifies each check word
before it hands the row on and advances the read counter. Each store is a separate C call
(numpy, memoryview, zlib) on memory the compiler cannot see through, so the compiler
keeps program order; the question is what another core observes:

* x86-64 (TSO): stores become visible in program order and loads are not reordered with
  older loads, so a consumer that sees ``w + 1`` sees row ``w`` whole; the check always
  passes (the tests assert no row ever failed it).
* ARM (AArch64, the robot PC may be one) is weakly ordered: without a barrier the
  counter may become visible before the row's bytes, and the consumer's loads may be
  satisfied out of order; Python exposes no fence, and a lock shared with the child on
  the hot path is what this design avoids. Hence the check word: the consumer recomputes
  the seeded CRC of what it read, so a row that is stale, part-written or from the
  slot's previous lap (seed ``w - capacity``: a CRC with another seed never matches the
  same bytes, CRC being affine in its initial value) fails, and the consumer simply
  reads it again on its next pass (coherence makes the stores visible within
  microseconds); a row still failing after :data:`TORN_TIMEOUT_S` is counted
  (``torn_rows``) and skipped. A mix of old and new bytes passes only with the CRC's
  2**-32 chance. The reverse direction needs no check: the consumer advances the read
  counter only after the comparison that depends on every byte it loaded (a
  control-dependent store, which ARM never makes visible before the loads it depends
  on), and the producer overwrites a slot only after the compare with the read counter
  it loaded (again a control dependency), so a slot is never rewritten while read.

Order of rows and control items (begin before the trial's ticks, end after them): each
item carries its stamp, the write counter when it was posted, and each row the number of
items posted before it (the check word's high half, verified with the CRC as one store).
The child applies an item once it has consumed exactly ``stamp`` rows, and consumes a row
only once it has received every item posted before it: the feeder thread may deliver an
item after rows written later (measured: without this rule the first 100 rows of a trial
reached the child before its begin and were counted as orphans).

Control items (begin/end with their :class:`TrialMeta`/result dict, events, health
samples, barriers, close) are pickled in the caller (a pickling error is the caller's, at
once; a health sample is a snapshot) and appended to a local buffer that a feeder thread
writes to a pipe (:class:`telemetry.supervisor.Feeder`; a stalled child blocks that thread, never the caller).
Items from several threads are stamped and buffered under one lock of this process, so
their order is their stamps' order. At most ``control_queue_size`` items wait: beyond
that events and health samples are dropped (counted) and begin/end/barrier raise
:class:`TelemetryBackpressureError` at once (the control thread never waits).

Crashes: a dead child never stops or slows the control loop. The supervisor thread sees
its sentinel, logs ``telemetry_process_died`` once (``g1reach.telemetry``), and from then
on ``sink`` returns False at once (counted in ``dropped``, which ``/metrics`` exports as
``g1reach_telemetry_dropped_total``); begin/end raise :class:`TelemetryProcessDeadError`
(the trial manager records it in the trial's ``telemetry_errors``). The next
``begin_trial`` restarts the child (at most every ``restart_min_interval_s``): the ring's
unread rows of the dead trial are discarded (counted), the process is spawned by the
supervisor thread (never the control thread: a spawn takes 2-10 ms, measured), and rows
and items posted meanwhile wait in the ring and a local backlog. Shared memory is
unlinked by :meth:`close`, by a finalizer at interpreter exit, by the child when its
parent died (it polls ``getppid``), and, for a SIGKILLed service whose whole process
tree died, by :func:`cleanup_stale_segments` at the next start (segment names carry the
creating pid: ``g1reach_tlm_<pid>_<n>``).
"""

from __future__ import annotations

import collections
import itertools
import logging
import multiprocessing
import os
import pickle
import threading
import time
import weakref
import zlib
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from policy_runtime.tick_record import TickRecord
from telemetry.archive import (
    ARCHIVE_CHUNK_SIZE_BYTES,
    ARCHIVE_COMPRESSION,
    ARCHIVE_FLUSH_PERIOD_S,
    NS_PER_S,
    TrialMeta,
)
from telemetry.child import CHILD_NICE, CONSUMER_BATCH_ROWS, HUB_QUEUE_RESERVE, ChildSettings
from telemetry.errors import (
    RerunPortTaken,
    TelemetryBackpressureError,
    TelemetryClosedError,
    TelemetryCloseTimeout,
    TelemetryError,
    TelemetryPayloadError,
    TelemetryProcessDeadError,
)
from telemetry.hub import (
    TELEMETRY_CONTROL_TIMEOUT_S,
    TELEMETRY_ERRORS_KEPT,
    TELEMETRY_QUEUE_SIZE,
    TelemetryStats,
)
from telemetry.rerun_sink import (
    RERUN_BATCH_PERIOD_S,
    RERUN_GRPC_HOST,
    RERUN_GRPC_PORT,
    RERUN_SERVER_MEMORY_LIMIT,
    check_rerun_port,
    refuse_rerun,
)
from telemetry.sink import TelemetrySink
from telemetry.ring import (CHILD_STATS, H_APPLIED, H_HEARTBEAT_NS, H_READ, H_STATS, H_WRITE, SEED_MASK, TickRing,
                            cleanup_stale_segments)
from telemetry.supervisor import RESTART_MIN_INTERVAL_S, START_TIMEOUT_S, ChildHandle, ChildSupervisor, Resources, row_bytes

if TYPE_CHECKING:
    from arm import ArmModel
    from power import PowerModel

log = logging.getLogger("g1reach.telemetry")

#: Ring capacity [rows]: 1024 ticks = 10.24 s of a 100 Hz trial (paper sec:mdp, dt 0.01 s),
#: the in-process hub's queue (``TELEMETRY_QUEUE_SIZE``); 845 KiB of shared memory.
RING_CAPACITY_ROWS = TELEMETRY_QUEUE_SIZE
#: Control items that may wait for the child [items]: ~100 s of the service's 10 Hz health
#: samples (``service.trials.PROGRESS_EVERY_TICKS``) with the child stalled.
CONTROL_QUEUE_SIZE = 1024


class TelemetryProcess(ChildSupervisor, TelemetrySink):
    """Telemetry in a child process behind a shared-memory ring (see the module docstring).

    Args:
        arm: the loop's arm model: the child loads ``arm.source_path`` (the service's arm
            is ``load_arm_model(settings.model_path)``); or give ``model_path``.
        model_path: arm model file for the child (None with no ``arm``: the embedded one).
        power: the loop's :class:`PowerModel` (pickled to the child) for the eq:power
            terms of each row; or ``power_params_path`` with ``power=True`` (built in the
            child); None/False: the rows' own power fields.
        power_params_path: power-model parameter file (None: the shipped parameters).
        link_frames: ``/tf`` link frames and the rerun arm (FK in the child).
        rerun: serve live rerun on ``rerun_grpc_host:rerun_grpc_port`` (:attr:`rerun_url`);
            when that address is taken, no rerun (logged ``rerun_port_taken``, said in
            :attr:`rerun_refused`).
        rerun_grpc_host: the rerun server's address (the service's host).
        rerun_grpc_port: [TCP port].
        rerun_memory_limit: the live server's buffer (rerun syntax).
        rerun_rrd_dir: also write one ``.rrd`` per trial.
        ring_capacity: ring rows [rows] (:data:`RING_CAPACITY_ROWS`).
        control_queue_size: most control items waiting [items] (:data:`CONTROL_QUEUE_SIZE`).
        flush_period_s, chunk_size_bytes, compression, fsync, rerun_batch_period_s: as
            :class:`TelemetryHub`.
        start_timeout_s: wait for the child's start [s] (:data:`START_TIMEOUT_S`).
        restart: restart a dead child at the next ``begin_trial``.
        restart_min_interval_s: at most one restart per this interval [s].
        nice: niceness added to the child (:data:`CHILD_NICE`).

    Raises :class:`TelemetryStartError` when the child does not start (e.g. the rerun
    port is taken), like :class:`TelemetryHub` raises from its constructor.
    """

    def __init__(self, arm: "ArmModel | None" = None, *, model_path: str | Path | None = None,
                 power: "PowerModel | bool | None" = None, power_params_path: str | Path | None = None,
                 link_frames: bool = True, rerun: bool = False, rerun_grpc_port: int = RERUN_GRPC_PORT,
                 rerun_memory_limit: str = RERUN_SERVER_MEMORY_LIMIT, rerun_rrd_dir: str | Path | None = None,
                 rerun_grpc_host: str = RERUN_GRPC_HOST, ring_capacity: int = RING_CAPACITY_ROWS, control_queue_size: int = CONTROL_QUEUE_SIZE,
                 flush_period_s: float = ARCHIVE_FLUSH_PERIOD_S, chunk_size_bytes: int = ARCHIVE_CHUNK_SIZE_BYTES,
                 compression: str = ARCHIVE_COMPRESSION, fsync: bool = False,
                 rerun_batch_period_s: float = RERUN_BATCH_PERIOD_S, start_timeout_s: float = START_TIMEOUT_S,
                 restart: bool = True, restart_min_interval_s: float = RESTART_MIN_INTERVAL_S,
                 nice: int = CHILD_NICE) -> None:
        if control_queue_size < 1:
            raise ValueError(f"control_queue_size {control_queue_size} must be >= 1")
        if model_path is None and arm is not None:
            model_path = arm.source_path
        self.rerun_refused: dict | None = None  # why a requested rerun server is not there
        if rerun:
            try:  # asked here, so that the service's own log says so (the child's stderr is raw)
                check_rerun_port(rerun_grpc_host, int(rerun_grpc_port))
            except RerunPortTaken as exc:
                rerun = False
                self.rerun_refused = refuse_rerun(exc)
        self._cfg = ChildSettings(
            model_path=str(model_path) if model_path is not None else None, link_frames=link_frames,
            power=None if power is None or isinstance(power, bool) else power,
            power_params_path=str(power_params_path) if power_params_path is not None else None,
            power_from_params=power is True, rerun=bool(rerun), rerun_grpc_port=int(rerun_grpc_port),
            rerun_grpc_host=str(rerun_grpc_host),
            rerun_memory_limit=rerun_memory_limit, rerun_rrd_dir=str(rerun_rrd_dir) if rerun_rrd_dir else None,
            hub=dict(flush_period_s=flush_period_s, chunk_size_bytes=chunk_size_bytes, compression=compression,
                     fsync=fsync, rerun_batch_period_s=rerun_batch_period_s,
                     queue_size=max(TELEMETRY_QUEUE_SIZE, 2 * HUB_QUEUE_RESERVE + CONSUMER_BATCH_ROWS),
                     control_timeout_s=TELEMETRY_CONTROL_TIMEOUT_S),
            nice=int(nice))
        self._ctx = multiprocessing.get_context("spawn")
        self._start_timeout_s = float(start_timeout_s)
        self._restart_enabled = bool(restart)
        self._restart_min_interval_s = float(restart_min_interval_s)
        self._control_size = int(control_queue_size)
        cleanup_stale_segments()
        ring = TickRing.create(ring_capacity)
        self._ring = ring
        self._res = Resources(ring)
        self._finalizer = weakref.finalize(self, Resources.cleanup, self._res)
        # hot-path state (control thread): ring views, counters, the accepting flag
        self._hdr, self._check, self._slots, self._cap = ring.hdr, ring.check, ring.slots, ring.capacity
        self._w = 0  # rows written [rows]; also queued_records
        self._read_seen = 0  # the read counter as last loaded [rows]
        self._src_rec: Any = None  # the last record sunk and its bytes (the loop reuses one row)
        self._src_mv: memoryview | None = None
        self._accepting = False  # sink writes rows (child alive or being restarted, not closed)
        self._dropped = 0  # rows dropped by sink (control thread only) [rows]
        # everything else
        self._post_lock = threading.Lock()  # control items: stamp + put in one step (this process only)
        self._closed = False
        self._alive = False
        self._restarting = False
        self._backlog: list = []  # items posted while a child is being started
        self._posted = 0  # control items put for the current child [items]
        self._dropped_ctl = 0  # events / health samples dropped [items]
        self._lost_rows = 0  # rows in the ring when a child died [rows]
        self._lost_items = 0  # control items a dead child never applied [items]
        self._base = dict.fromkeys(CHILD_STATS, 0)  # counters of dead children
        self._parent_errors = 0
        self.errors: collections.deque = collections.deque(maxlen=TELEMETRY_ERRORS_KEPT)
        self._barriers: dict[int, threading.Event] = {}
        self._barrier_seq = itertools.count()
        self._rerun_url: str | None = None
        self._final_stats: TelemetryStats | None = None
        self._generation = -1
        self.restarts = 0
        self._last_start = 0.0
        self._exitcode: int | None = None
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self._stop_supervisor = False
        self._child: ChildHandle | None = None
        try:
            child = self._spawn()
            self._await_ready(child)
        except BaseException:
            self._res.cleanup()
            self._finalizer.detach()
            os.close(self._wake_r)
            os.close(self._wake_w)
            raise
        self._install(child)
        self._supervisor = threading.Thread(target=self._supervise, name="telemetry-supervisor", daemon=True)
        self._supervisor.start()

    # ----------------------------------------------------------- hot path
    def sink(self, record: "np.record | np.void | TickRecord") -> bool:
        """Copy one tick into the ring without blocking; a full ring, a dead child or a
        closed hub drops it (counted). Returns True if written. ``record``: a
        :data:`TICK_DTYPE` row (copied here: the control loop reuses it) or a TickRecord."""
        if self._accepting:
            try:
                w = self._w
                if w - self._read_seen < self._cap or self._room(w):
                    if record is not self._src_rec:
                        self._src_mv, self._src_rec = row_bytes(record), record
                    i = w % self._cap
                    slot = self._slots[i]
                    slot[:] = self._src_mv
                    self._check[i] = zlib.crc32(slot, w & SEED_MASK) | (self._posted & SEED_MASK) << 32
                    w += 1
                    self._hdr[H_WRITE] = w
                    self._w = w
                    return True
            except (TypeError, IndexError, ValueError):  # close() released the ring under us
                if self._accepting:
                    raise
        self._dropped += 1
        return False

    def _room(self, w: int) -> bool:
        self._read_seen = int(self._hdr[H_READ])
        return w - self._read_seen < self._cap

    # ------------------------------------------------------ control items
    def _post(self, kind: str, payload: Any, operation: str, droppable: bool) -> bool:
        try:
            blob = pickle.dumps((kind, payload), protocol=pickle.HIGHEST_PROTOCOL)
        except (pickle.PicklingError, TypeError, AttributeError) as exc:
            if droppable:
                self._count_ctl_drop()
                return False
            raise TelemetryPayloadError(operation, exc) from exc
        with self._post_lock:
            refusal: TelemetryError | None = None
            if self._closed:
                refusal = TelemetryClosedError(operation)
            elif not (self._alive or self._restarting):
                refusal = TelemetryProcessDeadError(operation, self._exitcode)
            elif self._posted - self._applied() >= self._control_size:
                refusal = TelemetryBackpressureError(operation, self._control_size, 0.0)
            if refusal is not None:
                if droppable:
                    self._dropped_ctl += 1
                    return False
                raise refusal
            item = (self._w, blob)
            child = self._child
            if child is None or not child.ready:
                self._backlog.append(item)
            else:
                child.ctrl.put(item)  # appends to the feeder thread's buffer: never blocks
            self._posted += 1
            return True

    def _count_ctl_drop(self) -> None:
        with self._post_lock:
            self._dropped_ctl += 1

    def _applied(self) -> int:
        hdr = self._hdr
        return int(hdr[H_APPLIED]) if hdr is not None else 0

    def begin_trial(self, meta: TrialMeta | Mapping[str, Any]) -> None:
        """Queue the start of a trial (validated here: raises ``TrialMetaError``); restarts
        a dead child first when allowed (the restart runs on the supervisor thread)."""
        if not isinstance(meta, TrialMeta):
            meta = TrialMeta.from_mapping(meta)
        with self._post_lock:
            if not self._closed and not self._alive and not self._restarting and self._restart_allowed():
                self._begin_restart()
        self._post("begin", meta, "begin_trial", droppable=False)

    def end_trial(self, result: Mapping[str, Any]) -> None:
        """Queue the end of the trial (safety events, ``/result``, the file closed)."""
        self._post("end", dict(result), "end_trial", droppable=False)

    def event(self, message: str, level: str = "warning", t_s: float | None = None) -> bool:
        """Queue a text event without blocking; True if queued (``TelemetryHub.event``)."""
        return self._post("event", (t_s, level, message), "event", droppable=True)

    def health(self, t_s: float, sample: dict) -> bool:
        """Queue a health sample without blocking (pickled here: a snapshot); True if queued."""
        return self._post("health", (float(t_s), sample), "health", droppable=True)

    def barrier(self) -> threading.Event:
        """Queue a barrier: the event is set once the child processed everything posted
        before it (e.g. the trial's archive closed). Never set if the child dies first."""
        bid = next(self._barrier_seq)
        done = threading.Event()
        self._barriers[bid] = done
        try:
            self._post("barrier", bid, "barrier", droppable=False)
        except TelemetryError:
            self._barriers.pop(bid, None)
            raise
        return done

    def wait_idle(self, timeout_s: float = 5.0) -> bool:
        """Block until the child processed everything posted so far; False on timeout or
        when the child is dead."""
        try:
            return self.barrier().wait(timeout_s)
        except (TelemetryProcessDeadError, TelemetryBackpressureError):
            return False

    # ------------------------------------------------------------- close
    def close(self, timeout_s: float = 10.0) -> TelemetryStats:
        """Process everything posted (an open trial is closed without result), stop the
        child (joined within ``timeout_s``, else killed: :class:`TelemetryCloseTimeout`
        after the clean-up), unlink the shared memory. Idempotent; never blocked by a dead child."""
        with self._post_lock:
            if self._final_stats is not None:
                return self._final_stats
            first = not self._closed
            if first and (self._alive or self._restarting):
                item = (self._w, pickle.dumps(("close", None)))
                if self._child is not None and self._child.ready:
                    self._child.ctrl.put(item)
                else:
                    self._backlog.append(item)
                self._posted += 1
            self._closed = True
            self._accepting = False
        timed_out = False
        deadline = time.monotonic() + timeout_s
        while self._restarting and time.monotonic() < deadline:  # a start in progress finishes first
            time.sleep(0.01)
        child = self._child
        if child is not None and not child.exited:
            timed_out = not child.done.wait(max(0.0, deadline - time.monotonic()))
        self._stop_supervisor = True
        self._wake()
        self._supervisor.join(2.0)
        if child is not None and not child.exited:
            self._drain(child)  # the child's last errors, if the supervisor stopped first
        pending = self.stats.pending_items
        self._final_stats = self.stats
        self._base = self._child_stats()  # the last child's counters outlive the segment
        if child is not None:
            self._drop_child_channels(child)
        self._hdr = self._check = None  # type: ignore[assignment]  # (views into the segment)
        self._slots = []
        self._src_rec = self._src_mv = None
        self._res.cleanup()  # kills a child that did not exit, unlinks the segment
        self._finalizer.detach()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        if timed_out:
            raise TelemetryCloseTimeout(timeout_s, pending)
        return self._final_stats

    def __enter__(self) -> "TelemetryProcess":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ----------------------------------------------------------- counters
    @property
    def alive(self) -> bool:
        """The child runs and has started (False while restarting, dead or closed)."""
        return self._alive

    @property
    def child_pid(self) -> int | None:
        child = self._child
        return child.pid if child is not None else None

    @property
    def heartbeat_age_s(self) -> float | None:
        """Time since the child's last pass over the ring [s] (it passes at least every
        :data:`CONSUMER_POLL_S`; a large age with ``alive`` means a hung child); None when closed."""
        hdr = self._hdr
        if hdr is None or int(hdr[H_HEARTBEAT_NS]) == 0:
            return None
        return (time.monotonic_ns() - int(hdr[H_HEARTBEAT_NS])) / NS_PER_S

    @property
    def shm_name(self) -> str:
        return self._ring.name

    @property
    def ring_capacity(self) -> int:
        return self._ring.capacity

    def _child_stats(self) -> dict:
        hdr = self._hdr
        cur = {n: int(hdr[H_STATS + i]) for i, n in enumerate(CHILD_STATS)} if hdr is not None \
            else dict.fromkeys(CHILD_STATS, 0)
        return {n: self._base[n] + cur[n] for n in CHILD_STATS}

    @property
    def dropped_records(self) -> int:
        """Rows and items dropped: ring full, child dead or restarting too soon, hub closed,
        rows lost in a crash, rows whose check word never matched, the child hub's drops."""
        if self._final_stats is not None:
            return self._final_stats.dropped_records
        c = self._child_stats()
        return self._dropped + self._dropped_ctl + self._lost_rows + c["hub_dropped"] + c["torn_rows"]

    dropped = dropped_records  # the trial manager's NullTelemetry name

    @property
    def torn_rows(self) -> int:
        """Rows skipped because their check word never matched (0 on x86; see the module docstring)."""
        return self._child_stats()["torn_rows"]

    @property
    def written_messages(self) -> int:
        if self._final_stats is not None:
            return self._final_stats.written_messages
        return self._child_stats()["written_messages"]

    @property
    def rerun_url(self) -> str | None:
        """The rerun gRPC connect string of the child's server (when ``rerun``)."""
        return self._rerun_url

    @property
    def stats(self) -> TelemetryStats:
        if self._final_stats is not None:
            return self._final_stats
        c = self._child_stats()
        hdr = self._hdr
        unread = self._w - int(hdr[H_READ]) if hdr is not None else 0
        waiting = self._posted - self._applied()  # (the backlog is counted in _posted)
        return TelemetryStats(self._w, self.dropped_records, c["orphan_records"], c["written_messages"],
                              c["trials_started"], c["trials_finished"], c["rerun_rows"],
                              c["write_errors"] + self._parent_errors, max(0, unread) + max(0, waiting))


