"""Retention of what the service writes, for a robot PC with a fixed disk.

Runs on the recorder thread after each trial (never on the control thread):

* **archives**: MCAP files under ``runs/archives/`` beyond ``archive_max_age_days`` or,
  oldest first, beyond ``archive_max_mb`` in total are deleted, never the archive of a
  trial that is running (or still being written); the trial's record keeps its
  ``archive_path`` and gains ``result.archive_pruned`` (why and when), and
  ``GET /trials/{id}/archive`` answers 410 ``archive_pruned``.
* **trial records**: beyond ``trials_max_rows`` the oldest terminal rows are deleted
  (SQLite reuses their pages; the file stops growing).
* **logs** go to stderr / journald, whose own limits (``SystemMaxUse``) bound them.

With the fleet archive on (``sync_enabled``), an archive is deleted only once its upload is
verified (size and sha256 in the bucket, :func:`telemetry.sync.verified_archive_ids`): the
size and age limits pick among the verified ones, and unverified archives are kept even
past them (:func:`unverified_backlog`: logged ``archive_budget_exceeded_unverified`` and
counted in ``/metrics``); when they fill the disk, admission's ``disk_min_free_mb`` floor
refuses new reaches (507 ``disk_full``), it never deletes them. Without sync, nothing changes.

**Unrecoverable archives**: a trial archive that the start-up recovery cannot read at all
(:func:`telemetry.recovery.recover_archive` raises) is moved to
``runs/archives/unrecoverable/`` (:func:`quarantine_archive`), out of the folder that
retention and the uploader list (``*.mcap`` of ``runs/archives/`` only): it is never
uploaded and never counts as an unverified backlog. The quarantine has its own limits
(:func:`quarantine_policy`): the age limit (``archive_max_age_days``, else
:data:`UNRECOVERABLE_MAX_AGE_DAYS`) and a size limit of
:data:`UNRECOVERABLE_BUDGET_FRACTION` of ``archive_max_mb``, oldest first, sync on or off.

``disk_status`` feeds ``/metrics`` and the admission check that refuses a reach while the
free space is below ``disk_min_free_mb``.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

#: Seconds per day.
DAY_S = 86_400.0
#: The quarantine of unrecoverable archives, a sub-folder of ``runs/archives/``.
UNRECOVERABLE_DIR_NAME = "unrecoverable"
#: The quarantine's size limit as a fraction of ``archive_max_mb`` [-] (chosen: one cut file
#: per crash; a tenth of the budget keeps the latest crashes' bytes for a look without eating
#: the room of the archives that can be uploaded).
UNRECOVERABLE_BUDGET_FRACTION = 0.1
#: The quarantine's age limit when ``archive_max_age_days`` is unset [days] (chosen: a month
#: to notice a crash and copy its file off the robot; without sync nothing is kept longer).
UNRECOVERABLE_MAX_AGE_DAYS = 30.0


@dataclass(frozen=True)
class RetentionPolicy:
    """Attributes:
    archive_max_mb: largest total size of the archive directory [MB = 1e6 bytes]; None: unbounded.
    archive_max_age_days: oldest archive kept [days]; None: unbounded.
    trials_max_rows: most trial records kept [rows]; None: unbounded.
    """

    archive_max_mb: float | None = None
    archive_max_age_days: float | None = None
    trials_max_rows: int | None = None


@dataclass(frozen=True)
class Pruned:
    """One deleted archive: its trial id (file stem), path, size [bytes] and why (``size``, ``age``)."""

    trial_id: str
    path: Path
    size_bytes: int
    reason: str


def _archives_oldest_first(archive_dir: Path) -> list[tuple[float, int, Path]]:
    files = []
    for p in archive_dir.glob("*.mcap"):
        try:
            st = p.stat()
        except FileNotFoundError:
            continue
        files.append((st.st_mtime, st.st_size, p))
    files.sort()  # oldest first
    return files


def prune_archives(archive_dir: Path, policy: RetentionPolicy, keep: set[str], now_s: float | None = None,
                   headroom: bool = True, deletable: set[str] | None = None) -> list[Pruned]:
    """Delete archives past the age limit, then the oldest until the total fits the size
    limit. ``keep``: trial ids whose archives are never deleted (the running trial's).
    ``deletable``: when given (sync on), only these trial ids may be deleted (the verified
    uploads); the others still count towards the size.

    ``headroom``: leave room within the limit for the next trial's archive (as large as
    the largest one there), so the directory stays under the limit while it is written
    (pruning runs between trials; without it the 60-minute soak peaked 0.17 MB over a
    200 MB budget)."""
    if policy.archive_max_mb is None and policy.archive_max_age_days is None:
        return []
    now_s = time.time() if now_s is None else now_s
    files = _archives_oldest_first(archive_dir)
    total = sum(f[1] for f in files)
    reserve = max((f[1] for f in files), default=0) if headroom else 0
    out: list[Pruned] = []
    for mtime, size, p in files:
        if p.stem in keep or (deletable is not None and p.stem not in deletable):
            continue
        reason = None
        if policy.archive_max_age_days is not None and now_s - mtime > policy.archive_max_age_days * DAY_S:
            reason = "age"
        elif policy.archive_max_mb is not None and total + reserve > policy.archive_max_mb * 1e6:
            reason = "size"
        if reason is None:
            continue
        try:
            p.unlink()
        except FileNotFoundError:
            continue
        total -= size
        out.append(Pruned(p.stem, p, size, reason))
    return out


def prune_verified(archive_dir: Path, verified: set[str], keep: set[str]) -> list[Pruned]:
    """Delete every verified archive (``sync_delete_after_verify``) but those in ``keep``."""
    out = []
    for _, size, p in _archives_oldest_first(archive_dir):
        if p.stem in verified and p.stem not in keep:
            p.unlink(missing_ok=True)
            out.append(Pruned(p.stem, p, size, "uploaded"))
    return out


@dataclass(frozen=True)
class Backlog:
    """Archives retention may not delete yet (sync on, upload not verified): how many, their
    size [bytes], and how far the archive folder is over ``archive_max_mb`` [bytes, >= 0]."""

    unverified: int
    unverified_bytes: int
    over_budget_bytes: int


def unverified_backlog(archive_dir: Path, policy: RetentionPolicy, verified: set[str]) -> Backlog:
    """The archives not (yet) verified in the bucket, and the folder's excess over its budget."""
    files = _archives_oldest_first(archive_dir)
    waiting = [size for _, size, p in files if p.stem not in verified]
    total = sum(size for _, size, _ in files)
    over = 0 if policy.archive_max_mb is None else max(0, int(total - policy.archive_max_mb * 1e6))
    return Backlog(len(waiting), sum(waiting), over)


