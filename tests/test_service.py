"""End-to-end tests of the reach service against the in-process MuJoCo backend."""

import threading
import time
import warnings

import numpy as np
import pytest

warnings.filterwarnings("ignore", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402

from arm import load_arm_model  # noqa: E402
from arm.kinematics import matrix_to_quat_wxyz  # noqa: E402
from service.api import create_app  # noqa: E402
from service.settings import UnsafeSettingsError, load_settings  # noqa: E402
from service.trials import ReachRequest, TrialManager  # noqa: E402
from tests.realtime_helpers import wait_until  # noqa: E402

ARM = load_arm_model()
Q_REACHABLE = np.array([-0.6, 0.4, 0.1, 0.8, 0.2, 0.1, 0.0])
Q_FAR = np.array([-1.4, 0.2, 0.0, 0.3, 0.0, 0.0, 0.0])  # ~1 s of min-jerk from q = 0


def reachable_body(q=Q_REACHABLE, **extra):
    p, R = ARM.fk(q)
    return {"position": p.tolist(), "orientation": matrix_to_quat_wxyz(R).tolist(), **extra}


#: A lock-step manager is settled when neither its tick count nor the backend's sample
#: changed for this long [s] (chosen: a hold tick takes ~1 ms here; 0.1 s is 100 of them).
SETTLED_WINDOW_S = 0.1


def _settled(m, timeout_s: float = 5.0) -> None:
    """Wait for the start-up ticks (engage, the first hold) to finish: a test's "before"
    reading is then the settled arm, not one tick short."""
    t_end = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < t_end:
        now = (m.controller.ticks, m.backend.read_state().seq)
        if now == last:
            return
        last = now
        time.sleep(SETTLED_WINDOW_S)


@pytest.fixture()
def service(tmp_path, request):
    opts = dict(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False)
    opts.update(getattr(request, "param", {}))
    m = TrialManager(load_settings(**opts))
    m.start()
    if not m.settings.realtime:
        _settled(m)
    client = TestClient(create_app(m))
    yield m, client
    m.close()


def test_reachable_target_succeeds_with_energy(service):
    m, c = service
    r = c.post("/reach?wait=true", json=reachable_body())
    assert r.status_code == 200, r.text
    rec = r.json()
    assert rec["status"] == "succeeded", rec
    res = rec["result"]
    assert res["success"] and res["energy_j"] > 0
    assert set(res["energy_terms_j"]) == {"mechanical", "copper", "coulomb", "viscous", "interaction"}
    assert res["final_position_error_m"] < 0.04 and len(res["peak_torque_nm"]) == 7
    assert rec["admission"]["ik_position_residual_m"] < 0.02
    assert rec["admission"]["predicted_minjerk"]["energy_j"] > 0
    listed = c.get("/trials").json()
    assert [t["id"] for t in listed] == [rec["id"]]
    assert c.get(f"/trials/{rec['id']}").json()["status"] == "succeeded"


@pytest.mark.parametrize("service", [{"telemetry": True}], indirect=True)
def test_archive_is_readable_with_every_channel(service, tmp_path):
    from mcap.reader import make_reader

    m, c = service
    rec = c.post("/reach?wait=true", json=reachable_body(controller="policy")).json()
    assert rec["status"] == "succeeded"
    m.telemetry.wait_idle()
    r = c.get(f"/trials/{rec['id']}/archive")
    assert r.status_code == 200
    path = tmp_path / "a.mcap"
    path.write_bytes(r.content)
    counts, meta, attachments = {}, {}, []
    with path.open("rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        meta = {m_.name: m_.metadata for m_ in reader.iter_metadata()}
        attachments = [a.name for a in reader.iter_attachments()]
    ticks = rec["result"]["ticks"]
    for topic in ("/joint_state", "/command", "/power", "/tracking", "/loop_timing", "/ee/pose", "/tf",
                  "/policy/observation", "/policy/action"):
        assert counts.get(topic) == ticks, (topic, counts)
    for topic in ("/ee/target", "/result", "/events"):
        assert counts.get(topic, 0) >= 1, topic
    assert "trial" in meta and meta["trial"]["trial_id"] == rec["id"]
    assert len(attachments) >= 2


def test_minjerk_controller_by_request(service):
    m, c = service
    r = c.post("/reach?wait=true", json=reachable_body(controller="minjerk"))
    assert r.json()["status"] == "succeeded" and r.json()["controller"] == "minjerk"


@pytest.mark.parametrize("body,code,error", [
    ({"position": [0.5, 0.5, 0.5], "orientation": [1, 0, 0, 0]}, 422, "unreachable"),
    ({"position": [0.3, 0.3, 0.2], "orientation": [0.9, 0, 0, 0]}, 422, "not_unit_quaternion"),
    ({"position": [0.05, 0.3, 0.2], "orientation": [1, 0, 0, 0]}, 422, "outside_envelope"),
    ({"position": [0.3, 0.3, 0.2], "orientation": [1, 0, 0, 0], "frame": "camera"}, 422, "unknown_frame"),
    ({"position": [0.3, 0.3], "orientation": [1, 0, 0, 0]}, 422, "malformed"),
    ({"position": [0.3, "x", 0.2], "orientation": [1, 0, 0, 0]}, 422, "malformed"),
    ({"position": [0.3, 0.3, 0.2], "orientation": [1, 0, 0, 0], "speed": 3}, 422, "malformed"),
])
def test_bad_targets_are_rejected_and_nothing_moves(service, body, code, error):
    m, c = service
    before = m.backend.read_state()
    r = c.post("/reach", json=body)
    assert r.status_code == code, r.text
    assert r.json()["error"] == error
    after = m.backend.read_state()
    assert after.seq == before.seq
    np.testing.assert_array_equal(after.q_rad, before.q_rad)
    assert all(t["status"] == "rejected" for t in c.get("/trials").json())
    assert m.counters["trials_started"] == 0


def test_unreachable_reports_values(service):
    m, c = service
    r = c.post("/reach", json={"position": [0.5, 0.5, 0.5], "orientation": [1, 0, 0, 0]})
    j = r.json()
    assert j["position_residual_m"] > 0.02 and j["limit_m"] == 0.02 and "trial_id" in j
    assert c.get(f"/trials/{j['trial_id']}").json()["status"] == "rejected"


def test_dry_run_admits_without_motion(service):
    m, c = service
    r = c.post("/reach", json=reachable_body(dry_run=True))
    assert r.status_code == 200 and r.json()["dry_run"] is True
    assert c.get("/trials").json() == []


def test_idempotent_retries_return_the_same_trial(service):
    m, c = service
    h = {"Idempotency-Key": "pick-42"}
    a = c.post("/reach", json=reachable_body(), headers=h)
    b = c.post("/reach", json=reachable_body(), headers=h)
    assert a.status_code == b.status_code == 202 and b.headers["idempotent-replayed"] == "true"
    assert a.json()["trial_id"] == b.json()["trial_id"]
    other = c.post("/reach", json=reachable_body(q=Q_REACHABLE + 0.1), headers=h)
    assert other.status_code == 409 and other.json()["error"] == "idempotency_key_reused"
    m.wait(a.json()["trial_id"], 10)
    assert len(c.get("/trials").json()) == 1


@pytest.mark.parametrize("service", [{"realtime": True}], indirect=True)
@pytest.mark.parametrize("how", ["cancel", "stop"])
def test_cancel_and_stop_interrupt_within_one_tick(service, how):
    """Both interrupt within a tick; /stop is the emergency path (latched fault), a cancel
    holds the arm where it came and the next reach is accepted without /reset."""
    m, c = service
    body = reachable_body(q=Q_FAR, controller="minjerk", timeout_s=5)
    tid = c.post("/reach", json=body).json()["trial_id"]
    t_end = time.monotonic() + 5
    while m.counters["ticks"] < 20 and time.monotonic() < t_end:
        time.sleep(0.005)
    r = c.post(f"/trials/{tid}/cancel") if how == "cancel" else c.post("/stop")
    assert r.status_code == 200
    rec = m.wait(tid, 5)
    assert rec.status == "aborted" and rec.reason == ("cancelled" if how == "cancel" else "stopped")
    requested = rec.result["interrupt_requested_tick"]
    assert requested is not None and requested >= 19
    # the tick in flight when the request landed finishes; the next one does not run
    assert rec.result["ticks"] <= requested + 2
    if how == "stop":
        assert c.get("/ready").status_code == 503 and c.get("/state").json()["fault"] == "stopped"
        assert c.post("/reach", json=reachable_body()).status_code == 409  # latched
        assert c.post("/reset").status_code == 200
        assert c.get("/ready").json()["checks"]["no_fault"]
    else:
        assert c.get("/state").json()["fault"] is None
        nxt = c.post("/reach?wait=true", json=reachable_body(controller="minjerk")).json()
        assert nxt["status"] == "succeeded", nxt


def test_state_health_ready_metrics(service):
    m, c = service
    assert c.get("/health").json() == {"status": "ok"}
    assert c.get("/ready").status_code == 200
    s = c.get("/state").json()
    assert len(s["q_rad"]) == 7 and len(s["ee_orientation_wxyz"]) == 4 and s["fault"] is None
    c.post("/reach", json={"position": [0.5, 0.5, 0.5], "orientation": [1, 0, 0, 0]})
    text = c.get("/metrics").text
    assert 'g1reach_admission_rejections{error="unreachable"} 1.0' in text
    assert 'g1reach_trials{status="rejected"} 1.0' in text


def test_unknown_trial_and_archive_path_traversal(service, tmp_path):
    m, c = service
    assert c.get("/trials/nope").status_code == 404
    assert c.get("/trials/..%2F..%2Fetc%2Fpasswd/archive").status_code in (404, 400)
    secret = tmp_path / "secret.mcap"
    secret.write_bytes(b"not yours")
    rec = m.store.create("succeeded", {"position_m": [0, 0, 0]}, "policy")
    m.store.update(rec.id, archive_path=str(secret))  # a record pointing outside runs/archives
    r = c.get(f"/trials/{rec.id}/archive")
    assert r.status_code == 404 and r.json()["error"] == "no_archive" and b"not yours" not in r.content
    inside = m.settings.runs_dir / "archives" / "ok.mcap"
    inside.write_bytes(b"mcap bytes")
    m.store.update(rec.id, archive_path=str(inside / ".." / ".." / ".." / secret.name))
    assert c.get(f"/trials/{rec.id}/archive").status_code == 404


def test_cancelled_queued_trial_frees_its_queue_slot(tmp_path):
    m = TrialManager(load_settings(runs_dir=tmp_path / "r", realtime=True, telemetry=False, rerun=False, queue_size=1))
    m.start()
    try:
        c = TestClient(create_app(m))
        body = reachable_body(q=Q_FAR, controller="minjerk", timeout_s=5)
        first = c.post("/reach", json=body).json()["trial_id"]
        t_end = time.monotonic() + 5
        while m.running is None and time.monotonic() < t_end:
            time.sleep(0.005)
        queued = c.post("/reach", json=body).json()["trial_id"]
        assert c.post(f"/trials/{queued}/cancel").json()["status"] == "aborted"
        third = c.post("/reach", json=body)  # the cancelled one no longer holds the slot
        assert third.status_code == 202, third.text
        c.post(f"/trials/{first}/cancel")
        c.post("/reset")
        assert m.get(queued).status == "aborted" and m.get(queued).reason == "cancelled"
    finally:
        m.close()


def test_store_never_leaves_a_terminal_status(tmp_path):
    from service.store import TrialStore

    s = TrialStore(tmp_path / "t.sqlite")
    r = s.create("queued", {"x": 1}, "policy")
    assert s.update(r.id, only_from=("queued",), status="aborted", reason="cancelled").status == "aborted"
    assert s.update(r.id, only_from=("queued",), status="running").status == "aborted"
    assert s.update(r.id, status="running").status == "aborted"
    s.close()


def test_non_finite_results_are_stored_as_strict_json_and_served(tmp_path):
    # A trial aborted before its first state has no final error (nan in the loop's
    # outcome): the record stores null, and an older row holding a bare NaN reads as None.
    import sqlite3

    from service.store import TrialStore

    runs = tmp_path / "runs"
    s = TrialStore(runs / "trials.sqlite")
    r = s.create("running", {"position_m": [0.3, 0.2, 0.1]}, "policy")
    s.update(r.id, status="aborted", reason="stale_state",
             result={"final_position_error_m": float("nan"), "energy_j": 0.0, "peak": [1.0, float("inf")]})
    legacy = s.create("aborted", {"position_m": [0.3, 0.2, 0.1]}, "policy", reason="stale_state").id
    s.close()
    db = sqlite3.connect(runs / "trials.sqlite")
    raw = db.execute("SELECT result_json FROM trials WHERE id = ?", (r.id,)).fetchone()[0]
    assert "NaN" not in raw and "Infinity" not in raw and '"final_position_error_m":null' in raw
    with db:
        db.execute("UPDATE trials SET result_json = ? WHERE id = ?", ('{"final_position_error_m": NaN}', legacy))
    db.close()

    m = TrialManager(load_settings(runs_dir=runs, realtime=False, telemetry=False, rerun=False))
    m.start()
    try:
        c = TestClient(create_app(m))
        for tid in (r.id, legacy):
            got = c.get(f"/trials/{tid}")
            assert got.status_code == 200, got.text
            assert got.json()["result"]["final_position_error_m"] is None
        assert c.get(f"/trials/{r.id}").json()["result"]["peak"] == [1.0, None]
        assert c.get("/trials").status_code == 200
        # not through the store: a latched fault's values straight from the safety pipeline
        m.latch.latch("stale_state", {"age_s": float("inf"), "limit_s": 0.03})
        st = c.get("/state")
        assert st.status_code == 200, st.text
        assert st.json()["fault_details"] == {"age_s": None, "limit_s": 0.03}
    finally:
        m.close()


CLIENT, OPERATOR = "correct-horse-battery-staple", "operator-only-token-0123456789"


@pytest.mark.parametrize("service", [{"token": CLIENT, "operator_token": OPERATOR}], indirect=True)
def test_token_protects_state_changing_endpoints(service):
    m, c = service
    assert c.post("/reach", json=reachable_body(dry_run=True)).status_code == 401
    assert c.post("/stop").status_code == 401
    ok = c.post("/reach", json=reachable_body(dry_run=True), headers={"Authorization": f"Bearer {CLIENT}"})
    assert ok.status_code == 200
    assert c.get("/state").status_code == 200  # on loopback, reading needs no token
    # a client cannot clear its own trips: /reset needs the operator token
    assert c.post("/stop", headers={"Authorization": f"Bearer {CLIENT}"}).status_code == 200
    r = c.post("/reset", headers={"Authorization": f"Bearer {CLIENT}"})
    assert r.status_code == 403 and r.json()["error"] == "operator_token_required"
    assert c.get("/state").json()["fault"] == "stopped"
    assert c.post("/reset", headers={"Authorization": f"Bearer {OPERATOR}"}).status_code == 200
    assert c.get("/state").json()["fault"] is None


def test_client_token_needs_an_operator_token_and_off_loopback_reads_need_a_token(tmp_path):
    with pytest.raises(Exception, match="operator"):
        load_settings(token=CLIENT, runs_dir=tmp_path)
    with pytest.raises(Exception, match="different"):
        load_settings(token=CLIENT, operator_token=CLIENT, runs_dir=tmp_path)
    m = TrialManager(load_settings(host="0.0.0.0", token=CLIENT, operator_token=OPERATOR, runs_dir=tmp_path / "r",
                                   realtime=False, telemetry=False, rerun=False))
    m.start()
    try:
        c = TestClient(create_app(m))
        for path in ("/state", "/trials", "/metrics", "/ready"):
            assert c.get(path).status_code == 401, path
            assert c.get(path, headers={"Authorization": f"Bearer {CLIENT}"}).status_code in (200, 503), path
        assert c.get("/health").status_code == 200  # liveness stays open
    finally:
        m.close()


def test_body_size_limit(service):
    m, c = service
    r = c.post("/reach", content=b"{" + b" " * 20000 + b"}", headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_non_loopback_without_token_is_refused(tmp_path):
    with pytest.raises(Exception) as exc:
        load_settings(host="0.0.0.0", runs_dir=tmp_path)
    assert "token" in str(exc.value)
    assert load_settings(host="0.0.0.0", token="x" * 20, operator_token="y" * 20, runs_dir=tmp_path).host == "0.0.0.0"


def test_queue_bound(tmp_path):
    m = TrialManager(load_settings(runs_dir=tmp_path / "r", realtime=True, telemetry=False, rerun=False, queue_size=0))
    m.start()
    try:
        c = TestClient(create_app(m))
        body = reachable_body(q=Q_FAR, controller="minjerk", timeout_s=5)
        first = c.post("/reach", json=body)
        assert first.status_code == 202
        t_end = time.monotonic() + 5
        while m.running is None and time.monotonic() < t_end:
            time.sleep(0.005)
        second = c.post("/reach", json=body)
        assert second.status_code == 429 and second.json()["error"] == "queue_full"
    finally:
        m.close()


def test_records_survive_a_restart_and_running_ones_are_interrupted(tmp_path):
    from service.store import TrialStore

    runs = tmp_path / "runs"
    m = TrialManager(load_settings(runs_dir=runs, realtime=False, telemetry=False, rerun=False))
    m.start()
    c = TestClient(create_app(m))
    done = c.post("/reach?wait=true", json=reachable_body()).json()["id"]
    m.close()
    # a process that died mid-trial leaves a 'running' row behind
    s = TrialStore(runs / "trials.sqlite")
    killed = s.create("running", {"position_m": [0, 0, 0]}, "policy").id
    s.close()
    m2 = TrialManager(load_settings(runs_dir=runs, realtime=False, telemetry=False, rerun=False))
    m2.start()
    try:
        c2 = TestClient(create_app(m2))
        by_id = {t["id"]: t for t in c2.get("/trials").json()}
        assert by_id[done]["status"] == "succeeded"
        assert by_id[killed]["status"] == "interrupted" and by_id[killed]["reason"] == "process_restarted"
    finally:
        m2.close()


def test_sse_events_stream_until_the_end(service):
    m, c = service
    tid = c.post("/reach", json=reachable_body()).json()["trial_id"]
    m.wait(tid, 10)
    with c.stream("GET", f"/trials/{tid}/events") as r:
        text = "".join(r.iter_text())
    assert "event: queued" in text and "event: end" in text


class BlendBackend:
    """A kinematic arm behind a blend weight like the robot's rt/arm_sdk: ``write_command``
    refuses below weight 1; ``write_blend`` records each ramp command's weight and the
    calling thread."""

    has_blend = True

    def __init__(self) -> None:
        from sim_backend.kinematic import KinematicBackend

        self.inner = KinematicBackend()
        self.name, self.dt_s = "blend", self.inner.dt_s
        self.arm_sdk_weight = 0.0
        self.blends: list[tuple[float, str]] = []  # (weight, thread name) of each write_blend
        self.writes = 0
        self.age_s = 0.0  # what state_age_s() reports

    def read_state(self):
        return self.inner.read_state()

    def write_command(self, cmd) -> None:
        from hw_interface import BackendError

        if self.arm_sdk_weight < 1.0:
            raise BackendError(f"weight {self.arm_sdk_weight}: not engaged")
        self.writes += 1
        self.inner.write_command(cmd)

    def write_blend(self, cmd, weight: float) -> None:
        assert np.shape(cmd.q_target_rad) == (7,) and np.shape(cmd.tau_ff_nm) == (7,)
        self.blends.append((float(weight), threading.current_thread().name))
        self.arm_sdk_weight = float(weight)
        self.writes += 1
        self.inner.write_command(cmd)

    def ramps(self) -> list[str]:
        """The ramps seen: runs of rising (``in``) or falling (``out``) weights."""
        out, prev = [], None
        for w, _ in self.blends:
            if prev is not None and w != prev:
                kind = "in" if w > prev else "out"
                if not out or out[-1] != kind:
                    out.append(kind)
            elif prev is None:
                out.append("in" if w > 0 else "out")
            prev = w
        return out

    def state_age_s(self) -> float:
        return self.age_s

    def wait_for_state(self, timeout_s: float):
        return self.read_state()

    def reset(self, q) -> None:
        self.inner.reset(q)

    def close(self) -> None:
        self.inner.close()




def test_blend_backend_is_engaged_by_the_worker_and_keeps_holding_through_a_fault(tmp_path):
    be = BlendBackend()
    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=True, telemetry=False, rerun=False,
                                   auto_engage=True), backend=be)
    m.start()
    closed = False
    try:
        worker = "g1reach-control"
        assert wait_until(lambda: m.controller_state() == "holding", 5.0), m.state()
        # the ramp was ticks of the control thread: 100 commands over 1 s, weight rising by 0.01
        weights = [w for w, _ in be.blends]
        assert {t for _, t in be.blends} == {worker} and be.ramps() == ["in"]
        assert len(weights) == 100 and np.allclose(np.diff(weights), 0.01) and weights[-1] == 1.0
        assert wait_until(lambda: be.writes > 110)  # idle holds after the ramp-in, at weight 1
        assert m.readiness()["ready"]
        be.age_s = 0.5  # a live backend's own state age decides /ready's state_fresh
        assert not m.readiness()["checks"]["state_fresh"]
        be.age_s = float("nan")  # never received
        assert not m.readiness()["checks"]["state_fresh"]
        be.age_s = 0.0

        m.stop()  # a fault never releases: the damped hold of the captured pose goes on
        writes = be.writes
        assert wait_until(lambda: be.writes > writes + 5)
        assert be.ramps() == ["in"] and be.arm_sdk_weight == 1.0 and m.controller.state.value == "faulted"
        be.age_s = 1.0  # the robot went quiet: nothing is sent into the silence
        time.sleep(0.05)
        writes = be.writes
        time.sleep(0.2)
        assert be.writes == writes
        be.age_s = 0.0

        m.reset()  # from this (the HTTP) thread: the worker holds again at its next tick
        assert wait_until(lambda: be.writes > writes + 5)
        assert be.ramps() == ["in"] and be.arm_sdk_weight == 1.0 and m.controller_state() == "holding"

        body = reachable_body()
        out, _ = m.submit(ReachRequest(body["position"], body["orientation"], controller="minjerk"))
        rec = m.wait(out["trial_id"], 30.0)
        assert rec.status == "succeeded", (rec.reason, rec.result)
        assert be.ramps() == ["in"]  # engaged throughout: no ramp around a trial

        assert m.request_release()["controller_state"] == "releasing"  # explicit, by an operator
        assert wait_until(lambda: m.controller_state() == "released")
        assert be.ramps() == ["in", "out"] and be.arm_sdk_weight == 0.0
        assert {t for _, t in be.blends} == {worker}
        n = len(be.blends)
        m.close()
        closed = True
        assert len(be.blends) == n  # already released: nothing to ramp out at close
    finally:
        if not closed:
            m.close()


def test_blend_fault_during_the_ramp_holds_at_the_weight_sent_and_reset_ramps_on_from_there(tmp_path):
    """A trip halfway through the engage ramp: the fault hold goes on at the weight last
    sent (no step to 0 or 1); after the reset the ramp continues from that weight."""
    be = BlendBackend()
    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=True, telemetry=False, rerun=False,
                                   auto_engage=True), backend=be)
    m.start()
    try:
        assert wait_until(lambda: be.arm_sdk_weight >= 0.3)
        m.stop()
        assert wait_until(lambda: m.controller.state.value == "faulted")
        w_fault = be.arm_sdk_weight
        assert 0.3 <= w_fault < 1.0
        n = len(be.blends)
        assert wait_until(lambda: len(be.blends) > n + 10)  # the fault hold goes on, at that weight
        assert {w for w, _ in be.blends[n:]} == {w_fault}
        m.reset()
        assert wait_until(lambda: m.controller_state() == "holding")
        resumed = [w for w, _ in be.blends[n:] if w != w_fault]
        assert resumed and abs(resumed[0] - (w_fault + 0.01)) < 1e-9  # one ramp step on, not from 0
        assert be.ramps() == ["in"]
    finally:
        m.close()


