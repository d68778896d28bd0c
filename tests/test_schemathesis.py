"""Property-based API fuzzing against the service's own OpenAPI schema (Schemathesis).

Every answer, of every operation, for data that fits the schema (positive) and data that
does not (negative): never a 5xx (``/ready`` may say 503: not ready), every 4xx/5xx the
one error body ``{"error", "message", ...values}`` (``service.errors``; the schema declares
it, ``api.ErrorBody``, and ``response_schema_conformance`` holds each answer to the
schema), and negative data refused with a 4xx (``negative_data_rejection``). Then stateful
sequences along the schema's OpenAPI links (``POST /reach`` -> ``GET /trials/{id}``,
``POST /trials/{id}/cancel``, ``GET /trials/{id}/archive``), with the same checks.

The backend is the kinematic one in lock-step mode (the same loop, safety and store,
without physics). Cases per operation: G1REACH_FUZZ_EXAMPLES (default 40; 12 operations,
positive and negative -> about 1,000 cases per CI run); stateful scenarios:
G1REACH_FUZZ_SCENARIOS (default 40).
"""

import os
import tempfile
import warnings
import zlib

import hypothesis
import numpy as np

warnings.filterwarnings("ignore", category=DeprecationWarning)
import schemathesis  # noqa: E402  (a test dependency: missing means a broken install, not a skip)
from schemathesis.specs.openapi.checks import negative_data_rejection, response_schema_conformance  # noqa: E402

from arm import load_arm_model  # noqa: E402
from arm.kinematics import matrix_to_quat_wxyz  # noqa: E402
from service.api import create_app  # noqa: E402
from service.settings import load_settings  # noqa: E402
from service.trials import TrialManager  # noqa: E402

EXAMPLES = int(os.environ.get("G1REACH_FUZZ_EXAMPLES", "40"))
SCENARIOS = int(os.environ.get("G1REACH_FUZZ_SCENARIOS", "40"))

_runs = tempfile.mkdtemp(prefix="g1reach-fuzz-")
MANAGER = TrialManager(load_settings(runs_dir=_runs, backend="kinematic", realtime=False, telemetry=True,
                                     telemetry_process=False, rerun=False, queue_size=64,
                                     default_controller="minjerk"))
MANAGER.start()
APP = create_app(MANAGER)
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)
CASES = {"n": 0, "negative": 0, "5xx": [], "stateful": {}, "stateful_refusals": {}}

_p, _R = load_arm_model().fk(np.array([-0.6, 0.4, 0.1, 0.8, 0.2, 0.1, 0.0]))
#: A target the arm reaches (the stateful runs put it into some reaches, so that links
#: from an admitted trial lead somewhere).
REACHABLE = {"position": _p.tolist(), "orientation": matrix_to_quat_wxyz(_R).tolist(), "controller": "minjerk"}


def _may_be_5xx(path: str, status: int) -> bool:
    return status == 503 and path == "/ready"  # not ready (a fuzzed /stop latched a fault): the endpoint's answer


def check_answer(response, case) -> None:
    """No 5xx; every 4xx/5xx answers the one error body."""
    status = response.status_code
    if status >= 500 and not _may_be_5xx(case.path, status):
        CASES["5xx"].append((case.method, case.path, status, response.text[:200]))
    assert status < 500 or _may_be_5xx(case.path, status), \
        f"{case.method} {case.path} -> {status}: {response.text[:300]}"
    if status >= 400 and not (case.path == "/ready" and status == 503):
        body = response.json()
        assert isinstance(body, dict) and {"error", "message"} <= set(body) and "detail" not in body, \
            f"{case.method} {case.path} -> {status}: not the error body: {response.text[:300]}"
        assert isinstance(body["error"], str) and isinstance(body["message"], str)


@schema.parametrize()
@hypothesis.settings(max_examples=EXAMPLES, deadline=None,
                     suppress_health_check=list(hypothesis.HealthCheck), derandomize=True)
