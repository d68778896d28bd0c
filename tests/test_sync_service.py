"""The service's background uploader (``sync_enabled``): archives reach the bucket from a
process of their own, retention deletes them only once verified, and no credential from the
environment reaches an archive, a record, a log line or an HTTP response."""

from __future__ import annotations

import hashlib
import io
import json
import os
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

warnings.filterwarnings("ignore", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402

from arm import load_arm_model  # noqa: E402
from arm.kinematics import matrix_to_quat_wxyz  # noqa: E402
from service.api import create_app  # noqa: E402
from service.logs import configure_logging  # noqa: E402
from service.settings import UnsafeSettingsError, load_settings  # noqa: E402
from service.trials import TrialManager  # noqa: E402
from telemetry.bucket import BucketURL, IndexEntry, index_key  # noqa: E402
from tests.s3_server import FAKE_KEY_ID, FAKE_SECRET, s3_server  # noqa: E402,F401

BUCKET, ROBOT = "fleet-service", "g1-orchard-3"
#: Longest wait for the uploader process to verify a trial's archive [s] (its pass interval
#: here is 0.2 s; the spawn and boto3's import take ~2 s on this 2-core VM).
UPLOAD_DEADLINE_S = 30.0


def _body():
    p, R = load_arm_model().fk(np.array([-0.6, 0.4, 0.1, 0.8, 0.2, 0.1, 0.0]))
    return {"position": p.tolist(), "orientation": matrix_to_quat_wxyz(R).tolist(), "controller": "minjerk"}


def test_sync_settings_are_checked_and_hold_no_credentials(tmp_path):
    with pytest.raises(ValueError, match="sync_enabled"):
        load_settings(runs_dir=tmp_path, sync_enabled=True, robot_id=ROBOT)
    with pytest.raises(ValueError, match="credentials go through boto3"):
        load_settings(runs_dir=tmp_path, sync_endpoint_url=f"http://{FAKE_KEY_ID}:{FAKE_SECRET}@nas:9000")
    with pytest.raises(ValueError, match="robot_id"):
        load_settings(runs_dir=tmp_path, robot_id="has a space")
    with pytest.raises(ValueError):  # no setting takes a key (strict: unknown fields refused)
        load_settings(runs_dir=tmp_path, sync_secret_access_key=FAKE_SECRET)
    assert issubclass(UnsafeSettingsError, ValueError)
    s = load_settings(runs_dir=tmp_path)
    assert s.sync_enabled is False and s.robot_id is None  # off by default


def test_service_uploads_in_the_background_and_leaks_no_secret(s3_server, tmp_path, capfd):
    s3_server.create_bucket(BUCKET)
    stream = io.StringIO()
    listener = configure_logging("INFO", stream)
    runs = tmp_path / "runs"
    m = TrialManager(load_settings(runs_dir=runs, realtime=False, telemetry=True, rerun=False, sync_enabled=True,
                                   sync_bucket_url=f"s3://{BUCKET}/f", robot_id=ROBOT, robot_name="Orchard 3",
                                   sync_endpoint_url=s3_server.url, sync_region="us-east-1", sync_interval_s=0.2,
                                   archive_max_mb=1e-6))
    m.start()
    responses = []
    try:
        c = TestClient(create_app(m))
        rec = c.post("/reach?wait=true", json=_body()).json()
        tid = rec["id"]
        assert rec["status"] == "succeeded"
        deadline = time.monotonic() + UPLOAD_DEADLINE_S
        while time.monotonic() < deadline and "archive_pruned" not in (m.get(tid).result or {}):
            m.records.flush()
            m.events.wait_end("never", 0.1)  # a short bounded wait on a condition, not a sleep
        result = m.get(tid).result
        assert result["archive_pruned"]["reason"] == "size"  # deleted: over the budget, and verified
        assert result["archive_pruned"]["bucket_url"] == f"s3://{BUCKET}/f"  # where it lives on
        assert not list((runs / "archives").glob("*.mcap"))
        assert m.sync.counters["uploaded"] == 1
        cl, url = s3_server.client(), BucketURL.parse(f"s3://{BUCKET}/f")
        entry = IndexEntry.from_json(cl.get_object(Bucket=BUCKET, Key=index_key(url, ROBOT, tid))["Body"].read())
        assert result["archive_pruned"]["bucket_key"] == entry.key
        body = cl.get_object(Bucket=BUCKET, Key=entry.key)["Body"].read()
        assert hashlib.sha256(body).hexdigest() == entry.sha256 and entry.controller == "minjerk"
        assert entry.outcome == "succeeded" and entry.channels["/joint_state"] > 10
        with io.BytesIO(body) as f:
            records = {r.name: r.metadata for r in make_reader(f).iter_metadata()}
        assert records["foxglove"] == {"deviceId": ROBOT, "deviceName": "Orchard 3"}
        for path in ("/state", "/ready", "/metrics", "/trials", f"/trials/{tid}", f"/trials/{tid}/events"):
            responses.append(c.get(path).text)
        assert "g1reach_sync_uploaded_total 1.0" in responses[2]
    finally:
        m.close()
        listener.stop()
    logs = stream.getvalue() + capfd.readouterr().err  # the service's and the uploader process's
    assert "sync_verified" in logs and tid in logs
    stored = b"".join(p.read_bytes() for p in runs.rglob("*") if p.is_file())  # SQLite, WAL, sync state
    for secret in (FAKE_SECRET, FAKE_KEY_ID):
        assert secret.encode() not in body and secret.encode() not in stored
        assert secret not in logs and not any(secret in r for r in responses)
        assert secret not in records["trial"]["settings"]


def _closed_archive(path: Path, trial_id: str) -> None:
    """A closed trial archive of this robot (``telemetry.archive``), as the service writes it."""
    import dataclasses

    from telemetry.archive import TrialArchive
    from tests.telemetry_helpers import synthetic_meta, synthetic_record

    arm = load_arm_model()
    a = TrialArchive(dataclasses.replace(synthetic_meta(trial_id, path), robot_id=ROBOT, robot_name="Orchard 3"))
    for k in range(20):
        a.write_tick(synthetic_record(arm, k))
    a.close({"status": "succeeded", "reason": "success", "ticks": 20, "energy": {"net_j": 1.0, "absolute_j": 2.0}})


def test_an_unrecoverable_archive_is_quarantined_not_uploaded_and_blocks_no_retention(s3_server, tmp_path):
    """A trial the last process died running, whose archive start-up recovery cannot read at
    all: moved to ``archives/unrecoverable/`` (logged once with the trial id and why), never
    uploaded, counted in /metrics, and not a backlog that keeps the other archives' retention
    from deleting a verified upload."""
    from service.store import TrialStore

    s3_server.create_bucket(BUCKET)
    runs = tmp_path / "runs"
    archives = runs / "archives"
    archives.mkdir(parents=True)
    store = TrialStore(runs / "trials.sqlite")
    cut, good = (store.create("running", {"position_m": [0, 0, 0]}, "minjerk").id for _ in range(2))
    store.close()
    (archives / f"{cut}.mcap").write_bytes(b"\x00not an mcap file, a disk gone bad\xff" * 50)  # 1.8 kB
    _closed_archive(archives / f"{good}.mcap", good)
    stream = io.StringIO()
    listener = configure_logging("INFO", stream)
    m = TrialManager(load_settings(runs_dir=runs, realtime=False, telemetry=False, rerun=False, backend="kinematic",
                                   sync_enabled=True, sync_bucket_url=f"s3://{BUCKET}/q", robot_id=ROBOT,
                                   sync_endpoint_url=s3_server.url, sync_region="us-east-1", sync_interval_s=0.2,
                                   archive_max_mb=0.05))  # 50 kB: the good one (40 kB) + headroom is over it
    m.start()
    try:
        quarantined = archives / "unrecoverable" / f"{cut}.mcap"
        assert quarantined.is_file() and not (archives / f"{cut}.mcap").exists()
        assert m.get(cut).result["archive_unrecoverable"]["quarantined_path"] == str(quarantined)
        deadline = time.monotonic() + UPLOAD_DEADLINE_S
        while time.monotonic() < deadline and "archive_pruned" not in (m.get(good).result or {}):
            m.records.flush()
            m.events.wait_end("never", 0.1)  # a short bounded wait on a condition, not a sleep
        assert m.get(good).result["archive_pruned"]["reason"] == "size"  # verified, over budget: deleted
        keys = [o["Key"] for o in s3_server.client().list_objects_v2(Bucket=BUCKET).get("Contents", [])]
        assert any(good in k for k in keys) and not any(cut in k for k in keys)  # never uploaded
        assert m.sync.counters["failed"] == 0
        text = TestClient(create_app(m)).get("/metrics").text
        assert 'g1reach_archives_unverified{what="count"} 0.0' in text
        assert "g1reach_archives_quarantined_total 1.0" in text
        assert 'g1reach_archives_unrecoverable{what="count"} 1.0' in text  # within its 5 kB (10 %)
        old_s = time.time() - 31 * 86_400  # past the quarantine's age limit (30 days, none set)
        os.utime(quarantined, (old_s, old_s))
        m.records.post(m._retain)
        m.records.flush()
        assert not quarantined.exists()  # pruned by its own rule
        assert 'g1reach_archives_unrecoverable{what="count"} 0.0' in TestClient(create_app(m)).get("/metrics").text
    finally:
        m.close()
        listener.stop()
    logs = [json.loads(line) for line in stream.getvalue().splitlines() if line.startswith("{")]
    unrec = [r for r in logs if r.get("event") == "archive_unrecoverable"]
    assert len(unrec) == 1 and unrec[0]["trial_id"] == cut and "not an MCAP file" in unrec[0]["error"]
    assert [(r["trial_id"], r["reason"]) for r in logs if r.get("event") == "archive_unrecoverable_pruned"] == \
        [(cut, "age")]


def test_the_uploader_runs_in_the_idle_scheduling_class():
    """The uploader never competes with a tick: in SCHED_IDLE a waking control or telemetry
    thread preempts it at once (a nice value is only a smaller share); checked in a child
    process, as the uploader lowers its own priority, and for a thread it starts after."""
    import subprocess
    import sys

    code = ("import os, threading\n"
            "from service.sync import lower_priority\n"
            "used = lower_priority()\n"
            "out = []\n"
            "t = threading.Thread(target=lambda: out.append(os.sched_getscheduler(0)))\n"
            "t.start(); t.join()\n"
            "print(used, os.sched_getscheduler(0) == os.SCHED_IDLE, out[0] == os.SCHED_IDLE)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       cwd=str(Path(__file__).resolve().parents[1]))
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["SCHED_IDLE", "True", "True"]
