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
