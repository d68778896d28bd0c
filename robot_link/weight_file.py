"""The arm_sdk blend weight last sent, kept in a memory-mapped file that outlives the process.

The robot keeps the last blend weight it received (reference README: arm_sdk blends into
the built-in controller by ``motor_cmd[29].q``); LowState does not report it. A service
that died (SIGKILL, a crash, ``Restart=on-failure``) and comes back must therefore not
assume 0: its first engage would ramp from 0.01, a step from the dead process's last
command at weight 1 to the built-in controller. Each published command stores its weight
and the robot's ``tick`` [ms] of the latest state here (a store into a shared mapping, no
system call; the page cache keeps it through a killed process). At start-up the saved
weight is believed only when the robot has not rebooted since: its tick must have gone on
counting through the downtime (:func:`same_boot`).

Layout (little endian, 32 bytes): magic ``b"G1W1"``, weight float64 [1], robot tick uint32
[ms], padding, wall time int64 [ns since the epoch], sequence uint64 (commands written).
"""

from __future__ import annotations

import math
import mmap
import os
import struct
import time
from dataclasses import dataclass
from pathlib import Path

MAGIC = b"G1W1"
_FORMAT = "<4sdI4xqQ"
SIZE = struct.calcsize(_FORMAT)
#: Slack of the same-boot test [ms]: the robot's tick and this machine's wall clock may
#: disagree by this much over a restart (chosen: scheduling and clock steps, well below
#: any reboot, which takes tens of seconds).
BOOT_SLACK_MS = 2000


@dataclass(frozen=True)
class SavedWeight:
    """What the file holds: ``weight`` [1], the robot ``tick_ms`` [ms] and wall time
    ``unix_ns`` [ns] of the last command, and ``seq`` (commands written)."""

    weight: float
    tick_ms: int
    unix_ns: int
    seq: int


def same_boot(saved: SavedWeight, tick_now_ms: int, unix_now_ns: int | None = None,
              slack_ms: int = BOOT_SLACK_MS) -> bool:
    """The robot has not rebooted since ``saved``: its tick went on counting by the wall
    time that passed (within ``slack_ms``). A rebooted robot counts from 0, so its tick is
    smaller than the saved tick plus the downtime."""
    now_ns = time.time_ns() if unix_now_ns is None else unix_now_ns
    elapsed_ms = (now_ns - saved.unix_ns) / 1e6
    advanced_ms = tick_now_ms - saved.tick_ms
    return elapsed_ms >= -slack_ms and advanced_ms >= 0 and abs(advanced_ms - elapsed_ms) <= slack_ms


class WeightFile:
    """A :data:`SIZE`-byte memory-mapped record at ``path`` (created when missing)."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            if os.fstat(fd).st_size < SIZE:
                os.ftruncate(fd, SIZE)
            self._map = mmap.mmap(fd, SIZE)
        finally:
            os.close(fd)
        self._seq = 0
        saved = self.read()
        if saved is not None:
            self._seq = saved.seq

    def read(self) -> SavedWeight | None:
        """The saved record, or None (a new or foreign file, a weight outside [0, 1])."""
        magic, w, tick, unix_ns, seq = struct.unpack_from(_FORMAT, self._map, 0)
        if magic != MAGIC or not (math.isfinite(w) and 0.0 <= w <= 1.0):
            return None
        return SavedWeight(float(w), int(tick), int(unix_ns), int(seq))

    def write(self, weight: float, tick_ms: int) -> None:
        """Store one command's weight [1] and the robot tick [ms] it went out at."""
        self._seq += 1
        struct.pack_into(_FORMAT, self._map, 0, MAGIC, float(weight), int(tick_ms) & 0xFFFFFFFF, time.time_ns(),
                         self._seq)

    def close(self) -> None:
        self._map.flush()
        self._map.close()
