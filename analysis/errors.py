"""Every report and campaign exception."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence


# ---------------------------------------------------------------------------- errors
class ReportError(Exception):
    """Base of every failure of this module."""


class TrialArchiveReadError(ReportError, ValueError):
    """An archive cannot be read as MCAP (missing, truncated, corrupted).

    Attributes: path, reason.
    """

    def __init__(self, path: Path, reason: str) -> None:
        self.path, self.reason = Path(path), reason
        super().__init__(f"cannot read archive {self.path}: {reason} (a truncated file can be repaired with "
                         f"`g1reach archive recover {self.path}`)")


class TrialArchiveContentError(ReportError, ValueError):
    """An archive lacks what a report needs (e.g. no ``/joint_state`` or ``trial`` metadata).

    Attributes: path, missing.
    """

    def __init__(self, path: Path, missing: str) -> None:
        self.path, self.missing = Path(path), missing
        super().__init__(f"archive {self.path} has no {missing}")


class CampaignSourceError(ReportError, ValueError):
    """A campaign source yields no usable trial, or has an unknown form.

    Attributes: source, reason.
    """

    def __init__(self, source: Any, reason: str) -> None:
        self.source, self.reason = source, reason
        super().__init__(f"campaign source {source!s:.200}: {reason}")


class ReferenceDistributionError(ReportError, ValueError):
    """A reference energy distribution has no per-episode energies or percentiles.

    Attributes: source, found_keys.
    """

    def __init__(self, source: Any, found_keys: Sequence[str]) -> None:
        self.source, self.found_keys = source, list(found_keys)
        super().__init__(
            f"reference {source!s:.200} has no energy distribution (keys {self.found_keys}); expected a list of "
            "episode energies [J], or an object with 'episode_energy_j' (list) or 'energy_percentiles_j' "
            "({'p5': ..., 'p95': ...}), e.g. a campaign.json. The kinematic-eval JSON of `g1reach eval` keeps only "
            "mean/std/median of the energy; add per-episode energies to it to compare percentiles")


class CampaignError(ReportError, RuntimeError):
    """Base of every :func:`run_campaign` failure."""


class CampaignConfigError(CampaignError, ValueError):
    """An argument of :func:`run_campaign` is invalid. Attributes: name, value, requirement."""

    def __init__(self, name: str, value: Any, requirement: str) -> None:
        self.name, self.value, self.requirement = name, value, requirement
        super().__init__(f"{name} = {value!r}: {requirement}")


class CampaignResumeError(CampaignError, ValueError):
    """out_dir holds a campaign with other settings. Attributes: out_dir, name, recorded, requested."""

    def __init__(self, out_dir: Path, name: str, recorded: Any, requested: Any) -> None:
        self.out_dir, self.name, self.recorded, self.requested = Path(out_dir), name, recorded, requested
        super().__init__(f"{self.out_dir} holds a campaign with {name} = {recorded!r}, not {requested!r}; "
                         "resume with the same setting or choose another --out")


class CampaignHTTPError(CampaignError):
    """The service answered with an error the campaign cannot handle (fault latched, auth, ...).

    Attributes: method, url, status_code, body (decoded JSON or text).
    """

    def __init__(self, method: str, url: str, status_code: int, body: Any) -> None:
        self.method, self.url, self.status_code, self.body = method, url, status_code, body
        hint = ""
        if isinstance(body, Mapping) and body.get("error") == "fault_latched":
            hint = " (a fault is latched: inspect the robot, POST /reset, then run the campaign again to resume)"
        elif status_code == 401:
            hint = " (pass the service's bearer token with --token)"
        super().__init__(f"{method} {url} -> HTTP {status_code}: {str(body)[:500]}{hint}")


class TargetDrawError(CampaignError):
    """No reachable envelope point found for a target. Attributes: batch, index, attempt, draws, best_residual_m."""

    def __init__(self, batch: int, index: int, attempt: int, draws: int, best_residual_m: float) -> None:
        self.batch, self.index, self.attempt, self.draws, self.best_residual_m = batch, index, attempt, draws, \
            best_residual_m
        super().__init__(f"batch {batch} target {index} attempt {attempt}: no point with position-IK residual "
                         f"< 2 cm in {draws} draws (best {best_residual_m:.4f} m); check the envelope box")


class TargetRejectedError(CampaignError):
    """The service rejected every redraw of a target. Attributes: batch, index, attempts, last_rejection."""

    def __init__(self, batch: int, index: int, attempts: int, last_rejection: Any) -> None:
        self.batch, self.index, self.attempts, self.last_rejection = batch, index, attempts, last_rejection
        super().__init__(f"batch {batch} target {index}: the service rejected {attempts} draws; last: "
                         f"{str(last_rejection)[:300]}")


class TrialNotTerminalError(CampaignError):
    """A trial did not finish in time. Attributes: trial_id, status, waited_s."""

    def __init__(self, trial_id: str, status: str, waited_s: float) -> None:
        self.trial_id, self.status, self.waited_s = trial_id, status, waited_s
        super().__init__(f"trial {trial_id} still {status} after {waited_s:.1f} s")


class ArchiveDownloadError(CampaignError):
    """An archive could not be downloaded complete. Attributes: trial_id, url, attempts, reason."""

    def __init__(self, trial_id: str, url: str, attempts: int, reason: str) -> None:
        self.trial_id, self.url, self.attempts, self.reason = trial_id, url, attempts, reason
        super().__init__(f"archive of trial {trial_id} ({url}): {reason} after {attempts} attempt(s)")


class ArchiveWithoutPowerWarning(UserWarning):
    """An archive has no measured power (backend without power sensing); it is skipped.

    Attributes: path, trial_id.
    """

    def __init__(self, path: Path, trial_id: str) -> None:
        self.path, self.trial_id = Path(path), trial_id
        super().__init__(f"skipping {self.path} (trial {trial_id}): no measured power in /power.measured_w "
                         "(the backend does not measure power); it cannot be used for identification")


# ------------------------------------------------------------------ fleet (bucket) sources
class FleetError(ReportError):
    """Base of every failure reading the fleet archive in a bucket (:mod:`analysis.fleet`).
    No message carries a credential: endpoints are shown without user info."""


class FleetFilterError(FleetError, ValueError):
    """A filter option is invalid (a date that is not ISO, since after until, a filter for a
    folder source). Attributes: name, value, requirement."""

    def __init__(self, name: str, value: Any, requirement: str) -> None:
        self.name, self.value, self.requirement = name, value, requirement
        super().__init__(f"{name} = {value!r}: {requirement}")


class UnknownRobotError(FleetError, ValueError):
    """A requested robot has no index object under the bucket prefix. Attributes: robot_ids
    (the unknown ones), known (the robots the bucket holds), url."""

    def __init__(self, robot_ids: Sequence[str], known: Sequence[str], url: str) -> None:
        self.robot_ids, self.known, self.url = list(robot_ids), list(known), url
        super().__init__(f"{url} holds no archive of robot(s) {self.robot_ids}; robots there: "
                         f"{self.known or 'none'}")


class EmptySelectionError(FleetError, ValueError):
    """The filters select no archive. Attributes: url, selection (the filters as a dict),
    n_indexed (index objects read before filtering)."""

    def __init__(self, url: str, selection: Mapping[str, Any], n_indexed: int) -> None:
        self.url, self.selection, self.n_indexed = url, dict(selection), n_indexed
        super().__init__(f"no archive in {url} matches {self.selection} ({n_indexed} indexed)")


class FleetIndexError(FleetError, ValueError):
    """An index object is malformed or disagrees with its key. Attributes: key, reason."""

    def __init__(self, key: str, reason: str) -> None:
        self.key, self.reason = key, reason
        super().__init__(f"index object {key}: {reason}")


class ArchiveHashError(FleetError, ValueError):
    """A downloaded archive's sha256 is not the one its object metadata (or its index entry)
    states: a corrupted object. Attributes: key, expected_sha256, actual_sha256, against."""

    def __init__(self, key: str, expected_sha256: str | None, actual_sha256: str, against: str) -> None:
        self.key, self.expected_sha256, self.actual_sha256, self.against = key, expected_sha256, actual_sha256, against
        stated = f"the {against}'s {expected_sha256}" if expected_sha256 else f"stated: the {against} has no sha256"
        super().__init__(f"archive {key}: sha256 {actual_sha256} of the downloaded bytes is not {stated}; the object "
                         "is corrupted or was not uploaded by g1reach (not used)")


class BucketAccessError(FleetError, RuntimeError):
    """The store refused or lacks what was asked (no such bucket or key, access denied, no
    credentials). Attributes: url, key (None: the bucket), code (the S3 error code), hint."""

    def __init__(self, url: str, key: str | None, code: str, hint: str = "") -> None:
        self.url, self.key, self.code, self.hint = url, key, code, hint
        where = f"{url} ({key})" if key else url
        super().__init__(f"{where}: {code}" + (f"; {hint}" if hint else ""))


class BucketUnreachableError(FleetError, RuntimeError):
    """The store's endpoint does not answer. Attributes: endpoint (without user info), reason."""

    def __init__(self, endpoint: str, reason: str) -> None:
        self.endpoint, self.reason = endpoint, reason
        super().__init__(f"cannot reach the object store at {endpoint}: {reason} (check --endpoint-url / "
                         "AWS_ENDPOINT_URL and the network)")
