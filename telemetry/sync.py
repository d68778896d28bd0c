"""Archive sync: every closed MCAP archive of a folder to the fleet bucket (issue 28).

One pass (:meth:`ArchiveSync.sync_once`) takes the folder's ``*.mcap`` files oldest first
(modification time, then name) that the local state does not already hold as verified, and
for each *closed* one (the file ends in MCAP's footer and its summary reads; the archive of
a running trial has neither, a crashed one needs ``g1reach archive recover``):

1. sha256 of the file, computed locally; the MCAP summary (statistics: first/last message
   time, message counts per channel) and the ``trial`` / ``result`` / ``foxglove`` metadata
   records (controller, outcome, energy, robot) give the :class:`telemetry.bucket.IndexEntry`;
2. HEAD of ``robots/<robot_id>/<yyyy>/<mm>/<dd>/<trial_id>.mcap``: an object with the
   file's size and sha256 is already there (a rerun after a kill between upload and state);
   anything else is replaced: pending multipart uploads of that key are aborted (this robot
   is the only writer of its keys), then boto3's ``upload_file`` (multipart at
   ``multipart_threshold_bytes``, the sha256 as user metadata ``sha256``, S3's own
   ``ChecksumSHA256`` asked for so that the store checks the bytes it received);
3. verification: HEAD again; ``ContentLength`` must equal the local size, the metadata sha256
   the local hash and, where the store returns a whole-object ``ChecksumSHA256`` (a single
   PUT), that too. A mismatch is logged (``sync_object_mismatch``, with the trial id) and the
   object uploaded again, at most :data:`UPLOAD_ATTEMPTS` times (then :class:`SyncVerifyError`:
   the file stays, the next pass tries again);
4. the index object ``index/<robot_id>/<trial_id>.json`` with ``IfNoneMatch="*"``: 412
   means it is there already, and it is never overwritten;
5. the local state (``<folder>/.g1reach-sync.json``: file name, size, mtime, sha256, key,
   when verified), written atomically. Only a verified file may be deleted: by
   ``delete_after_verify`` here, or by the service's retention (:func:`verified_archive_ids`).
   Each pass starts by dropping the entries of files no longer in the folder, so the state
   holds at most the folder's files (a pruned trial's record keeps its bucket key).

The store unreachable (:class:`SyncOfflineError`) ends the pass at once, files kept: the
next pass starts again from the oldest unverified archive, so a robot back online catches
up in order. :func:`run_forever` repeats passes, the pause doubling from ``interval_s`` to
``backoff_max_s`` while offline. Credentials are boto3's chain only
(:func:`telemetry.bucket.make_client`); nothing here logs or stores one.
"""

from __future__ import annotations

import base64
import json
import logging
import math
import os
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from mcap.exceptions import McapError
from mcap.reader import make_reader

from arm.model import file_sha256
from telemetry.archive import FOXGLOVE_METADATA_NAME
from telemetry.bucket import (SHA256_METADATA_KEY, BucketURL, IndexEntry, archive_key, check_endpoint_url,
                              check_robot_id, index_key, make_client, public_endpoint)
from telemetry.errors import (ArchiveNotClosedError, SyncCredentialsError, SyncError, SyncOfflineError,
                              SyncRobotMismatchError, SyncStoreError, SyncVerifyError)

log = logging.getLogger("g1reach.sync")

