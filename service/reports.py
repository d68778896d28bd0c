"""Trial and campaign reports from MCAP trial archives (paper sec:hardware figures and tables).

* :func:`load_trial_archive` reads one archive (:mod:`telemetry.archive`) into numpy
  arrays (:class:`TrialSeries`).
* :func:`trial_report` draws one trial like the paper's fig:hw_trajectory (joint
  excursion, velocities, torques, EE position error with cumulative energy) plus its
  energy breakdown by term and by joint, and writes a JSON summary.
* :func:`campaign_report` aggregates many trials (a directory of archives, the service's
  ``GET /trials`` JSON, or a :func:`run_campaign` directory) into tab:hw_results,
  tab:hw_perjoint with the energy-term shares, fig:hw_ee_error and
  fig:energy_distribution: PNG files, ``campaign.json`` with every number and one
  self-contained ``report.html`` (PNGs embedded as base64 data URIs, no external links).
* :func:`run_campaign` runs the paper's hardware protocol (sec:hardware: envelope targets,
  position-IK residual < 2 cm, batches of targets) against a running service over HTTP,
  resumable, then reports it.
* :func:`load_mcap_trials` turns archives with measured power into
  :class:`power.identify.TrialData` for ``g1reach power identify --format mcap``.

Figures use matplotlib's object API with the Agg canvas (no pyplot, no global backend
switch, safe in threads). This module does not import FastAPI; ``training`` is imported
lazily by :func:`run_campaign` only.

Statistics: "std" is the population standard deviation (ddof 0), as
``training.evaluation`` reports the simulation tables; percentiles use numpy's linear
interpolation.
"""

from __future__ import annotations

import base64
import functools
import hashlib
import html
import json
import math
import os
import tempfile
import time
import uuid
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from mcap.exceptions import McapError
from mcap.reader import make_reader

from arm.model import JOINT_NAMES, ArmModel, embedded_model_path, file_sha256, load_arm_model
from safety.envelope import WorkspaceBox
from telemetry.archive import dumps_json
from telemetry.archive_schemas import POWER_TERMS

if TYPE_CHECKING:
    import httpx

    from power.identify import TrialData

# ------------------------------------------------------------------------- constants
#: Success tolerance on the final position error [m] (paper sec:hardware and eq:r_success: 4 cm).
POSITION_TOLERANCE_M = 0.04
#: Success tolerance on the final orientation error [rad] (paper: 0.15 rad = 8.6 deg).
ORIENTATION_TOLERANCE_RAD = 0.15
#: Energy percentiles of fig:energy_distribution [%].
ENERGY_PERCENTILES = (5, 10, 25, 50, 75, 90, 95)
#: Degrees of freedom of the reported std (0: population std, as training.evaluation._stats).
STD_DDOF = 0
#: Unit conversions: centimetres per metre, degrees per radian.
CM_PER_M = 100.0
DEG_PER_RAD = 180.0 / math.pi
#: PNG resolution [dots per inch] (a 10 in wide figure -> 1200 px).
FIGURE_DPI = 120
#: Seed of the horizontal jitter of the points over the box plot (deterministic figures).
JITTER_SEED = 0
#: Short joint labels of the paper's tables (tab:hw_perjoint), arm.JOINT_NAMES order.
JOINT_LABELS = ("Sh. pitch", "Sh. roll", "Sh. yaw", "Elbow", "Wr. roll", "Wr. pitch", "Wr. yaw")
#: Trial states with an outcome (service.store.TERMINAL minus ``rejected``: no motion).
OUTCOME_STATUSES = ("succeeded", "failed", "aborted", "interrupted")
#: MCAP magic, first and last 8 bytes of a finished file (MCAP spec, "Magic").
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: JSON channels read by :func:`load_trial_archive` (telemetry.archive.JSON_CHANNELS).
_READ_TOPICS = ("/joint_state", "/command", "/power", "/tracking", "/result")

#: run_campaign: most position-IK draws per target before giving up [draws] (the default
#: box is ~37 % reachable, safety.envelope, so 200 draws fail with probability ~1e-40).
CAMPAIGN_MAX_DRAWS_PER_TARGET = 200
#: run_campaign: IK random restarts per draw (paper sec:workspace: 30).
CAMPAIGN_IK_RESTARTS = 30
#: run_campaign: targets the service rejects at admission are redrawn at most this often [attempts].
CAMPAIGN_MAX_ADMISSION_ATTEMPTS = 5
#: run_campaign: HTTP timeouts [s]: connect, and read (a ?wait=true reach holds up to the
#: trial timeout, <= 30 s by service.api.ReachBody, plus the service's 30 s margin).
HTTP_CONNECT_TIMEOUT_S = 10.0
HTTP_READ_TIMEOUT_S = 90.0
#: run_campaign: how long to poll a trial that ?wait=true returned unfinished [s].
TRIAL_POLL_TIMEOUT_S = 120.0
TRIAL_POLL_PERIOD_S = 0.1
#: run_campaign: the archive is finished by the service's telemetry thread shortly after
#: the trial record turns terminal; an unfinished download is retried this often, this far apart.
ARCHIVE_DOWNLOAD_ATTEMPTS = 50
ARCHIVE_RETRY_DELAY_S = 0.2
#: run_campaign: a full queue (HTTP 429, another client) is retried this often, this far apart.
QUEUE_FULL_ATTEMPTS = 60
QUEUE_FULL_DELAY_S = 1.0
#: run_campaign file names inside out_dir.
CAMPAIGN_TRIALS_FILE = "campaign_trials.jsonl"
CAMPAIGN_CONFIG_FILE = "campaign_config.json"
CAMPAIGN_FORMAT = "g1reach.campaign/1"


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


