"""``/trials``: the records, a trial's archive, its progress events (SSE), cancel."""

import asyncio
import json
from pathlib import Path
from typing import Annotated, Literal

from fastapi import APIRouter, Query
from fastapi.responses import Response, StreamingResponse
from pydantic import Field

from service.deps import Guards, Manager, Settings
from service.errors import Conflict, Gone, NotFound
from telemetry.archive import dumps_json


def list_trials(m: Manager, limit: int = Query(100, ge=1, le=1000), offset: int = Query(0, ge=0, le=10**9),
                status: Literal["queued", "running", "succeeded", "failed", "aborted", "rejected",
                                "interrupted"] | None = None):
    return [r.to_dict() for r in m.store.list(limit, offset, status)]


def get_trial(trial_id: Annotated[str, Field(max_length=64)], m: Manager):
    return m.get(trial_id).to_dict()


def cancel_trial(trial_id: str, m: Manager):
    return m.cancel(trial_id).to_dict()


def get_archive(trial_id: str, m: Manager, settings: Settings):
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


def build(guards: Guards) -> APIRouter:
    router = APIRouter(prefix="/trials", tags=["trials"])
    router.add_api_route("", list_trials, methods=["GET"], dependencies=guards.reader)
    router.add_api_route("/{trial_id}", get_trial, methods=["GET"], dependencies=guards.reader,
                         operation_id="get_trial")
    router.add_api_route("/{trial_id}/cancel", cancel_trial, methods=["POST"], dependencies=guards.auth,
                         operation_id="cancel_trial")
    router.add_api_route("/{trial_id}/archive", get_archive, methods=["GET"], dependencies=guards.reader,
                         operation_id="get_archive")
    router.add_api_route("/{trial_id}/events", trial_events, methods=["GET"], dependencies=guards.reader,
                         operation_id="trial_events")
    return router