#: The local state's file name, in the archive folder (not ``*.mcap``: retention never sees it).
SYNC_STATE_FILE = ".g1reach-sync.json"
#: Version of the local state's JSON.
SYNC_STATE_VERSION = 1
#: boto3's TransferConfig defaults [bytes]: multipart from 8 MiB, 8 MiB parts (S3's smallest
#: part is 5 MiB, its largest count 10 000).
MULTIPART_THRESHOLD_BYTES = 8 * 1024 * 1024
MULTIPART_CHUNK_BYTES = 8 * 1024 * 1024
#: Uploads of one archive per pass before it counts as failed [-] (chosen: a corrupted
#: transfer twice in a row means something other than chance; the next pass tries again).
UPLOAD_ATTEMPTS = 3
#: Multipart uploads under this robot's prefix older than this are aborted at the first
#: pass [s] (a day: no upload of a trial archive takes that long; AWS's own lifecycle rule,
#: AbortIncompleteMultipartUpload, counts in days).
STALE_MULTIPART_AGE_S = 86_400.0
#: Most archives per pass [-] (chosen: ~5 s of uploads of service archives on a LAN store):
#: the service runs retention after each pass, so a backlog frees its room as it goes
#: instead of after the whole catch-up; the next pass follows at once while some are left.
PASS_MAX_FILES = 50
#: The MCAP magic that ends a closed file (the MCAP specification, "Magic").
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: Content type of the archive objects (the MCAP specification's media type).
MCAP_CONTENT_TYPE = "application/x-mcap"


# ------------------------------------------------------------------ the archive's summary
@dataclass(frozen=True)
class ArchiveSummary:
    """What the index needs from one closed archive (see :class:`telemetry.bucket.IndexEntry`)."""

    trial_id: str
    start_time_ns: int
    message_start_time_ns: int
    message_end_time_ns: int
    controller: str
    outcome: str | None
    energy: dict[str, float]
    channels: dict[str, int]
    device_id: str | None


def _json_or_none(text: str | None) -> Any:
    try:
        return None if text in (None, "") else json.loads(text)
    except ValueError:
        return None


def _energy_of(result: dict[str, str]) -> dict[str, float]:
    """The settled (else whole-reach) energy {metric: J} of a ``result`` record (keys ``*_j``)."""
    settled = _json_or_none(result.get("settled"))
    energy = settled.get("energy") if isinstance(settled, dict) else None
    if not isinstance(energy, dict):
        energy = _json_or_none(result.get("energy"))
    if not isinstance(energy, dict):
        return {}
    out = {}
    for k, v in energy.items():
        if str(k).endswith("_j") and isinstance(v, (int, float)) and math.isfinite(float(v)):
            out[str(k)] = float(v)
    return out


def is_closed(path: Path) -> bool:
    """The file ends in the MCAP magic (its writer finished it); cheap, no parsing."""
    try:
        with open(path, "rb") as f:
            f.seek(-len(MCAP_MAGIC), os.SEEK_END)
            return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


def read_archive_summary(path: Path) -> ArchiveSummary:
    """The summary and metadata of a closed archive.

    Raises:
        ArchiveNotClosedError: no footer, no summary or no statistics (being written, or cut).
    """
    path = Path(path)
    if not is_closed(path):
        raise ArchiveNotClosedError(path, "no MCAP footer (still being written, or cut by a crash)")
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                raise ArchiveNotClosedError(path, "no summary statistics")
            records = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except (McapError, ValueError, EOFError, OSError) as exc:
        raise ArchiveNotClosedError(path, f"summary unreadable ({exc!r})") from exc
    stats = summary.statistics
    channels: dict[str, int] = {}
    for cid, count in stats.channel_message_counts.items():
        ch = summary.channels.get(cid)
        topic = ch.topic if ch is not None else f"channel_{cid}"
        channels[topic] = channels.get(topic, 0) + int(count)
    trial, result, device = records.get("trial", {}), records.get("result", {}), records.get(FOXGLOVE_METADATA_NAME, {})
    try:
        start_ns = int(trial.get("start_time_ns") or stats.message_start_time)
    except ValueError:
        start_ns = int(stats.message_start_time)
    return ArchiveSummary(trial_id=trial.get("trial_id") or path.stem, start_time_ns=start_ns,
                          message_start_time_ns=int(stats.message_start_time),
                          message_end_time_ns=int(stats.message_end_time),
                          controller=trial.get("controller") or "unknown", outcome=result.get("status") or None,
                          energy=_energy_of(result), channels=channels, device_id=device.get("deviceId") or None)


# ---------------------------------------------------------------------- the local state
class SyncState:
    """What has been verified in the bucket: ``{file name: {size_bytes, mtime_ns, sha256, key,
    verified_unix_s}}`` in a JSON file, rewritten atomically (a kill leaves the old or the new)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.entries: dict[str, dict] = {}
        try:
            doc = json.loads(self.path.read_text())
            if int(doc.get("version", -1)) == SYNC_STATE_VERSION:
                self.entries = {str(k): dict(v) for k, v in dict(doc.get("verified") or {}).items()}
        except FileNotFoundError:
            pass
        except (ValueError, TypeError, AttributeError) as exc:  # unreadable: every file is verified again
            log.warning("sync_state_unreadable", extra={"path": str(self.path), "error": repr(exc)})

    def verified(self, path: Path, st: os.stat_result | None = None) -> bool:
        """The file is verified as it is now (same size and modification time as when verified)."""
        e = self.entries.get(Path(path).name)
        if e is None:
            return False
        try:
            st = st or Path(path).stat()
        except FileNotFoundError:
            return False
        return int(e.get("size_bytes", -1)) == st.st_size and int(e.get("mtime_ns", -1)) == st.st_mtime_ns

    def mark(self, path: Path, st: os.stat_result, sha256: str, key: str) -> None:
        self.entries[Path(path).name] = {"size_bytes": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": sha256,
                                         "key": key, "verified_unix_s": time.time()}

    def forget_missing(self, folder: Path) -> int:
        """Drop the entries of files no longer in ``folder`` (deleted by retention or after
        verification; their trial records keep ``bucket_url``/``bucket_key``): the state then
        holds at most the folder's files. Returns how many were dropped."""
        present = {p.name for p in Path(folder).glob("*.mcap")}  # one listing, not a stat per entry
        before = len(self.entries)
        self.entries = {k: v for k, v in self.entries.items() if k in present}
        return before - len(self.entries)

    def save(self) -> None:
        tmp = self.path.with_name(self.path.name + f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"version": SYNC_STATE_VERSION, "verified": self.entries}, sort_keys=True))
        os.replace(tmp, self.path)


