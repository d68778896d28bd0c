"""What the trial manager needs of telemetry: the sink protocol, declared once.

Implemented by :class:`telemetry.hub.TelemetryHub` (in-process thread),
:class:`telemetry.process.TelemetryProcess` (its own process) and
:class:`service.recording.NullTelemetry` (records nothing). ``health``, ``event`` and
``barrier`` are optional extras of the first two (the manager asks for them by name).
"""

from __future__ import annotations

from typing import Any, Mapping, Protocol, runtime_checkable


@runtime_checkable
class TelemetrySink(Protocol):
    """Per-trial telemetry: ``begin_trial`` before a trial's first tick, ``sink`` once per
    tick (must never block the control loop), ``end_trial`` with the result, ``close`` at
    shutdown. ``dropped``: records dropped so far [records]."""

    def begin_trial(self, meta: Any) -> None: ...

    def sink(self, record: Any) -> Any: ...

    def end_trial(self, result: Mapping[str, Any]) -> None: ...

    def close(self) -> Any: ...

    @property
    def dropped(self) -> int: ...
