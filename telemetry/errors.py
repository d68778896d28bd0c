"""Every telemetry exception, in one module that the hub, the ring, the child and the
process import (the child rebuilds a parent-side error by its class name from here)."""

from __future__ import annotations

from pathlib import Path


class TelemetryError(Exception):
    """Base of every telemetry failure."""


class TelemetryClosedError(TelemetryError):
    """The hub was used after :meth:`TelemetryHub.close`. Attributes: operation."""

    def __init__(self, operation: str) -> None:
        self.operation = operation
        super().__init__(f"telemetry hub is closed; cannot {operation}")


class TelemetryBackpressureError(TelemetryError):
    """A control item (begin/end trial, close) found the queue full for ``timeout_s``.

    Attributes: operation, queue_size, timeout_s.
    """

    def __init__(self, operation: str, queue_size: int, timeout_s: float) -> None:
        self.operation, self.queue_size, self.timeout_s = operation, queue_size, timeout_s
        super().__init__(f"telemetry queue full ({queue_size} items) for {timeout_s} s; cannot {operation}")


class TelemetryCloseTimeout(TelemetryError):
    """The telemetry thread did not finish within ``timeout_s``. Attributes: timeout_s, pending_items."""

    def __init__(self, timeout_s: float, pending_items: int) -> None:
        self.timeout_s, self.pending_items = timeout_s, pending_items
        super().__init__(f"telemetry thread still running after {timeout_s} s with {pending_items} items queued")


class TelemetryWriteError(TelemetryError):
    """The telemetry thread failed to write (kept in :attr:`TelemetryHub.errors`; never raised
    into the control loop). Attributes: target (``archive`` | ``rerun``), trial_id, operation, cause.
    """

    def __init__(self, target: str, trial_id: str | None, operation: str, cause: BaseException) -> None:
        self.target, self.trial_id, self.operation, self.cause = target, trial_id, operation, cause
        super().__init__(f"{target} {operation} failed for trial {trial_id}: {type(cause).__name__}: {cause}")


class TrialSequenceError(TelemetryError):
    """begin/end out of order (kept in :attr:`TelemetryHub.errors`). Attributes: operation,
    open_trial_id (the trial open at the time, or None)."""

    def __init__(self, operation: str, open_trial_id: str | None) -> None:
        self.operation, self.open_trial_id = operation, open_trial_id
        super().__init__(f"{operation} with open trial {open_trial_id!r}")


class RerunPortTaken(TelemetryError, OSError):
    """The rerun server's address is taken (another process listens there). Attributes:
    host, port, reason."""

    def __init__(self, host: str, port: int, reason: str) -> None:
        self.host, self.port, self.reason = host, port, reason
        super().__init__(f"rerun gRPC port {host}:{port} is taken: {reason}")


class RerunConfigError(TelemetryError, ValueError):
    """A :class:`RerunSink` with no destination. Attributes: serve, rrd_dir."""

    def __init__(self, serve: bool, rrd_dir: Path | None) -> None:
        self.serve, self.rrd_dir = serve, rrd_dir
        super().__init__(f"RerunSink needs serve=True or an rrd_dir (serve={serve}, rrd_dir={rrd_dir})")



class TelemetryProcessError(TelemetryError):
    """Base of the telemetry process's own failures."""



class RingLayoutError(TelemetryProcessError, ValueError):
    """A segment that is not this version's ring. Attributes: name, field_name, found, expected."""

    def __init__(self, name: str, field_name: str, found: int, expected: int) -> None:
        self.name, self.field_name, self.found, self.expected = name, field_name, found, expected
        super().__init__(f"shared memory {name}: {field_name} {found}, expected {expected}")



class TelemetryStartError(TelemetryProcessError):
    """The child did not come up. Attributes: reason, exitcode (None: still running, killed)."""

    def __init__(self, reason: str, exitcode: int | None = None) -> None:
        self.reason, self.exitcode = reason, exitcode
        super().__init__(f"telemetry process failed to start: {reason} (exit code {exitcode})")



class TelemetryProcessDied(TelemetryProcessError):
    """The child exited unexpectedly (kept in :attr:`TelemetryProcess.errors`).

    Attributes: pid, exitcode (negative: killed by that signal), generation (0: the first
    child), lost_rows (rows written to the ring it never read).
    """

    def __init__(self, pid: int | None, exitcode: int | None, generation: int, lost_rows: int) -> None:
        self.pid, self.exitcode, self.generation, self.lost_rows = pid, exitcode, generation, lost_rows
        super().__init__(f"telemetry process {pid} (generation {generation}) died with exit code {exitcode}; "
                         f"{lost_rows} rows unread")



