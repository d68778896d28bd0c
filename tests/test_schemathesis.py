"""Property-based API fuzzing against the service's own OpenAPI schema: never a 5xx.

The backend is the kinematic one in lock-step mode (stubbed for speed: the same loop,
safety and store, without physics). Cases per operation: G1REACH_FUZZ_EXAMPLES
(default 40; 12 operations -> about 480 cases per CI run; the README's full run uses
100 per operation, over 1,000 cases).
"""

import os
import tempfile
import warnings

import hypothesis
import pytest

warnings.filterwarnings("ignore", category=DeprecationWarning)
import schemathesis  # noqa: E402  (a test dependency: missing means a broken install, not a skip)

from service.api import create_app  # noqa: E402
from service.settings import load_settings  # noqa: E402
from service.trials import TrialManager  # noqa: E402

EXAMPLES = int(os.environ.get("G1REACH_FUZZ_EXAMPLES", "40"))

_runs = tempfile.mkdtemp(prefix="g1reach-fuzz-")
MANAGER = TrialManager(load_settings(runs_dir=_runs, backend="kinematic", realtime=False, telemetry=False,
                                     rerun=False, queue_size=64))
MANAGER.start()
APP = create_app(MANAGER)
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)
CASES = {"n": 0, "5xx": []}


@schema.parametrize()
@hypothesis.settings(max_examples=EXAMPLES, deadline=None,
                     suppress_health_check=list(hypothesis.HealthCheck), derandomize=True)
def test_api_never_answers_5xx(case):
    response = case.call()
    CASES["n"] += 1
    if response.status_code >= 500 and not (response.status_code == 503 and case.path == "/ready"):
        CASES["5xx"].append((case.method, case.path, response.status_code, response.text[:200]))
    assert response.status_code < 500 or (response.status_code == 503 and case.path == "/ready"), \
        f"{case.method} {case.path} -> {response.status_code}: {response.text[:300]}"


def teardown_module(module):
    print(f"\nschemathesis: {CASES['n']} generated cases, {len(CASES['5xx'])} answered 5xx")
    MANAGER.close()
