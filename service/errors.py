"""The service's errors: each maps to an HTTP status and one structured body.

Every 4xx/5xx the API answers has the body ``{"error": <code>, "message": <text>,
...values}`` (:func:`error_body`): the service's own errors, admission rejections, the
request validation of FastAPI, Starlette's own 404/405, the body limit's 413 and an
unhandled exception's 500 alike.

Statuses, by class of fault:

- 401 ``unauthorized``: no or a wrong bearer token; 403: the wrong one of the two tokens.
- 404: no such resource (trial, obstacle, archive, route).
- 409: the request is valid but the service's state refuses it now (fault latched, a
  trial running, not engaged, ...).
- 422: the request's content is refused: a schema or type fault (FastAPI's validation,
  ``malformed``), a value the schema cannot express (duplicate obstacle names, too many
  obstacles, a bad Idempotency-Key) or an admission check (``unreachable``, ...). The
  default of :class:`ServiceError`.
- 429/503/507: the service cannot take it now (queue full, worker unavailable, disk full).
- 500 ``internal_error``: a bug; the body says no more than that.
"""

from __future__ import annotations

from http import HTTPStatus


def error_body(error: str, message: str, **values) -> dict:
    """The one error body of every 4xx/5xx answer."""
    return {"error": error, "message": message, **values}


def status_error_code(status: int) -> str:
    """The ``error`` code of a bare HTTP status (Starlette's own 404/405/...): its
    reason phrase in snake case (``404`` -> ``not_found``)."""
    try:
        return HTTPStatus(status).phrase.lower().replace(" ", "_").replace("-", "_")
    except ValueError:
        return f"http_{status}"


class ServiceError(Exception):
    """An error the API maps to an HTTP status with a structured body (422: the request's
    content is refused, unless a subclass says otherwise)."""

    status_code = 422

    def __init__(self, error: str, message: str, **values) -> None:
        self.error, self.message, self.values = error, message, values
        super().__init__(f"{error}: {message}")

    def to_dict(self) -> dict:
        return error_body(self.error, self.message, **self.values)


class Unauthorized(ServiceError):
    status_code = 401


class Forbidden(ServiceError):
    status_code = 403


class NotFound(ServiceError):
    status_code = 404


class Conflict(ServiceError):
    status_code = 409


class Gone(ServiceError):
    status_code = 410


class QueueFull(ServiceError):
    status_code = 429


class Unavailable(ServiceError):
    status_code = 503


class InsufficientStorage(ServiceError):
    status_code = 507