class StreamingBackend:
    """A kinematic arm behind a 500 Hz state stream on ``time.monotonic()``: each read
    returns the latest sample with its receive time (the robot link's ``received_s``);
    after :meth:`silence` no sample comes any more (a robot that went quiet)."""

    PERIOD_S = 0.002

    def __init__(self) -> None:
        from sim_backend.kinematic import KinematicBackend

        self.inner = KinematicBackend()
        self.name, self.dt_s = "stream", self.inner.dt_s
        self.t0_s = time.monotonic()
        self.silent_from_s = float("inf")
        self.last_read_s = float("nan")
        self.commands_after_silence = 0

    def silence(self) -> float:
        """Stop the stream; returns the receive time of the last sample [s]."""
        self.silent_from_s = time.monotonic()
        return self._last_sample_s(self.silent_from_s)

    def _last_sample_s(self, now_s: float) -> float:
        return self.t0_s + np.floor((min(now_s, self.silent_from_s) - self.t0_s) / self.PERIOD_S) * self.PERIOD_S

    def read_state(self):
        from hw_interface import JointState

        s = self.inner.read_state()
        self.last_read_s = now_s = time.monotonic()
        rx = self._last_sample_s(now_s)
        return JointState(s.q_rad, s.dq_rad_s, s.tau_nm, rx, int(round((rx - self.t0_s) / self.PERIOD_S)),
                          received_s=rx)

    def write_command(self, cmd) -> None:
        if time.monotonic() > self.silent_from_s:
            self.commands_after_silence += 1
        self.inner.write_command(cmd)

    def reset(self, q) -> None:
        self.inner.reset(q)

    def close(self) -> None:
        self.inner.close()


