"""HTTP API (FastAPI; OpenAPI at /docs): routers per resource, one exception handler.

Endpoints that move the arm or change state need ``Authorization: Bearer <token>`` when
a token is configured (constant-time comparison). Request bodies are size-limited.
"""


import asyncio
import contextlib
import hmac
import json
import math
from pathlib import Path
from typing import Annotated, Literal, Union

from fastapi import APIRouter, Depends, FastAPI, Header, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response, StreamingResponse
from pydantic import BaseModel, Field, field_validator
from starlette.middleware.base import BaseHTTPMiddleware

from safety.admission import AdmissionError
from service.archive import dumps_json
from service.metrics import render_metrics
from arm.collision import CollisionModelError
from service.scene import MAX_OBSTACLES, SceneError, parse_obstacles
from service.settings import _is_loopback
from service.trials import Conflict, Forbidden, Gone, NotFound, ReachRequest, ServiceError, TrialManager

Coordinate = Annotated[float, Field(ge=-10.0, le=10.0)]
Point = Annotated[list[Coordinate], Field(min_length=3, max_length=3, description="[m], pelvis frame")]
Length = Annotated[float, Field(gt=0.0, le=5.0)]


class _ObstacleBody(BaseModel):
    name: str = Field(..., min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:-]+$", description="unique in the scene")
    ttl_s: float | None = Field(None, gt=0, le=86_400, description="the obstacle lapses after this long [s] (default: never)")
    model_config = {"extra": "forbid"}

    @field_validator("*", mode="after")
    @classmethod
    def _finite(cls, v):
        values = v if isinstance(v, list) else [v]
        if any(isinstance(x, float) and not math.isfinite(x) for x in values):
            raise ValueError("must be finite numbers")
        return v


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
    model_config = {"extra": "forbid"}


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
    timeout_s: float | None = Field(None, gt=0, le=30, description="timeout of the first entry into the tolerance [s] (default 3)")
    settle: bool | None = Field(None, description="settle after the first entry (default: the service setting, true); false: the paper's stop at first entry")
    settle_position_tolerance_m: float | None = Field(None, gt=0, le=0.2, description="settle position tolerance [m] (default 0.005)")
    settle_orientation_tolerance_rad: float | None = Field(None, gt=0, le=1.0, description="settle orientation tolerance [rad] (default 0.0262 = 1.5 deg)")
    settle_timeout_s: float | None = Field(None, gt=0, le=30, description="longest settle after the first entry [s] (default 3)")
    preempt: bool = Field(False, description="replace the running reach now: it stops where it is (no fault) and this one starts from there")
    obstacles: Annotated[list[ObstacleBody], Field(max_length=MAX_OBSTACLES)] | None = Field(
        None, description="obstacles (as PUT /scene's) that admission checks with the scene; put into the scene by name once admitted")
    dry_run: bool = Field(False, description="admission only: no trial, no motion")

    model_config = {"extra": "forbid"}

    @field_validator("position", "orientation")
    @classmethod
    def _finite(cls, v: list[float]) -> list[float]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("must be finite numbers")
        return v