# ------------------------------------------------------------------------ the series
@dataclass(frozen=True)
class TrialSeries:
    """One trial archive as arrays, one row per control tick (arm.JOINT_NAMES column order).

    Attributes:
        path: the archive file.
        trial_id, controller: from the ``trial`` metadata.
        meta: the ``trial`` metadata record, JSON values decoded.
        result: the trial result (``/result`` channel, else the ``result`` metadata), None
            when the archive has none (e.g. recovered after a crash).
        dt_s: control period [s].
        target_p_m: target position, pelvis frame [m], (3,); target_quat_wxyz: (4,).
        tick: tick index, (T,); t_s: trial time [s], (T,).
        q_rad, dq_rad_s, tau_nm: measured joint positions [rad], velocities [rad/s],
            torques [N m], (T, 7).
        q_target_rad: commanded position targets after safety shaping [rad], (T, 7).
        dq_cmd_rad_s: commanded velocities [rad/s], (T, 7).
        clamped: command clamped by the safety pipeline, (T, 7) bool.
        power_terms_w: modelled power per term [W], name -> (T,) (telemetry.archive.POWER_TERMS).
        power_w: total modelled power [W], (T,).
        energy_j: cumulative modelled energy [J], (T,).
        measured_power_w: measured power [W], (T,) with nan where not reported; None when
            the archive has no measured power at all.
        position_error_m: |p_target - p_ee| per tick [m], (T,).
        orientation_error_rad: |Log(R_target R_ee^T)| per tick [rad], (T,).
        q_min_rad, q_max_rad: joint limits of the trial's arm model [rad], (7,).
        joint_names: joint names, (7,).
        model_source: where the limits came from (``embedded`` | ``attachment`` |
            ``embedded (archive model differs: ...)``).
        ik_position_residual_m: |p_target - p(q_ik)| of the admission IK solution recorded in
            the trial settings [m], None when not recorded.
    """

    path: Path
    trial_id: str
    controller: str
    meta: dict
    result: dict | None
    dt_s: float
    target_p_m: np.ndarray
    target_quat_wxyz: np.ndarray
    tick: np.ndarray
    t_s: np.ndarray
    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    tau_nm: np.ndarray
    q_target_rad: np.ndarray
    dq_cmd_rad_s: np.ndarray
    clamped: np.ndarray
    power_terms_w: dict
    power_w: np.ndarray
    energy_j: np.ndarray
    measured_power_w: np.ndarray | None
    position_error_m: np.ndarray
    orientation_error_rad: np.ndarray
    q_min_rad: np.ndarray
    q_max_rad: np.ndarray
    joint_names: tuple = JOINT_NAMES
    model_source: str = "embedded"
    ik_position_residual_m: float | None = None

    @property
    def n_ticks(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def status(self) -> str:
        return str(self.result.get("status")) if self.result else "unknown"

    @property
    def q_centre_rad(self) -> np.ndarray:
        return 0.5 * (self.q_max_rad + self.q_min_rad)

    @property
    def excursion(self) -> np.ndarray:
        """Normalised joint excursion (q - q_centre) / (range / 2) [-], (T, 7); +-1 at the limits."""
        return (self.q_rad - self.q_centre_rad) / (0.5 * (self.q_max_rad - self.q_min_rad))

    def _result_float(self, key: str) -> float | None:
        v = (self.result or {}).get(key)
        return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None

    @property
    def energy_total_j(self) -> float:
        """Trial energy [J]: the result's, else the last finite cumulative sample (0 without one)."""
        v = self._result_float("energy_j")
        return v if v is not None else _last_finite(self.energy_j, 0.0)

    @property
    def final_position_error_m(self) -> float:
        """Final position error [m]: the result's (measured after the last tick), else the last tick's (nan: none)."""
        v = self._result_float("final_position_error_m")
        return v if v is not None else _last_finite(self.position_error_m)

    @property
    def final_orientation_error_rad(self) -> float:
        """Final orientation error [rad]: the result's, else the last tick's."""
        v = self._result_float("final_orientation_error_rad")
        return v if v is not None else _last_finite(self.orientation_error_rad)

    @property
    def duration_s(self) -> float:
        """Trial duration [s]: the result's, else ticks * dt."""
        v = self._result_float("duration_s")
        return v if v is not None else self.n_ticks * self.dt_s

    @property
    def energy_terms_j(self) -> dict[str, float]:
        """Energy per power term [J]: the result's, else the per-tick terms integrated (x dt)."""
        terms = (self.result or {}).get("energy_terms_j")
        if isinstance(terms, Mapping) and terms:
            return {str(k): float(v) for k, v in terms.items() if v is not None}
        return {k: float(np.nansum(v) * self.dt_s) for k, v in self.power_terms_w.items()}

    @property
    def energy_per_joint_j(self) -> np.ndarray | None:
        """Energy attributed to each joint [J], (7,) (pair terms split equally); None without a result."""
        v = (self.result or {}).get("energy_per_joint_j")
        if isinstance(v, (list, tuple)) and len(v) == len(self.joint_names):
            return np.array([np.nan if x is None else x for x in v], dtype=float)
        return None


def _last_finite(a: np.ndarray, default: float = math.nan) -> float:
    """Last finite entry of a 1-D array (a recovered archive may lack the last tick's /power)."""
    ok = np.flatnonzero(np.isfinite(a))
    return float(a[ok[-1]]) if ok.size else default


def _rows(values: list, n_cols: int) -> np.ndarray:
    """List of lists with None -> float array (T, n_cols), None -> nan."""
    if not values:
        return np.zeros((0, n_cols))
    return np.array([[np.nan if x is None else x for x in row] for row in values], dtype=float)


def _col(values: list) -> np.ndarray:
    return np.array([np.nan if x is None else x for x in values], dtype=float)


def _decode_metadata(md: Mapping[str, str]) -> dict:
    """MCAP metadata values are strings; objects/numbers are JSON (telemetry.archive), text stays text."""
    out: dict = {}
    for k, v in md.items():
        try:
            out[k] = json.loads(v) if v != "" else None
        except ValueError:
            out[k] = v
    for k in ("trial_id", "controller", "model_file", "model_sha256", "policy_sha256", "software_version"):
        if k in md:
            out[k] = md[k]
    return out


@functools.lru_cache(maxsize=8)
def _load_arm_cached(path: str) -> ArmModel:
    return load_arm_model(path)


def _arm_limits(meta: dict, attachments: dict[str, bytes], arm: ArmModel | None) -> tuple[ArmModel, str]:
    """The arm model whose limits normalise the excursion: the caller's, the embedded one when
    its sha256 matches the archive's ``model_sha256``, else the archive's attached model file."""
    if arm is not None:
        return arm, "caller"
    embedded = embedded_model_path()
    want = meta.get("model_sha256")
    if not want or want == file_sha256(embedded):
        return _load_arm_cached(str(embedded)), "embedded"
    name = meta.get("model_file")
    data = attachments.get(name) if name else None
    if data is not None and hashlib.sha256(data).hexdigest() == want:
        cache = Path(tempfile.gettempdir()) / "g1reach_archive_models" / want[:16] / Path(name).name
        if not cache.is_file():
            cache.parent.mkdir(parents=True, exist_ok=True)
            tmp = cache.with_name(cache.name + f".{os.getpid()}.tmp")
            tmp.write_bytes(data)
            os.replace(tmp, cache)
        try:
            return _load_arm_cached(str(cache)), "attachment"
        except (ValueError, RuntimeError, OSError) as exc:  # ArmModelError is a ValueError
            return _load_arm_cached(str(embedded)), f"embedded (attached model unreadable: {exc})"
    return _load_arm_cached(str(embedded)), "embedded (archive model differs and is not attached)"


def load_trial_archive(path: str | Path, arm: ArmModel | None = None) -> TrialSeries:
    """Read one MCAP trial archive (:mod:`telemetry.archive`) into a :class:`TrialSeries`.

    Rows are the ticks of ``/joint_state``; ``/command``, ``/power`` and ``/tracking`` are
    aligned to them by tick (nan where a tick is missing, e.g. in a recovered file).

    Args:
        path: the ``.mcap`` file.
        arm: model for the joint limits; default: the embedded model when its sha256
            matches the archive's, else the model file attached to the archive.
    Raises:
        FileNotFoundError: no file at ``path``.
        TrialArchiveReadError: not a readable (finished) MCAP file.
        TrialArchiveContentError: no ``trial`` metadata or no ``/joint_state`` message.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no archive at {p}")
    by_topic: dict[str, list[dict]] = {t: [] for t in _READ_TOPICS}
    try:
        with p.open("rb") as f:
            reader = make_reader(f)
            for _schema, channel, message in reader.iter_messages(topics=list(_READ_TOPICS)):
                by_topic[channel.topic].append(json.loads(message.data))
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            attachments = {a.name: a.data for a in reader.iter_attachments()}
    except (McapError, ValueError, EOFError, OSError) as exc:
        raise TrialArchiveReadError(p, f"{type(exc).__name__}: {exc}") from exc
    if "trial" not in metadata:
        raise TrialArchiveContentError(p, "'trial' metadata record")
    meta = _decode_metadata(metadata["trial"])
    js = sorted(by_topic["/joint_state"], key=lambda d: d.get("tick", 0))
    if not js and "result" not in metadata and not by_topic["/result"]:
        raise TrialArchiveContentError(p, "/joint_state messages and no result")
    if by_topic["/result"]:
        result = {k: v for k, v in by_topic["/result"][-1].items() if k not in ("tick", "t_s")}
    elif "result" in metadata:
        result = _decode_metadata(metadata["result"])
    else:
        result = None
    n = len(JOINT_NAMES)
    ticks = [int(d["tick"]) for d in js]
    row = {k: i for i, k in enumerate(ticks)}

    def aligned(topic: str, fn, width: int | None) -> np.ndarray:
        out = np.full((len(ticks), width) if width else len(ticks), np.nan)
        for d in by_topic[topic]:
            i = row.get(int(d.get("tick", -1)))
            if i is not None:
                out[i] = fn(d)
        return out

    vec = lambda key: (lambda d: [np.nan if x is None else x for x in d[key]])  # noqa: E731
    num = lambda key: (lambda d: np.nan if d.get(key) is None else d[key])  # noqa: E731
    terms = {k: aligned("/power", (lambda d, k=k: np.nan if d["terms_w"].get(k) is None else d["terms_w"][k]), None)
             for k in POWER_TERMS}
    measured = aligned("/power", num("measured_w"), None)
    clamped = np.zeros((len(ticks), n), dtype=bool)
    for d in by_topic["/command"]:
        i = row.get(int(d.get("tick", -1)))
        if i is not None:
            clamped[i] = [bool(c) for c in d["clamped"]]
    model, model_source = _arm_limits(meta, attachments, arm)
    target = meta.get("target") or {}
    target_p = np.asarray(target.get("p_m", [np.nan] * 3), dtype=float)
    q_ik = (meta.get("settings") or {}).get("q_ik_rad")
    ik_res = None
    if q_ik is not None and len(q_ik) == n and np.all(np.isfinite(target_p)):
        ik_res = float(np.linalg.norm(target_p - model.copy().fk(np.asarray(q_ik, dtype=float))[0]))
    return TrialSeries(
        path=p, trial_id=str(meta.get("trial_id", p.stem)), controller=str(meta.get("controller", "")), meta=meta,
        result=result, dt_s=float(meta.get("dt_s") or 0.01), target_p_m=target_p,
        target_quat_wxyz=np.asarray(target.get("quat_wxyz", [np.nan] * 4), dtype=float),
        tick=np.asarray(ticks, dtype=int), t_s=_col([d.get("t_s") for d in js]),
        q_rad=_rows([d["q_rad"] for d in js], n), dq_rad_s=_rows([d["dq_rad_s"] for d in js], n),
        tau_nm=_rows([d["tau_nm"] for d in js], n), q_target_rad=aligned("/command", vec("q_target_rad"), n),
        dq_cmd_rad_s=aligned("/command", vec("dq_cmd_rad_s"), n), clamped=clamped, power_terms_w=terms,
        power_w=aligned("/power", num("total_w"), None), energy_j=aligned("/power", num("energy_j"), None),
        measured_power_w=measured if np.isfinite(measured).any() else None,
        position_error_m=aligned("/tracking", num("position_error_m"), None),
        orientation_error_rad=aligned("/tracking", num("orientation_error_rad"), None),
        q_min_rad=np.asarray(model.q_min_rad, dtype=float), q_max_rad=np.asarray(model.q_max_rad, dtype=float),
        joint_names=tuple(model.joint_names) if hasattr(model, "joint_names") else JOINT_NAMES,
        model_source=model_source, ik_position_residual_m=ik_res)


# ------------------------------------------------------------------ identification
def load_mcap_trials(directory: str | Path, dedup_repeats: bool = True) -> list["TrialData"]:
    """Trial archives of a directory as :class:`power.identify.TrialData` (``--format mcap``).

    Torques and velocities come from ``/joint_state``; the measured power from
    ``/power.measured_w``. Archives whose measured power is null throughout (backends
    without power sensing: every simulated backend and the Zenoh bridge today) are skipped
    with an :class:`ArchiveWithoutPowerWarning`.

    Power samples: ticks with a measured value. With ``dedup_repeats`` a value equal to the
    previous tick's is taken as the same sensor sample held by the backend (the G1 reports
    power at 1 Hz, joint state at 100 Hz here), so a sample is stamped at the tick where it
    first appears and covers the window preceding it (power.identify.window_average);
    ``window_s`` is left to the median sample spacing.

    Raises:
        FileNotFoundError: ``directory`` is not a directory.
        power.identify.TooFewTrials: no archive, or none with measured power.
        TrialArchiveReadError, TrialArchiveContentError: an unreadable archive.
    """
    from power.identify import TooFewTrials, TrialData

    d = Path(directory)
    if not d.is_dir():
        raise FileNotFoundError(f"trial directory not found: {d}")
    files = sorted(d.glob("*.mcap"))
    if not files:
        raise TooFewTrials(0, 1, f"identification (no *.mcap files in {d})")
    trials = []
    for f in files:
        s = load_trial_archive(f)
        if s.measured_power_w is None:
            warnings.warn(ArchiveWithoutPowerWarning(f, s.trial_id), stacklevel=2)
            continue
        ok = np.isfinite(s.t_s) & np.isfinite(s.tau_nm).all(axis=1) & np.isfinite(s.dq_rad_s).all(axis=1)
        pw, t = s.measured_power_w[ok], s.t_s[ok]
        sample = np.isfinite(pw)
        if dedup_repeats:
            prev = np.concatenate([[np.nan], pw[:-1]])
            sample &= ~(pw == prev)
        trials.append(TrialData(s.trial_id, t, s.tau_nm[ok], s.dq_rad_s[ok], t[sample], pw[sample]))
    if not trials:
        raise TooFewTrials(0, 1, f"identification (none of the {len(files)} archives in {d} has measured power)")
    return trials


# ----------------------------------------------------------------------- statistics
def _finite(values: Iterable[Any]) -> np.ndarray:
    a = np.array([np.nan if v is None else v for v in values], dtype=float)
    return a[np.isfinite(a)]


def _stats(values: Iterable[Any]) -> dict:
    """mean, std (ddof :data:`STD_DDOF`), median, min, max, n of the finite values (None when n = 0)."""
    a = _finite(values)
    if a.size == 0:
        return {"mean": None, "std": None, "median": None, "min": None, "max": None, "n": 0}
    return {"mean": float(a.mean()), "std": float(a.std(ddof=STD_DDOF)), "median": float(np.median(a)),
            "min": float(a.min()), "max": float(a.max()), "n": int(a.size)}


def _f(x: Any) -> float | None:
    if x is None:
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def _nan_stat(fn, a: np.ndarray, axis=None):
    """nan-aware reduction that returns nan (not a warning) for empty/all-nan input."""
    a = np.asarray(a, dtype=float)
    if a.size == 0 or not np.isfinite(a).any():
        return np.full(a.shape[1], np.nan) if (axis == 0 and a.ndim == 2) else math.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return fn(a, axis=axis)


def trial_metrics(series: TrialSeries | None = None, record: Mapping[str, Any] | None = None,
                  campaign_ik_residual_m: float | None = None) -> dict:
    """Per-trial numbers of tab:hw_results / tab:hw_perjoint, SI units in the key names.

    From the archive when given (time-series metrics need it), else from the service's
    trial record (``GET /trials``): energy, errors, duration, mean power, peaks and steps only.

    IK residual (the paper's "IK residual", sec:hardware protocol): the campaign's
    position-IK residual when known, else the admission's full-pose IK residual from the
    record, else recomputed from the archive's recorded IK solution (``ik_residual_source``).
    """
    rec = dict(record or {})
    res = dict(series.result or {}) if series is not None and series.result else dict(rec.get("result") or {})
    adm = rec.get("admission") or {}
    out: dict[str, Any] = {
        "trial_id": series.trial_id if series is not None else str(rec.get("id") or rec.get("trial_id")),
        "status": (rec.get("status") or (series.status if series is not None else res.get("status")) or "unknown"),
        "reason": rec.get("reason") or res.get("reason"),
        "controller": series.controller if series is not None else rec.get("controller"),
        "archive": str(series.path) if series is not None else None,
        "has_time_series": series is not None,
    }
    if campaign_ik_residual_m is not None:
        out["ik_position_residual_m"], out["ik_residual_source"] = float(campaign_ik_residual_m), "campaign_position_ik"
    elif _f(adm.get("ik_position_residual_m")) is not None:
        out["ik_position_residual_m"], out["ik_residual_source"] = float(adm["ik_position_residual_m"]), "admission"
    elif series is not None and series.ik_position_residual_m is not None:
        out["ik_position_residual_m"], out["ik_residual_source"] = series.ik_position_residual_m, "archive_q_ik"
    else:
        out["ik_position_residual_m"], out["ik_residual_source"] = None, None
    if series is not None:
        s = series
        adq, atau, aexc = np.abs(s.dq_rad_s), np.abs(s.tau_nm), np.abs(s.excursion)
        per_joint_e = s.energy_per_joint_j
        out.update(
            position_error_m=_f(s.final_position_error_m), orientation_error_rad=_f(s.final_orientation_error_rad),
            energy_j=_f(s.energy_total_j), duration_s=_f(s.duration_s),
            mean_power_w=_f(s._result_float("mean_power_w")
                            or (s.energy_total_j / s.duration_s if s.duration_s > 0 else None)),
            steps=int(s._result_float("ticks") or s.n_ticks),
            dq_abs_mean_rad_s=_f(_nan_stat(np.nanmean, adq)), dq_abs_max_rad_s=_f(_nan_stat(np.nanmax, adq)),
            tau_abs_mean_nm=_f(_nan_stat(np.nanmean, atau)), tau_abs_max_nm=_f(_nan_stat(np.nanmax, atau)),
            excursion_abs_mean=_f(_nan_stat(np.nanmean, aexc)),
            per_joint={
                "dq_abs_mean_rad_s": [_f(v) for v in _nan_stat(np.nanmean, adq, 0)],
                "dq_abs_max_rad_s": [_f(v) for v in _nan_stat(np.nanmax, adq, 0)],
                "tau_abs_mean_nm": [_f(v) for v in _nan_stat(np.nanmean, atau, 0)],
                "tau_abs_max_nm": [_f(v) for v in _nan_stat(np.nanmax, atau, 0)],
                "excursion_abs_mean": [_f(v) for v in _nan_stat(np.nanmean, aexc, 0)],
                "excursion_abs_max": [_f(v) for v in _nan_stat(np.nanmax, aexc, 0)],
            },
            energy_terms_j={k: _f(v) for k, v in s.energy_terms_j.items()},
            energy_per_joint_j=None if per_joint_e is None else [_f(v) for v in per_joint_e],
            measured_energy_j=(_f(np.nansum(s.measured_power_w) * s.dt_s) if s.measured_power_w is not None
                               else None),
        )
    else:
        peaks_dq, peaks_tau = res.get("peak_velocity_rad_s"), res.get("peak_torque_nm")
        out.update(
            position_error_m=_f(res.get("final_position_error_m")),
            orientation_error_rad=_f(res.get("final_orientation_error_rad")),
            energy_j=_f(res.get("energy_j")), duration_s=_f(res.get("duration_s")),
            mean_power_w=_f(res.get("mean_power_w")),
            steps=int(res["ticks"]) if res.get("ticks") is not None else None,
            dq_abs_mean_rad_s=None, dq_abs_max_rad_s=_f(max(_finite(peaks_dq), default=None)) if peaks_dq else None,
            tau_abs_mean_nm=None, tau_abs_max_nm=_f(max(_finite(peaks_tau), default=None)) if peaks_tau else None,
            excursion_abs_mean=None,
            per_joint={"dq_abs_max_rad_s": [_f(v) for v in peaks_dq] if peaks_dq else None,
                       "tau_abs_max_nm": [_f(v) for v in peaks_tau] if peaks_tau else None},
            energy_terms_j={str(k): _f(v) for k, v in (res.get("energy_terms_j") or {}).items()},
            energy_per_joint_j=[_f(v) for v in res["energy_per_joint_j"]] if res.get("energy_per_joint_j") else None,
            measured_energy_j=None,
        )
    e = out["energy_j"]
    out["energy_terms_share_pct"] = ({k: 100.0 * v / e for k, v in out["energy_terms_j"].items() if v is not None}
                                     if e else None)
    out["energy_per_joint_share_pct"] = ([None if v is None else 100.0 * v / e for v in out["energy_per_joint_j"]]
                                         if e and out["energy_per_joint_j"] else None)
    return out


# -------------------------------------------------------------------------- figures
def _joint_labels(names: Sequence[str]) -> list[str]:
    if tuple(names) == JOINT_NAMES:
        return list(JOINT_LABELS)
    return [n.replace("left_", "").replace("_joint", "") for n in names]


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=FIGURE_DPI)
    return path


def trajectory_figure(s: TrialSeries, position_tolerance_m: float = POSITION_TOLERANCE_M) -> Figure:
    """fig:hw_trajectory: (a) excursion with +-1, (b) velocities, (c) torques, (d) position error and energy."""
    fig = Figure(figsize=(11, 7.5), layout="constrained")
    axes = fig.subplots(2, 2, sharex=True)
    t = s.t_s
    labels = _joint_labels(s.joint_names)
    (a, b), (c, d) = axes
    for j, lab in enumerate(labels):
        a.plot(t, s.excursion[:, j], lw=1.2, label=lab)
        b.plot(t, s.dq_rad_s[:, j], lw=1.2)
        c.plot(t, s.tau_nm[:, j], lw=1.2)
    for y in (-1.0, 1.0):
        a.axhline(y, color="0.3", ls="--", lw=0.9)
    a.set_ylabel(r"excursion $(q-\bar q)/(\Delta q/2)$")
    a.set_title("(a) joint excursion", loc="left", fontsize=10)
    a.legend(fontsize=7, ncol=4, loc="lower left")
    b.set_ylabel(r"$\dot q$ [rad/s]")
    b.set_title("(b) joint velocities", loc="left", fontsize=10)
    c.set_ylabel(r"$\tau$ [N m]")
    c.set_title("(c) measured joint torques", loc="left", fontsize=10)
    d.plot(t, s.position_error_m * CM_PER_M, color="tab:blue", lw=1.5, label="position error")
    d.axhline(position_tolerance_m * CM_PER_M, color="tab:blue", ls=":", lw=0.9, label="tolerance")
    d.set_ylabel("EE position error [cm]", color="tab:blue")
    d2 = d.twinx()
    d2.plot(t, s.energy_j, color="tab:red", lw=1.5, label="energy")
    d2.set_ylabel("cumulative energy [J]", color="tab:red")
    d.set_title("(d) EE position error and cumulative energy (eq:power)", loc="left", fontsize=10)
    for ax in (c, d):
        ax.set_xlabel("trial time [s]")
    for ax in (a, b, c, d):
        ax.grid(alpha=0.3)
    fig.suptitle(f"Trial {s.trial_id}: {s.status}, {s.n_ticks} steps, {s.energy_total_j:.1f} J, final error "
                 f"{s.final_position_error_m * CM_PER_M:.2f} cm / "
                 f"{s.final_orientation_error_rad * DEG_PER_RAD:.1f} deg", fontsize=11)
    return fig


def energy_breakdown_figure(s: TrialSeries) -> Figure:
    """Energy by power term and by joint [J] (bars, share of the total in %)."""
    fig = Figure(figsize=(11, 4), layout="constrained")
    a, b = fig.subplots(1, 2)
    terms = s.energy_terms_j
    total = s.energy_total_j
    names = [k for k in POWER_TERMS if k in terms] + [k for k in terms if k not in POWER_TERMS]
    vals = [terms[k] for k in names]
    bars = a.bar(names, vals, color="tab:orange")
    for r, v in zip(bars, vals):
        a.annotate(f"{v:.1f} J\n{100 * v / total:.0f} %" if total else f"{v:.1f} J",
                   (r.get_x() + r.get_width() / 2, max(v, 0.0)), ha="center", va="bottom", fontsize=8)
    a.set_ylabel("energy [J]")
    a.set_title(f"by term (total {total:.1f} J)", fontsize=10)
    a.axhline(0, color="0.3", lw=0.8)
    pj = s.energy_per_joint_j
    labels = _joint_labels(s.joint_names)
    if pj is not None:
        bars = b.bar(labels, pj, color="tab:green")
        for r, v in zip(bars, pj):
            b.annotate(f"{v:.1f}", (r.get_x() + r.get_width() / 2, max(v, 0.0)), ha="center", va="bottom", fontsize=8)
        b.set_title("by joint (pair terms split equally)", fontsize=10)
    else:
        b.text(0.5, 0.5, "per-joint energy not in the archive (no result)", ha="center", va="center",
               transform=b.transAxes)
        b.set_title("by joint", fontsize=10)
    b.axhline(0, color="0.3", lw=0.8)
    b.set_ylabel("energy [J]")
    b.tick_params(axis="x", labelrotation=30)
    fig.suptitle(f"Energy breakdown, trial {s.trial_id}", fontsize=11)
    return fig


def error_boxplot_figure(position_error_m: Sequence[float], orientation_error_rad: Sequence[float],
                         position_tolerance_m: float = POSITION_TOLERANCE_M,
                         orientation_tolerance_rad: float = ORIENTATION_TOLERANCE_RAD) -> Figure:
    """fig:hw_ee_error: final errors / tolerance, boxes (IQR, mean triangle), points, line at 1."""
    pe = _finite(position_error_m) / position_tolerance_m
    oe = _finite(orientation_error_rad) / orientation_tolerance_rad
    fig = Figure(figsize=(6, 4.5), layout="constrained")
    ax = fig.subplots()
    labels = [f"position / {position_tolerance_m * CM_PER_M:g} cm",
              f"orientation / {orientation_tolerance_rad * DEG_PER_RAD:.1f} deg"]
    ax.boxplot([pe, oe], tick_labels=labels, showmeans=True, widths=0.5,
               meanprops={"marker": "^", "markerfacecolor": "tab:red", "markeredgecolor": "tab:red"})
    rng = np.random.default_rng(JITTER_SEED)
    for k, v in enumerate((pe, oe), start=1):
        ax.scatter(k + rng.uniform(-0.12, 0.12, v.size), v, s=14, alpha=0.7, color="tab:blue", zorder=3)
    ax.axhline(1.0, color="tab:red", ls="--", lw=1.0, label="tolerance")
    ax.set_ylabel("final error / tolerance [-]")
    ax.set_ylim(bottom=0.0, top=max(1.15, float(max(pe.max(initial=0), oe.max(initial=0))) * 1.1))
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"Final end-effector error, n = {max(pe.size, oe.size)}", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    return fig


def energy_percentile_figure(percentiles_j: Mapping[str, float | None], label: str = "campaign",
                             reference: Mapping[str, Any] | None = None) -> Figure:
    """fig:energy_distribution: episode-energy percentiles as grouped bars (campaign vs. reference)."""
    keys = [f"p{p}" for p in ENERGY_PERCENTILES]
    x = np.arange(len(keys))
    fig = Figure(figsize=(7, 4), layout="constrained")
    ax = fig.subplots()
    series = [(label, percentiles_j, "tab:blue")]
    if reference is not None:
        series.append((str(reference.get("label", "reference")), reference["percentiles_j"], "tab:gray"))
    w = 0.8 / len(series)
    for k, (name, pct, color) in enumerate(series):
        vals = [np.nan if pct.get(key) is None else pct[key] for key in keys]
        ax.bar(x + (k - (len(series) - 1) / 2) * w, vals, w, label=name, color=color)
    ax.set_xticks(x, [f"{p}th" for p in ENERGY_PERCENTILES])
    ax.set_xlabel("percentile")
    ax.set_ylabel("episode energy [J]")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title("Episode-energy percentiles", fontsize=10)
    return fig


# ----------------------------------------------------------------- one-trial report
@dataclass(frozen=True)
class TrialReport:
    """Files written by :func:`trial_report` and the summary (also in ``summary_json``)."""

    trajectory_png: Path
    energy_png: Path
    summary_json: Path
    summary: dict


def trial_report(mcap_path: str | Path | TrialSeries, out_dir: str | Path, arm: ArmModel | None = None) -> TrialReport:
    """One-trial report: ``<id>_trajectory.png`` (fig:hw_trajectory), ``<id>_energy.png``
    (energy by term and joint) and ``<id>_summary.json`` in ``out_dir``.

    Raises: as :func:`load_trial_archive`; TrialArchiveContentError when the archive has no tick.
    """
    s = mcap_path if isinstance(mcap_path, TrialSeries) else load_trial_archive(mcap_path, arm)
    if s.n_ticks == 0:
        raise TrialArchiveContentError(s.path, "control ticks (nothing to plot)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    traj = _save(trajectory_figure(s), out / f"{s.trial_id}_trajectory.png")
    energy = _save(energy_breakdown_figure(s), out / f"{s.trial_id}_energy.png")
    m = trial_metrics(s)
    summary = {
        "trial_id": s.trial_id, "archive": str(s.path), "status": s.status, "reason": (s.result or {}).get("reason"),
        "controller": s.controller, "target_p_m": s.target_p_m, "target_quat_wxyz": s.target_quat_wxyz,
        "ticks": s.n_ticks, "dt_s": s.dt_s, "duration_s": m["duration_s"],
        "final_position_error_m": m["position_error_m"], "final_orientation_error_rad": m["orientation_error_rad"],
        "ik_position_residual_m": m["ik_position_residual_m"], "energy_j": m["energy_j"],
        "energy_terms_j": m["energy_terms_j"], "energy_terms_share_pct": m["energy_terms_share_pct"],
        "energy_per_joint_j": m["energy_per_joint_j"], "mean_power_w": m["mean_power_w"],
        "measured_power": ({"mean_w": _f(np.nanmean(s.measured_power_w)), "energy_j": m["measured_energy_j"]}
                           if s.measured_power_w is not None else None),
        "peak_torque_nm": m["per_joint"]["tau_abs_max_nm"], "peak_velocity_rad_s": m["per_joint"]["dq_abs_max_rad_s"],
        "excursion_abs_max": m["per_joint"]["excursion_abs_max"], "excursion_abs_mean": m["excursion_abs_mean"],
        "clamp_fraction": float(s.clamped.any(axis=1).mean()), "joint_names": list(s.joint_names),
        "model_source": s.model_source, "files": {"trajectory_png": traj.name, "energy_png": energy.name},
    }
    path = out / f"{s.trial_id}_summary.json"
    path.write_text(json.dumps(json.loads(dumps_json(summary)), indent=2))
    return TrialReport(traj, energy, path, json.loads(dumps_json(summary)))


# ------------------------------------------------------------------ campaign sources
@dataclass
class _Entry:
    trial_id: str
    record: dict | None = None
    archive: Path | None = None
    campaign: dict | None = None


def _read_jsonl(path: Path) -> list[dict]:
    """JSON lines of ``path``; a last line cut by a crash (not JSON) is ignored."""
    raw = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    lines = []
    for k, line in enumerate(raw):
        try:
            lines.append(json.loads(line))
        except ValueError as exc:
            if k == len(raw) - 1:
                break
            raise CampaignSourceError(path, f"line {k + 1} is not JSON ({exc})") from exc
    return lines


def _campaign_entries(lines: list[dict], base: Path) -> list[_Entry]:
    """Last non-rejected line per (batch, index) of a campaign_trials.jsonl."""
    last: dict[tuple[int, int], dict] = {}
    for line in lines:
        if line.get("status") != "rejected" and line.get("record"):
            last[(int(line["batch"]), int(line["index"]))] = line
    out = []
    for key in sorted(last):
        line = last[key]
        arch = base / line["archive"] if line.get("archive") else None
        out.append(_Entry(str(line["trial_id"]), dict(line["record"]), arch if arch and arch.is_file() else None,
                          line))
    return out


def _record_entries(records: Sequence[Any], archives_dir: Path | None, source: Any) -> tuple[list[_Entry], list]:
    entries, skipped = [], []
    for r in records:
        if not isinstance(r, Mapping):
            raise CampaignSourceError(source, f"a record is a {type(r).__name__}, not an object")
        if "record" in r and "batch" in r:  # a campaign line given directly
            if r.get("status") == "rejected" or not r.get("record"):
                continue
            camp, r = dict(r), dict(r["record"])
        else:
            camp = None
        tid = str(r.get("id") or r.get("trial_id") or "")
        if not tid:
            raise CampaignSourceError(source, "a record has no 'id'")
        if not r.get("result") or r.get("status") == "rejected":
            skipped.append({"trial_id": tid, "reason": f"status {r.get('status')}, no result"})
            continue
        arch = None
        if archives_dir is not None and (archives_dir / f"{tid}.mcap").is_file():
            arch = archives_dir / f"{tid}.mcap"
        elif r.get("archive_path") and Path(r["archive_path"]).is_file():
            arch = Path(r["archive_path"])
        entries.append(_Entry(tid, dict(r), arch, camp))
    return entries, skipped


def _collect(source: Any, archives_dir: str | Path | None) -> tuple[list[_Entry], list, str]:
    """(entries, skipped, description) of a campaign source."""
    adir = Path(archives_dir) if archives_dir is not None else None
    if isinstance(source, (list, tuple)):
        e, sk = _record_entries(source, adir, "records")
        return e, sk, f"{len(source)} trial records"
    src = Path(source)
    if src.is_dir():
        jl = src / CAMPAIGN_TRIALS_FILE
        if jl.is_file():
            return _campaign_entries(_read_jsonl(jl), src), [], f"campaign {src}"
        files = sorted(src.glob("*.mcap")) or sorted((src / "archives").glob("*.mcap"))
        if not files:
            raise CampaignSourceError(src, f"no *.mcap files (nor {CAMPAIGN_TRIALS_FILE})")
        return [_Entry(f.stem, None, f) for f in files], [], f"archives in {src}"
    if not src.is_file():
        raise FileNotFoundError(f"campaign source not found: {src}")
    if adir is None and (src.parent / "archives").is_dir():
        adir = src.parent / "archives"
    if src.suffix == ".mcap":
        return [_Entry(src.stem, None, src)], [], f"archive {src}"
    if src.suffix == ".jsonl":
        lines = _read_jsonl(src)
        if lines and "record" in lines[0]:
            return _campaign_entries(lines, src.parent), [], f"campaign {src}"
        e, sk = _record_entries(lines, adir, src)
        return e, sk, f"trial records {src}"
    try:
        doc = json.loads(src.read_text())
    except ValueError as exc:
        raise CampaignSourceError(src, f"not JSON ({exc})") from exc
    if isinstance(doc, Mapping) and isinstance(doc.get("trials"), list):
        doc = doc["trials"]
    if not isinstance(doc, list):
        raise CampaignSourceError(src, "expected a JSON list of trial records (GET /trials)")
    e, sk = _record_entries(doc, adir, src)
    return e, sk, f"trial records {src}"


def load_energy_reference(reference: Any, label: str | None = None) -> dict:
    """A reference episode-energy distribution for fig:energy_distribution.

    Accepts a list of episode energies [J], or a JSON file / object with
    ``episode_energy_j`` (list) or ``energy_percentiles_j`` (``{"p5": ..}``, e.g. a
    ``campaign.json``), optionally under ``runs[0]`` (``g1reach eval --compare`` output).
    Returns ``{"label", "n", "percentiles_j", "source"}``.

    Raises:
        FileNotFoundError: a path that does not exist.
        ReferenceDistributionError: no distribution found.
    """
    src = reference
    if isinstance(reference, (str, Path)):
        p = Path(reference)
        if not p.is_file():
            raise FileNotFoundError(f"reference file not found: {p}")
        try:
            reference = json.loads(p.read_text())
        except ValueError as exc:
            raise ReferenceDistributionError(p, [f"not JSON: {exc}"]) from exc
        label = label or p.stem
    if isinstance(reference, Mapping) and isinstance(reference.get("runs"), list) and reference["runs"]:
        reference = reference["runs"][0]
    energies = None
    if isinstance(reference, (list, tuple)):
        energies = reference
    elif isinstance(reference, Mapping):
        for key in ("episode_energy_j", "energies_j"):
            if isinstance(reference.get(key), list):
                energies = reference[key]
        if isinstance(reference.get("energy_j"), list):
            energies = reference["energy_j"]
        if energies is None and isinstance(reference.get("energy_percentiles_j"), Mapping):
            pct = {f"p{p}": _f(reference["energy_percentiles_j"].get(f"p{p}")) for p in ENERGY_PERCENTILES}
            if any(v is not None for v in pct.values()):
                n = reference.get("n_trials", reference.get("episodes"))
                name = label or reference.get("label") or ("campaign" if "table" in reference else "reference")
                return {"label": name, "n": n, "percentiles_j": pct, "source": str(src)[:200]}
    if energies is None:
        raise ReferenceDistributionError(src, list(reference) if isinstance(reference, Mapping) else
                                         [type(reference).__name__])
    a = _finite(energies)
    if a.size == 0:
        raise ReferenceDistributionError(src, ["an empty energy list"])
    name = label or (reference.get("controller") if isinstance(reference, Mapping) else None) or "reference"
    return {"label": str(name), "n": int(a.size), "source": str(src)[:200],
            "percentiles_j": {f"p{p}": float(np.percentile(a, p)) for p in ENERGY_PERCENTILES}}


# ----------------------------------------------------------------- campaign report
#: tab:hw_results rows: (key in campaign.json, label, unit, per-trial metric, scale to the unit).
RESULT_ROWS: tuple[tuple[str, str, str, str, float], ...] = (
    ("position_error_cm", "Pos. error", "cm", "position_error_m", CM_PER_M),
    ("orientation_error_deg", "Ori. error", "deg", "orientation_error_rad", DEG_PER_RAD),
    ("ik_residual_cm", "IK residual", "cm", "ik_position_residual_m", CM_PER_M),
    ("energy_j", "Energy", "J", "energy_j", 1.0),
    ("duration_s", "Duration", "s", "duration_s", 1.0),
    ("mean_power_w", "Mean power", "W", "mean_power_w", 1.0),
    ("dq_abs_mean_rad_s", "Mean |dq|", "rad/s", "dq_abs_mean_rad_s", 1.0),
    ("dq_abs_max_rad_s", "Max |dq|", "rad/s", "dq_abs_max_rad_s", 1.0),
    ("tau_abs_mean_nm", "Mean |tau|", "N m", "tau_abs_mean_nm", 1.0),
    ("tau_abs_max_nm", "Max |tau|", "N m", "tau_abs_max_nm", 1.0),
    ("steps", "Steps per episode", "-", "steps", 1.0),
    ("excursion_mean", "Mean excursion", "-", "excursion_abs_mean", 1.0),
)
#: Decimals shown per row of tab:hw_results (as the paper's table).
_ROW_DECIMALS = {"position_error_cm": 2, "orientation_error_deg": 2, "ik_residual_cm": 2, "energy_j": 1,
                 "duration_s": 3, "mean_power_w": 1, "dq_abs_mean_rad_s": 2, "dq_abs_max_rad_s": 2,
                 "tau_abs_mean_nm": 2, "tau_abs_max_nm": 1, "steps": 1, "excursion_mean": 3}


@dataclass(frozen=True)
class CampaignReport:
    """Files written by :func:`campaign_report` and every number (``data`` = campaign.json)."""

    campaign_json: Path
    report_html: Path
    figures: dict
    data: dict


def _per_joint(trials: list[dict], n_joints: int) -> dict:
    def col(key: str) -> np.ndarray:
        rows = [t["per_joint"][key] for t in trials if (t.get("per_joint") or {}).get(key)]
        return _rows(rows, n_joints) if rows else np.full((0, n_joints), np.nan)

    out = {}
    for key, how in (("dq_abs_mean_rad_s", "mean"), ("dq_abs_max_rad_s", "max"), ("tau_abs_mean_nm", "mean"),
                     ("tau_abs_max_nm", "max"), ("excursion_abs_mean", "mean"), ("excursion_abs_max", "max")):
        a = col(key)
        red = _nan_stat(np.nanmean if how == "mean" else np.nanmax, a, 0) if a.size else np.full(n_joints, np.nan)
        out[key] = [_f(v) for v in red]
        out[f"{key}_n"] = int(a.shape[0])
    ej = _rows([t["energy_per_joint_j"] for t in trials if t.get("energy_per_joint_j")], n_joints)
    sj = _rows([t["energy_per_joint_share_pct"] for t in trials if t.get("energy_per_joint_share_pct")], n_joints)
    out["energy_mean_j"] = [_f(v) for v in _nan_stat(np.nanmean, ej, 0)] if ej.size else [None] * n_joints
    out["energy_share_pct_mean"] = [_f(v) for v in _nan_stat(np.nanmean, sj, 0)] if sj.size else [None] * n_joints
    out["energy_share_pct_std"] = ([_f(v) for v in _nan_stat(lambda a, axis: np.nanstd(a, axis=axis, ddof=STD_DDOF),
                                                            sj, 0)] if sj.size else [None] * n_joints)
    out["energy_n"] = int(ej.shape[0])
    return out


def _b64_png(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def _fmt(v: Any, decimals: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "&ndash;"
    return f"{v:.{decimals}f}"


_CSS = """body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;max-width:1150px;
color:#222;padding:0 1em}h1{font-size:1.5em}h2{font-size:1.2em;margin-top:1.8em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.6em 0;font-size:.9em}th,td{border:1px solid #ccc;padding:.25em .6em;
text-align:right}th:first-child,td:first-child{text-align:left}thead th{background:#f2f2f2}
img{max-width:100%;border:1px solid #ddd;margin:.4em 0}.note{color:#666;font-size:.85em}.warn{color:#a40}"""


def _html_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _render_html(data: dict, figure_paths: dict[str, Path]) -> str:
    esc = html.escape
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{esc(data['title'])}</title>"
             f"<style>{_CSS}</style></head><body>", f"<h1>{esc(data['title'])}</h1>"]
    counts = ", ".join(f"{esc(k)} {v}" for k, v in data["status_counts"].items())
    tol = data["tolerances"]
    parts.append(f"<p>{esc(data['source'])}: n = {data['n_trials']} trials ({counts}); tolerances "
                 f"{tol['position_m'] * CM_PER_M:g} cm / {tol['orientation_rad'] * DEG_PER_RAD:.1f} deg; "
                 f"{data['n_within_tolerance']} of {data['n_trials']} within both. "
                 f"<span class='note'>Generated {esc(data['generated_utc'])} by g1reach "
                 f"{esc(data['software_version'])}; std is the population std (ddof {STD_DDOF}).</span></p>")
    if data["skipped"]:
        parts.append("<p class='warn'>Skipped: " + "; ".join(esc(f"{s['trial_id']}: {s['reason']}")
                                                           for s in data["skipped"]) + "</p>")
    parts.append("<h2>Results (tab:hw_results)</h2>")
    rows = []
    for key, label, unit, _m, _s in RESULT_ROWS:
        st, dec = data["table"][key], _ROW_DECIMALS[key]
        rows.append([esc(f"{label} ({unit})" if unit != "-" else label),
                     f"{_fmt(st['mean'], dec)} &plusmn; {_fmt(st['std'], dec)}", _fmt(st["median"], dec),
                     f"[{_fmt(st['min'], dec)}, {_fmt(st['max'], dec)}]", str(st["n"])])
    parts.append(_html_table(["Metric", "Mean ± std", "Median", "Range", "n"], rows))
    pj = data["per_joint"]
    parts.append("<h2>Per joint (tab:hw_perjoint)</h2><p class='note'>|dq|, |tau|, excursion: mean over trials of "
                 "the per-trial mean, max over all steps; energy: mean over trials, share of each trial's energy "
                 "averaged over trials (pair terms split equally between their joints).</p>")
    rows = []
    for j, lab in enumerate(data["joint_labels"]):
        rows.append([esc(lab)] + [_fmt(pj[k][j], d) for k, d in (
            ("dq_abs_mean_rad_s", 2), ("dq_abs_max_rad_s", 2), ("tau_abs_mean_nm", 2), ("tau_abs_max_nm", 2),
            ("excursion_abs_mean", 3), ("excursion_abs_max", 3), ("energy_mean_j", 2))]
            + [f"{_fmt(pj['energy_share_pct_mean'][j], 1)} &plusmn; {_fmt(pj['energy_share_pct_std'][j], 1)}"])
    parts.append(_html_table(["Joint", "|dq| mean (rad/s)", "|dq| max", "|tau| mean (N m)", "|tau| max (N m)",
                              "Exc. mean", "Exc. max", "Energy mean (J)", "Energy share (%)"], rows))
    shares = data["energy_term_shares_pct"]
    terms = list(shares)
    parts.append(_html_table(["Energy term"] + terms, [
        ["Share (%)"] + [f"{_fmt(shares[t]['mean'], 1)} &plusmn; {_fmt(shares[t]['std'], 1)}" for t in terms],
        ["Mean energy (J)"] + [_fmt(data["energy_terms_mean_j"][t], 2) for t in terms]]))
    parts.append("<h2>Final end-effector error (fig:hw_ee_error)</h2>")
    if "ee_error" in figure_paths:
        parts.append(f"<img alt='final error box plot' src='{_b64_png(figure_paths['ee_error'])}'>")
    parts.append("<h2>Episode-energy percentiles (fig:energy_distribution)</h2>")
    ref = data.get("reference")
    header = ["Percentile", "campaign (J)"] + ([f"{ref['label']} (J)"] if ref else [])
    rows = [[f"{p}th", _fmt(data["energy_percentiles_j"][f"p{p}"], 1)]
            + ([_fmt(ref["percentiles_j"].get(f"p{p}"), 1)] if ref else []) for p in ENERGY_PERCENTILES]
    parts.append(_html_table(header, rows))
    if "energy_distribution" in figure_paths:
        parts.append(f"<img alt='energy percentiles' src='{_b64_png(figure_paths['energy_distribution'])}'>")
    if data.get("batches"):
        parts.append("<h2>Batches</h2>")
        parts.append(_html_table(["Batch", "n", "Pos. error mean (cm)", "Ori. error mean (deg)", "Energy mean (J)"], [
            [str(b["batch"]), str(b["n"]), _fmt(b["position_error_cm_mean"]), _fmt(b["orientation_error_deg_mean"]),
             _fmt(b["energy_j_mean"], 1)] for b in data["batches"]]))
    parts.append("<h2>Trials</h2>")
    parts.append(_html_table(["Trial", "Batch", "Status", "Pos. error (cm)", "Ori. error (deg)", "IK res. (cm)",
                              "Energy (J)", "Steps", "Max |tau| (N m)"], [
        [esc(t["trial_id"]), "" if t.get("batch") is None else str(t["batch"]), esc(str(t["status"])),
         _fmt(None if t["position_error_m"] is None else t["position_error_m"] * CM_PER_M),
         _fmt(None if t["orientation_error_rad"] is None else t["orientation_error_rad"] * DEG_PER_RAD),
         _fmt(None if t["ik_position_residual_m"] is None else t["ik_position_residual_m"] * CM_PER_M),
         _fmt(t["energy_j"], 1), "" if t["steps"] is None else str(t["steps"]), _fmt(t["tau_abs_max_nm"])]
        for t in data["trials"]]))
    parts.append("</body></html>")
    return "\n".join(parts)


def campaign_report(source: str | Path | Sequence[Mapping[str, Any]], out_dir: str | Path, *,
                    reference: Any = None, reference_label: str | None = None,
                    archives_dir: str | Path | None = None, statuses: Sequence[str] | None = None,
                    position_tolerance_m: float = POSITION_TOLERANCE_M,
                    orientation_tolerance_rad: float = ORIENTATION_TOLERANCE_RAD,
                    title: str = "G1 left-arm reaching campaign", arm: ArmModel | None = None) -> CampaignReport:
    """Campaign report: tab:hw_results, tab:hw_perjoint + energy-term shares, fig:hw_ee_error,
    fig:energy_distribution; writes ``ee_error.png``, ``energy_distribution.png``,
    ``campaign.json`` (every number) and a self-contained ``report.html`` to ``out_dir``.

    Args:
        source: a directory of ``*.mcap`` archives (or with an ``archives/`` folder), a
            :func:`run_campaign` directory (``campaign_trials.jsonl``), a JSON file with the
            service's ``GET /trials`` list, or that list itself. Records get their archive
            from ``archives_dir/<id>.mcap`` (default: ``archives/`` beside a JSON file) or
            their ``archive_path`` when it exists here; without an archive only the
            record's numbers count (no mean |dq|, |tau| or excursion).
        out_dir: output directory (created).
        reference: optional reference energy distribution (:func:`load_energy_reference`).
        statuses: keep only trials with these statuses (default: every trial with a result).
        position_tolerance_m, orientation_tolerance_rad: normalisation of fig:hw_ee_error.
    Raises:
        CampaignSourceError: no usable trial; FileNotFoundError: a missing source;
        ReferenceDistributionError: an unusable reference.
    """
    entries, skipped, description = _collect(source, archives_dir)
    ref = load_energy_reference(reference, reference_label) if reference is not None else None
    trials: list[dict] = []
    seen: set[str] = set()
    joint_names: tuple = JOINT_NAMES
    for e in entries:
        series = None
        if e.archive is not None:
            try:
                series = load_trial_archive(e.archive, arm)
                joint_names = series.joint_names
            except (TrialArchiveReadError, TrialArchiveContentError) as exc:
                if e.record is None:
                    skipped.append({"trial_id": e.trial_id, "reason": str(exc)})
                    continue
                skipped.append({"trial_id": e.trial_id, "reason": f"archive unreadable, record numbers only: {exc}"})
        camp = e.campaign or {}
        m = trial_metrics(series, e.record, camp.get("ik_position_residual_m"))
        if m["trial_id"] in seen:
            skipped.append({"trial_id": m["trial_id"], "reason": f"duplicate ({e.archive})"})
            continue
        if m["energy_j"] is None and m["steps"] is None:
            skipped.append({"trial_id": m["trial_id"], "reason": "no result and no ticks"})
            continue
        if statuses is not None and m["status"] not in statuses:
            skipped.append({"trial_id": m["trial_id"], "reason": f"status {m['status']} not selected"})
            continue
        seen.add(m["trial_id"])
        m["batch"] = camp.get("batch")
        m["index"] = camp.get("index")
        trials.append(m)
    if not trials:
        raise CampaignSourceError(source, f"no trial with a result ({len(skipped)} skipped: "
                                          f"{[s['reason'] for s in skipped][:3]})")
    n_j = len(joint_names)
    table = {}
    for key, label, unit, metric, scale in RESULT_ROWS:
        vals = [None if t.get(metric) is None else t[metric] * scale for t in trials]
        table[key] = {"label": label, "unit": unit, **_stats(vals)}
    term_names = list(POWER_TERMS) + sorted({k for t in trials for k in (t["energy_terms_j"] or {})} - set(POWER_TERMS))
    shares = {k: _stats([(t["energy_terms_share_pct"] or {}).get(k) for t in trials]) for k in term_names}
    terms_mean = {k: _stats([t["energy_terms_j"].get(k) for t in trials])["mean"] for k in term_names}
    energies = _finite(t["energy_j"] for t in trials)
    pct = {f"p{p}": (float(np.percentile(energies, p)) if energies.size else None) for p in ENERGY_PERCENTILES}
    pe = [t["position_error_m"] for t in trials]
    oe = [t["orientation_error_rad"] for t in trials]
    within = sum(1 for a, b in zip(pe, oe) if a is not None and b is not None
                 and a < position_tolerance_m and b < orientation_tolerance_rad)
    status_counts: dict[str, int] = {}
    for t in trials:
        status_counts[t["status"]] = status_counts.get(t["status"], 0) + 1
    batches = []
    for b in sorted({t["batch"] for t in trials if t.get("batch") is not None}):
        bt = [t for t in trials if t.get("batch") == b]
        pe_b = _stats([t["position_error_m"] for t in bt])["mean"]
        oe_b = _stats([t["orientation_error_rad"] for t in bt])["mean"]
        batches.append({"batch": b, "n": len(bt),
                        "position_error_cm_mean": None if pe_b is None else pe_b * CM_PER_M,
                        "orientation_error_deg_mean": None if oe_b is None else oe_b * DEG_PER_RAD,
                        "energy_j_mean": _stats([t["energy_j"] for t in bt])["mean"]})
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = {"ee_error": _save(error_boxplot_figure(pe, oe, position_tolerance_m, orientation_tolerance_rad),
                                 out / "ee_error.png"),
               "energy_distribution": _save(energy_percentile_figure(pct, "campaign", ref),
                                            out / "energy_distribution.png")}
    from telemetry.archive import software_version

    data = {
        "format": "g1reach.campaign-report/1", "title": title, "source": description,
        "generated_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "software_version": software_version(),
        "n_trials": len(trials), "status_counts": status_counts, "n_within_tolerance": within,
        "tolerances": {"position_m": position_tolerance_m, "orientation_rad": orientation_tolerance_rad},
        "std_ddof": STD_DDOF, "table": table, "joint_names": list(joint_names),
        "joint_labels": _joint_labels(joint_names), "per_joint": _per_joint(trials, n_j),
        "energy_term_shares_pct": shares, "energy_terms_mean_j": terms_mean,
        "energy_percentiles_j": pct, "reference": ref, "batches": batches,
        "normalised_errors": {"position": [None if v is None else v / position_tolerance_m for v in pe],
                              "orientation": [None if v is None else v / orientation_tolerance_rad for v in oe]},
        "figures": {k: v.name for k, v in figures.items()}, "skipped": skipped, "trials": trials,
    }
    data = json.loads(dumps_json(data))
    json_path = out / "campaign.json"
    json_path.write_text(json.dumps(data, indent=2))
    html_path = out / "report.html"
    html_path.write_text(_render_html(data, figures), encoding="utf-8")
    return CampaignReport(json_path, html_path, figures, data)


# ------------------------------------------------------------------ the campaign
@dataclass(frozen=True)
class CampaignTarget:
    """One drawn target: position [m], orientation of the position-IK solution (w, x, y, z),
    the IK solution [rad] and its position residual [m]; ``draws`` box points tried."""

    position_m: np.ndarray
    orientation_wxyz: np.ndarray
    q_ik_rad: np.ndarray
    ik_position_residual_m: float
    draws: int


def draw_campaign_target(arm: ArmModel, seed: int, batch: int, index: int, attempt: int = 0,
                         box: WorkspaceBox | None = None) -> CampaignTarget:
    """The paper's hardware-protocol draw (sec:hardware), as the training companion's envelope sampler:
    a point in the envelope box with x >= min_x, position IK (30 restarts) from an initial
    state in the centre band; redrawn until the residual is < 2 cm. The target rotation is
    that of the IK solution (FK). Points the service would refuse as outside the training
    distribution (|p| <= 0.15 m, safety.admission) are redrawn too.

    Deterministic per (seed, batch, index, attempt), so a resumed campaign redraws the same
    targets without replaying earlier ones.

    Raises:
        TargetDrawError: no reachable point in :data:`CAMPAIGN_MAX_DRAWS_PER_TARGET` draws.
    """
    from arm.ik import IKMode, IKOptions, solve_ik
    from arm.kinematics import matrix_to_quat_wxyz
    from safety.admission import TRAINING_MIN_TARGET_NORM_M
    from arm.sampling import sample_initial_states
    from safety.envelope import REACHABLE_RESIDUAL_M

    box = box or WorkspaceBox()
    rng = np.random.default_rng([int(seed), int(batch), int(index), int(attempt)])
    best = math.inf
    for draw in range(1, CAMPAIGN_MAX_DRAWS_PER_TARGET + 1):
        p = box.sample(rng, 1)[0]
        q0 = sample_initial_states(arm, 1, rng)[0]
        ik_seed = int(rng.integers(2**31))
        if float(np.linalg.norm(p)) <= TRAINING_MIN_TARGET_NORM_M:
            continue
        sol = solve_ik(arm, p, None, IKMode.POSITION, q_init_rad=q0, seed=ik_seed,
                       options=IKOptions(restarts=CAMPAIGN_IK_RESTARTS))
        best = min(best, sol.position_residual_m)
        if sol.position_residual_m < REACHABLE_RESIDUAL_M:
            _, R = arm.fk(sol.q_rad)
            return CampaignTarget(p, matrix_to_quat_wxyz(R), np.asarray(sol.q_rad, dtype=float),
                                  float(sol.position_residual_m), draw)
    raise TargetDrawError(batch, index, attempt, CAMPAIGN_MAX_DRAWS_PER_TARGET, best)


def _body(r: "httpx.Response") -> Any:
    try:
        return r.json()
    except ValueError:
        return r.text


def _post_reach(http: "httpx.Client", body: dict, key: str) -> tuple[dict, bool]:
    """POST /reach?wait=true; (record or body, rejected). 429 is retried; other errors raise."""
    for _ in range(QUEUE_FULL_ATTEMPTS):
        r = http.post("/reach", params={"wait": "true"}, json=body, headers={"Idempotency-Key": key})
        if r.status_code == 429:
            time.sleep(QUEUE_FULL_DELAY_S)
            continue
        b = _body(r)
        if r.status_code == 422 and isinstance(b, Mapping) and b.get("trial_id"):
            return dict(b), True  # admission rejection, recorded by the service
        if r.status_code not in (200, 202):
            raise CampaignHTTPError("POST", str(r.request.url), r.status_code, b)
        if not isinstance(b, Mapping):
            raise CampaignHTTPError("POST", str(r.request.url), r.status_code, b)
        return dict(b), b.get("status") == "rejected"
    raise CampaignHTTPError("POST", f"{http.base_url}/reach", 429, f"queue full after {QUEUE_FULL_ATTEMPTS} tries")


def _get_record(http: "httpx.Client", trial_id: str) -> dict:
    r = http.get(f"/trials/{trial_id}")
    if r.status_code != 200:
        raise CampaignHTTPError("GET", str(r.request.url), r.status_code, _body(r))
    return dict(r.json())


def _wait_terminal(http: "httpx.Client", body: dict) -> dict:
    """The full trial record once terminal (``?wait=true`` may return early or a short body)."""
    from service.store import TERMINAL

    tid = str(body.get("id") or body.get("trial_id"))
    rec = body if "id" in body and "request" in body else _get_record(http, tid)
    t0 = time.monotonic()
    while rec.get("status") not in TERMINAL:
        if time.monotonic() - t0 > TRIAL_POLL_TIMEOUT_S:
            raise TrialNotTerminalError(tid, str(rec.get("status")), time.monotonic() - t0)
        time.sleep(TRIAL_POLL_PERIOD_S)
        rec = _get_record(http, tid)
    return rec


def _download_archive(http: "httpx.Client", trial_id: str, archives: Path) -> Path:
    """GET /trials/{id}/archive into ``archives/<id>.mcap``, retried until the file is finished
    (MCAP magic at both ends: the service's telemetry thread closes it just after the trial)."""
    url = f"/trials/{trial_id}/archive"
    reason = "not attempted"
    for attempt in range(1, ARCHIVE_DOWNLOAD_ATTEMPTS + 1):
        r = http.get(url)
        if r.status_code == 200 and r.content[:8] == MCAP_MAGIC and r.content[-8:] == MCAP_MAGIC:
            path = archives / f"{trial_id}.mcap"
            tmp = path.with_name(path.name + ".part")
            tmp.write_bytes(r.content)
            os.replace(tmp, path)
            return path
        reason = (f"HTTP {r.status_code}: {str(_body(r))[:200]}" if r.status_code != 200
                  else f"unfinished MCAP file ({len(r.content)} bytes)")
        if r.status_code not in (200, 400):  # 400 no_archive: the record may lag the file; retried too
            break
        time.sleep(ARCHIVE_RETRY_DELAY_S)
    raise ArchiveDownloadError(trial_id, url, attempt, reason)


def _append_line(path: Path, line: dict) -> None:
    with path.open("a", encoding="utf-8") as f:
        f.write(dumps_json(line) + "\n")
        f.flush()
        os.fsync(f.fileno())


def run_campaign(url: str, batches: int = 3, targets: int = 10, seed: int = 0, token: str | None = None,
                 out_dir: str | Path = "campaign", *, box: WorkspaceBox | None = None, controller: str | None = None,
                 reference: Any = None, progress: bool = True, arm: ArmModel | None = None,
                 transport: Any = None) -> CampaignReport:
    """The paper's hardware protocol (sec:hardware) against a running reach service, then its report.

    For every batch b < ``batches`` and target i < ``targets``: draw a reachable envelope
    target (:func:`draw_campaign_target`), ``POST /reach?wait=true`` with its position and
    the orientation of its IK solution, wait for the trial, download its archive to
    ``out_dir/archives/<id>.mcap`` and append a line to ``out_dir/campaign_trials.jsonl``.
    A target the service rejects at admission is redrawn (next ``attempt``), at most
    :data:`CAMPAIGN_MAX_ADMISSION_ATTEMPTS` times. Finally :func:`campaign_report` writes
    the report into ``out_dir``.

    Resumable: targets already in ``campaign_trials.jsonl`` are skipped (a missing archive
    is downloaded again); every POST carries an ``Idempotency-Key`` unique to this campaign,
    target and attempt, so a request cut off by a crash is not run twice by the service.
    ``out_dir/campaign_config.json`` pins the seed, box and controller of the campaign.

    A trial that trips the safety pipeline latches a fault in the service; the next POST
    then fails with :class:`CampaignHTTPError` (409 ``fault_latched``): inspect the robot,
    ``POST /reset``, and run the campaign again to resume.

    Args:
        url: service base URL, e.g. ``http://127.0.0.1:8000``.
        batches, targets: batches and targets per batch (paper: 3 x 10).
        seed: campaign seed (targets are a function of (seed, batch, index, attempt)).
        token: the service's bearer token, if it has one.
        out_dir: campaign directory.
        box: envelope box (default: safety.envelope.WorkspaceBox(), the service default).
        controller: ``policy`` | ``minjerk`` | None (the service default).
        reference: reference energy distribution for the report.
        transport: an ``httpx`` transport (tests).
    Raises:
        CampaignConfigError, CampaignResumeError, CampaignHTTPError, TargetDrawError,
        TargetRejectedError, TrialNotTerminalError, ArchiveDownloadError; httpx.HTTPError
        on connection failures.
    """
    import httpx
    from tqdm import tqdm

    for name, v in (("batches", batches), ("targets", targets)):
        if not (isinstance(v, int) and v >= 1):
            raise CampaignConfigError(name, v, "an integer >= 1")
    if controller not in (None, "policy", "minjerk", "optimal"):
        raise CampaignConfigError("controller", controller, "policy, minjerk, optimal or None")
    box = box or WorkspaceBox()
    out = Path(out_dir)
    archives = out / "archives"
    archives.mkdir(parents=True, exist_ok=True)
    cfg_path, lines_path = out / CAMPAIGN_CONFIG_FILE, out / CAMPAIGN_TRIALS_FILE
    pinned = {"seed": int(seed), "box": {"lower_m": list(box.lower_m), "upper_m": list(box.upper_m),
                                         "min_x_m": box.min_x_m}, "controller": controller}
    if cfg_path.is_file():
        cfg = json.loads(cfg_path.read_text())
        for k, v in pinned.items():
            if json.loads(json.dumps(cfg.get(k))) != json.loads(json.dumps(v)):
                raise CampaignResumeError(out, k, cfg.get(k), v)
    else:
        cfg = {"format": CAMPAIGN_FORMAT, "campaign_id": uuid.uuid4().hex[:16], **pinned}
    cfg.update(url=url, batches=max(int(cfg.get("batches", 0)), batches),
               targets=max(int(cfg.get("targets", 0)), targets))
    cfg_path.write_text(json.dumps(cfg, indent=2))
    done: dict[tuple[int, int], dict] = {}
    attempts: dict[tuple[int, int], int] = {}
    rejections: dict[tuple[int, int], Any] = {}
    for line in (_read_jsonl(lines_path) if lines_path.is_file() else []):
        key = (int(line["batch"]), int(line["index"]))
        if line.get("status") == "rejected":
            attempts[key] = max(attempts.get(key, 0), int(line.get("attempt", 0)) + 1)
            rejections[key] = line.get("rejection")
        elif line.get("record"):
            done[key] = line
    arm = arm or load_arm_model()
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    todo = [(b, i) for b in range(batches) for i in range(targets)]
    with httpx.Client(base_url=url.rstrip("/"), headers=headers, transport=transport,
                      timeout=httpx.Timeout(HTTP_READ_TIMEOUT_S, connect=HTTP_CONNECT_TIMEOUT_S)) as http, \
            tqdm(total=len(todo), initial=sum(k in done for k in todo), desc="campaign", unit="trial",
                 disable=not progress) as bar:
        for key in todo:
            b, i = key
            if key in done:
                line = done[key]
                if line.get("archive") and not (out / line["archive"]).is_file():
                    _download_archive(http, str(line["trial_id"]), archives)
                continue
            attempt, last_rejection = attempts.get(key, 0), rejections.get(key)
            while True:
                if attempt >= CAMPAIGN_MAX_ADMISSION_ATTEMPTS:
                    raise TargetRejectedError(b, i, attempt, last_rejection)
                tgt = draw_campaign_target(arm, seed, b, i, attempt, box)
                body = {"position": tgt.position_m.tolist(), "orientation": tgt.orientation_wxyz.tolist()}
                if controller:
                    body["controller"] = controller
                base_line = {"batch": b, "index": i, "attempt": attempt, "seed": int(seed),
                             "target": {"position_m": tgt.position_m, "orientation_wxyz": tgt.orientation_wxyz,
                                        "q_ik_rad": tgt.q_ik_rad, "draws": tgt.draws},
                             "ik_position_residual_m": tgt.ik_position_residual_m}
                key_str = f"g1c-{cfg['campaign_id']}-b{b}-t{i}-a{attempt}"
                resp, rejected = _post_reach(http, body, key_str)
                if rejected:
                    last_rejection = resp.get("admission") or resp
                    _append_line(lines_path, {**base_line, "status": "rejected",
                                              "trial_id": resp.get("trial_id") or resp.get("id"),
                                              "rejection": last_rejection})
                    attempt += 1
                    continue
                rec = _wait_terminal(http, resp)
                has_archive = bool(rec.get("archive_path") or (rec.get("result") or {}).get("archive_path"))
                line = {**base_line, "status": rec["status"], "trial_id": rec["id"], "record": rec,
                        "archive": f"archives/{rec['id']}.mcap" if has_archive else None}
                _append_line(lines_path, line)
                if has_archive:
                    _download_archive(http, rec["id"], archives)
                bar.set_postfix_str(f"b{b} t{i}: {rec['status']}")
                break
            bar.update(1)
    return campaign_report(out, out, reference=reference, title=f"G1 reaching campaign {cfg['campaign_id']} "
                                                                  f"(seed {seed}, {batches} x {targets})", arm=arm)
