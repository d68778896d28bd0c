"""The telemetry process's side: its settings, the consumer loop that feeds an ordinary
:class:`telemetry.hub.TelemetryHub` from the ring and the control pipe, and errors
carried back to the parent (the design: :mod:`telemetry.process`)."""

from __future__ import annotations

import collections
import dataclasses
import logging
import os
import pickle
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from policy_runtime.tick_record import TICK_DTYPE
from telemetry import errors as telemetry_errors
from telemetry.errors import TelemetryError, TelemetryProcessError, TelemetryRemoteCause
from telemetry.rerun_sink import RERUN_GRPC_HOST, RERUN_GRPC_PORT, RERUN_SERVER_MEMORY_LIMIT
from telemetry.ring import H_APPLIED, H_CHILD_PID, H_HEARTBEAT_NS, H_READ, H_STATS, H_WRITE, SEED_MASK, TickRing, row_check

log = logging.getLogger("g1reach.telemetry")

#: Most rows the child copies out of the ring per pass [rows] (1 s at 100 Hz, the
#: in-process hub's batch, ``TELEMETRY_BATCH_MAX``).
CONSUMER_BATCH_ROWS = 100
#: The child's wait for a control item when it has nothing to do [s]: one 10 ms control
#: period, the longest a row waits in the ring before the child looks (the archive's
#: SIGKILL loss bound is 1 s: ``telemetry.archive.ARCHIVE_FLUSH_PERIOD_S`` 0.5 s + this).
CONSUMER_POLL_S = 0.01
#: How long a row may fail its check word before it is counted torn and skipped [s] (a
#: store becomes visible to another core within microseconds; 0.1 s = 10 ticks means
#: the slot was corrupted, not late).
TORN_TIMEOUT_S = 0.1
#: Hub queue entries the child keeps free for control items [items] (it stops copying
#: rows out of the ring while the hub's queue holds more than its size minus this, so a
#: slow hub backs up into the ring, where the producer counts the drops).
HUB_QUEUE_RESERVE = 2 * CONSUMER_BATCH_ROWS
#: Niceness added to the telemetry process (chosen: under CPU contention on the robot PC
#: the control process wins; at +5 the child still gets ~25 % of a contended core, CFS
#: weight 335 vs 1024, where it needs ~5 %: ~0.5 ms of work per 10 ms tick with rerun,
#: the measurement in ``telemetry.hub``'s docstring).
CHILD_NICE = 5

# ---------------------------------------------------------------------- settings
@dataclass(frozen=True)
class ChildSettings:
    """What the child needs to build its :class:`TelemetryHub` (picklable).

    Attributes:
        model_path: arm model for the link frames (None: the embedded model).
        link_frames: write ``/tf`` and the rerun arm.
        power: a :class:`PowerModel` (pickled) for the eq:power terms of each row; None:
            the rows' own power fields (or ``power_params_path``).
        power_params_path: build the power model in the child from this file
            (``policy_runtime.energy.build_power_model``) when ``power`` is None and
            ``power_from_params`` is set.
        power_from_params: see above.
        rerun: serve live rerun on ``rerun_grpc_host:rerun_grpc_port``.
        rerun_grpc_host: the server's address (the service's host).
        rerun_grpc_port: [TCP port].
        rerun_memory_limit: the live server's buffer (rerun syntax).
        rerun_rrd_dir: also write one ``.rrd`` per trial there.
        hub: keyword arguments of :class:`TelemetryHub` (archive flush period, chunk size,
            compression, fsync, rerun batch period, queue size).
        nice: niceness added to the child.
    """

    model_path: str | None = None
    link_frames: bool = True
    power: Any = None
    power_params_path: str | None = None
    power_from_params: bool = False
    rerun: bool = False
    rerun_grpc_port: int = RERUN_GRPC_PORT
    rerun_grpc_host: str = RERUN_GRPC_HOST
    rerun_memory_limit: str = RERUN_SERVER_MEMORY_LIMIT
    rerun_rrd_dir: str | None = None
    hub: dict = dataclasses.field(default_factory=dict)
    nice: int = CHILD_NICE


# ------------------------------------------------------------------ error transfer
def _plain(v: Any) -> Any:
    if v is None or isinstance(v, (str, int, float, bool)):
        return v
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, BaseException):
        return ("__exception__", type(v).__name__, str(v))
    return repr(v)


def encode_error(err: BaseException) -> tuple:
    return type(err).__name__, str(err), {k: _plain(v) for k, v in vars(err).items()}


