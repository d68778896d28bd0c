"""Promises kept at the API's edges (issue 25, items 3-7): no secret in any artifact,
rerun listens where the service binds, who may stop and engage, strict request types, one
error body for every 4xx/5xx."""

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import httpx
import pytest

warnings.filterwarnings("ignore", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402

from service.api import create_app  # noqa: E402
from service.settings import load_settings  # noqa: E402
from service.trials import TrialManager  # noqa: E402
from tests.realtime_helpers import wait_until  # noqa: E402
from tests.service_helpers import Q_FAR, reachable_body  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CLIENT, OPERATOR = "client-secret-value-7f3a9c1d", "operator-secret-value-2b8e4f60"
ERROR_KEYS = {"error", "message"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _auth(token: str, scheme: str = "Bearer") -> dict:
    return {"Authorization": f"{scheme} {token}"}


def _is_error_body(r: httpx.Response) -> bool:
    body = r.json()
    return isinstance(body, dict) and ERROR_KEYS <= set(body) and "detail" not in body \
        and isinstance(body["error"], str) and isinstance(body["message"], str)


def _manager(tmp_path, **opts) -> TrialManager:
    base = dict(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False)
    m = TrialManager(load_settings(**{**base, **opts}))
    m.start()
    return m


@pytest.fixture()
def service(tmp_path, request):
    m = _manager(tmp_path, **getattr(request, "param", {}))
    yield m, TestClient(create_app(m), raise_server_exceptions=False)
    m.close()




# ------------------------------------------------------------------ 3. secrets
def _serve(cwd: Path, port: int | None, **env) -> subprocess.Popen:
    full = {k: v for k, v in os.environ.items() if not k.startswith("G1REACH_")}
    full.update(PYTHONPATH=str(REPO), **env)
    if port is not None:
        full.update(G1REACH_PORT=str(port), G1REACH_RERUN="false")
    return subprocess.Popen([sys.executable, "-m", "cli.main", "serve", "--backend", "kinematic"], cwd=cwd,
                            env=full, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def test_no_token_value_in_any_archive_log_error_or_response(tmp_path):
    """A real service with known tokens: reaches, refusals, a stop and reset, an archive
    download; then every artifact (MCAP archives, SQLite, stdout, stderr, every response
    body and header) is searched for the token values. A refused start-up too."""
    secrets = [CLIENT.encode(), OPERATOR.encode()]
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    proc = _serve(tmp_path, port, G1REACH_TOKEN=CLIENT, G1REACH_OPERATOR_TOKEN=OPERATOR)
    seen: list[bytes] = []

    def record(r: httpx.Response) -> httpx.Response:
        seen.append(r.content + b"\n" + b"\n".join(f"{k}: {v}".encode() for k, v in r.headers.items()))
        return r

    try:
        t_end = time.monotonic() + 120
        while True:
            assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
            try:
                if httpx.get(f"{url}/ready", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < t_end, "service did not become ready"
            time.sleep(0.3)
        with httpx.Client(base_url=url, timeout=60) as c:
            rec = record(c.post("/reach?wait=true", json=reachable_body(controller="minjerk"),
                                headers=_auth(CLIENT))).json()
            assert rec["status"] == "succeeded", rec
            for r in (c.post("/reach", json=reachable_body(), headers=_auth("wrong-token-0000000000")),
                      c.post("/reach", json={"position": "nope"}, headers=_auth(CLIENT)),
                      c.post("/reset", headers=_auth(CLIENT)),
                      c.post("/reach", json=reachable_body(position=[5.0, 5.0, 5.0]), headers=_auth(CLIENT))):
                assert record(r).status_code >= 400
            assert record(c.post("/stop", headers=_auth(CLIENT))).status_code == 200
            assert record(c.post("/reset", headers=_auth(OPERATOR))).status_code == 200
            for path in ("/state", "/trials", f"/trials/{rec['id']}", "/metrics", "/ready", "/openapi.json",
                         "/scene", f"/trials/{rec['id']}/events"):
                record(c.get(path, headers=_auth(CLIENT)))
            t_end = time.monotonic() + 20
            while (a := c.get(f"/trials/{rec['id']}/archive")).status_code == 409 and time.monotonic() < t_end:
                time.sleep(0.2)
            assert record(a).status_code == 200 and a.content.startswith(b"\x89MCAP")
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            out, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
    # a start-up refused for a token and for another setting: stderr names the setting, not the values
    refusals = []
    for env in ({"G1REACH_TOKEN": CLIENT, "G1REACH_OPERATOR_TOKEN": CLIENT},
                {"G1REACH_TOKEN": CLIENT, "G1REACH_OPERATOR_TOKEN": OPERATOR, "G1REACH_QUEUE_SIZE": "many"},
                {"G1REACH_TOKEN": CLIENT[:10], "G1REACH_OPERATOR_TOKEN": OPERATOR}):
        bad = _serve(tmp_path, None, **env)  # only these settings: pydantic would print them whole
        o, e = bad.communicate(timeout=120)
        assert bad.returncode == 2, e.decode()[-2000:]
        assert b"refusing to start" in e
        refusals.append(o + e)
    assert b"operator_token" in refusals[0] and b"queue_size" in refusals[1] and b"token" in refusals[2]
    artifacts = {p: p.read_bytes() for p in (tmp_path / "runs").rglob("*") if p.is_file()}
    assert any(p.suffix == ".mcap" for p in artifacts) and any(p.name == "trials.sqlite" for p in artifacts)
    artifacts.update({"stdout": out, "stderr": err, "responses": b"\n".join(seen),
                      **{f"refused start-up {i}": r for i, r in enumerate(refusals)}})
    # the values and their ends (pydantic shortens a long input to its first and last characters)
    pieces = secrets + [p for t in secrets for p in (t[:10], t[-10:])]
    leaks = [(str(name), s.decode()) for name, data in artifacts.items() for s in pieces if s in data]
    assert not leaks, f"token values found in: {leaks}"


def test_settings_keep_tokens_secret_and_errors_show_no_input():
    s = load_settings(token=CLIENT, operator_token=OPERATOR)
    assert CLIENT not in repr(s) and OPERATOR not in repr(s) and OPERATOR not in s.model_dump_json()
    with pytest.raises(Exception) as exc:
        load_settings(token=CLIENT, operator_token=OPERATOR, port="eighty")
    assert "port" in str(exc.value) and CLIENT not in str(exc.value) and OPERATOR not in str(exc.value)


# ------------------------------------------------------------------ 4. rerun bind
def _listeners(port: int) -> list[str]:
    """The IPv4 addresses listening on TCP ``port`` (what ``ss -ltn`` shows, read from
    /proc/net/tcp: no iproute2 needed)."""
    out = []
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        ip_hex, port_hex = local.split(":")
        if state == "0A" and int(port_hex, 16) == port:  # 0A: TCP_LISTEN
            out.append(f"{socket.inet_ntoa(bytes.fromhex(ip_hex)[::-1])}:{port}")
    return out


@pytest.mark.parametrize("process", [False, True], ids=["hub", "child"])
def test_rerun_listens_on_the_service_host_only(tmp_path, process):
    port = _free_port()
    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=True,
                                   telemetry_process=process, rerun=True, rerun_grpc_port=port))
    m.start()
    try:
        assert wait_until(lambda: bool(_listeners(port)), 10), "no rerun listener"
        assert _listeners(port) == [f"127.0.0.1:{port}"], _listeners(port)
        assert m.telemetry.rerun_url == f"rerun+http://127.0.0.1:{port}/proxy"
    finally:
        m.close()


@pytest.mark.parametrize("process", [False, True], ids=["hub", "child"])
def test_a_taken_rerun_port_disables_rerun_and_says_so(tmp_path, process, caplog):
    from service.server import banner

    port = _free_port()
    with socket.socket() as other:  # another process's server on the port, on every interface
        other.bind(("0.0.0.0", port))
        other.listen()
        with caplog.at_level(logging.WARNING, logger="g1reach"):
            m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=True,
                                           telemetry_process=process, rerun=True, rerun_grpc_port=port))
        m.start()
        try:
            assert m.telemetry.rerun_url is None
            warned = [r for r in caplog.records if r.getMessage() == "rerun_port_taken"]
            assert warned and warned[0].port == port and warned[0].host == "127.0.0.1", caplog.text
            text = "\n".join(banner(m.settings, m))
            assert "rerun --connect" not in text and f"{port}" in text and "taken" in text, text
        finally:
            m.close()


