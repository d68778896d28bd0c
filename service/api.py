"""HTTP API (FastAPI; OpenAPI at /docs): the app, its middleware and its one error body;
the routers, one module per resource, are in :mod:`service.routers` (their typed
dependencies: :mod:`service.deps`; the bodies: :mod:`service.schemas`).

Authority (when tokens are configured; ``Authorization: Bearer <token>``, the scheme
case-insensitive as RFC 7235 says, parsed by FastAPI's ``HTTPBearer``, compared in
constant time):

- client token: every endpoint that moves the arm or changes state (``/reach``,
  ``/trials/{id}/cancel``, ``/scene``);
- operator token: ``/reset``, ``/engage``, ``/release`` (a client cannot clear its own
  trips nor hand the arm over);
- either token: ``/stop`` (an operator console can always stop) and, bound off loopback,
  the read endpoints (``/health`` stays open).

Request bodies are strict (pydantic strict mode: no ``"yes"`` for a boolean, no ``"0.3"``
for a number; numbers finite) and size-limited. Every 4xx/5xx answers
``{"error", "message", ...values}`` (``service.errors``).
"""

import asyncio
import contextlib
import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.middleware.base import BaseHTTPMiddleware

from safety.admission import AdmissionError
from service.deps import Guards, Tokens
from service.docs import mount_offline_docs
from service.errors import ServiceError, Unauthorized, error_body, status_error_code
from service.routers import control, reach, scene, trials
from service.schemas import ERROR_RESPONSES, StrictJSONResponse
from service.trials import TrialManager

log = logging.getLogger("g1reach.api")


class BodyLimit(BaseHTTPMiddleware):
    def __init__(self, app, max_bytes: int) -> None:
        super().__init__(app)
        self.max_bytes = max_bytes

    async def dispatch(self, request: Request, call_next):
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_bytes):
            return self._too_large()
        if request.method in ("POST", "PUT", "PATCH"):
            body = await request.body()
            if len(body) > self.max_bytes:
                return self._too_large()
        return await call_next(request)

    def _too_large(self) -> JSONResponse:
        return StrictJSONResponse(error_body("body_too_large", f"request bodies are limited to {self.max_bytes} bytes",
                                             limit_bytes=self.max_bytes), status_code=413)


# ------------------------------------------------------------- errors: one body
async def service_error_handler(request: Request, exc: ServiceError):
    headers = {"Retry-After": str(exc.values["retry_after_s"])} if "retry_after_s" in exc.values else {}
    if isinstance(exc, Unauthorized):
        headers["WWW-Authenticate"] = "Bearer"  # RFC 7235: a 401 names the scheme it wants
    return StrictJSONResponse(exc.to_dict(), status_code=exc.status_code, headers=headers or None)


async def admission_error_handler(request: Request, exc: AdmissionError):
    return StrictJSONResponse(exc.to_dict(), status_code=exc.status_code)


async def validation_error_handler(request: Request, exc: RequestValidationError):
    # loc, msg and type only: never the input (it may be a header's value)
    errors = [{"loc": list(e.get("loc", [])), "msg": str(e.get("msg")), "type": e.get("type")} for e in exc.errors()]
    first = errors[0] if errors else {"loc": [], "msg": ""}
    where = ".".join(str(x) for x in first["loc"])
    return StrictJSONResponse(error_body("malformed", f"request does not match the schema: {where}: {first['msg']}",
                                         details=errors), status_code=422)


async def http_error_handler(request: Request, exc: StarletteHTTPException):
    # Starlette's own answers (404 no such route, 405 method not allowed, ...)
    return StrictJSONResponse(error_body(status_error_code(exc.status_code), str(exc.detail)),
                              status_code=exc.status_code, headers=exc.headers)


async def internal_error_handler(request: Request, exc: Exception):
    # a bug: logged with its traceback, answered without details
    log.error("internal_error", exc_info=exc, extra={"method": request.method, "path": request.url.path})
    return StrictJSONResponse(error_body("internal_error", "the service failed to answer this request; "
                                         "its log has the details"), status_code=500)


def create_app(manager: TrialManager, close_manager_on_shutdown: bool = False) -> FastAPI:
    """The FastAPI application around a started :class:`TrialManager`.

    ``close_manager_on_shutdown``: the app owns the manager and closes it when the server
    shuts down (``g1reach serve``): uvicorn re-raises SIGTERM/SIGINT once it has shut
    down, so code after ``uvicorn.run`` never runs on ``systemctl stop``; the lifespan's
    shutdown does, and that is where the arm is ramped out and archives are finished.
    """
    settings = manager.settings

    @contextlib.asynccontextmanager
    async def lifespan(_app: FastAPI):
        yield
        if close_manager_on_shutdown:
            await asyncio.to_thread(manager.close)

    app = FastAPI(title="g1reach", version="0.1.0", default_response_class=StrictJSONResponse, lifespan=lifespan,
                  docs_url=None, redoc_url=None,  # /docs from local files: service.docs
                  responses=ERROR_RESPONSES,
                  description="Energy-aware reaching for the Unitree G1 left arm: admission, trials, telemetry.")
    mount_offline_docs(app)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)

    app.state.manager = manager
    app.state.tokens = tokens = Tokens.from_settings(settings)
    guards = Guards.for_tokens(tokens)

    app.add_exception_handler(ServiceError, service_error_handler)
    app.add_exception_handler(AdmissionError, admission_error_handler)
    app.add_exception_handler(RequestValidationError, validation_error_handler)
    app.add_exception_handler(StarletteHTTPException, http_error_handler)
    app.add_exception_handler(Exception, internal_error_handler)

    app.include_router(reach.build(guards))
    app.include_router(scene.build(guards))
    app.include_router(trials.build(guards))
    app.include_router(control.build(guards))
    return app