class BodyLimit(BaseHTTPMiddleware):
    def __init__(self, app, max_bytes: int) -> None:
        super().__init__(app)
        self.max_bytes = max_bytes

    async def dispatch(self, request: Request, call_next):
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_bytes):
            return StrictJSONResponse({"error": "body_too_large", "limit_bytes": self.max_bytes}, status_code=413)
        if request.method in ("POST", "PUT", "PATCH"):
            body = await request.body()
            if len(body) > self.max_bytes:
                return StrictJSONResponse({"error": "body_too_large", "limit_bytes": self.max_bytes}, status_code=413)
        return await call_next(request)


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
                  description="Energy-aware reaching for the Unitree G1 left arm: admission, trials, telemetry.")
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)

    async def get_manager() -> TrialManager:  # async: no thread-pool hop (/stop must not wait for one)
        return manager

    async def require_token(authorization: Annotated[str | None, Header()] = None) -> None:
        if settings.token is None:
            return
        supplied = (authorization or "").removeprefix("Bearer ").strip()
        if not hmac.compare_digest(supplied.encode(), settings.token.encode()):
            raise ServiceError("unauthorized", "a valid bearer token is required")

    async def require_operator(authorization: Annotated[str | None, Header()] = None) -> None:
        if settings.operator_token is None:  # only possible with no client token either (settings)
            return
        supplied = (authorization or "").removeprefix("Bearer ").strip()
        if not hmac.compare_digest(supplied.encode(), settings.operator_token.encode()):
            raise Forbidden("operator_token_required", "this endpoint needs the operator token")

    off_loopback = not _is_loopback(settings.host)

    async def require_reader(authorization: Annotated[str | None, Header()] = None) -> None:
        """Off loopback the read endpoints need the client or the operator token."""
        if not off_loopback:
            return
        supplied = (authorization or "").removeprefix("Bearer ").strip().encode()
        if not any(t is not None and hmac.compare_digest(supplied, t.encode())
                   for t in (settings.token, settings.operator_token)):
            raise ServiceError("unauthorized", "a valid bearer token is required")

    Manager = Annotated[TrialManager, Depends(get_manager)]
    Auth = [Depends(require_token)]
    Operator = [Depends(require_operator)]
    Reader = [Depends(require_reader)]

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError):
        code = 401 if exc.error == "unauthorized" else exc.status_code
        headers = {"Retry-After": str(exc.values["retry_after_s"])} if "retry_after_s" in exc.values else None
        return StrictJSONResponse(exc.to_dict(), status_code=code, headers=headers)

    @app.exception_handler(AdmissionError)
    async def _admission_error(request: Request, exc: AdmissionError):
        return StrictJSONResponse(exc.to_dict(), status_code=exc.status_code)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        errors = [{"loc": list(e.get("loc", [])), "msg": str(e.get("msg")), "type": e.get("type")} for e in exc.errors()]
        return StrictJSONResponse({"error": "malformed", "message": "request does not match the schema",
                                   "details": errors}, status_code=422)

    # ---------------------------------------------------------------- reach
    reach = APIRouter(tags=["reach"])

    @reach.post("/reach", status_code=202, dependencies=Auth)
    def post_reach(body: ReachBody, m: Manager, wait: bool = Query(False, description="hold until the trial ends"),
                   idempotency_key: Annotated[str | None, Header(max_length=128)] = None):
        req = ReachRequest(body.position, body.orientation, body.frame, body.controller, body.position_tolerance_m,
                           body.orientation_tolerance_rad, body.timeout_s, body.dry_run, body.settle,
                           body.settle_position_tolerance_m, body.settle_orientation_tolerance_rad,
                           body.settle_timeout_s, body.preempt, tuple(_obstacle_dicts(body.obstacles or [])))
        out, created = m.submit(req, idempotency_key)
        if body.dry_run:
            return StrictJSONResponse(out, status_code=200)
        if wait and out["status"] not in ("succeeded", "failed", "aborted", "rejected", "interrupted"):
            rec = m.wait(out["trial_id"], (body.timeout_s or settings.default_timeout_s)
                         + (body.settle_timeout_s or settings.settle_timeout_s) + 30.0)
            return StrictJSONResponse(rec.to_dict(), status_code=200)
        return StrictJSONResponse(out, status_code=202 if created else 200)

    # --------------------------------------------------------------- trials
    trials = APIRouter(prefix="/trials", tags=["trials"])

    @trials.get("", dependencies=Reader)
    def list_trials(m: Manager, limit: int = Query(100, ge=1, le=1000), offset: int = Query(0, ge=0, le=10**9),
                    status: Literal["queued", "running", "succeeded", "failed", "aborted", "rejected",
                                    "interrupted"] | None = None):
        return [r.to_dict() for r in m.store.list(limit, offset, status)]

    @trials.get("/{trial_id}", dependencies=Reader)
    def get_trial(trial_id: Annotated[str, Field(max_length=64)], m: Manager):
        return m.get(trial_id).to_dict()

    @trials.post("/{trial_id}/cancel", dependencies=Auth)
    def cancel_trial(trial_id: str, m: Manager):
        return m.cancel(trial_id).to_dict()

    @trials.get("/{trial_id}/archive", dependencies=Reader)
    def get_archive(trial_id: str, m: Manager):
        rec = m.get(trial_id)
        archives = (settings.runs_dir / "archives").resolve()
        if not rec.archive_path:
            raise ServiceError("no_archive", "this trial has no archive", trial_id=trial_id)
        path = Path(rec.archive_path).resolve()
        if (rec.result or {}).get("archive_pruned"):
            raise Gone("archive_pruned", "the archive was deleted by the retention policy", trial_id=trial_id,
                       **rec.result["archive_pruned"])
        if archives not in path.parents or not path.is_file():  # never serve outside the archive folder
            raise ServiceError("no_archive", "archive not available", trial_id=trial_id)
        if not (rec.result or {}).get("archive_complete"):
            raise Conflict("archive_not_ready", "the archive is still being written; retry shortly", trial_id=trial_id)
        return Response(path.read_bytes(), media_type="application/octet-stream",
                        headers={"Content-Disposition": f'attachment; filename="{trial_id}.mcap"'})

    @trials.get("/{trial_id}/events", dependencies=Reader)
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

    @control.post("/stop", dependencies=Auth)
    async def stop(m: Manager):
        # on the event loop, not the thread pool: answered at once however many ?wait=true
        # requests hold the pool's threads (m.stop only sets events and the latch)
        return m.stop()

    @control.post("/reset", dependencies=Operator)
    def reset(m: Manager):
        return m.reset(by="operator")

    @control.post("/engage", dependencies=Auth)
    def engage(m: Manager):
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

    @control.get("/ready", dependencies=Reader)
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
        _scene_call(lambda: m.scene.replace(obstacles))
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