@pytest.mark.timeout(120)
def test_a_silent_stream_trips_the_idle_hold_30_ms_after_its_last_sample(tmp_path):
    # Between trials the worker holds the arm; a state that turns stale trips at that
    # moment (not at the next 10 ms idle tick), latches the fault and safe-stops.
    from safety.guards import STALE_STATE_MAX_AGE_S
    from tests.realtime_helpers import PauseWitness

    trip_jitter_s = 0.004  # wake-up, GIL, one read: a trip at the next idle tick exceeds it
    with PauseWitness() as witness:
        for attempt in range(12):  # attempts spoiled by a pause of this VM are repeated
            be = StreamingBackend()
            m = TrialManager(load_settings(runs_dir=tmp_path / f"runs{attempt}", realtime=True, telemetry=False,
                                           rerun=False), backend=be)
            m.start()
            try:
                assert wait_until(lambda: m.counters["idle_ticks"] > 20)
                assert m.readiness()["checks"]["no_fault"]
                # silence 3 ms after an idle tick's read: a check at the idle ticks would
                # trip only 37..39 ms after the last sample (its age is ~27 ms at the 3rd tick)
                read_s = be.last_read_s
                while be.last_read_s == read_s:
                    time.sleep(0.0002)
                time.sleep(max(0.0, be.last_read_s + 0.003 - time.monotonic()))
                last_sample_s = be.silence()
                assert wait_until(lambda: m.latch.active, 2.0)
                fault = m.latch.fault
                time.sleep(0.02)  # the safe stop follows the latch
                n_commands = be.commands_after_silence  # the holds until the trip, the safe stop
                time.sleep(0.1)
                assert n_commands >= 1 and be.commands_after_silence == n_commands  # latched: no command
                pauses = witness.paused_between(last_sample_s, fault.latched_at_s, min_s=trip_jitter_s - 0.001)
            finally:
                m.close()
            trip_age_s = fault.latched_at_s - last_sample_s
            print(f"attempt {attempt}: trip {trip_age_s * 1e3:.2f} ms after the last sample; "
                  f"pauses {[round((b - a) * 1e3, 1) for a, b in pauses]} ms")
            if not pauses:
                break
        else:
            pytest.fail("a pause of this machine in every attempt")
    assert fault.reason == "stale_state"
    assert STALE_STATE_MAX_AGE_S <= trip_age_s <= STALE_STATE_MAX_AGE_S + trip_jitter_s
    assert fault.details["age_s"] == pytest.approx(trip_age_s, abs=1e-3)
    assert fault.details["trigger"] == "deadline"


