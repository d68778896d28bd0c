"""``POST /reach``: admission, and optionally the wait for the trial's end."""

from typing import Annotated

from fastapi import APIRouter, Header, Query

from safety.admission import AdmissionError
from service.deps import Guards, Manager, Settings
from service.requests import ReachRequest
from service.schemas import StrictJSONResponse, ReachBody, obstacle_dicts
from service.store import TERMINAL

#: ``Idempotency-Key``: 1-128 printable ASCII characters (space to tilde).
IDEMPOTENCY_KEY_PATTERN = r"^[ -~]{1,128}$"

#: Header of an idempotent replay (the answer of an earlier request with that key).
REPLAYED_HEADER = "Idempotent-Replayed"

#: OpenAPI links: what a client (and Schemathesis's stateful tests) can do next.
TRIAL_LINKS = {
    "GetTrial": {"operationId": "get_trial", "parameters": {"trial_id": "$response.body#/trial_id"},
                 "description": "the trial's record"},
    "CancelTrial": {"operationId": "cancel_trial", "parameters": {"trial_id": "$response.body#/trial_id"},
                    "description": "cancel it"},
    "GetArchive": {"operationId": "get_archive", "parameters": {"trial_id": "$response.body#/trial_id"},
                   "description": "its MCAP archive once it has ended"},
}
RECORD_LINKS = {k: {**v, "parameters": {"trial_id": "$response.body#/id"}} for k, v in TRIAL_LINKS.items()}


def post_reach(body: ReachBody, m: Manager, settings: Settings,
               wait: bool = Query(False, description="hold until the trial ends (200 with the final record; "
                                                     "202 with the record so far and final false if it did not "
                                                     "end in time)"),
               idempotency_key: Annotated[str | None, Header(pattern=IDEMPOTENCY_KEY_PATTERN, description=(
                   "retries with the same key answer the first answer again (same status, same keys; header "
                   f"{REPLAYED_HEADER}: true); another body with it is 409 idempotency_key_reused"))] = None):
    req = ReachRequest(body.position, body.orientation, body.frame, body.controller, body.position_tolerance_m,
                       body.orientation_tolerance_rad, body.timeout_s, body.dry_run, body.settle,
                       body.settle_position_tolerance_m, body.settle_orientation_tolerance_rad,
                       body.settle_timeout_s, body.preempt, tuple(obstacle_dicts(body.obstacles or [])),
                       max_duration_s=body.max_duration_s,
                       ik_seed_rad=None if body.ik_seed_rad is None else tuple(body.ik_seed_rad))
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


def build(guards: Guards) -> APIRouter:
    router = APIRouter(tags=["reach"])
    router.add_api_route("/reach", post_reach, methods=["POST"], status_code=202, dependencies=guards.auth,
                         operation_id="post_reach", responses={
                             200: {"description": "`dry_run`: the admission report; `?wait=true`: the trial's final "
                                                  "record (`final`: true)", "links": RECORD_LINKS},
                             202: {"description": "admitted: `trial_id`, `status`, `admission`, `result`; "
                                                  "`?wait=true` that gave up waiting: the record so far, `final`: "
                                                  "false", "links": TRIAL_LINKS}})
    return router
