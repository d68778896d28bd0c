"""The fleet archive's layout in an S3-compatible bucket, and its client (issue 28).

One bucket holds every robot's closed trial archives and an index object per archive:

- ``robots/<robot_id>/<yyyy>/<mm>/<dd>/<trial_id>.mcap``: the MCAP file as written on the
  robot (the date: the trial's start, UTC), its sha256 in the object's user metadata
  (``x-amz-meta-sha256``; :data:`SHA256_METADATA_KEY`);
- ``index/<robot_id>/<trial_id>.json``: :class:`IndexEntry` as JSON, written with a
  conditional put (``IfNoneMatch="*"``) so a replayed upload never overwrites it.

A prefix (``s3://bucket/some/prefix``) puts both trees below it. Credentials are boto3's own
chain (environment, ``AWS_PROFILE``, the shared config, instance roles); the endpoint of a
non-AWS store is ``AWS_ENDPOINT_URL`` or the caller's ``endpoint_url``. Nothing here logs,
stores or returns a credential.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import re
from dataclasses import asdict, dataclass, field
from typing import Any
from urllib.parse import urlsplit, urlunsplit

#: The object metadata key holding the archive's sha256 (hex) (S3 sends it as ``x-amz-meta-sha256``).
SHA256_METADATA_KEY = "sha256"
#: Allowed robot ids: what a path segment and Foxglove's ``deviceId`` both accept.
ROBOT_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
#: Version of :class:`IndexEntry`'s JSON (bumped on an incompatible change).
INDEX_SCHEMA_VERSION = 1


class BucketError(ValueError):
    """A bad bucket URL, robot id or index object. Attributes: field, value, why."""

    def __init__(self, field_name: str, value: Any, why: str) -> None:
        self.field, self.value, self.why = field_name, value, why
        super().__init__(f"{field_name} = {value!r}: {why}")


@dataclass(frozen=True)
class BucketURL:
    """``s3://<bucket>[/<prefix>]``: where the fleet archive lives."""

    bucket: str
    prefix: str = ""

    @classmethod
    def parse(cls, url: str) -> "BucketURL":
        """Parse ``s3://bucket[/prefix]`` (a trailing slash is dropped).

        Raises:
            BucketError: not an ``s3://`` URL, or no bucket name.
        """
        m = re.fullmatch(r"s3://([a-z0-9][a-z0-9.-]{1,61}[a-z0-9])(/.*)?", str(url))
        if m is None:
            raise BucketError("bucket_url", url, "s3://<bucket>[/<prefix>] (bucket: 3-63 lower-case letters, "
                                                 "digits, dots, hyphens)")
        prefix = (m.group(2) or "").strip("/")
        return cls(m.group(1), prefix)

    def key(self, *parts: str) -> str:
        """The object key of ``parts`` below the prefix."""
        return "/".join(([self.prefix] if self.prefix else []) + list(parts))

    def __str__(self) -> str:
        return f"s3://{self.bucket}" + (f"/{self.prefix}" if self.prefix else "")


def is_bucket_url(source: str) -> bool:
    """Whether ``source`` names a bucket (``s3://...``) rather than a local folder."""
    return str(source).startswith("s3://")


def public_endpoint(endpoint_url: str | None) -> str:
    """An endpoint URL fit to show: without user info, query or fragment."""
    if not endpoint_url:
        return "the default S3 endpoint"
    p = urlsplit(str(endpoint_url))
    host = p.hostname or ""
    try:
        port = p.port
    except ValueError:  # a port that is not a number: shown without it
        port = None
    netloc = host + (f":{port}" if port else "")
    return urlunsplit((p.scheme, netloc, p.path, "", ""))


def check_endpoint_url(endpoint_url: str | None) -> str | None:
    """``endpoint_url`` unless it carries user info (``http://KEY:SECRET@host``), which would
    reach logs and error messages: :class:`BucketError`, its value shown without the user info."""
    if endpoint_url is not None:
        p = urlsplit(str(endpoint_url))
        if p.username or p.password:
            raise BucketError("endpoint_url", public_endpoint(endpoint_url), "credentials go through boto3's "
                              "chain (AWS_* environment, a profile), never in the endpoint URL")
    return endpoint_url


