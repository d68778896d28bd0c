"""Archive sync to an S3-compatible bucket (issue 28): a real S3 protocol server on loopback
(moto's server mode, ``tests/s3_server.py``), real MCAP archives written by
``telemetry.archive``: upload, index and metadata; resume after a kill mid-upload; offline
then catch-up in order; retention only after a verified upload; a corrupted object found by
its hash and uploaded again; the conditional index put; the ``foxglove`` record."""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from mcap.reader import make_reader

from arm import load_arm_model
from service.retention import RetentionPolicy, prune_archives
from telemetry.archive import FOXGLOVE_METADATA_NAME, TrialArchive
from telemetry.bucket import BucketURL, IndexEntry, archive_key, index_key, make_client
from telemetry.sync import ArchiveSync, SyncConfig, SyncState, read_archive_summary, verified_archive_ids
from tests.s3_server import s3_server  # noqa: F401 - the fixture
from tests.telemetry_helpers import synthetic_meta, synthetic_record

REPO = Path(__file__).resolve().parents[1]
BUCKET = "fleet-test"
ROBOT = "g1-left-07"
#: A fixed trial start (2026-03-04 05:06:07 UTC) [ns]: the key's date path is known.
START_NS = int(dt.datetime(2026, 3, 4, 5, 6, 7, tzinfo=dt.timezone.utc).timestamp() * 1e9)


@pytest.fixture(scope="module")
def arm():
    return load_arm_model()


def write_archive(arm, folder: Path, trial_id: str, ticks: int = 20, start_ns: int = START_NS, model_path=None,
                  mtime_s: float | None = None, robot_id: str | None = ROBOT) -> Path:
    """A closed trial archive as the service writes it (``telemetry.archive``), with a result."""
    import dataclasses

    path = folder / f"{trial_id}.mcap"
    meta = dataclasses.replace(synthetic_meta(trial_id, path), start_time_ns=start_ns, robot_id=robot_id,
                               robot_name="Left G1 #7" if robot_id else None,
                               **({"model_path": model_path} if model_path else {}))
    a = TrialArchive(meta)
    for k in range(ticks):
        a.write_tick(synthetic_record(arm, k))
    a.close({"status": "succeeded", "reason": "success", "ticks": ticks,
             "energy": {"net_j": 1.5, "absolute_j": 2.5, "battery_j": 2.5, "duration_s": 0.2},
             "settled": {"tick": ticks, "energy": {"net_j": 1.25, "absolute_j": 2.25, "baseline_w": 3.3}}})
    if mtime_s is not None:
        os.utime(path, (mtime_s, mtime_s))
    return path


def sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def new_sync(s3, folder: Path, **kw) -> ArchiveSync:
    return ArchiveSync(SyncConfig(f"s3://{BUCKET}/fleet", ROBOT, folder, endpoint_url=s3.url, region="us-east-1",
                                  **kw))


