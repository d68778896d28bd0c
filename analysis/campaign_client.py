"""The paper's hardware campaign (sec:hardware) against a running service over HTTP (httpx), resumable."""

from __future__ import annotations

import json
import math
import os
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from arm.model import ArmModel, load_arm_model
from safety.envelope import WorkspaceBox
from telemetry.archive import dumps_json
from analysis.constants import (
    ARCHIVE_DOWNLOAD_ATTEMPTS,
    ARCHIVE_RETRY_DELAY_S,
    CAMPAIGN_CONFIG_FILE,
    CAMPAIGN_FORMAT,
    CAMPAIGN_IK_RESTARTS,
    CAMPAIGN_MAX_ADMISSION_ATTEMPTS,
    CAMPAIGN_MAX_DRAWS_PER_TARGET,
    CAMPAIGN_TRIALS_FILE,
    HTTP_CONNECT_TIMEOUT_S,
    HTTP_READ_TIMEOUT_S,
    MCAP_MAGIC,
    QUEUE_FULL_ATTEMPTS,
    QUEUE_FULL_DELAY_S,
    TERMINAL_STATUSES,
    TRIAL_POLL_PERIOD_S,
    TRIAL_POLL_TIMEOUT_S,
)
from analysis.errors import (
    ArchiveDownloadError,
    CampaignConfigError,
    CampaignHTTPError,
    CampaignResumeError,
    TargetDrawError,
    TargetRejectedError,
    TrialNotTerminalError,
)
from analysis.report import CampaignReport, campaign_report
from analysis.sources import read_jsonl

if TYPE_CHECKING:
    import httpx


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
    tid = str(body.get("id") or body.get("trial_id"))
    rec = body if "id" in body and "request" in body else _get_record(http, tid)
    t0 = time.monotonic()
    while rec.get("status") not in TERMINAL_STATUSES:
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
    for line in (read_jsonl(lines_path) if lines_path.is_file() else []):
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