def test_reach_on_a_payload_plant_settles_and_reports_entry_and_settle(tmp_path):
    """Through the service: a plant with an unknown 0.5 kg payload (settings.plant_path)."""
    plant = tmp_path / "plant.toml"
    plant.write_text("payload_kg = 0.5\npayload_com_m = [0.05, 0.0, 0.0]\ncommand_delay_ticks = 1\n")
    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False,
                                   plant_path=plant))
    m.start()
    try:
        c = TestClient(create_app(m))
        assert m.backend.plant.payload_kg == 0.5
        rec = c.post("/reach?wait=true", json=reachable_body(controller="minjerk")).json()
        assert rec["status"] == "succeeded", rec
        res = rec["result"]
        fe, st = res["first_entry"], res["settled"]
        assert fe["tick"] < st["tick"] == res["ticks"] and fe["energy_j"] < st["energy_j"] == pytest.approx(res["energy_j"])
        assert st["position_error_m"] < 0.005 and st["orientation_error_rad"] < 0.02618
        state = c.get("/state").json()  # the measured pose, at the settled target
        p_target = np.array(reachable_body()["position"])
        assert np.linalg.norm(np.array(state["ee_position_m"]) - p_target) < 0.005
        # the paper's stop at first entry is still selectable per request
        rec2 = c.post("/reach?wait=true", json=reachable_body(Q_FAR, controller="minjerk", settle=False)).json()
        assert rec2["status"] == "succeeded" and rec2["result"]["settled"] is None
        assert rec2["result"]["first_entry"]["tick"] == rec2["result"]["ticks"]
    finally:
        m.close()