def test_upload_index_metadata_and_the_foxglove_record(s3_server, arm, tmp_path):
    s3_server.create_bucket(BUCKET)
    paths = [write_archive(arm, tmp_path, f"t{i}", ticks=10 + i, mtime_s=1_000 + i) for i in range(3)]
    r = new_sync(s3_server, tmp_path).sync_once()
    assert r.uploaded == ["t0.mcap", "t1.mcap", "t2.mcap"] and not r.failed and r.offline is None
    c, url = s3_server.client(), BucketURL.parse(f"s3://{BUCKET}/fleet")
    for i, p in enumerate(paths):
        key = archive_key(url, ROBOT, p.stem, START_NS)
        assert key == f"fleet/robots/{ROBOT}/2026/03/04/{p.stem}.mcap"
        obj = c.get_object(Bucket=BUCKET, Key=key)
        body = obj["Body"].read()
        assert body == p.read_bytes() and obj["Metadata"]["sha256"] == sha(p)
        entry = IndexEntry.from_json(c.get_object(Bucket=BUCKET, Key=index_key(url, ROBOT, p.stem))["Body"].read())
        assert (entry.robot_id, entry.trial_id, entry.key, entry.size_bytes, entry.sha256) == \
            (ROBOT, p.stem, key, p.stat().st_size, sha(p))
        assert entry.controller == "policy" and entry.outcome == "succeeded"
        assert entry.energy == {"net_j": 1.25, "absolute_j": 2.25}  # the settled energy, joules only
        assert entry.channels["/joint_state"] == 10 + i and entry.channels["/result"] == 1
        assert START_NS <= entry.start_time_ns < entry.end_time_ns
    again = new_sync(s3_server, tmp_path)
    assert again.candidates() == [] and again.sync_once().uploaded == []  # the state holds them as verified
    with open(paths[0], "rb") as f:  # the robot, in Foxglove's form
        records = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert records[FOXGLOVE_METADATA_NAME] == {"deviceId": ROBOT, "deviceName": "Left G1 #7"}


def test_the_index_put_is_conditional_and_never_overwrites(s3_server, arm, tmp_path):
    s3_server.create_bucket(BUCKET)
    p = write_archive(arm, tmp_path, "replayed")
    c, url = s3_server.client(), BucketURL.parse(f"s3://{BUCKET}/fleet")
    ikey = index_key(url, ROBOT, "replayed")
    c.put_object(Bucket=BUCKET, Key=ikey, Body=b'{"first": "writer"}')
    r = new_sync(s3_server, tmp_path).sync_once()
    assert r.uploaded == ["replayed.mcap"]  # the archive went, its index stayed as it was
    assert c.get_object(Bucket=BUCKET, Key=ikey)["Body"].read() == b'{"first": "writer"}'
    from botocore.exceptions import ClientError

    with pytest.raises(ClientError) as err:  # the store's answer itself: 412
        c.put_object(Bucket=BUCKET, Key=ikey, Body=b"{}", IfNoneMatch="*")
    assert err.value.response["ResponseMetadata"]["HTTPStatusCode"] == 412
    assert p.exists()


KILL_SCRIPT = textwrap.dedent("""
    import sys, threading
    sys.path.insert(0, {repo!r})
    from telemetry.sync import ArchiveSync, SyncConfig
    sync = ArchiveSync(SyncConfig({bucket!r}, {robot!r}, {folder!r}, endpoint_url={url!r}, region="us-east-1",
                                  multipart_threshold_bytes=5 * 2**20, multipart_chunk_bytes=5 * 2**20))
    parts = []
    def after_part(**kw):
        parts.append(1)
        if len(parts) == 2:
            print("parts", len(parts), flush=True)
            threading.Event().wait()  # hang here: the test kills us mid-upload
    sync.client.meta.events.register("after-call.s3.UploadPart", after_part)
    sync.sync_once()
""")


def test_resume_after_a_kill_mid_multipart_upload(s3_server, arm, tmp_path):
    s3_server.create_bucket(BUCKET)
    big = tmp_path / "big_model.xml"  # an attachment makes a real archive of three 5 MiB parts
    big.write_bytes(os.urandom(12 * 2**20))
    folder = tmp_path / "archives"
    folder.mkdir()
    p = write_archive(arm, folder, "bigone", model_path=big)
    script = KILL_SCRIPT.format(repo=str(REPO), bucket=f"s3://{BUCKET}/fleet", robot=ROBOT, folder=str(folder),
                                url=s3_server.url)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, env=os.environ.copy())
    try:
        assert proc.stdout.readline().strip() == "parts 2"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    c, url = s3_server.client(), BucketURL.parse(f"s3://{BUCKET}/fleet")
    key = archive_key(url, ROBOT, "bigone", START_NS)
    assert [u["Key"] for u in c.list_multipart_uploads(Bucket=BUCKET).get("Uploads", [])] == [key]
    assert "Contents" not in c.list_objects_v2(Bucket=BUCKET, Prefix=key)  # nothing complete went up
    assert verified_archive_ids(folder) == set()
    sync = new_sync(s3_server, folder, multipart_threshold_bytes=5 * 2**20, multipart_chunk_bytes=5 * 2**20)
    r = sync.sync_once()
    assert r.uploaded == ["bigone.mcap"]
    assert c.list_multipart_uploads(Bucket=BUCKET).get("Uploads", []) == []  # the stale one aborted
    head = c.head_object(Bucket=BUCKET, Key=key)
    assert head["ContentLength"] == p.stat().st_size and head["Metadata"]["sha256"] == sha(p)
    assert head["ETag"].strip('"').endswith("-3")  # multipart: three parts
    assert hashlib.sha256(c.get_object(Bucket=BUCKET, Key=key)["Body"].read()).hexdigest() == sha(p)
    assert verified_archive_ids(folder) == {"bigone"}


