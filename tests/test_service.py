"""End-to-end tests of the reach service against the in-process MuJoCo backend."""

import threading
import time
import warnings

import numpy as np
import pytest

warnings.filterwarnings("ignore", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402

from service.api import create_app  # noqa: E402
from service.settings import load_settings  # noqa: E402
from service.trials import TrialManager  # noqa: E402
from tests.service_helpers import Q_FAR, Q_REACHABLE, reachable_body, wait_settled  # noqa: E402


@pytest.fixture()
def service(tmp_path, request):
    opts = dict(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False)
    opts.update(getattr(request, "param", {}))
    m = TrialManager(load_settings(**opts))
    m.start()
    if not m.settings.realtime:
        wait_settled(m)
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