def check_robot_id(robot_id: str) -> str:
    """``robot_id`` if it is a valid id (:data:`ROBOT_ID_PATTERN`), else :class:`BucketError`."""
    if not isinstance(robot_id, str) or ROBOT_ID_PATTERN.fullmatch(robot_id) is None:
        raise BucketError("robot_id", robot_id, "1-64 letters, digits, '.', '_' or '-', starting with a letter "
                                                "or digit")
    return robot_id


def archive_key(url: BucketURL, robot_id: str, trial_id: str, start_time_ns: int) -> str:
    """``robots/<robot_id>/<yyyy>/<mm>/<dd>/<trial_id>.mcap`` (the trial's start date, UTC)."""
    day = _dt.datetime.fromtimestamp(start_time_ns / 1e9, tz=_dt.timezone.utc)
    return url.key("robots", check_robot_id(robot_id), f"{day:%Y}", f"{day:%m}", f"{day:%d}", f"{trial_id}.mcap")


def index_key(url: BucketURL, robot_id: str, trial_id: str) -> str:
    """``index/<robot_id>/<trial_id>.json``."""
    return url.key("index", check_robot_id(robot_id), f"{trial_id}.json")


@dataclass(frozen=True)
class IndexEntry:
    """One archive's index object (``index/<robot_id>/<trial_id>.json``).

    Attributes:
        robot_id, trial_id: whose and which trial.
        key: the archive's object key; size_bytes [B] and sha256 (hex) of the file uploaded.
        start_time_ns, end_time_ns: first and last message log time [ns since the Unix epoch]
            (the MCAP summary's statistics).
        controller: the trial's controller (the ``trial`` metadata record); outcome: its
            status (``succeeded``, ``failed``, ...; the ``result`` record), None if unknown.
        energy: the result's settled (else whole-reach) energy {metric: J}, e.g.
            ``{"absolute_j": 19.3, "net_j": 9.1}``; empty if the trial has none.
        channels: {topic: message count} from the MCAP summary.
        schema: :data:`INDEX_SCHEMA_VERSION`.
    """

    robot_id: str
    trial_id: str
    key: str
    size_bytes: int
    sha256: str
    start_time_ns: int
    end_time_ns: int
    controller: str
    outcome: str | None = None
    energy: dict[str, float] = field(default_factory=dict)
    channels: dict[str, int] = field(default_factory=dict)
    schema: int = INDEX_SCHEMA_VERSION

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str | bytes) -> "IndexEntry":
        """Parse an index object. Raises :class:`BucketError` on a malformed one."""
        try:
            d = json.loads(text)
            if int(d.get("schema", -1)) != INDEX_SCHEMA_VERSION:
                raise BucketError("schema", d.get("schema"), f"index schema {INDEX_SCHEMA_VERSION}")
            energy = {str(k): float(v) for k, v in dict(d.get("energy") or {}).items()
                      if v is not None and math.isfinite(float(v))}
            return cls(check_robot_id(d["robot_id"]), str(d["trial_id"]), str(d["key"]), int(d["size_bytes"]),
                       str(d["sha256"]), int(d["start_time_ns"]), int(d["end_time_ns"]), str(d["controller"]),
                       None if d.get("outcome") is None else str(d["outcome"]), energy,
                       {str(k): int(v) for k, v in dict(d.get("channels") or {}).items()})
        except BucketError:
            raise
        except (ValueError, KeyError, TypeError) as exc:
            raise BucketError("index", str(text)[:80], f"an index object ({exc})") from exc


def make_client(endpoint_url: str | None = None, region: str | None = None, profile: str | None = None):
    """A boto3 S3 client by boto3's own credential chain (``profile``: a named profile;
    ``endpoint_url``: a non-AWS store, else ``AWS_ENDPOINT_URL``/the config's; ``region``:
    else the chain's, else ``us-east-1``). Path-style addressing (MinIO, Ceph, moto)."""
    import boto3
    from botocore.config import Config

    session = boto3.session.Session(profile_name=profile) if profile else boto3.session.Session()
    return session.client("s3", endpoint_url=endpoint_url, region_name=region or session.region_name or "us-east-1",
                          config=Config(s3={"addressing_style": "path"}, retries={"max_attempts": 3,
                                                                                   "mode": "standard"}))