def test_offline_keeps_the_files_then_catches_up_oldest_first(s3_server, arm, tmp_path):
    s3_server.create_bucket(BUCKET)
    # modification order differs from name order: the catch-up follows the age
    for name, mtime in (("c", 1_000), ("a", 2_000), ("b", 3_000)):
        write_archive(arm, tmp_path, name, mtime_s=mtime)
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        dead = f"http://127.0.0.1:{s.getsockname()[1]}"
    offline = ArchiveSync(SyncConfig(f"s3://{BUCKET}/fleet", ROBOT, tmp_path, endpoint_url=dead, region="us-east-1",
                                     delete_after_verify=True))
    r = offline.sync_once()
    assert r.offline is not None and "unreachable" in r.offline and r.left == 3 and not r.uploaded
    assert sorted(p.name for p in tmp_path.glob("*.mcap")) == ["a.mcap", "b.mcap", "c.mcap"]  # all kept
    order = []
    back = new_sync(s3_server, tmp_path, delete_after_verify=True)
    r = back.sync_once(progress=lambda i, n, path, outcome: order.append((path.stem, outcome)))
    assert order == [("c", "uploaded"), ("a", "uploaded"), ("b", "uploaded")]
    assert r.deleted == ["c.mcap", "a.mcap", "b.mcap"] and not list(tmp_path.glob("*.mcap"))
    keys = [o["Key"] for o in s3_server.client().list_objects_v2(Bucket=BUCKET, Prefix="fleet/robots/")["Contents"]]
    assert sorted(Path(k).stem for k in keys) == ["a", "b", "c"]


def test_retention_deletes_only_after_a_verified_upload(s3_server, arm, tmp_path, monkeypatch):
    s3_server.create_bucket(BUCKET)
    for i, name in enumerate(["old", "mid", "new"]):
        write_archive(arm, tmp_path, name, mtime_s=1_000 + i)
    sync = new_sync(s3_server, tmp_path)
    real_upload = ArchiveSync._upload

    def corrupt_mid(self, path, key, sha256):  # "mid" never arrives intact: never verified
        if path.stem == "mid":
            self.client.put_object(Bucket=self.url.bucket, Key=key, Body=b"garbage", Metadata={"sha256": sha256})
        else:
            real_upload(self, path, key, sha256)

    monkeypatch.setattr(ArchiveSync, "_upload", corrupt_mid)
    r = sync.sync_once()
    assert r.uploaded == ["old.mcap", "new.mcap"] and list(r.failed) == ["mid.mcap"]
    verified = verified_archive_ids(tmp_path)
    assert verified == {"old", "new"}
    # a budget of nothing: without sync everything would go; with it only the verified
    pruned = prune_archives(tmp_path, RetentionPolicy(archive_max_mb=1e-9), keep=set(), deletable=verified)
    assert sorted(p.trial_id for p in pruned) == ["new", "old"]
    assert [p.name for p in tmp_path.glob("*.mcap")] == ["mid.mcap"]
    # a verified file changed afterwards (rewritten) is no longer verified
    write_archive(arm, tmp_path, "new", ticks=5)
    assert "new" not in verified_archive_ids(tmp_path)


