"""The service's errors: each maps to an HTTP status and a structured body."""

from __future__ import annotations


class ServiceError(Exception):
    """An error the API maps to an HTTP status with a structured body."""

    status_code = 400

    def __init__(self, error: str, message: str, **values) -> None:
        self.error, self.message, self.values = error, message, values
        super().__init__(f"{error}: {message}")

    def to_dict(self) -> dict:
        return {"error": self.error, "message": self.message, **self.values}


class QueueFull(ServiceError):
    status_code = 429


class Conflict(ServiceError):
    status_code = 409


class NotFound(ServiceError):
    status_code = 404


class Unavailable(ServiceError):
    status_code = 503


class Gone(ServiceError):
    status_code = 410


class InsufficientStorage(ServiceError):
    status_code = 507


class Forbidden(ServiceError):
    status_code = 403