def decode_error(enc: tuple) -> TelemetryError:
    """A child's error as the same class (:mod:`telemetry.errors`), its text
    and attributes; a nested exception (``cause``) as :class:`TelemetryRemoteCause`."""
    name, message, attrs = enc
    cls = getattr(telemetry_errors, name, None)
    if not (isinstance(cls, type) and issubclass(cls, TelemetryError)):
        cls = TelemetryProcessError
    err = cls.__new__(cls)
    Exception.__init__(err, message)
    for k, v in attrs.items():
        if isinstance(v, tuple) and len(v) == 3 and v[0] == "__exception__":
            v = TelemetryRemoteCause(v[1], v[2])
        setattr(err, k, v)
    return err


# ----------------------------------------------------------------------- child
def _build_hub(cfg: ChildSettings):
    from telemetry.errors import RerunPortTaken
    from telemetry.hub import TelemetryHub
    from telemetry.rerun_sink import RerunSink

    arm = None
    if cfg.link_frames or cfg.power_from_params:
        from arm import load_arm_model

        arm = load_arm_model(cfg.model_path)
    power = cfg.power
    if power is None and cfg.power_from_params:
        from policy_runtime.energy import build_power_model

        power = build_power_model(arm, cfg.power_params_path)
    rerun = None
    if cfg.rerun or cfg.rerun_rrd_dir is not None:
        try:
            rerun = RerunSink(serve=cfg.rerun, grpc_host=cfg.rerun_grpc_host, grpc_port=cfg.rerun_grpc_port,
                              rrd_dir=cfg.rerun_rrd_dir, server_memory_limit=cfg.rerun_memory_limit)
        except RerunPortTaken:  # taken since the parent looked (or by the child before a restart): no live rerun
            rerun = None if cfg.rerun_rrd_dir is None else RerunSink(rrd_dir=cfg.rerun_rrd_dir)
    return TelemetryHub(arm, power=power, link_frames=cfg.link_frames, rerun=rerun, **cfg.hub)


