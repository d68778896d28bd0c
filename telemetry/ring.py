"""The telemetry ring: a shared-memory block of :data:`policy_runtime.tick_record.TICK_DTYPE`
rows with one check word per slot and each writer's counters on its own cache line (the
design and its memory-ordering argument: :mod:`telemetry.process`)."""

from __future__ import annotations

import itertools
import logging
import os
import re
import zlib
from multiprocessing import shared_memory
from pathlib import Path
from typing import Any

import numpy as np

from policy_runtime.tick_record import TICK_DTYPE
from telemetry.errors import RingLayoutError


log = logging.getLogger("g1reach.telemetry")

#: Shared-memory segment name prefix; names are ``<prefix><creator pid>_<n>`` (31
#: characters at most, the macOS limit; Linux: /dev/shm/<name>).
SHM_PREFIX = "g1reach_tlm_"
#: Where Linux keeps POSIX shared memory (shm_overview(7)).
SHM_DIR = Path("/dev/shm")
#: Cache line [bytes]: 64 on x86-64 and on the Cortex-A/Neoverse cores of ARM robot PCs;
#: each writer's counters get their own line (no false sharing between the processes).
CACHE_LINE_BYTES = 64
#: Ring identification, header word 0: ASCII "g1reachR" as a big-endian 64-bit number.
RING_MAGIC = 0x67317265_61636852
#: Ring layout version, header word 1 (this module's layout; a child of another version refuses).
RING_LAYOUT_VERSION = 1
#: Low 32 bits of a row index: the seed of its check word.
SEED_MASK = 0xFFFF_FFFF
_WORDS_PER_LINE = CACHE_LINE_BYTES // 8

# header word indices (uint64); line 0: layout (parent, written once)
H_MAGIC, H_VERSION, H_CAPACITY, H_ITEMSIZE, H_PRODUCER_PID = range(5)
H_WRITE = 1 * _WORDS_PER_LINE  # line 1: the producer's write counter [rows]
H_READ = 2 * _WORDS_PER_LINE  # line 2: the consumer's read counter [rows] and what else it writes
H_APPLIED = H_READ + 1  # control items applied [items]
H_CHILD_PID = H_READ + 2
H_HEARTBEAT_NS = H_READ + 3  # child's time.monotonic_ns() at its last pass
#: the child's statistics (line 3), in this order; absolute counts of the current child
CHILD_STATS = ("orphan_records", "written_messages", "trials_started", "trials_finished", "rerun_rows",
               "write_errors", "hub_dropped", "torn_rows")
H_STATS = 3 * _WORDS_PER_LINE
HEADER_WORDS = 4 * _WORDS_PER_LINE

_SEGMENT_SEQ = itertools.count()
_SEGMENT_RE = re.compile(re.escape(SHM_PREFIX) + r"(\d+)_(\d+)")



# ----------------------------------------------------------------- shared memory
def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def cleanup_stale_segments(shm_dir: Path = SHM_DIR) -> list[str]:
    """Unlink ring segments whose creating process is dead (a SIGKILLed service whose
    child and resource tracker died with it); returns the names removed. Segments of
    live processes (this one included) are left alone; no-op where ``shm_dir`` is absent."""
    removed: list[str] = []
    if not shm_dir.is_dir():
        return removed
    for path in shm_dir.glob(SHM_PREFIX + "*"):
        m = _SEGMENT_RE.fullmatch(path.name)
        if m is None:
            continue
        pid = int(m.group(1))
        if pid == os.getpid() or _pid_alive(pid):
            continue
        try:
            path.unlink()
            removed.append(path.name)
        except FileNotFoundError:
            pass
        except PermissionError as exc:
            log.warning("telemetry_stale_segment_kept", extra={"segment": path.name, "error": repr(exc)})
    if removed:
        log.warning("telemetry_stale_segments_removed", extra={"segments": removed})
    return removed


def _align(n: int) -> int:
    return (n + CACHE_LINE_BYTES - 1) // CACHE_LINE_BYTES * CACHE_LINE_BYTES


def ring_size_bytes(capacity: int) -> int:
    """Bytes of a ring of ``capacity`` rows: header, check words, rows."""
    return HEADER_WORDS * 8 + _align(8 * capacity) + capacity * TICK_DTYPE.itemsize