def test_bad_plant_file_refuses_start_up(tmp_path):
    from pydantic import ValidationError

    plant = tmp_path / "plant.toml"
    plant.write_text("payload_kilograms = 0.5\n")
    with pytest.raises(ValidationError, match="payload_kilograms"):
        load_settings(runs_dir=tmp_path / "runs", plant_path=plant)
    with pytest.raises(ValidationError, match="not found"):
        load_settings(runs_dir=tmp_path / "runs", plant_path=tmp_path / "missing.toml")
    plant.write_text("payload_kg = 0.5\n")
    with pytest.raises(ValidationError, match="needs the mujoco backend"):
        load_settings(runs_dir=tmp_path / "runs", plant_path=plant, backend="kinematic")


def test_faults_survive_restarts_and_a_death_mid_trial_starts_faulted(tmp_path):
    opts = dict(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False)
    m = TrialManager(load_settings(**opts))
    m.start()
    try:
        TestClient(create_app(m)).post("/stop")
        m.records.flush()
    finally:
        m.close()
    m = TrialManager(load_settings(**opts))  # a restart (systemd Restart=on-failure)
    m.start()
    try:
        c = TestClient(create_app(m))
        st = c.get("/state").json()
        assert st["fault"] == "stopped" and st["fault_details"]["restored"] is True
        assert c.get("/ready").status_code == 503
        assert c.post("/reach", json=reachable_body()).status_code == 409
        assert c.post("/reset").status_code == 200
    finally:
        m.close()
    m = TrialManager(load_settings(**opts))  # cleared stays cleared
    m.start()
    try:
        assert not m.latch.active
        rec = m.store.create("running", {"position_m": [0, 0, 0]}, "policy")  # as a SIGKILL mid-trial leaves it
    finally:
        m.close()
    m = TrialManager(load_settings(**opts))
    m.start()
    try:
        assert m.latch.reason == "died_mid_trial" and m.get(rec.id).status == "interrupted"
        text = TestClient(create_app(m)).get("/metrics").text
        assert 'g1reach_controller_state{state="faulted"} 1.0' in text
        assert 'g1reach_faults_total{reason="died_mid_trial"} 1.0' in text
    finally:
        m.close()