# ------------------------------------------------------------------ 5. authority
@pytest.mark.parametrize("service", [{"token": CLIENT, "operator_token": OPERATOR, "realtime": True}], indirect=True)
def test_operator_can_stop_engage_needs_operator_and_is_refused_during_a_trial(service):
    m, c = service
    assert c.post("/stop", headers=_auth(OPERATOR)).status_code == 200  # an operator console can always stop
    assert c.get("/state").json()["fault"] == "stopped"
    assert c.post("/stop").status_code == 401
    assert c.post("/reset", headers=_auth(OPERATOR)).status_code == 200
    r = c.post("/engage", headers=_auth(CLIENT))
    assert r.status_code == 403 and r.json()["error"] == "operator_token_required"
    assert c.post("/engage", headers=_auth(OPERATOR)).status_code == 200
    tid = c.post("/reach", json=reachable_body(q=Q_FAR, controller="minjerk", timeout_s=5),
                 headers=_auth(CLIENT)).json()["trial_id"]
    assert wait_until(lambda: m.running is not None)
    r = c.post("/engage", headers=_auth(OPERATOR))
    assert r.status_code == 409 and r.json()["error"] == "trial_running" and r.json()["trial_id"] == tid
    assert m.wait(tid, 10).status == "succeeded"


# ------------------------------------------------------------------ 6. strict input
@pytest.mark.parametrize("field, value", [
    ("settle", "no"), ("dry_run", "yes"), ("preempt", 1), ("position", ["0.3", "0.25", "0.13"]),
    ("position", [True, False, True]), ("timeout_s", "2"), ("controller", 1)])
