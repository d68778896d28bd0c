"""The parent side of the telemetry process's channels and its supervisor: the feeder thread that
writes control items to the child's pipe, a child's handles, the shared resources and their
clean-up, and :class:`ChildSupervisor` (spawn, readiness, restarts, exit handling), a mixin of
:class:`telemetry.process.TelemetryProcess` on its state (the design: :mod:`telemetry.process`)."""

from __future__ import annotations

import collections
import dataclasses
import logging
import multiprocessing.connection as mpc
import os
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from policy_runtime.tick_record import TICK_DTYPE, TickRecord
from telemetry.child import child_main, decode_error
from telemetry.errors import TelemetryError, TelemetryProcessDied, TelemetryStartError, TickRowTypeError
from telemetry.ring import CHILD_STATS, H_APPLIED, H_READ, H_STATS, TickRing


log = logging.getLogger("g1reach.telemetry")

#: Longest wait for the child's ``ready`` (imports Pinocchio, mcap, rerun; starts the
#: rerun server) [s] (measured 0.6-2.5 s on a shared 2-core x86 machine; 20x margin for a
#: slow ARM robot PC).
START_TIMEOUT_S = 60.0
#: Shortest time between two restarts of a dead child [s] (chosen: a child that crashes
#: at start-up is retried at most every 10 s, not at every trial).
RESTART_MIN_INTERVAL_S = 10.0


# --------------------------------------------------------------------- parent
class Feeder:
    """Control items to the child through a plain pipe, written by a thread of its own, so
    a caller only appends to a list: a stalled child (full pipe) blocks this thread, never
    the control thread. (A ``multiprocessing.Queue`` does the same with three named
    semaphores, which a SIGKILLed process tree leaves in /dev/shm.)"""

    def __init__(self, conn, generation: int) -> None:
        self.conn = conn
        self._buf: collections.deque = collections.deque()
        self._cond = threading.Condition()  # this process only
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"telemetry-feeder-{generation}", daemon=True)
        self._thread.start()

    def put(self, item: tuple) -> None:
        with self._cond:
            self._buf.append(item)
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._buf and not self._closed:
                    self._cond.wait()
                if not self._buf:
                    break
                item = self._buf.popleft()
            try:
                self.conn.send(item)
            except OSError:  # the child is gone (EPIPE)
                break
        try:
            self.conn.close()
        except OSError:
            pass

    def close(self) -> None:
        """Send what is buffered, then close the pipe (the thread stays blocked, as a daemon,
        only if the child stopped reading)."""
        with self._cond:
            self._closed = True
            self._cond.notify()


@dataclass
class ChildHandle:
    """One child process and its channels."""

    generation: int
    proc: Any
    ctrl: "Feeder"  # (stamp, pickled item) to the child
    reply: Any  # the parent's end of the child's reply pipe
    pid: int | None = None
    ready: bool = False
    exited: bool = False
    #: set by the supervisor once it reaped the process: only that thread joins it
    #: (``Process.join``/``is_alive`` from two threads race on ``waitpid``: the loser
    #: reads a reaped child as alive, with no exit code)
    done: threading.Event = dataclasses.field(default_factory=threading.Event)


class Resources:
    """What the interpreter-exit finalizer cleans (no reference back to the TelemetryProcess)."""

    def __init__(self, ring: TickRing) -> None:
        self.ring = ring
        self.child: ChildHandle | None = None

    def cleanup(self) -> None:
        child, self.child = self.child, None
        if child is not None and not child.done.is_set() and child.proc.is_alive():  # (supervisor stopped)
            child.proc.terminate()  # SIGTERM: the child closes its hub and exits
            child.proc.join(3.0)
            if child.proc.is_alive():
                child.proc.kill()
                child.proc.join(1.0)
        if self.ring is not None:
            ring, self.ring = self.ring, None
            ring.unlink()
            ring.release()


