"""Issue 28's acceptance: archives uploaded from a running service during continuous reaches.

An in-process service (``TrialManager`` + the FastAPI app over the ASGI test client, MuJoCo
backend, real-time 100 Hz loop, telemetry in its own process writing one MCAP per trial,
``sync_enabled`` against a moto S3 server in a separate process) with ``--archives`` small
closed archives pre-generated in its archive folder (older than any reach) and a disk budget
(``archive_max_mb``) well below what the folder holds. Reaches run back to back (min-jerk
between two poses, ``?wait=true``) through three phases:

* **A** (``--phase-a-s``): the uploader not started; nothing is verified, so retention
  deletes nothing and the folder stays over its budget (logged);
* **B**: the uploader process started: reaches go on until every archive (pre-generated and
  reached) is verified in the bucket;
* **A2** (``--phase-a-s`` / 2): the uploader stopped again (drift check).

Every reach tick's lateness is recorded from the loop's sink (the control thread), so the
phases' p50/p99/p99.9/max sit side by side. At the end: every archive the service wrote is in
the bucket with the sha256 the benchmark computed itself before upload (the pre-generated files
as written, each reach's archive as soon as it is closed; a GET of each object, hashed), every
deletion by retention was of an archive the sync state held as verified at that moment (the
state retention itself read), the folder's size over time (under budget only once the backlog
is verified), and the sync state's size (it names only the folder's files: bounded). The moto server
stands in for a remote store, so it runs in SCHED_IDLE (``chrt --idle``) on the same cores.

    .venv/bin/python benchmarks/bench_sync_upload.py --archives 500 --out results/fleet/sync_upload_<date>.json
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import logging
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

#: Fake credentials for the loopback store (moto accepts any): in the environment only.
FAKE_ENV = {"AWS_ACCESS_KEY_ID": "bench-key-id", "AWS_SECRET_ACCESS_KEY": "bench-secret", "AWS_DEFAULT_REGION":
            "us-east-1"}
BUCKET, ROBOT = "fleet-bench", "g1-bench"
#: Ticks of one pre-generated archive [ticks] (0.3 s of trial: a small archive, ~50 kB).
PREGEN_TICKS = 30
#: Sampling period of the folder size and the verified count [s].
SAMPLE_PERIOD_S = 0.5
#: Longest wait for the uploader to verify everything once the reaches stopped [s].
FINAL_SYNC_TIMEOUT_S = 120.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pregen(args: tuple[str, list[str], int]) -> list[tuple[str, str]]:
    """Worker: closed archives for ``ids`` (telemetry.archive), each a second older than the next."""
    import dataclasses

    from arm import load_arm_model
    from telemetry.archive import TrialArchive
    from tests.telemetry_helpers import synthetic_meta, synthetic_record

    folder, ids, base_s = args
    arm = load_arm_model()
    out = []
    for i, tid in enumerate(ids):
        path = Path(folder) / f"{tid}.mcap"
        meta = dataclasses.replace(synthetic_meta(tid, path), robot_id=ROBOT, robot_name="bench",
                                   start_time_ns=int((base_s + i) * 1e9))
        a = TrialArchive(meta)
        for k in range(PREGEN_TICKS):
            a.write_tick(synthetic_record(arm, k))
        a.close({"status": "succeeded", "reason": "success", "ticks": PREGEN_TICKS,
                 "energy": {"net_j": 1.0, "absolute_j": 2.0}})
        os.utime(path, (base_s + i, base_s + i))
        out.append((path.name, hashlib.sha256(path.read_bytes()).hexdigest()))
    return out


def pregenerate(folder: Path, n: int) -> dict[str, str]:
    """``n`` closed archives in ``folder`` (two worker processes); {file name: sha256}."""
    import multiprocessing as mp

    base_s = time.time() - 86_400 - n  # yesterday: older than every reach archive
    ids = [f"pre{i:04d}" for i in range(n)]
    half = (n + 1) // 2
    jobs = [(str(folder), ids[:half], base_s), (str(folder), ids[half:], base_s + half)]
    with mp.get_context("spawn").Pool(2) as pool:
        return dict(kv for chunk in pool.map(_pregen, jobs) for kv in chunk)


def stats_ms(x: np.ndarray) -> dict:
    x = np.asarray(x, float) * 1e3
    if not x.size:
        return {"ticks": 0}
    return {"ticks": int(x.size), "p50_ms": round(float(np.percentile(x, 50)), 4),
            "p99_ms": round(float(np.percentile(x, 99)), 4), "p999_ms": round(float(np.percentile(x, 99.9)), 4),
            "max_ms": round(float(x.max()), 4), "over_5ms": int((x > 5).sum())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--archives", type=int, default=500)
    ap.add_argument("--phase-a-s", type=float, default=60.0, help="phase A's length [s] (A2: half of it)")
    ap.add_argument("--budget-fraction", type=float, default=0.3,
                    help="archive_max_mb as a fraction of the pre-generated archives' size [-]")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    os.environ.update(FAKE_ENV)
    os.environ.pop("AWS_PROFILE", None)

    import warnings

    warnings.filterwarnings("ignore", category=DeprecationWarning)
    from fastapi.testclient import TestClient

    from arm import load_arm_model
    from arm.kinematics import matrix_to_quat_wxyz
    from service.api import create_app
    from service.composition import compose
    from service.settings import load_settings
    from service.trials import TrialManager
    from telemetry.bucket import BucketURL, make_client
    import service.trial_records as trial_records
    from telemetry.sync import SYNC_STATE_FILE, SyncState, is_closed

    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    moto = subprocess.Popen(["chrt", "--idle", "0", str(Path(sys.executable).parent / "moto_server"), "-H",
                             "127.0.0.1", "-p", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    tmp = tempfile.TemporaryDirectory()
    try:
        client = make_client(url, "us-east-1")
        for _ in range(100):
            try:
                client.create_bucket(Bucket=BUCKET)
                break
            except Exception:  # the server is starting
                time.sleep(0.1)
        runs = Path(tmp.name) / "runs"
        archives = runs / "archives"
        archives.mkdir(parents=True)
        t_gen = time.monotonic()
        local_sha = pregenerate(archives, args.archives)
        gen_s = time.monotonic() - t_gen
        pre_bytes = sum(p.stat().st_size for p in archives.glob("*.mcap"))
        budget_mb = round(args.budget_fraction * pre_bytes / 1e6, 3)
        print(f"{args.archives} archives pre-generated in {gen_s:.1f} s, {pre_bytes / 1e6:.1f} MB; budget "
              f"{budget_mb} MB", flush=True)

        settings = load_settings(runs_dir=runs, realtime=True, telemetry=True, rerun=False, sync_enabled=True,
                                 sync_bucket_url=f"s3://{BUCKET}/bench", robot_id=ROBOT, sync_endpoint_url=url,
                                 sync_region="us-east-1", sync_interval_s=1.0, archive_max_mb=budget_mb)
        parts = compose(settings)
        uploader, parts.sync = parts.sync, None  # phase A: not started
        m = TrialManager(settings, composition=parts)
        state_path = archives / SYNC_STATE_FILE

        # every reach tick's lateness, on the control thread (a preallocated array, no lock)
        lat = np.zeros(2_000_000)
        n_lat = [0]
        sink = m.loop.sink

        def recording_sink(rec) -> None:
            if n_lat[0] < lat.size:
                lat[n_lat[0]] = rec["lateness_s"]
                n_lat[0] += 1
            sink(rec)

        m.loop.sink = recording_sink
        # every deletion by retention: was it verified in the sync state at that moment? (the
        # state as retention read it, on the recorder thread, just before it deleted: the
        # uploader's next pass drops the entries of deleted files, so a later read may miss it)
        pruned: list[dict] = []
        phase = ["A"]
        seen_verified: set[str] = set()  # every file name the state ever held as verified
        retention_read: list[set[str]] = [set()]
        real_verified_archives = trial_records.verified_archives

        def recording_verified_archives(archive_dir, state_path=None):
            keys = real_verified_archives(archive_dir, state_path)
            retention_read[0] = {f"{t}.mcap" for t in keys}
            seen_verified.update(retention_read[0])
            return keys

        trial_records.verified_archives = recording_verified_archives

        def state_now() -> SyncState:
            st = SyncState(state_path)
            seen_verified.update(st.entries)
            return st

        class PruneCheck(logging.Handler):
            def emit(self, record: logging.LogRecord) -> None:
                if record.getMessage() == "archive_pruned":
                    name = f"{record.trial_id}.mcap"
                    pruned.append({"trial_id": record.trial_id, "reason": record.reason, "phase": phase[0],
                                   "verified": name in retention_read[0]})

        trials_log = logging.getLogger("g1reach.trials")
        trials_log.addHandler(PruneCheck())
        trials_log.setLevel(logging.INFO)
        m.start()
        samples: list[dict] = []
        stop_sampling = threading.Event()
        t0 = time.monotonic()

        def sample() -> None:
            while not stop_sampling.wait(SAMPLE_PERIOD_S):
                files = list(archives.glob("*.mcap"))
                size = 0
                for p in files:
                    try:
                        size += p.stat().st_size
                    except FileNotFoundError:
                        pass
                try:
                    state_bytes = state_path.stat().st_size
                except FileNotFoundError:
                    state_bytes = 0
                entries = len(state_now().entries)
                samples.append({"t_s": round(time.monotonic() - t0, 2), "archive_bytes": size, "files": len(files),
                                "verified": len(seen_verified), "state_entries": entries,
                                "state_bytes": state_bytes, "phase": phase[0]})

        threading.Thread(target=sample, daemon=True).start()
        c = TestClient(create_app(m))
        arm = load_arm_model()
        poses = [np.array([-0.6, 0.4, 0.1, 0.8, 0.2, 0.1, 0.0]), np.array([-0.2, 0.3, 0.0, 1.0, 0.0, 0.0, 0.0])]
        bodies = []
        for q in poses:
            p, R = arm.fk(q)
            bodies.append({"position": p.tolist(), "orientation": matrix_to_quat_wxyz(R).tolist(),
                           "controller": "minjerk"})
        reach_ids: dict[str, list[str]] = {"A": [], "B": [], "A2": []}
        bounds: dict[str, list[int]] = {}
        outcomes: dict[str, int] = {}
        pending_hash: list[str] = []  # reach archives not closed yet when their reach ended
        hash_missed: list[str] = []  # gone before the benchmark could hash them (uploaded first)

        def hash_closed() -> None:
            """The local sha256 of each reach archive once closed (before retention may delete it:
            only after its upload is verified, which takes a pass)."""
            for name in list(pending_hash):
                path = archives / name
                if not path.exists():
                    pending_hash.remove(name)
                    hash_missed.append(name)
                elif is_closed(path):
                    try:
                        local_sha[name] = hashlib.sha256(path.read_bytes()).hexdigest()
                    except FileNotFoundError:
                        hash_missed.append(name)
                    pending_hash.remove(name)

        def reach_until(name: str, done) -> None:
            phase[0] = name
            start = n_lat[0]
            k = 0
            while not done():
                rec = c.post("/reach?wait=true", json=bodies[k % 2]).json()
                k += 1
                outcomes[rec.get("status", "?")] = outcomes.get(rec.get("status", "?"), 0) + 1
                if rec.get("id"):
                    reach_ids[name].append(rec["id"])
                    pending_hash.append(f"{rec['id']}.mcap")
                hash_closed()
                if rec.get("status") != "succeeded" and c.get("/state").json().get("fault"):
                    c.post("/reset")
            bounds[name] = [start, n_lat[0]]

        def verified(skip_last: bool) -> bool:
            """Every archive so far is verified (``skip_last``: but the reach that just ended)."""
            ids = [t for v in reach_ids.values() for t in v]
            last = {f"{ids[-1]}.mcap"} if skip_last and ids else set()
            names = ({p.name for p in archives.glob("*.mcap")} | {f"{t}.mcap" for t in ids}) - last
            state_now()
            return names <= seen_verified

        t_a = time.monotonic()
        reach_until("A", lambda: time.monotonic() - t_a >= args.phase_a_s)
        over_a = sum(p.stat().st_size for p in archives.glob("*.mcap"))
        m.sync = uploader
        t_b = time.monotonic()
        m.start_sync()
        reach_until("B", lambda: verified(skip_last=True))
        catch_up_s = time.monotonic() - t_b
        t_end = time.monotonic() + FINAL_SYNC_TIMEOUT_S
        while not verified(skip_last=False) and time.monotonic() < t_end:  # the last reach's archive
            time.sleep(0.2)
        m.sync.close()
        m.records.post(m._retain)
        m.records.flush()
        end_b_bytes = sum(p.stat().st_size for p in archives.glob("*.mcap"))
        m.sync = None
        t_a2 = time.monotonic()
        reach_until("A2", lambda: time.monotonic() - t_a2 >= args.phase_a_s / 2)
        m.records.flush()
        stop_sampling.set()
        # the A2 reaches' archives: uploaded once more by the same code (the CLI's path) for the bucket check
        from telemetry.sync import ArchiveSync, SyncConfig

        last = ArchiveSync(SyncConfig(f"s3://{BUCKET}/bench", ROBOT, archives, endpoint_url=url,
                                      region="us-east-1", pass_max_files=None)).sync_once()
        m.records.post(m._retain)  # and retention once more: they may go now
        m.records.flush()
        hash_closed()
        m.close()
        trial_records.verified_archives = real_verified_archives
        # retention deleted the last pass's files after it: the next pass drops their entries
        left_before = len(set(SyncState(state_path).entries) - {p.name for p in archives.glob("*.mcap")})
        ArchiveSync(SyncConfig(f"s3://{BUCKET}/bench", ROBOT, archives, endpoint_url=url, region="us-east-1",
                               pass_max_files=None)).sync_once()
        state = SyncState(state_path)
        state_bytes_end = state_path.stat().st_size if state_path.exists() else 0
        files_end = {p.name for p in archives.glob("*.mcap")}
        # the bucket: every archive the service held, with the sha256 computed locally
        url_b = BucketURL.parse(f"s3://{BUCKET}/bench")
        objs = []
        for page in client.get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=url_b.key("robots", ROBOT)):
            objs += page.get("Contents", [])
        by_name = {Path(o["Key"]).name: o["Key"] for o in objs}
        expected = set(local_sha) | {f"{t}.mcap" for ids in reach_ids.values() for t in ids}
        mismatched, missing = [], sorted(expected - set(by_name))
        no_local_hash = sorted((expected & set(by_name)) - set(local_sha))
        for name in sorted((expected & set(by_name)) & set(local_sha)):
            body = client.get_object(Bucket=BUCKET, Key=by_name[name])["Body"].read()
            if hashlib.sha256(body).hexdigest() != local_sha[name]:
                mismatched.append(name)
        final_bytes = sum(p.stat().st_size for p in archives.glob("*.mcap"))
        under = [s for s in samples if s["archive_bytes"] <= budget_mb * 1e6]
        lat_of = {k: lat[b[0]:b[1]] for k, b in bounds.items()}
        result = {
            "benchmark": "bench_sync_upload", "date": dt.date.today().isoformat(),
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
            "setup": {"archives_pregenerated": args.archives, "pregenerated_mb": round(pre_bytes / 1e6, 3),
                      "pregen_ticks": PREGEN_TICKS, "pregen_s": round(gen_s, 1), "archive_max_mb": budget_mb,
                      "phase_a_s": args.phase_a_s, "controller": "minjerk", "backend": "mujoco, real-time 100 Hz",
                      "store": "moto_server (separate process, SCHED_IDLE, same 2 cores)",
                      "uploader": "service.sync process (SCHED_IDLE), sync_interval_s 1.0"},
            "tick_lateness": {k: stats_ms(v) for k, v in lat_of.items()},
            "reaches": {k: len(v) for k, v in reach_ids.items()}, "outcomes": outcomes,
            "upload": {"catch_up_s": round(catch_up_s, 1),
                       "archives_per_s": round((args.archives + len(reach_ids["A"]) + len(reach_ids["B"]))
                                               / catch_up_s, 2),
                       "uploader_counters": uploader.counters, "last_pass_after_a2": len(last.uploaded)},
            "bucket": {"objects": len(by_name), "expected": len(expected), "missing": missing,
                       "hash_mismatch": mismatched, "hashed_locally": len(set(local_sha) & expected),
                       "no_local_hash": no_local_hash},
            "sync_state": {"entries_end": len(state.entries), "bytes_end": state_bytes_end,
                           "entries_of_deleted_files_before_the_next_pass": left_before,
                           "entries_not_in_folder_end": len(set(state.entries) - files_end),
                           "files_end": len(files_end),
                           "max_entries": max((s_["state_entries"] for s_ in samples), default=0),
                           "max_bytes": max((s_["state_bytes"] for s_ in samples), default=0),
                           "archives_verified_in_all": len(seen_verified)},
            "disk": {"budget_bytes": int(budget_mb * 1e6), "end_of_phase_a_bytes": over_a,
                     "max_bytes": max(s["archive_bytes"] for s in samples),
                     "first_under_budget_t_s": under[0]["t_s"] if under else None,
                     "first_under_budget_phase": under[0]["phase"] if under else None,
                     "phase_b_start_t_s": round(t_b - t0, 2), "end_of_phase_b_bytes": end_b_bytes,
                     "end_of_phase_b_under_budget": end_b_bytes <= budget_mb * 1e6, "final_bytes": final_bytes,
                     "final_under_budget": final_bytes <= budget_mb * 1e6},
            "retention": {"pruned": len(pruned), "pruned_unverified": sum(not p["verified"] for p in pruned),
                          "pruned_by_phase": {k: sum(p["phase"] == k for p in pruned) for k in ("A", "B", "A2")}},
            "samples": samples,
        }
        a, b = result["tick_lateness"].get("A", {}), result["tick_lateness"].get("B", {})
        result["verdict"] = {
            "p99_ratio_b_over_a": round(b["p99_ms"] / a["p99_ms"], 3) if a.get("p99_ms") and b.get("p99_ms")
            else None,
            "every_archive_in_bucket_with_matching_hash": not missing and not mismatched and not no_local_hash,
            "state_holds_only_present_files": not (set(state.entries) - files_end),
            "deleted_only_after_verification": result["retention"]["pruned_unverified"] == 0,
            "under_budget_after_catch_up": result["disk"]["end_of_phase_b_under_budget"],
            "over_budget_until_uploader_started": over_a > budget_mb * 1e6 and result["retention"]["pruned_by_phase"]["A"] == 0,
            "under_budget_at_end": result["disk"]["final_under_budget"]}
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))
        print(json.dumps({k: result[k] for k in ("tick_lateness", "reaches", "upload", "bucket", "sync_state", "disk",
                                                  "retention", "verdict")}, indent=1, default=str))
        return 0
    finally:
        moto.terminate()
        moto.wait(10)
        tmp.cleanup()


if __name__ == "__main__":
    sys.exit(main())