def test_a_corrupted_object_is_found_by_its_hash_and_uploaded_again(s3_server, arm, tmp_path, caplog):
    s3_server.create_bucket(BUCKET)
    p = write_archive(arm, tmp_path, "bitrot")
    assert new_sync(s3_server, tmp_path).sync_once().uploaded == ["bitrot.mcap"]
    c, url = s3_server.client(), BucketURL.parse(f"s3://{BUCKET}/fleet")
    key = archive_key(url, ROBOT, "bitrot", START_NS)
    good = p.read_bytes()
    wrong = bytes([good[0] ^ 0xFF]) + good[1:]  # same length, the right sha256 in its metadata
    c.put_object(Bucket=BUCKET, Key=key, Body=wrong, Metadata={"sha256": sha(p)}, ChecksumAlgorithm="SHA256")
    caplog.set_level(logging.WARNING, logger="g1reach.sync")
    r = new_sync(s3_server, tmp_path, reverify=True).sync_once()
    assert r.uploaded == ["bitrot.mcap"]
    hits = [rec for rec in caplog.records if rec.getMessage() == "sync_object_mismatch"]
    assert len(hits) == 1 and hits[0].trial_id == "bitrot" and "checksum" in hits[0].why
    assert c.get_object(Bucket=BUCKET, Key=key)["Body"].read() == good
    # a shorter object with no metadata at all: found by the size
    c.put_object(Bucket=BUCKET, Key=key, Body=good[:100])
    assert new_sync(s3_server, tmp_path, reverify=True).sync_once().uploaded == ["bitrot.mcap"]
    assert c.get_object(Bucket=BUCKET, Key=key)["Body"].read() == good