def test_request_bodies_are_strictly_typed(service, field, value):
    m, c = service
    r = c.post("/reach", json=reachable_body(**{field: value}))
    assert r.status_code == 422, r.text
    assert _is_error_body(r) and r.json()["error"] == "malformed"
    assert any(d["loc"][-1] == field or field in d["loc"] for d in r.json()["details"]), r.json()
    assert c.get("/trials").json() == []


def test_integers_are_still_numbers(service):
    m, c = service
    assert c.post("/reach", json=reachable_body(dry_run=True, timeout_s=2)).status_code == 200


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e400"])
def test_non_finite_numbers_are_refused_as_not_finite(service, literal):
    m, c = service
    good = reachable_body()
    text = json.dumps({**good, "position": [good["position"][0], 0.1, 0.1]}).replace(
        json.dumps(good["position"][0]), literal, 1)
    r = c.post("/reach", content=text, headers={"content-type": "application/json"})
    assert r.status_code == 422 and _is_error_body(r), r.text
    msgs = [d["msg"] for d in r.json()["details"]]
    assert any("finite" in s for s in msgs) and not any("less than" in s or "greater than" in s for s in msgs), msgs
    box = {"obstacles": [{"name": "b", "type": "sphere", "center_m": [0.3, 0.2, 0.1], "radius_m": 0.05}]}
    text = json.dumps(box).replace("0.05", literal)
    r = c.put("/scene", content=text, headers={"content-type": "application/json"})
    assert r.status_code == 422 and any("finite" in d["msg"] for d in r.json()["details"]), r.text


@pytest.mark.parametrize("service", [{"token": CLIENT, "operator_token": OPERATOR}], indirect=True)
@pytest.mark.parametrize("scheme", ["Bearer", "bearer", "BEARER"])
def test_bearer_scheme_is_case_insensitive(service, scheme):
    m, c = service
    assert c.post("/reach", json=reachable_body(dry_run=True), headers=_auth(CLIENT, scheme)).status_code == 200
    r = c.post("/reach", json=reachable_body(dry_run=True), headers=_auth(CLIENT, "Basic"))
    assert r.status_code == 401 and _is_error_body(r) and r.headers["www-authenticate"] == "Bearer"


# ------------------------------------------------------------------ 7. one error shape
def test_starlette_404_405_and_413_answer_the_error_body(service):
    m, c = service
    for r, code, error in ((c.get("/nowhere"), 404, "not_found"), (c.get("/stop"), 405, "method_not_allowed"),
                           (c.post("/reach", content=b"{" + b" " * 20000 + b"}",
                                   headers={"content-type": "application/json"}), 413, "body_too_large"),
                           (c.get("/trials/nope"), 404, "trial_not_found")):
        assert r.status_code == code and _is_error_body(r) and r.json()["error"] == error, r.text


