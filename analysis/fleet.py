"""The fleet archive in an S3-compatible bucket as a report source (issue 28, deliverable 2).

:mod:`telemetry.bucket` lays the bucket out: ``robots/<robot_id>/<yyyy>/<mm>/<dd>/<trial_id>.mcap``
(sha256 in the object's metadata) and one index object per archive,
``index/<robot_id>/<trial_id>.json`` (:class:`telemetry.bucket.IndexEntry`). Here:

* :class:`FleetSelection`: which trials (robots, a UTC date or time range on the trial's
  start, controllers); it is applied to the index objects, so an archive the filters
  exclude is never downloaded.
* :class:`FleetBucket`: lists and reads the index (``index/<robot>/`` per requested robot,
  else ``index/``), and fetches the selected archives into a cache folder, each checked
  against the sha256 of its object metadata and of its index entry
  (:class:`~analysis.errors.ArchiveHashError` names the key of a corrupted object).
* :func:`fleet_report`: the campaign report (:func:`analysis.report.campaign_report`) of
  the selected archives, with the robots compared (n reaches, net and absolute energy per
  reach: mean, median, p95) and where every archive came from.

The power identification of a bucket (``g1reach power identify s3://...``) fetches the
same way: :mod:`analysis.fleet_power`.

Credentials are boto3's own chain (:func:`telemetry.bucket.make_client`); no message,
record or report here carries one, and an endpoint is shown without its user info.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import os
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from arm.model import file_sha256
from telemetry.bucket import (
    SHA256_METADATA_KEY,
    BucketError,
    BucketURL,
    IndexEntry,
    check_robot_id,
    index_key,
    make_client,
    public_endpoint,
)
from analysis.errors import (
    ArchiveHashError,
    BucketAccessError,
    BucketUnreachableError,
    EmptySelectionError,
    FleetFilterError,
    FleetIndexError,
    UnknownRobotError,
)

#: Parallel S3 requests (index GETs, archive downloads) [requests] (chosen: botocore's
#: default connection pool holds 10; a robot day of a few hundred small objects then takes
#: seconds instead of tens of seconds).
FETCH_WORKERS = 8
#: Bytes read from a download stream at a time [B] (chosen: 1 MiB, a few archives' worth
#: of ticks; memory stays flat for any archive size).
DOWNLOAD_CHUNK_BYTES = 1 << 20
#: Keys per list request [keys] (S3's maximum for ListObjectsV2).
LIST_PAGE_KEYS = 1000
#: Nanoseconds per second (index times are ns since the Unix epoch, telemetry.bucket).
NS_PER_S = 1_000_000_000
#: S3 error codes meaning "not there" and "not allowed" (AWS S3 API reference, Error codes;
#: HEAD answers bare HTTP status codes).
MISSING_CODES = ("NoSuchBucket", "NoSuchKey", "404", "NotFound")
DENIED_CODES = ("AccessDenied", "403", "InvalidAccessKeyId", "SignatureDoesNotMatch", "ExpiredToken")
#: How a credential failure is explained (boto3's chain, telemetry.bucket.make_client).
CREDENTIALS_HINT = ("credentials come from boto3's chain: AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY, AWS_PROFILE, "
                    "~/.aws/credentials, an instance role")


# ------------------------------------------------------------------------ selection
def _parse_bound(text: str, name: str, end: bool) -> int:
    """A filter bound [ns since the Unix epoch]: ``YYYY-MM-DD`` (a UTC day: its start for
    ``since``, the next day's start for ``until``, so the day is included) or an ISO
    date-time (naive: UTC; ``until`` includes that instant)."""
    s = str(text).strip()
    try:
        if len(s) == 10:
            day = _dt.date.fromisoformat(s)
            t = _dt.datetime(day.year, day.month, day.day, tzinfo=_dt.timezone.utc)
            return int((t + (_dt.timedelta(days=1) if end else _dt.timedelta())).timestamp()) * NS_PER_S
        t = _dt.datetime.fromisoformat(s.replace("Z", "+00:00"))
    except ValueError as exc:
        raise FleetFilterError(name, text, "an ISO date (YYYY-MM-DD, UTC) or date-time "
                                           "(YYYY-MM-DDTHH:MM[:SS][+HH:MM|Z])") from exc
    if t.tzinfo is None:
        t = t.replace(tzinfo=_dt.timezone.utc)
    whole_s = int(t.timestamp() // 1)
    ns = whole_s * NS_PER_S + t.microsecond * 1000
    return ns + 1 if end else ns


@dataclass(frozen=True)
class FleetSelection:
    """Which trials of the bucket: every filter given must hold (none: every trial).

    Attributes:
        robots: robot ids (any of them); empty: every robot.
        since, until: the trial's start (its index entry's ``start_time_ns``) within
            [since, until], as given (ISO date = a whole UTC day, or date-time); None: open.
        controllers: controller names (any of them); empty: every controller.
    """

    robots: tuple[str, ...] = ()
    since: str | None = None
    until: str | None = None
    controllers: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        robots = tuple(dict.fromkeys(str(r) for r in self.robots))
        for r in robots:
            try:
                check_robot_id(r)
            except BucketError as exc:
                raise FleetFilterError("robot", r, exc.why) from exc
        object.__setattr__(self, "robots", robots)
        object.__setattr__(self, "controllers", tuple(dict.fromkeys(str(c) for c in self.controllers)))
        if self.since_ns is not None and self.until_ns is not None and self.since_ns >= self.until_ns:
            raise FleetFilterError("since/until", (self.since, self.until), "since before until")

    @property
    def since_ns(self) -> int | None:
        """Earliest trial start selected [ns since the Unix epoch], inclusive; None: open."""
        return None if self.since is None else _parse_bound(self.since, "since", end=False)

    @property
    def until_ns(self) -> int | None:
        """First trial start no longer selected [ns since the Unix epoch]; None: open."""
        return None if self.until is None else _parse_bound(self.until, "until", end=True)

    def matches(self, entry: IndexEntry) -> bool:
        lo, hi = self.since_ns, self.until_ns
        return ((not self.robots or entry.robot_id in self.robots)
                and (not self.controllers or entry.controller in self.controllers)
                and (lo is None or entry.start_time_ns >= lo) and (hi is None or entry.start_time_ns < hi))

    def to_dict(self) -> dict:
        return {"robots": list(self.robots), "since": self.since, "until": self.until,
                "controllers": list(self.controllers)}

    def __str__(self) -> str:
        parts = [f"{k}={','.join(v) if isinstance(v, list) else v}" for k, v in self.to_dict().items() if v]
        return " ".join(parts) or "every trial"


def utc_iso(ns: int) -> str:
    """``YYYY-MM-DDTHH:MM:SS.ffffffZ`` of a time [ns since the Unix epoch]."""
    return _dt.datetime.fromtimestamp(ns / NS_PER_S, tz=_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


# --------------------------------------------------------------------------- bucket
@dataclass(frozen=True)
class FetchedArchive:
    """A selected archive, downloaded and verified: its index entry and the local file."""

    entry: IndexEntry
    path: Path


class FleetBucket:
    """The fleet archive at ``url`` (``s3://bucket[/prefix]``), read through one boto3 client.

    Args:
        url: the bucket URL (a string is parsed: :class:`telemetry.bucket.BucketError` when malformed).
        endpoint_url, region, profile: as :func:`telemetry.bucket.make_client`.
        client: a ready S3 client (then the three above are unused).
    """

    def __init__(self, url: str | BucketURL, *, endpoint_url: str | None = None, region: str | None = None,
                 profile: str | None = None, client: Any = None) -> None:
        self.url = url if isinstance(url, BucketURL) else BucketURL.parse(url)
        if client is None:
            try:
                client = make_client(endpoint_url, region, profile)
            except ValueError as exc:  # botocore: an invalid endpoint URL (its text may hold user info)
                raise FleetFilterError("endpoint_url", public_endpoint(endpoint_url), "an http(s) URL of an S3 "
                                       f"endpoint ({type(exc).__name__})") from None
            except Exception as exc:  # botocore.exceptions.ProfileNotFound and its kin: no credential in them
                from botocore.exceptions import BotoCoreError

                if not isinstance(exc, BotoCoreError):
                    raise
                hint = (f"no profile {profile!r} in the AWS config" if type(exc).__name__ == "ProfileNotFound"
                        else CREDENTIALS_HINT)
                raise BucketAccessError(str(self.url), None, type(exc).__name__, hint) from None
        self.client = client
        self.endpoint = public_endpoint(getattr(getattr(self.client, "meta", None), "endpoint_url", None))

    # ------------------------------------------------------------ requests
    def _call(self, fn: Callable[..., Any], key: str | None, **kw: Any) -> Any:
        """One S3 request; botocore's failures as this module's errors (no credential, no
        raw message that could hold the endpoint's user info)."""
        from botocore.exceptions import (
            BotoCoreError,
            ClientError,
            ConnectionClosedError,
            ConnectTimeoutError,
            EndpointConnectionError,
            NoCredentialsError,
            PartialCredentialsError,
            ReadTimeoutError,
        )

        try:
            return fn(Bucket=self.url.bucket, **({"Key": key} if key is not None else {}), **kw)
        except (EndpointConnectionError, ConnectTimeoutError, ReadTimeoutError, ConnectionClosedError) as exc:
            raise BucketUnreachableError(self.endpoint, type(exc).__name__) from None
        except (NoCredentialsError, PartialCredentialsError) as exc:
            raise BucketAccessError(str(self.url), key, type(exc).__name__, CREDENTIALS_HINT) from None
        except ClientError as exc:
            code = str(exc.response.get("Error", {}).get("Code", "unknown"))
            if code in DENIED_CODES:
                raise BucketAccessError(str(self.url), key, code, CREDENTIALS_HINT) from None
            if code == "NoSuchBucket" or (key is None and code in MISSING_CODES):
                raise BucketAccessError(str(self.url), None, "NoSuchBucket", f"no bucket {self.url.bucket!r} at "
                                                                             f"{self.endpoint}") from None
            raise BucketAccessError(str(self.url), key, code) from None
        except BotoCoreError as exc:
            raise BucketUnreachableError(self.endpoint, type(exc).__name__) from None

    def _list(self, prefix: str, delimiter: str | None = None) -> tuple[list[str], list[str]]:
        """(keys, common prefixes) below ``prefix``, every page (boto3's paginator)."""
        paginator = self.client.get_paginator("list_objects_v2")
        kw: dict[str, Any] = {"Prefix": prefix, "PaginationConfig": {"PageSize": LIST_PAGE_KEYS}}
        if delimiter:
            kw["Delimiter"] = delimiter
        pages = self._call(lambda **a: list(paginator.paginate(**a)), None, **kw)
        keys = [o["Key"] for page in pages for o in page.get("Contents", [])]
        prefixes = [p["Prefix"] for page in pages for p in page.get("CommonPrefixes", [])]
        return keys, prefixes

    def _map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
        if len(items) <= 1:
            return [fn(x) for x in items]
        with ThreadPoolExecutor(max_workers=FETCH_WORKERS) as pool:
            return list(pool.map(fn, items))

    # ------------------------------------------------------------ the index
    def robots(self) -> list[str]:
        """The robot ids with an index folder (``index/<robot_id>/``), sorted."""
        base = self.url.key("index") + "/"
        _keys, prefixes = self._list(base, "/")
        return sorted(p[len(base):].strip("/") for p in prefixes)

    def _entry(self, key: str) -> IndexEntry:
        body = self._call(self.client.get_object, key)["Body"].read()
        try:
            e = IndexEntry.from_json(body)
        except BucketError as exc:
            raise FleetIndexError(key, str(exc)) from None
        if index_key(self.url, e.robot_id, e.trial_id) != key:
            raise FleetIndexError(key, f"holds robot {e.robot_id!r} trial {e.trial_id!r}, whose index key is "
                                       f"{index_key(self.url, e.robot_id, e.trial_id)}")
        if not e.key.startswith(self.url.key("robots", e.robot_id) + "/") or not e.key.endswith(".mcap"):
            raise FleetIndexError(key, f"archive key {e.key!r} is not below {self.url.key('robots', e.robot_id)}/")
        return e

    def index(self, robots: Sequence[str] = ()) -> list[IndexEntry]:
        """Every index entry of ``robots`` (empty: of every robot)."""
        prefixes = ([self.url.key("index", check_robot_id(r)) + "/" for r in robots] if robots
                    else [self.url.key("index") + "/"])
        keys = [k for p in prefixes for k in self._list(p)[0] if k.endswith(".json")]
        return self._map(self._entry, keys)

    def select(self, selection: FleetSelection) -> tuple[list[IndexEntry], int]:
        """(the entries ``selection`` keeps, by robot, start time and trial id; how many
        index entries were read).

        Raises:
            UnknownRobotError: a requested robot has no index folder.
            EmptySelectionError: nothing matches.
            BucketAccessError, BucketUnreachableError, FleetIndexError: as the requests.
        """
        if selection.robots:
            known = self.robots()
            unknown = [r for r in selection.robots if r not in known]
            if unknown:
                raise UnknownRobotError(unknown, known, str(self.url))
        else:
            self._call(self.client.head_bucket, None)  # a missing bucket is an error, not an empty listing
        entries = self.index(selection.robots)
        chosen = sorted((e for e in entries if selection.matches(e)),
                        key=lambda e: (e.robot_id, e.start_time_ns, e.trial_id))
        if not chosen:
            raise EmptySelectionError(str(self.url), selection.to_dict(), len(entries))
        return chosen, len(entries)

    # ------------------------------------------------------------ archives
    def _fetch_one(self, entry: IndexEntry, cache_dir: Path) -> FetchedArchive:
        path = cache_dir / entry.robot_id / f"{entry.trial_id}.mcap"
        if path.is_file() and file_sha256(path) == entry.sha256:
            head = self._call(self.client.head_object, entry.key)
            stated = (head.get("Metadata") or {}).get(SHA256_METADATA_KEY)
            if stated != entry.sha256:
                raise ArchiveHashError(entry.key, stated, entry.sha256, "object metadata")
            return FetchedArchive(entry, path)
        path.parent.mkdir(parents=True, exist_ok=True)
        resp = self._call(self.client.get_object, entry.key)
        stated = (resp.get("Metadata") or {}).get(SHA256_METADATA_KEY)
        tmp = path.with_name(f"{path.name}.part-{os.getpid()}-{threading.get_ident()}")
        h = hashlib.sha256()
        try:
            with tmp.open("wb") as f:
                for block in resp["Body"].iter_chunks(DOWNLOAD_CHUNK_BYTES):
                    h.update(block)
                    f.write(block)
            actual = h.hexdigest()
            if stated != actual:
                raise ArchiveHashError(entry.key, stated, actual, "object metadata")
            if entry.sha256 != actual:
                raise ArchiveHashError(entry.key, entry.sha256, actual, "index entry")
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        return FetchedArchive(entry, path)

    def fetch(self, entries: Sequence[IndexEntry], cache_dir: str | Path) -> list[FetchedArchive]:
        """Download ``entries``' archives to ``cache_dir/<robot_id>/<trial_id>.mcap`` (a file
        already there with the index's sha256 is kept once the object's metadata agrees).

        Raises:
            ArchiveHashError: downloaded bytes whose sha256 is not the object metadata's
                or the index entry's (the key named; the file is not kept).
            BucketAccessError, BucketUnreachableError: as the requests.
        """
        cache = Path(cache_dir)
        cache.mkdir(parents=True, exist_ok=True)
        return self._map(lambda e: self._fetch_one(e, cache), list(entries))


@contextmanager
def cache_folder(cache_dir: str | Path | None) -> Iterator[Path]:
    """``cache_dir`` (kept), or a temporary folder removed afterwards."""
    if cache_dir is not None:
        Path(cache_dir).mkdir(parents=True, exist_ok=True)
        yield Path(cache_dir)
        return
    with tempfile.TemporaryDirectory(prefix="g1reach-fleet-") as tmp:
        yield Path(tmp)


def provenance(bucket: FleetBucket, selection: FleetSelection, chosen: Sequence[IndexEntry], n_indexed: int) -> dict:
    """Where a fleet report's archives came from (JSON): bucket, endpoint, filters, each archive."""
    return {"bucket": str(bucket.url), "endpoint": bucket.endpoint, "selection": selection.to_dict(),
            "n_indexed": n_indexed, "n_selected": len(chosen),
            "archives": [{"robot_id": e.robot_id, "trial_id": e.trial_id, "key": e.key, "sha256": e.sha256,
                          "size_bytes": e.size_bytes, "start_utc": utc_iso(e.start_time_ns),
                          "controller": e.controller, "outcome": e.outcome} for e in chosen]}


# ---------------------------------------------------------------------------- report
@dataclass(frozen=True)
class FleetReport:
    """:func:`fleet_report`'s outcome: the campaign report (``report.data["robots"]``: the
    comparison, ``report.data["fleet"]``: the provenance) and the selected index entries."""

    report: Any
    selected: tuple[IndexEntry, ...]


def fleet_report(url: str | BucketURL, out_dir: str | Path, selection: FleetSelection | None = None, *,
                 endpoint_url: str | None = None, region: str | None = None, profile: str | None = None,
                 client: Any = None, cache_dir: str | Path | None = None, **report_kw: Any) -> FleetReport:
    """The campaign report of the bucket's selected archives, robots compared.

    Same outputs as :func:`analysis.report.campaign_report` of a folder holding those
    archives (``campaign.json``, ``report.html``, the figures), plus ``data["robots"]``
    (per robot: n reaches, net and absolute energy per reach: mean, median, p95, ...; the
    spread of the robots' means), its table in the HTML and ``energy_per_robot.png``,
    and ``data["fleet"]`` (bucket, endpoint, filters, every archive's key and sha256).

    Args:
        url: ``s3://bucket[/prefix]``; selection: the filters (default: every trial).
        endpoint_url, region, profile, client: as :class:`FleetBucket`.
        cache_dir: keep the downloads here (reused when their sha256 matches); default: a
            temporary folder, removed.
        report_kw: :func:`~analysis.report.campaign_report`'s keywords (reference, statuses, title, ...).
    Raises:
        telemetry.bucket.BucketError: a malformed URL; the errors of :meth:`FleetBucket.select`
        and :meth:`FleetBucket.fetch`; :class:`~analysis.errors.CampaignSourceError`: no
        selected archive is a usable trial.
    """
    from analysis.report import campaign_report

    sel = selection or FleetSelection()
    bucket = FleetBucket(url, endpoint_url=endpoint_url, region=region, profile=profile, client=client)
    chosen, n_indexed = bucket.select(sel)
    with cache_folder(cache_dir) as cache:
        fetched = bucket.fetch(chosen, cache)
        groups = {str(f.path): f.entry.robot_id for f in fetched}
        fetched.sort(key=lambda f: (f.entry.trial_id, f.entry.robot_id))  # a folder's order: by file name
        c = campaign_report([f.path for f in fetched], out_dir, groups=groups,
                            fleet=provenance(bucket, sel, chosen, n_indexed),
                            source_label=f"{bucket.url} ({sel})",
                            archive_labels={str(f.path): f"s3://{bucket.url.bucket}/{f.entry.key}" for f in fetched},
                            **report_kw)
    return FleetReport(c, tuple(chosen))