def test_an_archive_being_written_is_not_uploaded(s3_server, arm, tmp_path):
    s3_server.create_bucket(BUCKET)
    p = write_archive(arm, tmp_path, "done")
    cut = tmp_path / "running.mcap"
    cut.write_bytes(p.read_bytes()[: p.stat().st_size // 2])  # no footer yet
    r = new_sync(s3_server, tmp_path, delete_after_verify=True).sync_once()
    assert r.uploaded == ["done.mcap"] and r.not_closed == ["running.mcap"] and cut.exists()
    with pytest.raises(Exception, match="not a closed MCAP archive"):
        read_archive_summary(cut)


def test_an_archive_of_another_robot_is_refused(s3_server, arm, tmp_path):
    s3_server.create_bucket(BUCKET)
    write_archive(arm, tmp_path, "theirs")
    r = ArchiveSync(SyncConfig(f"s3://{BUCKET}", "g1-other", tmp_path, endpoint_url=s3_server.url,
                               delete_after_verify=True)).sync_once()
    assert list(r.failed) == ["theirs.mcap"] and "g1-left-07" in r.failed["theirs.mcap"]
    assert (tmp_path / "theirs.mcap").exists()


def test_state_file_survives_garbage(tmp_path):
    (tmp_path / ".g1reach-sync.json").write_text("{not json")
    assert SyncState(tmp_path / ".g1reach-sync.json").entries == {}
    assert verified_archive_ids(tmp_path) == set()


def test_g1reach_sync_command(s3_server, arm, tmp_path, capsys):
    from cli.main import main

    s3_server.create_bucket(BUCKET)
    write_archive(arm, tmp_path, "cli1")
    rc = main(["sync", str(tmp_path), "--bucket", f"s3://{BUCKET}/p", "--robot-id", ROBOT, "--endpoint-url",
               s3_server.url, "--delete-after-verify"])
    out = capsys.readouterr()
    assert rc == 0 and "[1/1] cli1.mcap" in out.out and "1 uploaded" in out.out, out
    assert not (tmp_path / "cli1.mcap").exists()
    write_archive(arm, tmp_path, "cli2")
    rc = main(["sync", str(tmp_path), "--bucket", "s3://no-such-bucket", "--robot-id", ROBOT, "--endpoint-url",
               s3_server.url])
    err = capsys.readouterr().err
    assert rc == 2 and "NoSuchBucket" in err and (tmp_path / "cli2.mcap").exists()
    assert main(["sync", str(tmp_path), "--bucket", "http://nope", "--robot-id", ROBOT]) == 2
    assert "s3://<bucket>" in capsys.readouterr().err


def test_run_forever_reports_offline_and_takes_a_backlog_without_waiting(s3_server, arm, tmp_path):
    import socket
    import threading

    from telemetry.sync import run_forever

    s3_server.create_bucket(BUCKET)
    for i in range(3):
        write_archive(arm, tmp_path, f"b{i}", mtime_s=1_000 + i)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        dead = f"http://127.0.0.1:{s.getsockname()[1]}"
    reports, stop = [], threading.Event()

    def on_pass(report):
        reports.append(report)
        stop.set()

    run_forever(SyncConfig(f"s3://{BUCKET}", ROBOT, tmp_path, endpoint_url=dead, region="us-east-1",
                           interval_s=600.0), stop, on_pass)
    assert reports[0].offline is not None and reports[0].left == 3
    reports.clear()
    stop.clear()

    def until_done(report):
        reports.append(report)
        if report.left == 0:
            stop.set()

    # one archive per pass, 600 s between passes: a backlog must not wait for the interval
    t = threading.Thread(target=run_forever, args=(SyncConfig(f"s3://{BUCKET}", ROBOT, tmp_path,
                                                              endpoint_url=s3_server.url, region="us-east-1",
                                                              interval_s=600.0, pass_max_files=1), stop, until_done))
    t.start()
    t.join(30.0)
    stop.set()
    assert not t.is_alive()
    assert [r.uploaded for r in reports] == [["b0.mcap"], ["b1.mcap"], ["b2.mcap"]]
    assert [r.left for r in reports] == [2, 1, 0]


def test_a_vanished_or_unreadable_archive_fails_alone_not_the_pass(s3_server, arm, tmp_path, monkeypatch):
    """A file deleted after the listing, or one that cannot be read, costs that file only:
    the pass goes on (the uploader process does not die on an OSError)."""
    import telemetry.sync as sync_mod

    s3_server.create_bucket(BUCKET)
    for i, name in enumerate(["first", "bad", "last"]):
        write_archive(arm, tmp_path, name, mtime_s=1_000 + i)
    sync = new_sync(s3_server, tmp_path)
    listed = sync.candidates() + [tmp_path / "vanished.mcap"]  # listed, then deleted before its turn
    monkeypatch.setattr(sync, "candidates", lambda: listed)
    real_hash = sync_mod.file_sha256

    def failing_hash(path):
        if Path(path).stem == "bad":
            raise OSError(5, "Input/output error", str(path))
        return real_hash(path)

    monkeypatch.setattr(sync_mod, "file_sha256", failing_hash)
    outcomes = []
    r = sync.sync_once(progress=lambda i, n, path, outcome: outcomes.append((path.stem, outcome)))
    assert r.uploaded == ["first.mcap", "last.mcap"] and list(r.failed) == ["bad.mcap"]
    assert "Input/output error" in r.failed["bad.mcap"]
    assert outcomes == [("first", "uploaded"), ("bad", "failed"), ("last", "uploaded"), ("vanished", "gone")]
    assert verified_archive_ids(tmp_path) == {"first", "last"} and (tmp_path / "bad.mcap").exists()


def test_credentials_in_the_endpoint_url_are_refused_and_never_shown(arm, tmp_path, capsys):
    """``--endpoint-url http://KEY:SECRET@host``: refused before any request (the archive
    stays), and neither part of the user info reaches the error."""
    from cli.main import main
    from telemetry.bucket import BucketError

    p = write_archive(arm, tmp_path, "kept")
    url = "http://KEYID-XYZ:SECRET-XYZ@127.0.0.1:9"
    with pytest.raises(BucketError) as err:
        ArchiveSync(SyncConfig(f"s3://{BUCKET}", ROBOT, tmp_path, endpoint_url=url))
    assert err.value.field == "endpoint_url" and err.value.value == "http://127.0.0.1:9"
    assert main(["sync", str(tmp_path), "--bucket", f"s3://{BUCKET}", "--robot-id", ROBOT, "--endpoint-url", url,
                 "--delete-after-verify"]) == 2
    cap = capsys.readouterr()
    assert "never in the endpoint URL" in cap.err and p.exists()
    for secret in ("KEYID-XYZ", "SECRET-XYZ"):
        assert secret not in cap.err + cap.out + str(err.value)


#: Most bytes one state entry takes [B] (measured ~230: name, size, mtime, a 64-hex sha256,
#: the key, when verified); the state's JSON wrapper adds less than 100.
STATE_ENTRY_MAX_BYTES = 400


def test_the_state_holds_only_present_files_while_retention_deletes(s3_server, arm, tmp_path):
    """The service's uploader (no ``delete_after_verify``) with retention deleting behind it:
    after many uploads the state names only the folder's files (bounded, not one entry per
    archive ever), a present file is still known as verified, and retention deletes only
    verified files (a cut archive is never verified, never deleted)."""
    from telemetry.sync import SYNC_STATE_FILE

    s3_server.create_bucket(BUCKET)
    cut = write_archive(arm, tmp_path, "cut", mtime_s=500)
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size * 6 // 10])  # killed mid-write: never closed
    sync = new_sync(s3_server, tmp_path)
    rounds, per_round = 6, 3
    pruned_ids: list[str] = []
    for r in range(rounds):
        names = [f"t{r}_{i}" for i in range(per_round)]
        for i, name in enumerate(names):
            write_archive(arm, tmp_path, name, mtime_s=1_000 + 10 * r + i)
        report = sync.sync_once()
        assert sorted(report.uploaded) == sorted(f"{n}.mcap" for n in names) and report.not_closed == ["cut.mcap"]
        verified = verified_archive_ids(tmp_path)
        assert set(names) <= verified and "cut" not in verified
        # a budget of nothing: every verified archive goes but the newest (a running trial's keep)
        pruned = prune_archives(tmp_path, RetentionPolicy(archive_max_mb=1e-9), keep={names[-1]},
                                deletable=verified)
        assert {p.trial_id for p in pruned} <= verified and cut.exists()
        pruned_ids += [p.trial_id for p in pruned]
    assert len(pruned_ids) == rounds * per_round - 1
    sync.sync_once()  # the next pass starts by dropping the deleted files' entries
    present = {p.name for p in tmp_path.glob("*.mcap")}
    assert present == {"cut.mcap", f"t{rounds - 1}_{per_round - 1}.mcap"}
    state = SyncState(tmp_path / SYNC_STATE_FILE)
    assert set(state.entries) == {f"t{rounds - 1}_{per_round - 1}.mcap"}  # only present files, all verified
    assert (tmp_path / SYNC_STATE_FILE).stat().st_size <= STATE_ENTRY_MAX_BYTES * len(present) + 100
    assert verified_archive_ids(tmp_path) == {f"t{rounds - 1}_{per_round - 1}"}  # retention still knows it
    for tid in pruned_ids:  # what was deleted lives on in the bucket (its record keeps the key)
        assert sync.client.head_object(Bucket=BUCKET, Key=archive_key(sync.url, ROBOT, tid, START_NS))
