"""HTTP API (FastAPI; OpenAPI at /docs): routers per resource, one error body.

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
import hmac
import json
import logging
from pathlib import Path
from typing import Annotated, Literal, Union

from fastapi import APIRouter, Depends, FastAPI, Header, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response, StreamingResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.middleware.base import BaseHTTPMiddleware

from policy_runtime.loop import LoopConfig
from safety.admission import AdmissionError
from telemetry.archive import dumps_json
from service.errors import Unauthorized, error_body, status_error_code
from service.docs import mount_offline_docs
from service.metrics import render_metrics
from arm.collision import CollisionModelError
from service.scene import MAX_OBSTACLES, SceneError, parse_obstacles
from service.settings import is_loopback
from service.store import TERMINAL
from service.trials import Conflict, Forbidden, Gone, NotFound, ReachRequest, ServiceError, TrialManager

log = logging.getLogger("g1reach.api")

#: The control loop's period [s] (policy_runtime.loop.LoopConfig.dt_s; paper sec:mdp: 0.01 s):
#: the shortest timeout a reach may ask for (one tick).
CONTROL_PERIOD_S: float = LoopConfig.dt_s

#: Request bodies: strict types (a JSON string is never a number or a boolean; pydantic
#: strict mode still takes an integer for a float), finite numbers (NaN, Infinity and
#: 1e400, which JSON parsers read as inf, answer "Input should be a finite number" before
#: any range check), no unknown fields.
STRICT_BODY = ConfigDict(strict=True, allow_inf_nan=False, extra="forbid")

#: ``Idempotency-Key``: 1-128 printable ASCII characters (space to tilde).
IDEMPOTENCY_KEY_PATTERN = r"^[ -~]{1,128}$"

#: Header of an idempotent replay (the answer of an earlier request with that key).
REPLAYED_HEADER = "Idempotent-Replayed"

Coordinate = Annotated[float, Field(ge=-10.0, le=10.0)]
Point = Annotated[list[Coordinate], Field(min_length=3, max_length=3, description="[m], pelvis frame")]
Length = Annotated[float, Field(gt=0.0, le=5.0)]


class _ObstacleBody(BaseModel):
    name: str = Field(..., min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:-]+$", description="unique in the scene")
    ttl_s: float | None = Field(None, gt=0, le=86_400, description="the obstacle lapses after this long [s] (default: never)")
    model_config = STRICT_BODY


class BoxBody(_ObstacleBody):
    type: Literal["box"]
    center_m: Point
    half_extents_m: Annotated[list[Length], Field(min_length=3, max_length=3, description="[m], > 0")]
    orientation_wxyz: Annotated[list[Annotated[float, Field(ge=-2.0, le=2.0)]],
                                Field(min_length=4, max_length=4)] | None = Field(
        None, description="unit quaternion (w, x, y, z) of the box axes in the pelvis frame (default: aligned)")


class SphereBody(_ObstacleBody):
    type: Literal["sphere"]
    center_m: Point
    radius_m: Length


class CapsuleBody(_ObstacleBody):
    type: Literal["capsule"]
    from_m: Point
    to_m: Point
    radius_m: Length


ObstacleBody = Annotated[Union[BoxBody, SphereBody, CapsuleBody], Field(discriminator="type")]


class SceneBody(BaseModel):
    """The whole scene: named obstacles in the pelvis frame."""

    obstacles: Annotated[list[ObstacleBody], Field(max_length=MAX_OBSTACLES)]
    model_config = STRICT_BODY


class ErrorBody(BaseModel):
    """The body of every 4xx/5xx answer (``service.errors``): a code, a sentence, and the
    values of the check that failed (limits, the offending field, ``details`` of a schema
    fault, ``trial_id``, ``retry_after_s``, ...)."""

    error: str = Field(..., description="what failed, snake_case (e.g. unreachable, malformed, fault_latched)")
    message: str = Field(..., description="the same, for a person")
    model_config = ConfigDict(extra="allow")


#: Declared for every operation: FastAPI's default 422 schema (``{"detail": ...}``) is
#: not what this API answers.
ERROR_RESPONSES = {"4XX": {"model": ErrorBody, "description": "refused: the one error body"},
                   "5XX": {"model": ErrorBody, "description": "failed: the one error body (503 from /ready: its "
                                                              "readiness report)"}}


def _obstacle_dicts(items) -> list[dict]:
    return [o.model_dump(exclude_none=True) for o in items]


class StrictJSONResponse(JSONResponse):
    """JSON response that never fails on a non-finite float: NaN/Infinity (no JSON
    values) are sent as null, e.g. the final error of a trial aborted before its first
    state. The app's default response class and that of its own error handlers
    (Starlette's built-in 404/405 answers carry no numbers)."""

    def render(self, content) -> bytes:
        return dumps_json(content).encode()


class ReachBody(BaseModel):
    """A target end-effector pose."""

    position: Annotated[list[Annotated[float, Field(ge=-10.0, le=10.0)]],
                        Field(min_length=3, max_length=3, description="target position [m] in `frame`, |x| <= 10 m")]
    orientation: Annotated[list[Annotated[float, Field(ge=-2.0, le=2.0)]],
                           Field(min_length=4, max_length=4, description="unit quaternion (w, x, y, z), EE frame -> `frame`")]
    frame: str = Field("pelvis", max_length=64, description="frame of the pose (pelvis: x forward, y left, z up)")
    controller: Literal["policy", "minjerk", "optimal"] | None = Field(
        None, description="default: the service setting; optimal: the energy oracle's plan, solved at admission "
                           "within optimal_budget_s (min-jerk when there is none, said in the record)")
    position_tolerance_m: float | None = Field(None, gt=0, le=0.2, description="success tolerance [m] (default 0.04)")
    orientation_tolerance_rad: float | None = Field(None, gt=0, le=1.0, description="success tolerance [rad] (default 0.15)")
    timeout_s: float | None = Field(None, ge=CONTROL_PERIOD_S, le=30, description="timeout of the first entry into the tolerance [s] (default 3; at least one control tick, 0.01 s)")
    settle: bool | None = Field(None, description="settle after the first entry (default: the service setting, true); false: the paper's stop at first entry")
    settle_position_tolerance_m: float | None = Field(None, gt=0, le=0.2, description="settle position tolerance [m] (default 0.005)")
    settle_orientation_tolerance_rad: float | None = Field(None, gt=0, le=1.0, description="settle orientation tolerance [rad] (default 0.0262 = 1.5 deg)")
    settle_timeout_s: float | None = Field(None, ge=CONTROL_PERIOD_S, le=30, description="longest settle after the first entry [s] (default 3; at least one control tick, 0.01 s)")
    preempt: bool = Field(False, description="replace the running reach now: it stops where it is (no fault) and this one starts from there")
    obstacles: Annotated[list[ObstacleBody], Field(max_length=MAX_OBSTACLES)] | None = Field(
        None, description="obstacles (as PUT /scene's) that admission checks with the scene; put into the scene by name once admitted")
    dry_run: bool = Field(False, description="admission only: no trial, no motion")

    model_config = STRICT_BODY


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

    async def get_manager() -> TrialManager:  # async: no thread-pool hop (/stop must not wait for one)
        return manager

    client_token = settings.secret("token")
    operator_token = settings.secret("operator_token")
    bearer = HTTPBearer(auto_error=False, description="the client or the operator token (see the endpoint)")
    Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]

    def _matches(credentials: HTTPAuthorizationCredentials | None, *tokens: str | None) -> bool:
        supplied = (credentials.credentials if credentials is not None else "").encode()
        # every configured token is compared (constant time each), whichever matches
        return any([hmac.compare_digest(supplied, t.encode()) for t in tokens if t is not None])

    async def require_token(credentials: Credentials) -> None:
        """The client token (when tokens are configured)."""
        if client_token is not None and not _matches(credentials, client_token):
            raise Unauthorized("unauthorized", "a valid bearer token is required")

    async def require_operator(credentials: Credentials) -> None:
        """The operator token (when tokens are configured)."""
        if operator_token is None:  # only possible with no client token either (settings)
            return
        if not _matches(credentials, operator_token):
            raise Forbidden("operator_token_required", "this endpoint needs the operator token")

    async def require_any_token(credentials: Credentials) -> None:
        """The client or the operator token (when tokens are configured)."""
        if client_token is not None and not _matches(credentials, client_token, operator_token):
            raise Unauthorized("unauthorized", "a valid bearer token is required")

    off_loopback = not is_loopback(settings.host)

    async def require_reader(credentials: Credentials) -> None:
        """Off loopback the read endpoints need the client or the operator token."""
        if off_loopback and not _matches(credentials, client_token, operator_token):
            raise Unauthorized("unauthorized", "a valid bearer token is required")

    def guard(check, needed: bool) -> list:
        # only where a token is needed: the OpenAPI schema then says which endpoints ask for
        # one (a bearer security requirement) in this configuration, and no more
        return [Depends(check)] if needed else []

    Manager = Annotated[TrialManager, Depends(get_manager)]
    Auth = guard(require_token, client_token is not None)
    Operator = guard(require_operator, operator_token is not None)
    AnyToken = guard(require_any_token, client_token is not None)
    Reader = guard(require_reader, off_loopback)

    # ------------------------------------------------------------- errors: one body
    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError):
        headers = {"Retry-After": str(exc.values["retry_after_s"])} if "retry_after_s" in exc.values else {}
        if isinstance(exc, Unauthorized):
            headers["WWW-Authenticate"] = "Bearer"  # RFC 7235: a 401 names the scheme it wants
        return StrictJSONResponse(exc.to_dict(), status_code=exc.status_code, headers=headers or None)

    @app.exception_handler(AdmissionError)
    async def _admission_error(request: Request, exc: AdmissionError):
        return StrictJSONResponse(exc.to_dict(), status_code=exc.status_code)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        # loc, msg and type only: never the input (it may be a header's value)
        errors = [{"loc": list(e.get("loc", [])), "msg": str(e.get("msg")), "type": e.get("type")} for e in exc.errors()]
        first = errors[0] if errors else {"loc": [], "msg": ""}
        where = ".".join(str(x) for x in first["loc"])
        return StrictJSONResponse(error_body("malformed", f"request does not match the schema: {where}: {first['msg']}",
                                             details=errors), status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        # Starlette's own answers (404 no such route, 405 method not allowed, ...)
        return StrictJSONResponse(error_body(status_error_code(exc.status_code), str(exc.detail)),
                                  status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(Exception)
    async def _internal_error(request: Request, exc: Exception):
        # a bug: logged with its traceback, answered without details
        log.error("internal_error", exc_info=exc, extra={"method": request.method, "path": request.url.path})
        return StrictJSONResponse(error_body("internal_error", "the service failed to answer this request; "
                                             "its log has the details"), status_code=500)

    # ---------------------------------------------------------------- reach
    reach = APIRouter(tags=["reach"])

    trial_links = {  # OpenAPI links: what a client (and Schemathesis's stateful tests) can do next
        "GetTrial": {"operationId": "get_trial", "parameters": {"trial_id": "$response.body#/trial_id"},
                     "description": "the trial's record"},
        "CancelTrial": {"operationId": "cancel_trial", "parameters": {"trial_id": "$response.body#/trial_id"},
                        "description": "cancel it"},
        "GetArchive": {"operationId": "get_archive", "parameters": {"trial_id": "$response.body#/trial_id"},
                       "description": "its MCAP archive once it has ended"},
    }
    record_links = {k: {**v, "parameters": {"trial_id": "$response.body#/id"}} for k, v in trial_links.items()}

    @reach.post("/reach", status_code=202, dependencies=Auth, operation_id="post_reach", responses={
        200: {"description": "`dry_run`: the admission report; `?wait=true`: the trial's final record "
                             "(`final`: true)", "links": record_links},
        202: {"description": "admitted: `trial_id`, `status`, `admission`, `result`; `?wait=true` that gave up "
                             "waiting: the record so far, `final`: false", "links": trial_links}})
    def post_reach(body: ReachBody, m: Manager,
                   wait: bool = Query(False, description="hold until the trial ends (200 with the final record; "
                                                         "202 with the record so far and final false if it did not "
                                                         "end in time)"),
                   idempotency_key: Annotated[str | None, Header(pattern=IDEMPOTENCY_KEY_PATTERN, description=(
                       "retries with the same key answer the first answer again (same status, same keys; header "
                       f"{REPLAYED_HEADER}: true); another body with it is 409 idempotency_key_reused"))] = None):
        req = ReachRequest(body.position, body.orientation, body.frame, body.controller, body.position_tolerance_m,
                           body.orientation_tolerance_rad, body.timeout_s, body.dry_run, body.settle,
                           body.settle_position_tolerance_m, body.settle_orientation_tolerance_rad,
                           body.settle_timeout_s, body.preempt, tuple(_obstacle_dicts(body.obstacles or [])))
        out, created = m.submit(req, idempotency_key)
        if body.dry_run:
            return StrictJSONResponse(out, status_code=200)
        headers = None if created else {REPLAYED_HEADER: "true"}
        if not created and out["status"] == "rejected":  # the first answer was the admission's refusal
            adm = dict(out["admission"] or {})
            values = {k: v for k, v in adm.items() if k not in ("error", "message")}
            refusal = AdmissionError(adm.get("error", "rejected"), adm.get("message", ""), **values,
                                     trial_id=out["trial_id"])
            return StrictJSONResponse(refusal.to_dict(), status_code=refusal.status_code, headers=headers)
        if wait:
            rec = m.wait(out["trial_id"], (body.timeout_s or settings.default_timeout_s)
                         + (body.settle_timeout_s or settings.settle_timeout_s) + 30.0)
            final = rec.status in TERMINAL
            return StrictJSONResponse({**rec.to_dict(), "final": final}, status_code=200 if final else 202,
                                      headers=headers)
        return StrictJSONResponse(out, status_code=202, headers=headers)

    # --------------------------------------------------------------- trials
    trials = APIRouter(prefix="/trials", tags=["trials"])

    @trials.get("", dependencies=Reader)
    def list_trials(m: Manager, limit: int = Query(100, ge=1, le=1000), offset: int = Query(0, ge=0, le=10**9),
                    status: Literal["queued", "running", "succeeded", "failed", "aborted", "rejected",
                                    "interrupted"] | None = None):
        return [r.to_dict() for r in m.store.list(limit, offset, status)]

    @trials.get("/{trial_id}", dependencies=Reader, operation_id="get_trial")
    def get_trial(trial_id: Annotated[str, Field(max_length=64)], m: Manager):
        return m.get(trial_id).to_dict()

    @trials.post("/{trial_id}/cancel", dependencies=Auth, operation_id="cancel_trial")
    def cancel_trial(trial_id: str, m: Manager):
        return m.cancel(trial_id).to_dict()

    @trials.get("/{trial_id}/archive", dependencies=Reader, operation_id="get_archive")
    def get_archive(trial_id: str, m: Manager):
        rec = m.get(trial_id)
        archives = (settings.runs_dir / "archives").resolve()
        if not rec.archive_path:
            raise NotFound("no_archive", "this trial has no archive", trial_id=trial_id)
        path = Path(rec.archive_path).resolve()
        if (rec.result or {}).get("archive_pruned"):
            raise Gone("archive_pruned", "the archive was deleted by the retention policy", trial_id=trial_id,
                       **rec.result["archive_pruned"])
        if archives not in path.parents or not path.is_file():  # never serve outside the archive folder
            raise NotFound("no_archive", "archive not available", trial_id=trial_id)
        if not (rec.result or {}).get("archive_complete"):
            raise Conflict("archive_not_ready", "the archive is still being written; retry shortly", trial_id=trial_id)
        return Response(path.read_bytes(), media_type="application/octet-stream",
                        headers={"Content-Disposition": f'attachment; filename="{trial_id}.mcap"'})

    @trials.get("/{trial_id}/events", dependencies=Reader, operation_id="trial_events")
    async def trial_events(trial_id: str, m: Manager):
        m.get(trial_id)

        async def stream():
            i = 0
            while True:
                new = m.events.since(trial_id, i)
                for ev in new:
                    yield f"event: {ev.get('event', 'message')}\ndata: {dumps_json(ev)}\n\n"
                i += len(new)
                if any(ev.get("event") == "end" for ev in new):
                    return
                rec = m.store.get(trial_id)
                if rec is not None and rec.status in ("succeeded", "failed", "aborted", "rejected", "interrupted") \
                        and not new and i == len(m.events.since(trial_id, 0)):
                    yield f"event: end\ndata: {json.dumps({'event': 'end', 'status': rec.status})}\n\n"
                    return
                await asyncio.sleep(0.05)

        return StreamingResponse(stream(), media_type="text/event-stream")

    # -------------------------------------------------------------- control
    control = APIRouter(tags=["control"])

    @control.post("/stop", dependencies=AnyToken)
    async def stop(m: Manager):
        # on the event loop, not the thread pool: answered at once however many ?wait=true
        # requests hold the pool's threads (m.stop only sets events and the latch)
        return m.stop()

    @control.post("/reset", dependencies=Operator)
    def reset(m: Manager):
        return m.reset(by="operator")

    @control.post("/engage", dependencies=Operator)
    def engage(m: Manager):
        running = m.running
        if running is not None:  # as /release: the arm is the trial's until it ends
            raise Conflict("trial_running", "a trial runs; cancel or stop it first", trial_id=running.trial_id)
        return m.request_engage()

    @control.post("/release", dependencies=Operator)
    def release(m: Manager):
        return m.request_release()

    @control.get("/state", dependencies=Reader)
    def state(m: Manager):
        return m.state()

    @control.get("/health")
    async def health():
        return {"status": "ok"}

    @control.get("/ready", dependencies=Reader, responses={
        503: {"description": "not ready: the same readiness report, `ready` false (not an error body)"}})
    def ready(m: Manager):
        r = m.readiness()
        return StrictJSONResponse(r, status_code=200 if r["ready"] else 503)

    @control.get("/metrics", response_class=PlainTextResponse, dependencies=Reader)
    def metrics(m: Manager):
        return PlainTextResponse(render_metrics(m), media_type="text/plain; version=0.0.4")

    # ---------------------------------------------------------------- scene
    scene = APIRouter(prefix="/scene", tags=["scene"])

    def _scene_call(fn):
        try:
            return fn()
        except (CollisionModelError, SceneError) as exc:
            error = getattr(exc, "error", "malformed")
            raise ServiceError(error, str(exc), **getattr(exc, "values", {})) from exc

    @scene.get("", dependencies=Reader)
    def get_scene(m: Manager):
        return m.scene.to_dict()

    @scene.put("", dependencies=Auth)
    def put_scene(body: SceneBody, m: Manager):
        obstacles = _scene_call(lambda: parse_obstacles(_obstacle_dicts(body.obstacles)))
        _scene_call(lambda: m.put_scene(obstacles))  # refused near the arm (409)
        return m.scene.to_dict()

    @scene.delete("/{name}", dependencies=Auth)
    def delete_obstacle(name: Annotated[str, Field(max_length=64)], m: Manager):
        if not m.scene.delete(name):
            raise NotFound("no_such_obstacle", f"the scene has no obstacle {name!r}", name=name)
        return m.scene.to_dict()

    app.include_router(reach)
    app.include_router(scene)
    app.include_router(trials)
    app.include_router(control)
    return app