def test_preempt_replaces_the_running_reach_without_a_fault(tmp_path):
    m = TrialManager(load_settings(runs_dir=tmp_path / "r", realtime=True, telemetry=False, rerun=False, queue_size=0))
    m.start()
    try:
        c = TestClient(create_app(m))
        first = c.post("/reach", json=reachable_body(q=Q_FAR, controller="minjerk", timeout_s=5)).json()["trial_id"]
        t_end = time.monotonic() + 5
        while m.counters["ticks"] < 20 and time.monotonic() < t_end:
            time.sleep(0.005)
        live = c.get("/state").json()  # live during the trial, and ready
        assert live["running_trial"] == first and live["state_age_s"] < 0.1
        assert c.get("/ready").status_code == 200
        full = c.post("/reach", json=reachable_body(controller="minjerk"))
        assert full.status_code == 429 and int(full.headers["Retry-After"]) >= 1
        second = c.post("/reach?wait=true", json=reachable_body(controller="minjerk", preempt=True)).json()
        assert second["status"] == "succeeded", second
        rec = m.get(first)
        assert rec.status == "aborted" and rec.reason == "preempted" and rec.result["preempted_by"] == second["id"]
        assert c.get("/state").json()["fault"] is None
    finally:
        m.close()


def test_stop_answers_at_once_with_40_waiters_open(tmp_path):
    """/stop runs on the event loop: 40 ?wait=true requests hold the thread pool's 40 threads."""
    import httpx
    import uvicorn

    m = TrialManager(load_settings(runs_dir=tmp_path / "r", realtime=True, telemetry=False, rerun=False,
                                   queue_size=64))
    m.start()
    server = uvicorn.Server(uvicorn.Config(create_app(m), host="127.0.0.1", port=0, log_level="error"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    try:
        t_end = time.monotonic() + 10
        while not server.started and time.monotonic() < t_end:
            time.sleep(0.01)
        port = server.servers[0].sockets[0].getsockname()[1]
        url = f"http://127.0.0.1:{port}"
        body = reachable_body(q=Q_FAR, controller="minjerk", timeout_s=5)
        waiters = [threading.Thread(target=lambda: httpx.post(f"{url}/reach?wait=true", json=body, timeout=60),
                                    daemon=True) for _ in range(40)]
        for w in waiters:
            w.start()
        t_end = time.monotonic() + 20
        while m.queue.qsize() + (m.running is not None) < 30 and time.monotonic() < t_end:
            time.sleep(0.05)
        with httpx.Client(timeout=5) as client:  # connect first: the answer is what is timed
            assert client.get(f"{url}/health").status_code == 200
            t0 = time.monotonic()
            r = client.post(f"{url}/stop")
            elapsed_s = time.monotonic() - t0
        assert r.status_code == 200 and elapsed_s < 0.1, elapsed_s
    finally:
        server.should_exit = True
        th.join(10)
        m.close()


def test_a_fault_keeps_holding_and_release_needs_a_blend_backend(tmp_path):
    m = TrialManager(load_settings(runs_dir=tmp_path / "r", realtime=True, telemetry=False, rerun=False))
    m.start()
    try:
        c = TestClient(create_app(m))
        assert c.get("/state").json()["controller_state"] == "holding"  # sim backends engage by themselves
        r = c.post("/release")  # MuJoCo has no built-in controller to hand the arm to
        assert r.status_code == 409 and r.json()["error"] == "release_unsupported"
        assert c.post("/reach?wait=true", json=reachable_body(controller="minjerk")).json()["status"] == "succeeded"
        # a fault safe-stops and keeps the arm in a damped hold of the captured pose: never released
        assert c.post("/stop").status_code == 200
        t_end = time.monotonic() + 2
        while m.counters.get("fault_hold_ticks", 0) < 5 and time.monotonic() < t_end:
            time.sleep(0.01)
        held = m.counters.get("fault_hold_ticks", 0)
        time.sleep(0.2)
        assert m.counters.get("fault_hold_ticks", 0) > held + 5
        assert c.get("/state").json()["controller_state"] == "faulted"
        assert c.post("/engage").status_code == 409  # an operator resets first
        assert c.post("/reset").status_code == 200
        assert c.get("/state").json()["controller_state"] == "holding"
    finally:
        m.close()


def test_the_robot_starts_released_and_engages_only_when_asked(tmp_path):
    be = BlendBackend()
    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False),
                     backend=be)  # auto_engage default: off on a blend backend (the robot)
    m.start()
    try:
        c = TestClient(create_app(m))
        assert c.get("/state").json()["controller_state"] == "released" and be.blends == [] and be.writes == 0
        r = c.post("/reach", json=reachable_body(controller="minjerk"))
        assert r.status_code == 409 and r.json()["error"] == "not_engaged" and be.blends == []
        assert c.post("/engage").status_code == 200
        rec = c.post("/reach?wait=true", json=reachable_body(controller="minjerk")).json()
        assert rec["status"] == "succeeded" and be.ramps() == ["in"]
    finally:
        m.close()


