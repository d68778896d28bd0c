"""Retention: archives by size and age (never the running trial's), records by rows, disk refusal."""

import os
import time
import warnings

import numpy as np
import pytest

warnings.filterwarnings("ignore", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402

from arm import load_arm_model  # noqa: E402
from arm.kinematics import matrix_to_quat_wxyz  # noqa: E402
from service.api import create_app  # noqa: E402
from service.retention import RetentionPolicy, prune_archives  # noqa: E402
from service.settings import load_settings  # noqa: E402
from service.store import TrialStore  # noqa: E402
from service.trials import TrialManager  # noqa: E402


def _archive(d, name, size_bytes, age_s):
    p = d / f"{name}.mcap"
    p.write_bytes(b"\0" * size_bytes)
    t = time.time() - age_s
    os.utime(p, (t, t))
    return p


def test_size_limit_prunes_oldest_first_and_never_the_running_trial(tmp_path):
    d = tmp_path / "archives"
    d.mkdir()
    for i, name in enumerate(["a", "b", "c", "d"]):  # a oldest
        _archive(d, name, 400_000, age_s=100 - i)
    pruned = prune_archives(d, RetentionPolicy(archive_max_mb=1.0), keep={"a"}, headroom=False)
    assert [p.trial_id for p in pruned] == ["b", "c"] and all(p.reason == "size" for p in pruned)
    assert sorted(p.stem for p in d.glob("*.mcap")) == ["a", "d"]
    assert sum(p.stat().st_size for p in d.glob("*.mcap")) <= 1e6


def test_size_limit_leaves_room_for_the_next_trial_archive(tmp_path):
    """Pruning runs between trials: it leaves room for one more archive as large as the
    largest there, so the directory stays within the limit while the next one is written."""
    d = tmp_path / "archives"
    d.mkdir()
    for i, name in enumerate(["a", "b", "c", "d"]):
        _archive(d, name, 400_000, age_s=100 - i)
    pruned = prune_archives(d, RetentionPolicy(archive_max_mb=1.0), keep=set())
    assert [p.trial_id for p in pruned] == ["a", "b", "c"]
    assert sum(p.stat().st_size for p in d.glob("*.mcap")) + 400_000 <= 1e6


def test_age_limit(tmp_path):
    d = tmp_path / "archives"
    d.mkdir()
    _archive(d, "old", 10, age_s=3 * 86400)
    _archive(d, "new", 10, age_s=60)
    pruned = prune_archives(d, RetentionPolicy(archive_max_age_days=2.0), keep=set())
    assert [(p.trial_id, p.reason) for p in pruned] == [("old", "age")]
    assert not prune_archives(d, RetentionPolicy(), keep=set())  # no limits: nothing goes


def test_row_limit_keeps_the_newest_and_unfinished_records(tmp_path):
    s = TrialStore(tmp_path / "t.sqlite")
    ids = [s.create("succeeded", {"i": i}, "policy").id for i in range(10)]
    running = s.create("running", {"i": 10}, "policy").id
    assert s.prune_rows(5) == 6
    left = {r.id for r in s.list(100)}
    assert left == set(ids[-4:]) | {running}


def _body():
    p, R = load_arm_model().fk(np.array([-0.6, 0.4, 0.1, 0.8, 0.2, 0.1, 0.0]))
    return {"position": p.tolist(), "orientation": matrix_to_quat_wxyz(R).tolist(), "controller": "minjerk"}


def test_service_prunes_after_a_trial_and_says_so(tmp_path):
    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=True, rerun=False,
                                   archive_max_mb=1e-6))
    m.start()
    try:
        c = TestClient(create_app(m))
        first = c.post("/reach?wait=true", json=_body()).json()
        second = c.post("/reach?wait=true", json=_body()).json()
        m.records.flush()
        r1 = m.get(first["id"])
        assert r1.archive_path and r1.result["archive_pruned"]["reason"] == "size"
        assert c.get(f"/trials/{first['id']}/archive").status_code == 410
        assert m.get(second["id"]).result.get("archive_pruned", {}).get("reason") == "size"
        assert not list((tmp_path / "runs" / "archives").glob("*.mcap"))
        assert 'g1reach_disk_bytes{what="free"}' in c.get("/metrics").text
    finally:
        m.close()


def test_admission_refuses_before_the_disk_is_full(tmp_path):
    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False,
                                   disk_min_free_mb=1e12))
    m.start()
    try:
        c = TestClient(create_app(m))
        r = c.post("/reach", json=_body())
        assert r.status_code == 507 and r.json()["error"] == "disk_full" and r.json()["limit_mb"] == 1e12
        assert c.get("/trials").json() == []  # nothing recorded, nothing moved
        assert c.post("/reach", json={**_body(), "dry_run": True}).status_code == 200
    finally:
        m.close()


def test_the_quarantine_of_unrecoverable_archives_has_its_own_limits(tmp_path):
    """``archives/unrecoverable/``: pruned by age (the archives' limit, else 30 days) and to a
    tenth of ``archive_max_mb``, oldest first; the main folder's listing never sees it."""
    from service.retention import (UNRECOVERABLE_BUDGET_FRACTION, UNRECOVERABLE_MAX_AGE_DAYS, prune_quarantine,
                                   quarantine_archive, quarantine_policy, quarantine_status)

    now_s = 1_000_000_000.0
    for i, name in enumerate(["a", "b", "c", "d"]):  # 400 B each, a second apart
        p = tmp_path / f"{name}.mcap"
        p.write_bytes(b"x" * 400)
        os.utime(p, (now_s - 10 + i, now_s - 10 + i))
        assert quarantine_archive(p) == tmp_path / "unrecoverable" / f"{name}.mcap"
    assert not list(tmp_path.glob("*.mcap")) and quarantine_status(tmp_path) == (4, 1600)
    assert quarantine_policy(RetentionPolicy(None, None)).archive_max_age_days == UNRECOVERABLE_MAX_AGE_DAYS
    policy = RetentionPolicy(archive_max_mb=0.01, archive_max_age_days=7)  # quarantine: 1000 B, 7 days
    assert quarantine_policy(policy).archive_max_mb == pytest.approx(0.01 * UNRECOVERABLE_BUDGET_FRACTION)
    pruned = prune_quarantine(tmp_path, policy, now_s=now_s)
    assert [(p.trial_id, p.reason) for p in pruned] == [("a", "size"), ("b", "size")]  # 1600 -> 800 <= 1000
    assert quarantine_status(tmp_path) == (2, 800)
    assert [(p.trial_id, p.reason) for p in prune_quarantine(tmp_path, policy, now_s=now_s + 8 * 86_400)] == \
        [("c", "age"), ("d", "age")]
    assert prune_quarantine(tmp_path / "nowhere", policy) == []