class TelemetryProcessDeadError(TelemetryProcessError):
    """A control item for a dead child that is not being restarted. Attributes: operation, exitcode."""

    def __init__(self, operation: str, exitcode: int | None) -> None:
        self.operation, self.exitcode = operation, exitcode
        super().__init__(f"telemetry process is dead (exit code {exitcode}); cannot {operation}")



class TelemetryPayloadError(TelemetryProcessError, TypeError):
    """A control item that does not pickle. Attributes: operation, cause."""

    def __init__(self, operation: str, cause: BaseException) -> None:
        self.operation, self.cause = operation, cause
        super().__init__(f"cannot send {operation} to the telemetry process: {type(cause).__name__}: {cause}")



class TickRowTypeError(TelemetryProcessError, TypeError):
    """``sink`` got something that is not a :data:`TICK_DTYPE` row or a TickRecord. Attributes: got."""

    def __init__(self, got: str) -> None:
        self.got = got
        super().__init__(f"sink needs a TICK_DTYPE row or a TickRecord, got {got}")



class TelemetryRemoteCause(Exception):
    """An exception of the child, carried over as its type name and text. Attributes: type_name."""

    def __init__(self, type_name: str, message: str) -> None:
        self.type_name = type_name
        super().__init__(f"{type_name}: {message}")


# ------------------------------------------------------------ archive sync (telemetry.sync)
class SyncError(TelemetryError):
    """Base of every archive-sync failure (:mod:`telemetry.sync`). None carries a credential."""


class ArchiveNotClosedError(SyncError):
    """An archive has no readable MCAP summary yet (being written, or cut by a crash:
    ``g1reach archive recover``). Attributes: path, reason."""

    def __init__(self, path: Path, reason: str) -> None:
        self.path, self.reason = Path(path), reason
        super().__init__(f"{self.path} is not a closed MCAP archive: {reason}")


class SyncOfflineError(SyncError):
    """The store did not answer (connection refused, DNS, timeout). Attributes: endpoint, operation, reason."""

    def __init__(self, endpoint: str, operation: str, reason: str) -> None:
        self.endpoint, self.operation, self.reason = endpoint, operation, reason
        super().__init__(f"store {endpoint} unreachable during {operation}: {reason}")


class SyncCredentialsError(SyncError):
    """boto3's chain found no (or partial) credentials. Attributes: operation, reason (never a value)."""

    def __init__(self, operation: str, reason: str) -> None:
        self.operation, self.reason = operation, reason
        super().__init__(f"no usable credentials for {operation}: {reason} (set AWS_ACCESS_KEY_ID/"
                         "AWS_SECRET_ACCESS_KEY, AWS_PROFILE or the sync profile)")


class SyncStoreError(SyncError):
    """The store refused a request. Attributes: operation, key, code (S3 error code), status (HTTP)."""

    def __init__(self, operation: str, key: str, code: str, status: int | None, message: str = "") -> None:
        self.operation, self.key, self.code, self.status = operation, key, code, status
        super().__init__(f"{operation} {key}: {code} (HTTP {status}) {message}".rstrip())


class SyncVerifyError(SyncError):
    """The object in the bucket still differs from the local file after every upload attempt.

    Attributes: trial_id, key, local_size_bytes, local_sha256, remote_size_bytes, remote_sha256, attempts.
    """

    def __init__(self, trial_id: str, key: str, local_size_bytes: int, local_sha256: str,
                 remote_size_bytes: int | None, remote_sha256: str | None, attempts: int) -> None:
        self.trial_id, self.key, self.attempts = trial_id, key, attempts
        self.local_size_bytes, self.local_sha256 = local_size_bytes, local_sha256
        self.remote_size_bytes, self.remote_sha256 = remote_size_bytes, remote_sha256
        super().__init__(f"trial {trial_id}: {key} differs from the local archive after {attempts} uploads "
                         f"(local {local_size_bytes} B sha256 {local_sha256[:12]}, remote {remote_size_bytes} B "
                         f"sha256 {(remote_sha256 or '-')[:12]})")


class SyncRobotMismatchError(SyncError):
    """An archive's ``foxglove`` record names another robot. Attributes: path, archive_robot_id, robot_id."""

    def __init__(self, path: Path, archive_robot_id: str, robot_id: str) -> None:
        self.path, self.archive_robot_id, self.robot_id = Path(path), archive_robot_id, robot_id
        super().__init__(f"{self.path} was recorded by robot {archive_robot_id!r}, not {robot_id!r}: not uploaded")