def test_an_internal_error_answers_500_in_the_error_body(service, monkeypatch):
    m, c = service

    def boom():
        raise RuntimeError("a bug with a secret detail")

    monkeypatch.setattr(m, "state", boom)
    r = c.get("/state")
    assert r.status_code == 500 and _is_error_body(r) and r.json()["error"] == "internal_error"
    assert "secret detail" not in r.text


def test_schema_faults_answer_422_everywhere(service):
    m, c = service
    dup = [{"name": "a", "type": "sphere", "center_m": [0.3, 0.5, 0.5], "radius_m": 0.01}] * 2
    answers = {
        "bad idempotency key": c.post("/reach", json=reachable_body(), headers={"Idempotency-Key": "x" * 200}),
        "duplicate obstacles in the scene": c.put("/scene", json={"obstacles": dup}),
        "duplicate obstacles in a reach": c.post("/reach", json=reachable_body(obstacles=dup)),
        "unknown field": c.post("/reach", json=reachable_body(speed=3)),
        "timeout shorter than a tick": c.post("/reach", json=reachable_body(timeout_s=0.001)),
        "settle timeout shorter than a tick": c.post("/reach", json=reachable_body(settle_timeout_s=0.004)),
        "bad query": c.get("/trials?limit=0"),
        "not JSON": c.post("/reach", content=b'{"position": [0.3,', headers={"content-type": "application/json"}),
        "path parameter too long": c.get("/trials/" + "x" * 100),
    }
    for what, r in answers.items():
        assert r.status_code == 422 and _is_error_body(r), (what, r.status_code, r.text)
        assert "LoopConfig" not in r.text, (what, r.text)
    assert c.get("/trials").json() == []


def test_an_archive_that_is_not_there_is_404(service):
    m, c = service
    rec = m.store.create("succeeded", {"position_m": [0, 0, 0]}, "policy")
    r = c.get(f"/trials/{rec.id}/archive")
    assert r.status_code == 404 and _is_error_body(r) and r.json()["error"] == "no_archive"


@pytest.mark.parametrize("wait", [False, True])
def test_an_idempotent_replay_answers_the_same_shape_and_status(service, wait):
    m, c = service
    h = {"Idempotency-Key": f"pick-{wait}"}
    path = "/reach?wait=true" if wait else "/reach"
    a = c.post(path, json=reachable_body(controller="minjerk"), headers=h)
    m.wait(a.json().get("trial_id") or a.json()["id"], 10)
    b = c.post(path, json=reachable_body(controller="minjerk"), headers=h)
    assert a.status_code == b.status_code == (200 if wait else 202), (a.status_code, b.status_code)
    assert list(a.json()) == list(b.json()), (list(a.json()), list(b.json()))
    assert b.headers.get("idempotent-replayed") == "true" and "idempotent-replayed" not in a.headers


def test_an_idempotent_replay_of_a_rejection_answers_the_same_error(service):
    m, c = service
    h = {"Idempotency-Key": "far-away"}
    body = reachable_body(position=[0.5, 0.5, 0.5])
    a, b = c.post("/reach", json=body, headers=h), c.post("/reach", json=body, headers=h)
    assert a.status_code == b.status_code == 422 and _is_error_body(b)
    assert a.json() == b.json()


@pytest.mark.parametrize("service", [{"realtime": True}], indirect=True)
def test_wait_that_gives_up_answers_202_with_the_record_not_200(service, monkeypatch):
    m, c = service
    wait = m.wait
    monkeypatch.setattr(m, "wait", lambda tid, timeout_s: wait(tid, 0.05))  # give up at once
    r = c.post("/reach?wait=true", json=reachable_body(q=Q_FAR, controller="minjerk", timeout_s=5))
    body = r.json()
    assert r.status_code == 202 and body["status"] in ("queued", "running") and body["final"] is False, r.text
    done = wait(body["id"], 10)
    monkeypatch.setattr(m, "wait", wait)
    assert done.status == "succeeded"
    fin = c.post("/reach?wait=true", json=reachable_body(controller="minjerk"))
    assert fin.status_code == 200 and fin.json()["final"] is True and list(fin.json()) == list(body)
