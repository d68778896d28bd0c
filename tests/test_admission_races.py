"""Races around admission (issue 25, items 1 and 8).

1. A fault that latches at any moment between a reach's request and its first tick aborts
   it, even when an operator has reset the fault by then: nothing admitted before a fault
   runs after the reset.
8. Backpressure before work: a full queue answers 429 at once (no IK, no path check), and
   admissions in progress are bounded (429 ``admission_busy`` with ``Retry-After``).

The admission worker is the real one; :class:`HookedAdmission` runs a hook in the
submitting thread just before each admission job, which is where the tests open their
windows (a fault, a gate that holds admissions back).
"""

import threading
import time
import warnings

import numpy as np
import pytest

warnings.filterwarnings("ignore", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402

from arm import load_arm_model  # noqa: E402
from arm.kinematics import matrix_to_quat_wxyz  # noqa: E402
from service.admission_worker import admission_job  # noqa: E402
from service.api import create_app  # noqa: E402
from service.settings import load_settings  # noqa: E402
from service.trials import QueueFull, ReachRequest, TrialManager  # noqa: E402
from tests.realtime_helpers import wait_until  # noqa: E402
from tests.service_helpers import Q_FAR, Q_REACHABLE, reachable_body  # noqa: E402

ARM = load_arm_model()


def reach_body(q=Q_REACHABLE, **extra):
    return reachable_body(q, controller="minjerk", **extra)


def reach_request(q=Q_REACHABLE, **extra) -> ReachRequest:
    p, R = ARM.fk(q)
    return ReachRequest(p.tolist(), matrix_to_quat_wxyz(R).tolist(), controller="minjerk", **extra)


class HookedAdmission:
    """The manager's admission executor, with ``before()`` called in the submitting thread
    before each admission job is handed to the worker process; ``calls`` counts them."""

    def __init__(self, inner, before=None) -> None:
        self.inner, self.before, self.calls = inner, before, 0
        self._lock = threading.Lock()

    def submit(self, fn, *args, **kwargs):
        if fn is admission_job:
            with self._lock:
                self.calls += 1
            if self.before is not None:
                self.before()
        return self.inner.submit(fn, *args, **kwargs)

    def shutdown(self, **kwargs):
        self.inner.shutdown(**kwargs)


@pytest.fixture()
def make_manager(tmp_path):
    made = []

    def make(**opts):
        settings = dict(runs_dir=tmp_path / f"runs{len(made)}", realtime=False, telemetry=False, rerun=False,
                        backend="kinematic")
        settings.update(opts)
        m = TrialManager(load_settings(**settings))
        m.start()
        made.append(m)
        return m

    yield make
    for m in made:
        m.close()




# ---------------------------------------------------------------------------- item 1
def test_a_fault_latched_and_reset_during_admission_refuses_the_reach(make_manager):
    """The issue's single reach with /stop 20-150 ms later and then /reset: the fault comes
    and goes while the admission runs. The reach is refused (409 fault_latched) and never
    moves the arm, though the latch is clear again when its admission ends."""
    m = make_manager()
    m._admission = HookedAdmission(m._admission, before=lambda: (m.stop(), m.reset()))
    c = TestClient(create_app(m))
    q_before = m.backend.read_state().q_rad.copy()
    r = c.post("/reach?wait=true", json=reach_body())
    assert r.status_code == 409, r.text
    body = r.json()
    assert body["error"] == "fault_latched" and body["fault"] == "stopped" and body["still_latched"] is False
    assert not m.latch.active  # the operator's reset stands: the next reach is welcome
    time.sleep(0.2)  # 20 lock-step periods for anything queued to start
    assert m.counters["trials_started"] == 0
    assert [t.status for t in m.store.list(100, 0, None)] == []
    np.testing.assert_array_equal(m.backend.read_state().q_rad, q_before)
    m._admission.before = None
    after = c.post("/reach?wait=true", json=reach_body())
    assert after.status_code == 200 and after.json()["status"] == "succeeded", after.text


def test_a_fault_between_admission_and_enqueue_aborts_the_queued_reach_at_its_start(make_manager):
    """The narrowest window: the fault latches (and is reset) after the reach passed every
    check and before it is in the queue, so the latch's queue purge cannot see it. It is
    aborted as it enters the queue (its fault generation moved; the control thread's start
    check is the backstop); ?wait=true answers the final record."""
    m = make_manager()
    put = m.queue.put_nowait

    def put_after_a_fault(job):
        m.stop()
        m.reset()
        put(job)

    m.queue.put_nowait = put_after_a_fault
    c = TestClient(create_app(m))
    q_before = m.backend.read_state().q_rad.copy()
    r = c.post("/reach?wait=true", json=reach_body())
    assert r.status_code == 200, r.text
    rec = r.json()
    assert rec["status"] == "aborted" and rec["reason"] == "fault_latched:stopped", rec
    assert m.counters["trials_started"] == 0
    np.testing.assert_array_equal(m.backend.read_state().q_rad, q_before)
    m.queue.put_nowait = put
    after = c.post("/reach?wait=true", json=reach_body())
    assert after.json()["status"] == "succeeded", after.text


def test_a_fault_latched_while_queued_behind_a_trial_aborts_it_and_reset_starts_nothing(make_manager):
    """The issue's 30 concurrent reaches, /stop, /reset, small: a trial runs, two wait, /stop,
    /reset: the waiting ones end aborted (fault_latched:stopped) and nothing starts after
    the reset."""
    m = make_manager(realtime=True)
    c = TestClient(create_app(m))
    first = c.post("/reach", json=reach_body(q=Q_FAR, timeout_s=5))
    assert first.status_code == 202, first.text
    assert wait_until(lambda: m.running is not None)
    waiting = [c.post("/reach", json=reach_body(q=q)).json()["trial_id"] for q in (Q_REACHABLE, Q_REACHABLE + 0.05)]
    c.post("/stop")
    assert wait_until(lambda: m.running is None)
    assert c.post("/reset").status_code == 200
    started = m.counters["trials_started"]
    time.sleep(0.3)  # 30 control periods
    assert m.counters["trials_started"] == started == 1
    for tid in waiting:
        rec = m.wait(tid, 5)
        assert rec.status == "aborted" and rec.reason == "fault_latched:stopped", rec


# ---------------------------------------------------------------------------- item 8
def test_a_full_queue_refuses_at_once_without_admission_work(make_manager):
    """queue_size 0 and a trial running: the next reach is 429 queue_full before any IK or
    path check (the admission worker never sees it)."""
    m = make_manager(realtime=True, queue_size=0)
    m._admission = hooked = HookedAdmission(m._admission)
    c = TestClient(create_app(m))
    assert c.post("/reach", json=reach_body(q=Q_FAR, timeout_s=5)).status_code == 202
    assert wait_until(lambda: m.running is not None)
    assert hooked.calls == 1
    r = c.post("/reach", json=reach_body())
    assert r.status_code == 429 and r.json()["error"] == "queue_full", r.text
    assert int(r.headers["Retry-After"]) >= 1
    assert hooked.calls == 1  # refused before admission


def _submit_all(m, requests):
    """Submit each request in its own thread; returns [(outcome, seconds to answer)]."""
    out = [None] * len(requests)

    def one(i, req):
        t0 = time.monotonic()
        try:
            body, _ = m.submit(req)
            out[i] = ("ok", body.get("status", "dry_run"), time.monotonic() - t0)
        except QueueFull as exc:
            out[i] = (exc.error, exc.values.get("retry_after_s"), time.monotonic() - t0)
        except Exception as exc:  # noqa: BLE001 - reported by the assertions
            out[i] = (repr(exc), None, time.monotonic() - t0)

    threads = [threading.Thread(target=one, args=(i, r), daemon=True) for i, r in enumerate(requests)]
    for t in threads:
        t.start()
    return threads, out


#: How long a refusal may take while the admissions ahead of it are held [s] (chosen: a
#: refusal is a few dictionary reads under a lock; 2 s leaves room for this 2-core VM's
#: scheduling while being far below the 6.8 s the issue measured and the hold itself).
REFUSAL_LATENCY_LIMIT_S = 2.0


def test_concurrent_reaches_beyond_the_queue_are_refused_while_admissions_are_held(make_manager):
    """queue_size 1, nothing running: 2 slots. 12 concurrent reaches while the admission
    worker is held: 10 are refused (429 queue_full) at once, without waiting for the 2
    admissions in progress; released, those 2 are queued."""
    m = make_manager(queue_size=1)
    gate = threading.Event()
    m._admission = hooked = HookedAdmission(m._admission, before=lambda: gate.wait(30))
    threads, out = _submit_all(m, [reach_request(q=Q_REACHABLE + 0.01 * i) for i in range(12)])
    try:
        assert wait_until(lambda: sum(o is not None for o in out) >= 10, REFUSAL_LATENCY_LIMIT_S + 3), out
        refused = [o for o in out if o is not None]
        assert len(refused) == 10 and all(o[0] == "queue_full" and o[1] >= 1 for o in refused), out
        assert max(o[2] for o in refused) < REFUSAL_LATENCY_LIMIT_S, out
        assert hooked.calls == 2
    finally:
        gate.set()
        for t in threads:
            t.join(30)
    assert sorted(o[0] for o in out).count("ok") == 2, out


def test_dry_runs_beyond_the_admission_bound_are_refused_with_retry_after(make_manager):
    """Dry runs take no queue slot, but admissions in progress are bounded (queue_size + 1
    + ADMISSIONS_EXTRA_IN_FLIGHT): beyond it, 429 admission_busy at once, over HTTP with a
    Retry-After header."""
    import service.admission_queue

    m = make_manager(queue_size=1)
    limit = 1 + 1 + getattr(service.admission_queue, "ADMISSIONS_EXTRA_IN_FLIGHT", 3)  # 3: the documented default
    gate = threading.Event()
    m._admission = hooked = HookedAdmission(m._admission, before=lambda: gate.wait(30))
    threads, out = _submit_all(m, [reach_request(dry_run=True) for _ in range(limit + 3)])
    try:
        assert wait_until(lambda: sum(o is not None for o in out) >= 3, REFUSAL_LATENCY_LIMIT_S + 3), out
        refused = [o for o in out if o is not None]
        assert len(refused) == 3 and all(o[0] == "admission_busy" for o in refused), out
        r = TestClient(create_app(m)).post("/reach", json=reach_body(dry_run=True))
        assert r.status_code == 429 and r.json()["error"] == "admission_busy", r.text
        assert r.json()["limit"] == limit and int(r.headers["Retry-After"]) >= 1
        assert hooked.calls == limit
    finally:
        gate.set()
        for t in threads:
            t.join(30)
    assert [o[0] for o in out].count("ok") == limit, out
