"""Trial records in a SQLite file under the runs directory (survive restarts).

One row per trial: id, status, timestamps, the request, the admission report, the
result, the archive path and the idempotency key. Writes are serialised by a lock; the
database is in WAL mode so readers never wait on the control thread's writer.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from telemetry.archive import dumps_json


def _loads(text: str):
    """JSON of a stored column; a non-finite float (``NaN``/``Infinity``, written by
    versions before strict JSON) reads as None, so every record renders as strict JSON."""
    return json.loads(text, parse_constant=lambda _name: None)


STATUSES = ("queued", "running", "succeeded", "failed", "aborted", "rejected", "interrupted")
TERMINAL = ("succeeded", "failed", "aborted", "rejected", "interrupted")

SCHEMA = """
CREATE TABLE IF NOT EXISTS trials (
    id TEXT PRIMARY KEY,
    created_unix_s REAL NOT NULL,
    updated_unix_s REAL NOT NULL,
    status TEXT NOT NULL,
    controller TEXT,
    idempotency_key TEXT UNIQUE,
    request_json TEXT NOT NULL,
    admission_json TEXT,
    result_json TEXT,
    archive_path TEXT,
    reason TEXT
);
CREATE INDEX IF NOT EXISTS trials_created ON trials(created_unix_s);
CREATE TABLE IF NOT EXISTS faults (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    latched_unix_s REAL NOT NULL,
    reason TEXT NOT NULL,
    details_json TEXT NOT NULL,
    cleared_unix_s REAL,
    cleared_by TEXT
);
"""


@dataclass(frozen=True)
class TrialRecord:
    id: str
    created_unix_s: float
    updated_unix_s: float
    status: str
    controller: str | None
    idempotency_key: str | None
    request: dict
    admission: dict | None
    result: dict | None
    archive_path: str | None
    reason: str | None

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d.pop("idempotency_key")
        return d


class TrialStore:
    """SQLite-backed trial records. Thread-safe."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @staticmethod
    def _row(r) -> TrialRecord:
        return TrialRecord(r[0], r[1], r[2], r[3], r[4], r[5], _loads(r[6]),
                           _loads(r[7]) if r[7] else None, _loads(r[8]) if r[8] else None, r[9], r[10])

    _COLS = ("id, created_unix_s, updated_unix_s, status, controller, idempotency_key, request_json, "
             "admission_json, result_json, archive_path, reason")

    def create(self, status: str, request: dict, controller: str | None, idempotency_key: str | None = None,
               admission: dict | None = None, reason: str | None = None) -> TrialRecord:
        if status not in STATUSES:
            raise ValueError(f"unknown status {status!r}")
        now = time.time()
        tid = uuid.uuid4().hex[:16]
        with self._lock:
            self._db.execute(
                f"INSERT INTO trials ({self._COLS}) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                (tid, now, now, status, controller, idempotency_key, dumps_json(request),
                 dumps_json(admission) if admission is not None else None, None, None, reason))
        return self.get(tid)

    def update(self, trial_id: str, only_from: tuple[str, ...] | None = None, **fields) -> TrialRecord:
        """Update a record; a status change never leaves a terminal status, and with
        ``only_from`` it applies only when the current status is one of those."""
        allowed = {"status", "admission", "result", "archive_path", "reason"}
        if set(fields) - allowed:
            raise ValueError(f"cannot update {set(fields) - allowed}")
        if "status" in fields and fields["status"] not in STATUSES:
            raise ValueError(f"unknown status {fields['status']!r}")
        cols, vals = [], []
        for k, v in fields.items():
            col = {"admission": "admission_json", "result": "result_json"}.get(k, k)
            cols.append(f"{col} = ?")
            vals.append(dumps_json(v) if k in ("admission", "result") and v is not None else v)
        cols.append("updated_unix_s = ?")
        vals.append(time.time())
        where, args = "id = ?", [trial_id]
        if only_from is not None:
            where += f" AND status IN ({','.join('?' * len(only_from))})"
            args += list(only_from)
        if "status" in fields:
            where += f" AND status NOT IN ({','.join('?' * len(TERMINAL))})"
            args += list(TERMINAL)
        with self._lock:
            self._db.execute(f"UPDATE trials SET {', '.join(cols)} WHERE {where}", (*vals, *args))
        return self.get(trial_id)

    def get(self, trial_id: str) -> TrialRecord | None:
        with self._lock:
            r = self._db.execute(f"SELECT {self._COLS} FROM trials WHERE id = ?", (trial_id,)).fetchone()
        return self._row(r) if r else None

    def by_idempotency_key(self, key: str) -> TrialRecord | None:
        with self._lock:
            r = self._db.execute(f"SELECT {self._COLS} FROM trials WHERE idempotency_key = ?", (key,)).fetchone()
        return self._row(r) if r else None

    def list(self, limit: int = 100, offset: int = 0, status: str | None = None) -> list[TrialRecord]:
        q = f"SELECT {self._COLS} FROM trials"
        args: tuple = ()
        if status:
            q += " WHERE status = ?"
            args = (status,)
        q += " ORDER BY created_unix_s DESC LIMIT ? OFFSET ?"
        with self._lock:
            rows = self._db.execute(q, (*args, limit, offset)).fetchall()
        return [self._row(r) for r in rows]

    def mark_interrupted(self) -> int:
        """At start-up: trials left queued or running by a dead process become ``interrupted``."""
        return sum(self.mark_interrupted_by_status().values())

    def mark_interrupted_by_status(self) -> dict[str, int]:
        """As :meth:`mark_interrupted`; returns how many were ``queued`` and ``running``
        (a running one means the process died with the arm under its command)."""
        with self._lock:
            counts = dict(self._db.execute(
                "SELECT status, COUNT(*) FROM trials WHERE status IN ('queued', 'running') GROUP BY status").fetchall())
            self._db.execute(
                "UPDATE trials SET status = 'interrupted', reason = 'process_restarted', updated_unix_s = ? "
                "WHERE status IN ('queued', 'running')", (time.time(),))
        return {"queued": counts.get("queued", 0), "running": counts.get("running", 0)}

    # ------------------------------------------------------------------ retention
    def mark_archive_pruned(self, trial_id: str, reason: str, **where) -> None:
        """Record in the trial's result that its archive was deleted (``archive_pruned``);
        ``where``: where it lives on (``bucket_url``, ``bucket_key`` of a verified upload)."""
        doc = dumps_json({"reason": reason, "at_unix_s": time.time(), **where})
        with self._lock:
            self._db.execute("UPDATE trials SET result_json = json_set(COALESCE(result_json, '{}'), "
                             "'$.archive_pruned', json(?)) WHERE id = ?", (doc, trial_id))

    def prune_rows(self, max_rows: int) -> int:
        """Delete the oldest terminal records beyond ``max_rows`` rows in all; returns how many."""
        with self._lock:
            n = self._db.execute("SELECT COUNT(*) FROM trials").fetchone()[0]
            excess = n - max_rows
            if excess <= 0:
                return 0
            marks = ",".join("?" * len(TERMINAL))
            return self._db.execute(
                f"DELETE FROM trials WHERE id IN (SELECT id FROM trials WHERE status IN ({marks}) "
                f"ORDER BY created_unix_s LIMIT ?)", (*TERMINAL, excess)).rowcount

    # ------------------------------------------------------------------ faults
    def persist_fault(self, reason: str, details: dict) -> None:
        """Record a latched fault; it stays active (survives restarts) until :meth:`clear_faults`."""
        with self._lock:
            self._db.execute("INSERT INTO faults (latched_unix_s, reason, details_json) VALUES (?, ?, ?)",
                             (time.time(), reason, dumps_json(details)))

    def active_fault(self) -> dict | None:
        """The oldest fault not cleared: ``{"reason", "details", "latched_unix_s"}``, or None."""
        with self._lock:
            r = self._db.execute("SELECT reason, details_json, latched_unix_s FROM faults WHERE cleared_unix_s IS NULL "
                                 "ORDER BY id LIMIT 1").fetchone()
        return None if r is None else {"reason": r[0], "details": _loads(r[1]), "latched_unix_s": r[2]}

    def clear_faults(self, by: str) -> int:
        """Mark every active fault cleared (an operator's reset); returns how many."""
        with self._lock:
            return self._db.execute("UPDATE faults SET cleared_unix_s = ?, cleared_by = ? WHERE cleared_unix_s IS NULL",
                                    (time.time(), by)).rowcount

    def counts(self) -> dict[str, int]:
        with self._lock:
            rows = self._db.execute("SELECT status, COUNT(*) FROM trials GROUP BY status").fetchall()
        return {s: 0 for s in STATUSES} | {s: n for s, n in rows}
