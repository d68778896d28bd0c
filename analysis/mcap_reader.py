"""One MCAP trial archive (:mod:`telemetry.archive`) read into numpy arrays (:class:`TrialSeries`)."""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

from arm.model import JOINT_NAMES, ArmModel, embedded_model_path, file_sha256, load_arm_model
from telemetry.archive_schemas import POWER_TERMS
from analysis.errors import TrialArchiveContentError, TrialArchiveReadError

#: JSON channels read by :func:`load_trial_archive` (telemetry.archive.JSON_CHANNELS).
READ_TOPICS = ("/joint_state", "/command", "/power", "/tracking", "/result")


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

    def result_float(self, key: str) -> float | None:
        v = (self.result or {}).get(key)
        return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None

    @property
    def energy_total_j(self) -> float:
        """Trial energy [J]: the result's, else the last finite cumulative sample (0 without one)."""
        v = self.result_float("energy_j")
        return v if v is not None else _last_finite(self.energy_j, 0.0)

    @property
    def final_position_error_m(self) -> float:
        """Final position error [m]: the result's (measured after the last tick), else the last tick's (nan: none)."""
        v = self.result_float("final_position_error_m")
        return v if v is not None else _last_finite(self.position_error_m)

    @property
    def final_orientation_error_rad(self) -> float:
        """Final orientation error [rad]: the result's, else the last tick's."""
        v = self.result_float("final_orientation_error_rad")
        return v if v is not None else _last_finite(self.orientation_error_rad)

    @property
    def duration_s(self) -> float:
        """Trial duration [s]: the result's, else ticks * dt."""
        v = self.result_float("duration_s")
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


def rows_array(values: list, n_cols: int) -> np.ndarray:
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
    by_topic: dict[str, list[dict]] = {t: [] for t in READ_TOPICS}
    try:
        with p.open("rb") as f:
            reader = make_reader(f)
            for _schema, channel, message in reader.iter_messages(topics=list(READ_TOPICS)):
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
        q_rad=rows_array([d["q_rad"] for d in js], n), dq_rad_s=rows_array([d["dq_rad_s"] for d in js], n),
        tau_nm=rows_array([d["tau_nm"] for d in js], n), q_target_rad=aligned("/command", vec("q_target_rad"), n),
        dq_cmd_rad_s=aligned("/command", vec("dq_cmd_rad_s"), n), clamped=clamped, power_terms_w=terms,
        power_w=aligned("/power", num("total_w"), None), energy_j=aligned("/power", num("energy_j"), None),
        measured_power_w=measured if np.isfinite(measured).any() else None,
        position_error_m=aligned("/tracking", num("position_error_m"), None),
        orientation_error_rad=aligned("/tracking", num("orientation_error_rad"), None),
        q_min_rad=np.asarray(model.q_min_rad, dtype=float), q_max_rad=np.asarray(model.q_max_rad, dtype=float),
        joint_names=tuple(model.joint_names) if hasattr(model, "joint_names") else JOINT_NAMES,
        model_source=model_source, ik_position_residual_m=ik_res)