def test_the_control_thread_is_pinned_to_control_cpus_and_a_bad_cpu_is_refused_not_fatal(tmp_path):
    import os

    from service.settings import load_settings
    from service.trials import TrialManager

    cpu = sorted(os.sched_getaffinity(0))[0]
    for cpus, want in (([cpu], {cpu}), ([4095], None)):
        m = TrialManager(load_settings(runs_dir=tmp_path / f"runs{cpus[0]}", realtime=True, telemetry=False,
                                       rerun=False, control_cpus=cpus))
        m.start()
        try:
            got = os.sched_getaffinity(m._worker.native_id)
            assert got == (want if want is not None else os.sched_getaffinity(0))
            assert m._worker.is_alive()
        finally:
            m.close()


@pytest.mark.parametrize("service", [{"standby_power_w": 25.0}], indirect=True)
def test_a_trial_and_its_admission_carry_net_absolute_and_battery_energy(service):
    m, c = service
    r = c.post("/reach?wait=true", json=reachable_body())
    assert r.status_code == 200, r.json()
    body = r.json()
    e = body["result"]["energy"]
    T = body["result"]["duration_s"]
    assert e["net_j"] == body["result"]["energy_j"] and e["duration_s"] == T
    assert e["absolute_j"] == pytest.approx(e["net_j"] + m.power.baseline_w * T)
    assert e["battery_j"] == pytest.approx(e["absolute_j"] + 25.0 * T)
    assert body["result"]["energy_model_absolute_j"] == e["absolute_j"]
    fe = body["result"]["first_entry"]["energy"]
    assert fe["absolute_j"] == pytest.approx(fe["net_j"] + m.power.baseline_w * fe["duration_s"])
    pred = body["admission"]["predicted_minjerk"]["energy"]
    assert pred["battery_j"] == pytest.approx(pred["absolute_j"] + 25.0 * pred["duration_s"])