def row_bytes(record: Any) -> memoryview:
    """A byte view of ``record``'s memory (a :data:`TICK_DTYPE` ``np.record``/``np.void``,
    e.g. the loop's reused row: the view follows its values) or, for a TickRecord, of a
    new row with its values."""
    if isinstance(record, TickRecord):
        arr = record.to_row()
    else:
        arr = np.asarray(record)
        if arr.dtype != TICK_DTYPE or arr.size != 1:
            raise TickRowTypeError(f"{type(record).__name__} of dtype {getattr(arr, 'dtype', None)}")
        arr = arr.reshape(1)
        if not arr.flags.c_contiguous:
            arr = arr.copy()
    return memoryview(arr.view(np.uint8))


class ChildSupervisor:
    """Starts, watches and restarts the child (see the module docstring)."""

    # ------------------------------------------------------- child life cycle
    def _spawn(self) -> ChildHandle:
        """A new child on the current ring (its read counter where the child should start)."""
        self._generation += 1
        ctrl_r, ctrl_w = self._ctx.Pipe(duplex=False)
        reply_r, reply_w = self._ctx.Pipe(duplex=False)
        proc = self._ctx.Process(target=child_main, name=f"g1reach-telemetry-{self._generation}",
                                 args=(self._cfg, self._ring.name, ctrl_r, reply_w, os.getpid()), daemon=True)
        proc.start()
        ctrl_r.close()  # the child's ends: a dead child closes them (EPIPE/EOF here, not a hang)
        reply_w.close()
        child = ChildHandle(self._generation, proc, Feeder(ctrl_w, self._generation), reply_r)
        self._res.child = child
        self._last_start = time.monotonic()
        return child

    def _await_ready(self, child: ChildHandle) -> None:
        deadline = time.monotonic() + self._start_timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TelemetryStartError(f"no ready within {self._start_timeout_s} s")
            ready = mpc.wait([child.reply, child.proc.sentinel], left)
            if child.reply in ready:
                try:
                    msg = child.reply.recv()
                except EOFError:
                    child.proc.join(5.0)
                    raise TelemetryStartError("exited before ready", child.proc.exitcode) from None
                if msg[0] == "ready":
                    self._rerun_url, child.pid = msg[1], msg[2]
                    return
                if msg[0] == "failed":
                    child.proc.join(5.0)
                    raise TelemetryStartError(msg[1], child.proc.exitcode)
            elif child.proc.sentinel in ready:
                child.proc.join(5.0)
                raise TelemetryStartError("exited before ready", child.proc.exitcode)

    def _install(self, child: ChildHandle) -> None:
        """The started child takes over: backlog to its feeder, rows accepted."""
        with self._post_lock:
            child.ready = True
            self._child = child
            for item in self._backlog:
                child.ctrl.put(item)
            self._backlog = []
            self._alive, self._restarting = True, False
            self._accepting = not self._closed
        log.info("telemetry_process_started", extra={"pid": child.pid, "generation": child.generation,
                                                     "segment": self._ring.name, "ring_rows": self._ring.capacity})

    def _restart_allowed(self) -> bool:
        return self._restart_enabled and time.monotonic() - self._last_start >= self._restart_min_interval_s

    def _begin_restart(self) -> None:
        """Under the post lock, on the caller's thread: discard the dead child's unread rows,
        accept rows again, ask the supervisor to spawn."""
        hdr = self._hdr
        if self._child is not None:
            self._child.ready = False  # items wait in the backlog for the new child
        read = int(hdr[H_READ])
        self._lost_rows += max(0, self._w - read)
        for i, n in enumerate(CHILD_STATS):
            hdr[H_STATS + i] = 0
        hdr[H_READ] = self._w
        hdr[H_APPLIED] = 0
        self._read_seen = self._w
        self._posted = 0
        self._backlog = []
        self._restarting = True
        self._accepting = True
        self._wake()

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except (BlockingIOError, OSError):  # full: a wake-up is pending anyway; closed: shutting down
            pass

    def _drop_child_channels(self, child: ChildHandle) -> None:
        for close in (child.reply.close, child.ctrl.close):
            try:
                close()
            except OSError:
                pass

    # ------------------------------------------------------------ supervisor
    def _supervise(self) -> None:
        """Replies of the child, its death, restarts (this process's only other thread)."""
        while not self._stop_supervisor:
            child = self._child
            waits: list = [self._wake_r]
            if child is not None and not child.exited:
                waits += [child.reply, child.proc.sentinel]
            try:
                ready = mpc.wait(waits)
            except OSError:  # the wake pipe closed under us: shutting down
                return
            if self._wake_r in ready:
                try:
                    os.read(self._wake_r, 4096)
                except OSError:
                    return
                if self._restarting and not self._stop_supervisor:
                    self._restart()
                    continue
            if child is None or child.exited:
                continue
            if child.reply in ready:
                self._drain(child)
            if child.proc.sentinel in ready:
                self._drain(child)
                child.proc.join(1.0)
                child.exited = True
                self._on_exit(child)
                child.done.set()

    def _drain(self, child: ChildHandle) -> None:
        try:
            while child.reply.poll():
                self._reply(child.reply.recv())
        except (EOFError, OSError):
            pass

    def _reply(self, msg: tuple) -> None:
        kind = msg[0]
        if kind == "barrier":
            done = self._barriers.pop(msg[1], None)
            if done is not None:
                done.set()
        elif kind == "errors":
            for enc in msg[1]:
                self.errors.append(decode_error(enc))

    def _on_exit(self, child: ChildHandle) -> None:
        with self._post_lock:
            expected = self._closed
            self._alive = False
            if not self._restarting:
                self._accepting = False
            self._exitcode = child.proc.exitcode
            hdr = self._hdr
            lost = max(0, self._w - int(hdr[H_READ])) if hdr is not None else 0
            lost_items = max(0, self._posted - self._applied())
        if expected and child.proc.exitcode == 0:
            return
        # carry the dead child's counters (the next child starts from 0)
        if hdr is not None:
            for i, n in enumerate(CHILD_STATS):
                self._base[n] += int(hdr[H_STATS + i])
                hdr[H_STATS + i] = 0
        self._lost_items += lost_items
        self._parent_errors += 1
        self._barriers.clear()  # never set: what they wait for will not happen
        err = TelemetryProcessDied(child.pid, child.proc.exitcode, child.generation, lost)
        self.errors.append(err)
        log.error("telemetry_process_died", extra={"pid": child.pid, "exitcode": child.proc.exitcode,
                                                   "generation": child.generation, "unread_rows": lost,
                                                   "unapplied_items": lost_items, "restart": self._restart_enabled})

    def _restart(self) -> None:
        old = self._child
        if old is not None:
            if old.proc.is_alive():  # a hung child replaced: make sure it is gone
                old.proc.kill()
                old.proc.join(1.0)
            self._drop_child_channels(old)
        child = None
        try:
            child = self._spawn()
            self._await_ready(child)
        except (TelemetryStartError, OSError) as exc:
            if child is not None:  # a child that hangs at start-up, or its channels
                if child.proc.is_alive():
                    child.proc.kill()
                    child.proc.join(1.0)
                child.exited = True
                child.done.set()
                self._drop_child_channels(child)
            with self._post_lock:
                self._restarting = False
                self._accepting = False
                self._lost_items += len(self._backlog)
                self._backlog = []
                self._parent_errors += 1
            self.errors.append(exc if isinstance(exc, TelemetryError) else TelemetryStartError(repr(exc)))
            log.error("telemetry_process_restart_failed", extra={"error": repr(exc), "restarts": self.restarts})
            return
        self.restarts += 1
        self._install(child)
        log.warning("telemetry_process_restarted", extra={"pid": child.pid, "restarts": self.restarts})
