"""Structured logs: one JSON object per line on stderr (journald keeps them with the unit).

Every record carries ``ts`` (UTC, ISO 8601), ``level``, ``logger``, ``event`` (the message,
a snake_case name such as ``trial_ended``) and the structured values passed as ``extra``
(``trial_id``, ``reason``, values and limits of a trip, ...): what an operator needs to
reconstruct an incident. The control thread only enqueues (``QueueHandler``); a listener
thread formats and writes, so a slow stderr (a full journald pipe) cannot delay a tick.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import logging.handlers
import math
import queue
import sys
from typing import TextIO

#: Attributes every LogRecord has; anything else came in through ``extra``.
_STANDARD = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime", "taskName"}


def _clean(v):
    """JSON-safe: non-finite floats as null, numpy scalars/arrays as numbers/lists."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    tolist = getattr(v, "tolist", None)
    if callable(tolist):
        return _clean(tolist())
    if isinstance(v, (str, int, bool)) or v is None:
        return v
    return str(v)


class JsonFormatter(logging.Formatter):
    """Formats a record as one line of strict JSON."""

    def format(self, record: logging.LogRecord) -> str:
        doc = {"ts": _dt.datetime.fromtimestamp(record.created, _dt.timezone.utc).isoformat(timespec="milliseconds"),
               "level": record.levelname.lower(), "logger": record.name, "event": record.getMessage()}
        for k, v in vars(record).items():
            if k not in _STANDARD and not k.startswith("_"):
                doc[k] = _clean(v)
        if record.exc_info:
            doc["exception"] = self.formatException(record.exc_info)
        return json.dumps(doc, allow_nan=False, separators=(",", ":"))


def configure_logging(level: str = "INFO", stream: TextIO | None = None) -> logging.handlers.QueueListener:
    """Route the ``g1reach`` loggers through a queue to JSON lines on ``stream`` (stderr).

    Returns the started listener; ``stop()`` it at shutdown to flush."""
    q: queue.SimpleQueue = queue.SimpleQueue()
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonFormatter())
    listener = logging.handlers.QueueListener(q, handler, respect_handler_level=False)
    root = logging.getLogger("g1reach")
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(logging.handlers.QueueHandler(q))
    root.setLevel(level.upper())
    root.propagate = False
    listener.start()
    return listener