def verified_archives(archive_dir: Path, state_path: Path | None = None) -> dict[str, str]:
    """{trial id (file stem): object key} of the archives in ``archive_dir`` whose upload is
    verified as they are now: the only ones retention may delete while sync is on."""
    archive_dir = Path(archive_dir)
    state = SyncState(state_path or archive_dir / SYNC_STATE_FILE)
    return {Path(name).stem: str(e.get("key")) for name, e in state.entries.items()
            if state.verified(archive_dir / name)}


def verified_archive_ids(archive_dir: Path, state_path: Path | None = None) -> set[str]:
    """The trial ids of :func:`verified_archives`."""
    return set(verified_archives(archive_dir, state_path))


# ---------------------------------------------------------------------- the uploader
@dataclass(frozen=True)
class SyncConfig:
    """Attributes:
    bucket_url: ``s3://bucket[/prefix]``; robot_id: this robot (bucket keys, checked against
        the archives' ``foxglove`` record); archive_dir: the folder of ``*.mcap`` archives.
    state_path: the local state (default ``archive_dir/.g1reach-sync.json``).
    endpoint_url, region, profile: the store and boto3 profile (None: boto3's chain).
    interval_s: pause between passes [s]; backoff_max_s: longest pause while offline [s].
    multipart_threshold_bytes, multipart_chunk_bytes: boto3's TransferConfig [bytes].
    delete_after_verify: delete each local file once its upload is verified.
    reverify: HEAD the files the state holds as verified too (a fresh check of the bucket).
    pass_max_files: most archives per pass (None: all), :data:`PASS_MAX_FILES`.
    """

    bucket_url: str
    robot_id: str
    archive_dir: Path
    state_path: Path | None = None
    endpoint_url: str | None = None
    region: str | None = None
    profile: str | None = None
    interval_s: float = 10.0
    backoff_max_s: float = 300.0
    multipart_threshold_bytes: int = MULTIPART_THRESHOLD_BYTES
    multipart_chunk_bytes: int = MULTIPART_CHUNK_BYTES
    delete_after_verify: bool = False
    reverify: bool = False
    pass_max_files: int | None = PASS_MAX_FILES


@dataclass
class SyncReport:
    """One pass: file names uploaded, found already verified in the bucket, deleted after
    verification, skipped as not closed, failed (name -> why); the offline error that ended
    it early, and how many archives were left for the next pass (offline, stopped, or past
    ``pass_max_files``)."""

    uploaded: list[str] = field(default_factory=list)
    present: list[str] = field(default_factory=list)
    deleted: list[str] = field(default_factory=list)
    not_closed: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    offline: str | None = None
    left: int = 0
    uploaded_bytes: int = 0
    duration_s: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


def _remote_sha256(head: dict) -> tuple[str | None, str | None]:
    """(metadata sha256, the store's whole-object ChecksumSHA256 as hex or None)."""
    meta = {str(k).lower(): v for k, v in (head.get("Metadata") or {}).items()}
    checksum = head.get("ChecksumSHA256")
    whole = None
    if checksum and "-" not in str(head.get("ETag", "")) and "-" not in str(checksum):  # a single PUT's
        try:
            whole = base64.b64decode(checksum).hex()
        except ValueError:
            whole = None
    return meta.get(SHA256_METADATA_KEY), whole