def child_main(cfg: ChildSettings, shm_name: str, ctrl, reply, parent_pid: int) -> None:
    """Entry point of the telemetry process (``spawn``)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C is the parent's to handle
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())  # terminate(): close the hub, then exit
    try:
        os.nice(cfg.nice)
    except OSError:
        pass
    try:
        ring = TickRing.attach(shm_name)
        hub = _build_hub(cfg)
    except BaseException as exc:  # everything, to tell the parent why before exiting
        reply.send(("failed", f"{type(exc).__name__}: {exc}"))
        raise SystemExit(1) from exc
    ring.hdr[H_CHILD_PID] = os.getpid()
    reply.send(("ready", hub.rerun_url, os.getpid()))
    _Consumer(ring, hub, ctrl, reply, parent_pid, stop, cfg.hub["queue_size"]).run()
    # The archive, rerun and the ring are closed: skip the interpreter's teardown (rerun's
    # and Pinocchio's exit hooks: 0.3-1.3 s measured), which the parent's close() waits for.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


class _Consumer:
    """The child's loop: rows from the ring and control items from the pipe into the hub,
    in the order of their stamps; statistics into the ring header; replies to the parent."""

    def __init__(self, ring: TickRing, hub, ctrl, reply, parent_pid: int, stop: threading.Event,
                 hub_queue_size: int) -> None:
        self.ring, self.hub, self.ctrl, self.reply = ring, hub, ctrl, reply
        self.parent_pid, self.stop = parent_pid, stop
        self.read = int(ring.hdr[H_READ])
        self.pending: collections.deque = collections.deque()
        self.barriers: list[tuple[int, threading.Event]] = []
        self.applied = 0
        self.received = 0  # control items taken from the pipe [items]
        self.parent_gone = False
        self.errors_sent = 0
        self.torn = 0
        self.torn_since: float | None = None
        self.hub_limit = int(hub_queue_size) - HUB_QUEUE_RESERVE

    def run(self) -> None:
        progressed = True
        while True:
            self._receive(block=not progressed)
            progressed, closing = self._apply()
            self._publish()
            if closing:
                self._finish(orderly=True)
                return
            if self.stop.is_set() or self.parent_gone or os.getppid() != self.parent_pid:
                self._finish(orderly=False)
                return

    def _receive(self, block: bool) -> None:
        try:
            timeout_s = CONSUMER_POLL_S if block else 0.0
            while self.ctrl.poll(timeout_s):
                self.pending.append(self.ctrl.recv())
                self.received += 1
                timeout_s = 0.0
        except (EOFError, OSError):  # the parent closed its end or died
            self.parent_gone = True

    def _apply(self) -> tuple[bool, bool]:
        """Rows and items in stamp order; returns (progress made, close reached)."""
        progressed = False
        while True:
            limit = self.pending[0][0] if self.pending else int(self.ring.hdr[H_WRITE])
            if self.read < limit:
                n = self._take(limit)
                if n == 0:
                    return progressed, False
                progressed = True
                if not self.pending:  # caught up with the rows: let the loop publish and poll
                    return True, False
            elif self.pending:
                _, blob = self.pending.popleft()
                closing = self._item(*pickle.loads(blob))
                self.applied += 1
                self.ring.hdr[H_APPLIED] = self.applied
                progressed = True
                if closing:
                    return True, True
            else:
                return progressed, False

    def _take(self, limit: int) -> int:
        """Verified rows ``read ..`` (at most a batch, and what the hub's queue takes) into the hub."""
        space = self.hub_limit - self.hub.stats.pending_items
        n = min(limit - self.read, CONSUMER_BATCH_ROWS, space)
        if n <= 0:
            return 0
        rows, checks = self.ring.read_rows(self.read, n)
        raw = rows.view(np.uint8).reshape(n, TICK_DTYPE.itemsize)
        done = 0
        for j in range(n):
            k = self.read + j
            word = int(checks[j])
            if row_check(raw[j], k) != word & SEED_MASK:
                now = time.monotonic()
                if self.torn_since is None:
                    self.torn_since = now
                if now - self.torn_since < TORN_TIMEOUT_S:
                    break  # not visible yet: read it again next pass
                self.torn += 1  # corrupted: skip it
            elif 0 < ((word >> 32) - self.received) & SEED_MASK < 1 << 31:
                break  # a control item posted before this row is still in the pipe: wait for it
            else:
                self.hub.sink(rows[j])
            self.torn_since = None
            done = j + 1
        self.read += done
        self.ring.hdr[H_READ] = self.read
        return done

    def _item(self, kind: str, payload: Any) -> bool:
        hub = self.hub
        try:
            if kind == "begin":
                hub.begin_trial(payload)
            elif kind == "end":
                hub.end_trial(payload)
            elif kind == "event":
                hub.event(payload[2], payload[1], payload[0])
            elif kind == "health":
                hub.health(payload[0], payload[1])
            elif kind == "barrier":
                self.barriers.append((payload, hub.barrier()))
            elif kind == "close":
                return True
        except TelemetryError as exc:  # the hub's backpressure: tell the parent, go on
            self._send(("errors", [encode_error(exc)]))
        return False

    def _send(self, msg: tuple) -> None:
        try:
            self.reply.send(msg)
        except OSError:  # the parent is gone (BrokenPipeError): run() notices and finishes
            pass

    def _write_stats(self) -> None:
        s, hdr = self.hub.stats, self.ring.hdr
        values = (s.orphan_records, s.written_messages, s.trials_started, s.trials_finished, s.rerun_rows,
                  s.write_errors, s.dropped_records, self.torn)
        for i, v in enumerate(values):
            hdr[H_STATS + i] = v
        hdr[H_HEARTBEAT_NS] = time.monotonic_ns()

    def _send_errors(self) -> None:
        total = self.hub.stats.write_errors
        if total > self.errors_sent:
            new = list(self.hub.errors)[-(total - self.errors_sent):]
            self.errors_sent = total
            self._send(("errors", [encode_error(e) for e in new]))

    def _publish(self) -> None:
        self._write_stats()
        done = [b for b in self.barriers if b[1].is_set()]
        if done:
            self._send_errors()
            for bid, _ in done:
                self._send(("barrier", bid))
            self.barriers = [b for b in self.barriers if not b[1].is_set()]

    def _finish(self, orderly: bool) -> None:
        """Close the hub (an open trial without result unless the close item came after
        its end), publish the last counters; unlink the segment if the parent died."""
        try:
            self.hub.close()
        except TelemetryError as exc:
            self._send(("errors", [encode_error(exc)]))
        self._write_stats()
        self._send_errors()
        self._send(("closed", dataclasses.asdict(self.hub.stats), orderly))
        if os.getppid() != self.parent_pid:  # the parent died: nobody else will unlink the segment
            self.ring.unlink()
        self.ring.release()
