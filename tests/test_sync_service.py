"""The service's background uploader (``sync_enabled``): archives reach the bucket from a
process of their own, retention deletes them only once verified, and no credential from the
environment reaches an archive, a record, a log line or an HTTP response."""

from __future__ import annotations

import hashlib
import io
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