class ArchiveSync:
    """Uploads a folder's closed archives (see the module docstring). Not thread-safe: one
    pass at a time. ``client``: a boto3 S3 client to use (default: :func:`make_client`)."""

    def __init__(self, config: SyncConfig, client: Any = None) -> None:
        self.config = config
        self.url = BucketURL.parse(config.bucket_url)
        self.robot_id = check_robot_id(config.robot_id)
        check_endpoint_url(config.endpoint_url)
        self.archive_dir = Path(config.archive_dir)
        self.state = SyncState(config.state_path or self.archive_dir / SYNC_STATE_FILE)
        self._client = client
        self._swept = False

    @property
    def client(self):
        if self._client is None:
            self._client = make_client(self.config.endpoint_url, self.config.region, self.config.profile)
        return self._client

    @property
    def endpoint(self) -> str:
        """The store's endpoint fit to show (no user info: :func:`telemetry.bucket.public_endpoint`)."""
        return public_endpoint(getattr(getattr(self._client, "meta", None), "endpoint_url", None)
                               or self.config.endpoint_url)

    # ------------------------------------------------------------- store calls
    def _call(self, operation: str, key: str, fn: Callable, *args, **kwargs):
        """``fn(*args, **kwargs)`` with botocore's failures as this module's exceptions."""
        from boto3.exceptions import S3UploadFailedError
        from botocore.exceptions import (ClientError, HTTPClientError, NoCredentialsError, PartialCredentialsError)
        from botocore.exceptions import ConnectionError as BotoConnectionError

        try:
            return fn(*args, **kwargs)
        except (NoCredentialsError, PartialCredentialsError) as exc:
            raise SyncCredentialsError(operation, type(exc).__name__) from exc
        except (BotoConnectionError, HTTPClientError) as exc:
            raise SyncOfflineError(self.endpoint, operation, type(exc).__name__) from exc
        except (ClientError, S3UploadFailedError) as exc:
            cause = exc if isinstance(exc, ClientError) else exc.__context__
            if isinstance(cause, (BotoConnectionError, HTTPClientError)):
                raise SyncOfflineError(self.endpoint, operation, type(cause).__name__) from exc
            if isinstance(cause, ClientError):
                err, meta = cause.response.get("Error", {}), cause.response.get("ResponseMetadata", {})
                raise SyncStoreError(operation, key, str(err.get("Code", "?")), meta.get("HTTPStatusCode"),
                                     str(err.get("Message", ""))) from exc
            raise SyncStoreError(operation, key, type(exc).__name__, None, str(exc)) from exc

    def _head(self, key: str) -> dict | None:
        try:
            return self._call("head_object", key, self.client.head_object, Bucket=self.url.bucket, Key=key,
                              ChecksumMode="ENABLED")
        except SyncStoreError as exc:
            if exc.status == 404 or exc.code in ("404", "NoSuchKey", "NotFound"):
                return None
            raise

    def _abort_pending(self, key: str, older_than_s: float | None = None) -> int:
        """Abort the multipart uploads of ``key`` (a prefix when ``older_than_s`` is given: only
        those started that long ago); returns how many."""
        resp = self._call("list_multipart_uploads", key, self.client.list_multipart_uploads,
                          Bucket=self.url.bucket, Prefix=key)
        n = 0
        for up in resp.get("Uploads") or []:
            if older_than_s is None and up.get("Key") != key:
                continue
            started = up.get("Initiated")
            if older_than_s is not None and started is not None and time.time() - started.timestamp() < older_than_s:
                continue
            self._call("abort_multipart_upload", up["Key"], self.client.abort_multipart_upload,
                       Bucket=self.url.bucket, Key=up["Key"], UploadId=up["UploadId"])
            log.warning("sync_multipart_aborted", extra={"key": up["Key"], "upload_id": up["UploadId"],
                                                         "trial_id": Path(up["Key"]).stem})
            n += 1
        return n

    def _upload(self, path: Path, key: str, sha256: str) -> None:
        from boto3.s3.transfer import TransferConfig

        config = TransferConfig(multipart_threshold=self.config.multipart_threshold_bytes,
                                multipart_chunksize=self.config.multipart_chunk_bytes, use_threads=False)
        self._call("upload_file", key, self.client.upload_file, str(path), self.url.bucket, key,
                   ExtraArgs={"Metadata": {SHA256_METADATA_KEY: sha256}, "ContentType": MCAP_CONTENT_TYPE,
                              "ChecksumAlgorithm": "SHA256"}, Config=config)

    def _put_index(self, entry: IndexEntry) -> bool:
        """The index object, never overwritten: True if written, False if it was there (412)."""
        key = index_key(self.url, entry.robot_id, entry.trial_id)
        try:
            self._call("put_object", key, self.client.put_object, Bucket=self.url.bucket, Key=key,
                       Body=entry.to_json().encode(), ContentType="application/json", IfNoneMatch="*")
            return True
        except SyncStoreError as exc:
            if exc.status == 412 or exc.code == "PreconditionFailed":
                log.info("sync_index_exists", extra={"trial_id": entry.trial_id, "key": key})
                return False
            raise

    @staticmethod
    def _mismatch(head: dict | None, size: int, sha256: str) -> str | None:
        """Why the object in ``head`` is not the local file (None: it is)."""
        if head is None:
            return "missing"
        if int(head.get("ContentLength", -1)) != size:
            return f"size {head.get('ContentLength')} != {size}"
        meta, whole = _remote_sha256(head)
        if meta != sha256:
            return f"metadata sha256 {meta} != {sha256}"
        if whole is not None and whole != sha256:
            return f"store checksum sha256 {whole} != {sha256}"
        return None

    # ------------------------------------------------------------- one archive
    def sync_file(self, path: Path) -> str:
        """Upload (if needed), verify and index one archive; ``uploaded`` or ``present``.

        Raises:
            ArchiveNotClosedError, SyncRobotMismatchError, SyncVerifyError, SyncOfflineError,
            SyncStoreError, SyncCredentialsError.
        """
        path = Path(path)
        st = path.stat()
        summary = read_archive_summary(path)
        if summary.device_id is not None and summary.device_id != self.robot_id:
            raise SyncRobotMismatchError(path, summary.device_id, self.robot_id)
        sha256 = file_sha256(path)
        # the file's stem names the object: a recovered copy (<id>.recovered.mcap) never
        # takes the key of its original
        tid = path.stem
        if summary.trial_id != tid:
            log.info("sync_trial_id_differs", extra={"trial_id": tid, "archive_trial_id": summary.trial_id})
        key = archive_key(self.url, self.robot_id, tid, summary.start_time_ns)
        head = self._head(key)
        why = self._mismatch(head, st.st_size, sha256)
        outcome = "present"
        attempts = 0
        while why is not None:
            if head is not None:  # an object that is not this file: a corrupted or cut upload
                log.warning("sync_object_mismatch", extra={"trial_id": tid, "key": key, "why": why,
                                                           "attempt": attempts})
            if attempts >= UPLOAD_ATTEMPTS:
                meta, _ = _remote_sha256(head or {})
                raise SyncVerifyError(tid, key, st.st_size, sha256, None if head is None else
                                      int(head.get("ContentLength", -1)), meta, attempts)
            self._abort_pending(key)
            self._upload(path, key, sha256)
            attempts += 1
            outcome = "uploaded"
            head = self._head(key)
            why = self._mismatch(head, st.st_size, sha256)
        entry = IndexEntry(self.robot_id, tid, key, st.st_size, sha256, summary.message_start_time_ns,
                           summary.message_end_time_ns, summary.controller, summary.outcome, summary.energy,
                           summary.channels)
        indexed = self._put_index(entry)
        if path.stat().st_mtime_ns != st.st_mtime_ns:  # rewritten meanwhile: verify the new file next pass
            raise ArchiveNotClosedError(path, "changed while it was uploaded")
        self.state.mark(path, st, sha256, key)
        self.state.save()
        log.info("sync_verified", extra={"trial_id": tid, "key": key, "size_bytes": st.st_size, "outcome": outcome,
                                         "uploads": attempts, "index_written": indexed})
        return outcome

    # ------------------------------------------------------------- a pass
    def candidates(self) -> list[Path]:
        """The folder's archives not verified as they are now, oldest first."""
        rows = []
        for p in self.archive_dir.glob("*.mcap"):
            try:
                st = p.stat()
            except FileNotFoundError:
                continue
            if self.config.reverify or not self.state.verified(p, st):
                rows.append((st.st_mtime_ns, p.name, p))
        rows.sort()
        return [r[2] for r in rows]

    def sync_once(self, progress: Callable[[int, int, Path, str], None] | None = None,
                  stop: threading.Event | None = None) -> SyncReport:
        """One pass over the folder (see the module docstring); ``progress(i, n, path, outcome)``
        after each file (outcome: uploaded, present, not_closed, failed, offline, gone: deleted
        since the listing).

        Raises:
            SyncCredentialsError, SyncStoreError: nothing can be uploaded (no credentials, no
                bucket, access denied); SyncOfflineError is reported, not raised.
        """
        t0 = time.monotonic()
        report = SyncReport()
        # bounded state: the entries of files retention deleted since the last pass go (else
        # ~230 B per archive for ever, rewritten after each upload and parsed after each trial)
        if self.state.forget_missing(self.archive_dir):
            self.state.save()
        files = self.candidates()
        cap = self.config.pass_max_files
        if cap is not None and len(files) > cap:
            files, report.left = files[:cap], len(files) - cap
        if not self._swept and files:
            try:
                self._abort_pending(self.url.key("robots", self.robot_id) + "/", older_than_s=STALE_MULTIPART_AGE_S)
                self._swept = True
            except SyncOfflineError as exc:
                report.offline = str(exc)
                report.left += len(files)
                return report
        for i, path in enumerate(files):
            if stop is not None and stop.is_set():
                report.left += len(files) - i
                break
            outcome = "failed"
            try:
                outcome = self.sync_file(path)
                (report.uploaded if outcome == "uploaded" else report.present).append(path.name)
                if outcome == "uploaded":
                    report.uploaded_bytes += self.state.entries[path.name]["size_bytes"]
                if self.config.delete_after_verify and self.state.verified(path):
                    path.unlink(missing_ok=True)
                    report.deleted.append(path.name)
                    log.info("sync_deleted_after_verify", extra={"trial_id": path.stem})
            except ArchiveNotClosedError:
                outcome = "not_closed"
                report.not_closed.append(path.name)
            except SyncOfflineError as exc:
                report.offline = str(exc)
                report.left += len(files) - i
                log.warning("sync_offline", extra={"trial_id": path.stem, "endpoint": exc.endpoint,
                                                   "operation": exc.operation, "reason": exc.reason,
                                                   "archives_left": report.left})
                if progress is not None:
                    progress(i, len(files), path, "offline")
                break
            except (SyncVerifyError, SyncRobotMismatchError) as exc:
                report.failed[path.name] = str(exc)
                log.error("sync_failed", extra={"trial_id": path.stem, "error": str(exc)})
            except SyncStoreError as exc:
                if exc.code in ("NoSuchBucket", "AccessDenied", "InvalidAccessKeyId", "SignatureDoesNotMatch"):
                    raise  # nothing else would go either
                report.failed[path.name] = str(exc)
                log.error("sync_failed", extra={"trial_id": path.stem, "error": str(exc), "code": exc.code})
            except FileNotFoundError:  # deleted since the listing: nothing left to upload
                outcome = "gone"
                log.info("sync_archive_gone", extra={"trial_id": path.stem})
            except OSError as exc:  # unreadable here (permissions, I/O error): this file only, not the pass
                report.failed[path.name] = f"{type(exc).__name__}: {exc}"
                log.error("sync_failed", extra={"trial_id": path.stem, "error": repr(exc)})
            if progress is not None:
                progress(i, len(files), path, outcome)
        if report.deleted:
            self.state.forget_missing(self.archive_dir)
            self.state.save()
        report.duration_s = time.monotonic() - t0
        return report


def run_forever(config: SyncConfig, stop: threading.Event, on_pass: Callable[[SyncReport], None] | None = None,
                client: Any = None) -> None:
    """Passes until ``stop`` is set: ``interval_s`` apart, the pause doubling up to
    ``backoff_max_s`` while the store is unreachable or refuses (no credentials, no bucket)."""
    sync = ArchiveSync(config, client)
    delay_s = config.interval_s
    while not stop.is_set():
        try:
            report = sync.sync_once(stop=stop)
            trouble = report.offline is not None
        except (SyncCredentialsError, SyncStoreError) as exc:
            report = SyncReport(failed={"*": str(exc)})
            trouble = True
            log.error("sync_refused", extra={"error": str(exc)})
        except SyncError as exc:  # any other sync failure: logged, the next pass tries again
            report = SyncReport(failed={"*": str(exc)})
            trouble = True
            log.error("sync_error", extra={"error": str(exc)})
        delay_s = min(delay_s * 2.0, config.backoff_max_s) if trouble else config.interval_s
        if on_pass is not None:
            on_pass(report)
        if not trouble and report.left > 0:
            continue  # a backlog: the next pass at once
        stop.wait(delay_s)