def test_api_never_answers_5xx_and_every_error_is_the_one_body(case):
    response = case.call()
    CASES["n"] += 1
    negative = case.meta is not None and case.meta.generation.mode.is_negative
    CASES["negative"] += negative
    check_answer(response, case)
    # the answer matches the schema's (every 4xx/5xx its ErrorBody); data outside the
    # schema is refused, never acted upon
    case.validate_response(response, checks=[response_schema_conformance]
                           + ([negative_data_rejection] if negative else []))


class APIWorkflow(schema.as_state_machine()):
    """Sequences along the OpenAPI links; some reaches target a reachable pose."""

    def setup(self) -> None:
        """Each scenario starts from a clean service (the fuzzing before, or the scenario
        before, may have stopped it, released it or filled its scene): reset, engaged, an
        empty scene, as an operator would leave it."""
        if MANAGER.latch.active:
            MANAGER.reset(by="operator")
        MANAGER.scene.replace([])
        if not MANAGER.engage_wanted:
            MANAGER.request_engage()

    def before_call(self, case) -> None:
        # which reaches become reachable ones: by a stable hash of the body (Python's hash() of
        # a str changes with every process, and so did the scenario), and without a generated
        # Idempotency-Key: the keys repeat across scenarios, and a key reused for another body
        # is refused (409 idempotency_key_reused: 13 of a CI run's reaches, none admitted)
        if case.method == "POST" and case.path == "/reach" and isinstance(case.body, dict) \
                and zlib.crc32(repr(sorted(case.body)).encode()) % 2 == 0:
            if case.headers:
                case.headers = {k: v for k, v in case.headers.items() if k.lower() != "idempotency-key"}
            case.body = {**case.body, **REACHABLE, "dry_run": False, "obstacles": None, "preempt": False}
            case.body = {k: v for k, v in case.body.items() if v is not None}
            case.body.pop("frame", None)
            for k in ("timeout_s", "settle_timeout_s"):
                if k in case.body:
                    case.body[k] = max(float(case.body[k]), 0.5)

    def after_call(self, response, case) -> None:
        key = (case.method, case.path, response.status_code)
        CASES["stateful"][key] = CASES["stateful"].get(key, 0) + 1
        if case.path == "/reach" and response.status_code == 409:  # why, for a failure's message
            why = response.json().get("error")
            CASES["stateful_refusals"][why] = CASES["stateful_refusals"].get(why, 0) + 1

    def validate_response(self, response, case, additional_checks=None, **kwargs) -> None:
        check_answer(response, case)
        case.validate_response(response, checks=[response_schema_conformance])


def test_stateful_sequences_follow_the_links_and_keep_the_promises():
    APIWorkflow.run(settings=hypothesis.settings(max_examples=SCENARIOS, stateful_step_count=6, deadline=None,
                                                 suppress_health_check=list(hypothesis.HealthCheck),
                                                 derandomize=True))
    seen = CASES["stateful"]
    admitted = sum(n for (m, p, s), n in seen.items() if (m, p, s) == ("POST", "/reach", 202))
    followed = {(m, p) for (m, p, s), n in seen.items() if "{trial_id}" in p and s < 400}
    why = {"calls": seen, "POST /reach 409 by error": CASES["stateful_refusals"]}
    assert admitted > 0, why
    # a link from an admitted trial was followed to an existing trial (not a fuzzed id's 404)
    assert ("GET", "/trials/{trial_id}") in followed, why


def test_the_links_are_in_the_schema():
    spec = APP.openapi()
    links = spec["paths"]["/reach"]["post"]["responses"]["202"]["links"]
    assert {v["operationId"] for v in links.values()} >= {"get_trial", "cancel_trial", "get_archive"}
    ops = {op.get("operationId") for path in spec["paths"].values() for op in path.values()}
    assert {v["operationId"] for v in links.values()} <= ops


def teardown_module(module):
    print(f"\nschemathesis: {CASES['n']} generated cases ({CASES['negative']} negative), "
          f"{len(CASES['5xx'])} answered 5xx; stateful calls: {sum(CASES['stateful'].values())}")
    MANAGER.close()