def quarantine_dir(archive_dir: Path) -> Path:
    """The quarantine of ``archive_dir``'s unrecoverable archives (not created here)."""
    return Path(archive_dir) / UNRECOVERABLE_DIR_NAME


def quarantine_archive(path: Path) -> Path:
    """Move an unrecoverable archive into its folder's quarantine (same file system: a rename,
    its modification time kept for the age limit); returns the new path.

    Raises:
        OSError: the quarantine cannot be created or the file moved.
    """
    path = Path(path)
    dest_dir = quarantine_dir(path.parent)
    dest_dir.mkdir(exist_ok=True)
    dest = dest_dir / path.name
    os.replace(path, dest)
    return dest


def quarantine_policy(policy: RetentionPolicy) -> RetentionPolicy:
    """The quarantine's limits: the archives' age limit (else :data:`UNRECOVERABLE_MAX_AGE_DAYS`)
    and :data:`UNRECOVERABLE_BUDGET_FRACTION` of their size limit (None: unbounded by size)."""
    age_days = policy.archive_max_age_days if policy.archive_max_age_days is not None else UNRECOVERABLE_MAX_AGE_DAYS
    max_mb = None if policy.archive_max_mb is None else policy.archive_max_mb * UNRECOVERABLE_BUDGET_FRACTION
    return RetentionPolicy(archive_max_mb=max_mb, archive_max_age_days=age_days)


def prune_quarantine(archive_dir: Path, policy: RetentionPolicy, now_s: float | None = None) -> list[Pruned]:
    """Apply :func:`quarantine_policy` to the quarantine (oldest first, no headroom: nothing is
    written there between two prunes but a start-up's cut files)."""
    q = quarantine_dir(archive_dir)
    if not q.is_dir():
        return []
    return prune_archives(q, quarantine_policy(policy), keep=set(), now_s=now_s, headroom=False)


def quarantine_status(archive_dir: Path) -> tuple[int, int]:
    """(files, bytes) in the quarantine."""
    q = quarantine_dir(archive_dir)
    files = _archives_oldest_first(q) if q.is_dir() else []
    return len(files), sum(f[1] for f in files)


def directory_size_bytes(path: Path) -> int:
    """Total size of the files under ``path`` [bytes]."""
    total = 0
    for p in path.rglob("*"):
        try:
            if p.is_file():
                total += p.stat().st_size
        except FileNotFoundError:
            continue
    return total


@dataclass(frozen=True)
class DiskStatus:
    """Attributes (bytes): ``archives`` (archive directory), ``store`` (SQLite incl. WAL),
    ``free`` and ``total`` of the file system holding the runs directory."""

    archives: int
    store: int
    free: int
    total: int


def disk_status(runs_dir: Path) -> DiskStatus:
    usage = shutil.disk_usage(runs_dir)
    store = sum(p.stat().st_size for p in runs_dir.glob("trials.sqlite*") if p.is_file())
    return DiskStatus(directory_size_bytes(runs_dir / "archives"), store, usage.free, usage.total)
