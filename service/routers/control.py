"""Control and health: ``/stop``, ``/reset``, ``/engage``, ``/release``, ``/state``,
``/health``, ``/ready``, ``/metrics``."""

from fastapi import APIRouter
from fastapi.responses import PlainTextResponse

from service.deps import Guards, Manager
from service.errors import Conflict
from service.metrics import render_metrics
from service.schemas import StrictJSONResponse


async def stop(m: Manager):
    # on the event loop, not the thread pool: answered at once however many ?wait=true
    # requests hold the pool's threads (m.stop only sets events and the latch)
    return m.stop()


def reset(m: Manager):
    return m.reset(by="operator")


def engage(m: Manager):
    running = m.running
    if running is not None:  # as /release: the arm is the trial's until it ends
        raise Conflict("trial_running", "a trial runs; cancel or stop it first", trial_id=running.trial_id)
    return m.request_engage()


def release(m: Manager):
    return m.request_release()


def state(m: Manager):
    return m.state()


async def health():
    return {"status": "ok"}


def ready(m: Manager):
    r = m.readiness()
    return StrictJSONResponse(r, status_code=200 if r["ready"] else 503)


def metrics(m: Manager):
    return PlainTextResponse(render_metrics(m), media_type="text/plain; version=0.0.4")


def build(guards: Guards) -> APIRouter:
    router = APIRouter(tags=["control"])
    router.add_api_route("/stop", stop, methods=["POST"], dependencies=guards.any_token)
    router.add_api_route("/reset", reset, methods=["POST"], dependencies=guards.operator)
    router.add_api_route("/engage", engage, methods=["POST"], dependencies=guards.operator)
    router.add_api_route("/release", release, methods=["POST"], dependencies=guards.operator)
    router.add_api_route("/state", state, methods=["GET"], dependencies=guards.reader)
    router.add_api_route("/health", health, methods=["GET"])
    router.add_api_route("/ready", ready, methods=["GET"], dependencies=guards.reader, responses={
        503: {"description": "not ready: the same readiness report, `ready` false (not an error body)"}})
    router.add_api_route("/metrics", metrics, methods=["GET"], response_class=PlainTextResponse,
                         dependencies=guards.reader)
    return router