class TickRing:
    """The shared block: header counters (``hdr``), one check word per slot (``check``)
    and the rows (``rows``, ``capacity`` of :data:`TICK_DTYPE`); see the module docstring
    for who writes what and the ordering argument. Build with :meth:`create` (the control
    process) or :meth:`attach` (the child)."""

    def __init__(self, shm: shared_memory.SharedMemory, capacity: int) -> None:
        self.shm, self.name, self.capacity = shm, shm.name, int(capacity)
        buf = shm.buf
        check_off = HEADER_WORDS * 8
        rows_off = check_off + _align(8 * self.capacity)
        self.hdr = np.ndarray((HEADER_WORDS,), np.uint64, buffer=buf, offset=0)
        self.check = np.ndarray((self.capacity,), np.uint64, buffer=buf, offset=check_off)
        self.rows = np.ndarray((self.capacity,), TICK_DTYPE, buffer=buf, offset=rows_off)
        size = TICK_DTYPE.itemsize
        #: per slot, its bytes (what ``sink`` assigns into and the CRC reads)
        self.slots = [buf[rows_off + i * size: rows_off + (i + 1) * size] for i in range(self.capacity)]

    @classmethod
    def create(cls, capacity: int, name: str | None = None) -> "TickRing":
        if capacity < 2:
            raise ValueError(f"ring capacity {capacity} must be >= 2 rows")
        name = name or f"{SHM_PREFIX}{os.getpid()}_{next(_SEGMENT_SEQ)}"
        try:
            shm = shared_memory.SharedMemory(name=name, create=True, size=ring_size_bytes(capacity))
        except FileExistsError:  # left by a dead process that had this pid (names are unique per process)
            old = shared_memory.SharedMemory(name=name)
            old.close()
            old.unlink()
            shm = shared_memory.SharedMemory(name=name, create=True, size=ring_size_bytes(capacity))
        ring = cls(shm, capacity)
        ring.hdr[:] = 0
        ring.check[:] = 0
        ring.hdr[H_MAGIC], ring.hdr[H_VERSION] = RING_MAGIC, RING_LAYOUT_VERSION
        ring.hdr[H_CAPACITY], ring.hdr[H_ITEMSIZE] = capacity, TICK_DTYPE.itemsize
        ring.hdr[H_PRODUCER_PID] = os.getpid()
        return ring

    @classmethod
    def attach(cls, name: str) -> "TickRing":
        shm = shared_memory.SharedMemory(name=name)
        hdr = np.ndarray((HEADER_WORDS,), np.uint64, buffer=shm.buf, offset=0)
        found = {"magic": int(hdr[H_MAGIC]), "layout version": int(hdr[H_VERSION]),
                 "row size": int(hdr[H_ITEMSIZE])}
        capacity = int(hdr[H_CAPACITY])
        del hdr
        for field_name, expected in (("magic", RING_MAGIC), ("layout version", RING_LAYOUT_VERSION),
                                     ("row size", TICK_DTYPE.itemsize)):
            if found[field_name] != expected:
                shm.close()
                raise RingLayoutError(name, field_name, found[field_name], expected)
        return cls(shm, capacity)

    def read_rows(self, start: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Copies of rows ``start .. start + n - 1`` and their check words (consumer side)."""
        i = start % self.capacity
        j = i + n
        if j <= self.capacity:
            return self.rows[i:j].copy(), self.check[i:j].copy()
        j -= self.capacity
        return (np.concatenate([self.rows[i:], self.rows[:j]]), np.concatenate([self.check[i:], self.check[:j]]))

    def release(self) -> None:
        """Drop the views and close the mapping (the segment stays until unlinked)."""
        for mv in self.slots:
            mv.release()
        self.slots = []
        self.hdr = self.check = self.rows = None  # type: ignore[assignment]
        try:
            self.shm.close()
        except BufferError:  # a view is still held somewhere: the mapping goes with the process
            pass

    def unlink(self) -> None:
        try:
            self.shm.unlink()
        except FileNotFoundError:
            pass


def row_check(row_bytes: Any, index: int) -> int:
    """The check word of row ``index`` (CRC-32 of its bytes seeded with the index's low 32 bits)."""
    return zlib.crc32(row_bytes, index & SEED_MASK)
