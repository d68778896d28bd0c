"""Per-trial MCAP archive: one file per trial, crash-safe to within one flush period.

Channel encodings (a deliberate split):

* Poses, transforms and log text use Foxglove's well-known protobuf schemas from
  ``foxglove-sdk`` (``foxglove.PoseInFrame``, ``foxglove.FrameTransforms``,
  ``foxglove.Log``; schema encoding ``protobuf``, the schema data is the
  ``FileDescriptorSet`` the SDK ships), so Foxglove, rerun and ``mcap-protobuf-support``
  decode them without project code.
* Numeric vectors (joint state, commands, observation, action, power, timing, tracking
  errors) and the final result are JSON channels (schema encoding ``jsonschema``,
  message encoding ``json``). Their JSON Schemas carry field names with units; Foxglove
  plots them by message path (e.g. ``/joint_state.q_rad[3]``) and any tool can read them
  without a protobuf toolchain. There is no well-known schema for a 7-joint PD command
  or a power breakdown, and JSON keeps the archive self-describing. Non-finite floats
  (e.g. ``measured_power_w`` when the backend has no power sensing) are written as
  ``null`` because JSON has no NaN.

Timestamps: ``log_time`` = ``publish_time`` = trial wall-clock start
(:attr:`TrialMeta.start_time_ns`, ns since the Unix epoch) + the loop's trial time
``t_s``; the tick index is the MCAP ``sequence``.

Crash safety: mcap's default chunk is 1 MiB, about 3 s of this archive, and a chunk is
written only when it fills up (the chunk in progress lives in memory), so a SIGKILL lost
the whole of a typical (< 3 s) trial. The writer
here uses small chunks and closes the chunk in progress and flushes the file every
:data:`ARCHIVE_FLUSH_PERIOD_S` of trial time (or of wall time when the loop stalls), so
a killed process loses at most that much data plus the telemetry queue latency.
:func:`telemetry.recovery.recover_archive` rewrites a truncated file into a valid MCAP with every intact
message.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from importlib import metadata as _pkg_metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np
from mcap.writer import CompressionType, Writer

from arm.model import embedded_model_path, file_sha256
from telemetry.archive_schemas import JSON_CHANNELS, PROTOBUF_CHANNELS, foxglove_messages

if TYPE_CHECKING:
    from policy_runtime.tick_record import TickRecord

#: Upper bound of one MCAP chunk, uncompressed [bytes]. mcap's default, 1 MiB, holds ~3 s
#: of this archive (3.5 kB per 10 ms tick uncompressed, 1.2 kB zstd-compressed, measured
#: with the link frames on); 128 KiB is ~0.37 s, so a chunk closes at whichever of this
#: bound and the flush period below comes first.
ARCHIVE_CHUNK_SIZE_BYTES = 128 * 1024
#: Flush period [s]: the chunk in progress is closed and the file flushed once this much
#: trial time (or wall time, if the loop stalls) has passed since the last flush. Chosen
#: so that a SIGKILL loses < 1 s of data (the task's requirement), with margin for the
#: telemetry queue latency.
ARCHIVE_FLUSH_PERIOD_S = 0.5
#: Chunk compression of the archive (zstd via ``zstandard``, a dependency of mcap).
ARCHIVE_COMPRESSION = "zstd"
#: Pelvis frame id used for every pose (arm.model: positions in the pelvis frame).
PELVIS_FRAME = "pelvis"
#: Frame id of the reach target in ``/tf_static``.
TARGET_FRAME = "target"
#: Largest record the recovery reader will load [bytes]; a corrupted length field beyond
#: it stops recovery instead of allocating gigabytes (mcap's default is 4 GiB).
RECOVERY_RECORD_LIMIT_BYTES = 256 * 1024 * 1024
#: Nanoseconds per second.
NS_PER_S = 1_000_000_000
#: Name of the metadata record with the robot (``deviceId``, ``deviceName``): Foxglove's
#: convention for associating an MCAP recording with a device on import (docs.foxglove.dev,
#: Devices / MCAP metadata).
FOXGLOVE_METADATA_NAME = "foxglove"


# ---------------------------------------------------------------------------- errors
class ArchiveError(Exception):
    """Base of every archive failure."""


class ArchiveStateError(ArchiveError):
    """An archive was used after it was closed.

    Attributes: path, operation.
    """

    def __init__(self, path: Path, operation: str) -> None:
        self.path, self.operation = Path(path), operation
        super().__init__(f"archive {self.path} is closed; cannot {operation}")


class TrialMetaError(ArchiveError, ValueError):
    """A :class:`TrialMeta` field is invalid.

    Attributes: field_name, value, requirement.
    """

    def __init__(self, field_name: str, value: Any, requirement: str) -> None:
        self.field_name, self.value, self.requirement = field_name, value, requirement
        super().__init__(f"TrialMeta.{field_name} = {value!r}: {requirement}")


class ArchiveRecoveryError(ArchiveError, ValueError):
    """A file cannot be recovered at all (not an MCAP file, or the output path is the input).

    Attributes: path, reason.
    """

    def __init__(self, path: Path, reason: str) -> None:
        self.path, self.reason = Path(path), reason
        super().__init__(f"cannot recover {self.path}: {reason}")


# ----------------------------------------------------------------------- metadata
def software_version() -> str:
    """Installed ``g1reach`` distribution version, or ``unknown`` when not installed."""
    try:
        return _pkg_metadata.version("g1reach")
    except _pkg_metadata.PackageNotFoundError:
        return "unknown"


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return _finite_list(o)
    if isinstance(o, np.generic):
        return _finite(o.item())
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, (set, tuple)):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _finite(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _finite_list(a: Any) -> list:
    """Array -> nested list of Python scalars, non-finite floats as None (JSON has no NaN)."""
    out = np.asarray(a).tolist()
    if isinstance(out, list):
        return [_finite_list(v) if isinstance(v, list) else _finite(v) for v in out]
    return _finite(out)


def _scrub(o: Any) -> Any:
    """Recursively replace non-finite floats by None in dicts/lists (for ``allow_nan=False``)."""
    if isinstance(o, float):
        return _finite(o)
    if isinstance(o, Mapping):
        return {str(k): _scrub(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_scrub(v) for v in o]
    if isinstance(o, np.ndarray):
        return _finite_list(o)
    if isinstance(o, np.generic):
        return _finite(o.item())
    return o


def _vec(a: Any) -> list:
    """1-D array -> list of floats, non-finite as None (fast path of :func:`_finite_list`)."""
    x = np.asarray(a, dtype=float).ravel()
    out = x.tolist()
    if not np.isfinite(x).all():
        out = [v if math.isfinite(v) else None for v in out]
    return out


def _f(x: Any) -> float | None:
    v = float(x)
    return v if math.isfinite(v) else None


def _dumps_clean(o: Any) -> bytes:
    """JSON of an object already made of finite floats/None, lists, dicts, str, int, bool."""
    return json.dumps(o, allow_nan=False, separators=(",", ":")).encode()


def dumps_json(o: Any) -> str:
    """Strict JSON (no NaN/Infinity: they become null), numpy-aware, compact."""
    return json.dumps(_scrub(o), default=_json_default, allow_nan=False, separators=(",", ":"))


@dataclass(frozen=True)
class TrialMeta:
    """What the archive records about a trial before its first tick.

    Attributes:
        trial_id: unique id; also the rerun recording id (non-empty, no path separators).
        archive_path: MCAP file to write, e.g. ``runs/archives/<trial_id>.mcap``; None: no
            archive for this trial (rerun only).
        controller: controller name (``policy`` | ``minjerk`` | ...).
        target_p_m: target position in the pelvis frame [m], (3,).
        target_quat_wxyz: target orientation (pelvis <- EE), unit quaternion (w, x, y, z).
        kp_nm_per_rad, kd_nm_s_per_rad: PD gains [N m/rad], [N m s/rad].
        dt_s: control period [s] (paper: 0.01 s); used to time-stamp events given by tick.
        policy_sha256: sha256 of the policy weights, when a policy runs.
        policy_card: the policy card (JSON object), attached as ``policy_card.json``.
        model_path: arm model file (MJCF/URDF), attached to the archive.
        settings: service settings in force (JSON object).
        software_version: ``g1reach`` version.
        start_time_ns: wall-clock trial start [ns since the Unix epoch]; base of every
            message's log time.
        extra: other JSON facts about the trial (e.g. backend name), metadata key ``extra``.
        robot_id, robot_name: the robot that recorded it (settings ``robot_id``/``robot_name``),
            written as the ``foxglove`` metadata record (:data:`FOXGLOVE_METADATA_NAME`); None:
            no such record.
    """

    trial_id: str
    archive_path: Path | None
    controller: str
    target_p_m: tuple[float, float, float]
    target_quat_wxyz: tuple[float, float, float, float]
    kp_nm_per_rad: float
    kd_nm_s_per_rad: float
    dt_s: float = 0.01
    policy_sha256: str | None = None
    policy_card: dict | None = None
    model_path: Path = field(default_factory=embedded_model_path)
    settings: dict = field(default_factory=dict)
    software_version: str = field(default_factory=software_version)
    start_time_ns: int = field(default_factory=time.time_ns)
    extra: dict = field(default_factory=dict)
    robot_id: str | None = None
    robot_name: str | None = None

    def __post_init__(self) -> None:
        if not self.trial_id or any(c in self.trial_id for c in "/\\\0") or self.trial_id in (".", ".."):
            raise TrialMetaError("trial_id", self.trial_id, "non-empty, without path separators")
        if self.archive_path is not None:
            object.__setattr__(self, "archive_path", Path(self.archive_path))
        object.__setattr__(self, "model_path", Path(self.model_path))
        p = np.asarray(self.target_p_m, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise TrialMetaError("target_p_m", self.target_p_m, "3 finite numbers [m]")
        q = np.asarray(self.target_quat_wxyz, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
            raise TrialMetaError("target_quat_wxyz", self.target_quat_wxyz, "unit quaternion (w, x, y, z)")
        object.__setattr__(self, "target_p_m", tuple(float(v) for v in p))
        object.__setattr__(self, "target_quat_wxyz", tuple(float(v) for v in q))
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise TrialMetaError("dt_s", self.dt_s, "> 0 [s]")
        if not (self.kp_nm_per_rad >= 0 and self.kd_nm_s_per_rad >= 0):
            raise TrialMetaError("kp_nm_per_rad/kd_nm_s_per_rad", (self.kp_nm_per_rad, self.kd_nm_s_per_rad),
                                 ">= 0")
        if not self.model_path.is_file():
            raise TrialMetaError("model_path", str(self.model_path), "an existing model file")

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any]) -> "TrialMeta":
        """Build from a plain dict, as the trial manager writes it.

        Keys: ``trial_id``, ``archive_path`` (None: no archive), ``controller``, ``target``
        (``{"position_m": [3], "orientation_wxyz": [4], "q_ik_rad": [7]}``), ``gains``
        (``{"kp_nm_per_rad", "kd_nm_s_per_rad"}``), and optionally ``policy_sha256``,
        ``policy_card`` (object) or ``policy_card_path`` (JSON file), ``model_path``,
        ``settings``, ``version``, ``dt_s``, ``start_time_ns``; other keys go to ``extra``.

        Raises:
            TrialMetaError: a required key is missing or invalid.
        """
        d = dict(d)
        try:
            target, gains = dict(d.pop("target")), dict(d.pop("gains"))
            trial_id, controller = str(d.pop("trial_id")), str(d.pop("controller"))
            p, q = target.pop("position_m"), target.pop("orientation_wxyz")
            kp, kd = float(gains.pop("kp_nm_per_rad")), float(gains.pop("kd_nm_s_per_rad"))
        except KeyError as exc:
            raise TrialMetaError(str(exc.args[0]), None, "required key of the trial dict") from exc
        archive = d.pop("archive_path", None)
        card = d.pop("policy_card", None)
        card_path = d.pop("policy_card_path", None)
        if card is None and card_path and Path(card_path).is_file():
            try:
                card = json.loads(Path(card_path).read_text())
            except ValueError as exc:
                raise TrialMetaError("policy_card_path", card_path, f"a JSON file ({exc})") from exc
        settings = dict(d.pop("settings", None) or {})
        if target.get("q_ik_rad") is not None:
            settings.setdefault("q_ik_rad", _scrub(target.pop("q_ik_rad")))
        kw: dict[str, Any] = {}
        if d.get("model_path"):
            kw["model_path"] = Path(d.pop("model_path"))
        if d.get("version"):
            kw["software_version"] = str(d.pop("version"))
        for key in ("dt_s", "start_time_ns", "robot_id", "robot_name"):
            if d.get(key) is not None:
                kw[key] = d.pop(key)
        for key in ("robot_id", "robot_name"):  # None: no robot named, not an ``extra`` fact
            d.pop(key, None)
        d.pop("model_sha256", None)  # recomputed from model_path
        return cls(trial_id, Path(archive) if archive else None, controller, tuple(p), tuple(q), kp, kd,
                   policy_sha256=d.pop("policy_sha256", None), policy_card=card, settings=settings,
                   extra=_scrub({k: v for k, v in d.items() if k not in ("dt_s", "start_time_ns", "model_path",
                                                                        "version")}), **kw)

    def foxglove_record(self) -> dict[str, str] | None:
        """The ``foxglove`` metadata record (``deviceId``, ``deviceName``: Foxglove's import
        associates the recording with that device), or None without a robot id."""
        if not self.robot_id:
            return None
        return {"deviceId": str(self.robot_id), "deviceName": str(self.robot_name or self.robot_id)}

    def metadata_record(self) -> dict[str, str]:
        """The ``trial`` metadata record (MCAP metadata values are strings; objects are JSON)."""
        return {
            "trial_id": self.trial_id,
            "controller": self.controller,
            "target": dumps_json({"frame_id": PELVIS_FRAME, "p_m": self.target_p_m,
                                  "quat_wxyz": self.target_quat_wxyz}),
            "policy_sha256": self.policy_sha256 or "",
            "policy_card": dumps_json(self.policy_card) if self.policy_card is not None else "",
            "model_file": self.model_path.name,
            "model_sha256": file_sha256(self.model_path),
            "gains": dumps_json({"kp_nm_per_rad": self.kp_nm_per_rad, "kd_nm_s_per_rad": self.kd_nm_s_per_rad}),
            "dt_s": repr(self.dt_s),
            "settings": dumps_json(self.settings),
            "software_version": self.software_version,
            "start_time_ns": str(self.start_time_ns),
            "extra": dumps_json(self.extra),
        }


# ---------------------------------------------------------------------- the writer
class TrialArchive:
    """Writes one trial's MCAP file; not thread-safe (the telemetry thread owns it).

    Args:
        meta: the trial.
        chunk_size_bytes: chunk bound [bytes] (see :data:`ARCHIVE_CHUNK_SIZE_BYTES`).
        flush_period_s: flush period [s] (see :data:`ARCHIVE_FLUSH_PERIOD_S`).
        compression: ``zstd``, ``lz4`` or ``none``.
        fsync: also ``os.fsync`` at every flush (survives power loss, not only SIGKILL).
    """

    def __init__(self, meta: TrialMeta, *, chunk_size_bytes: int = ARCHIVE_CHUNK_SIZE_BYTES,
                 flush_period_s: float = ARCHIVE_FLUSH_PERIOD_S, compression: str = ARCHIVE_COMPRESSION,
                 fsync: bool = False) -> None:
        if chunk_size_bytes <= 0 or not flush_period_s > 0:
            raise ValueError(f"chunk_size_bytes {chunk_size_bytes} and flush_period_s {flush_period_s} must be > 0")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}.get(compression)
        if comp is None:
            raise ValueError(f"compression {compression!r} not in zstd | lz4 | none")
        if meta.archive_path is None:
            raise TrialMetaError("archive_path", None, "a file path for a TrialArchive")
        self.meta = meta
        self.path = meta.archive_path
        self.flush_period_s = float(flush_period_s)
        self.fsync = fsync
        self.messages_written = 0
        self.flushes = 0
        self.closed = False
        self._last_flush_t_s = 0.0
        self._last_flush_wall_s = time.monotonic()
        self._last_t_s = 0.0
        self._unflushed = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size_bytes, compression=comp)
            self._writer.start(profile="", library=f"g1reach {meta.software_version}")
            self._channels: dict[str, int] = {}
            for topic, (name, schema) in JSON_CHANNELS.items():
                sid = self._writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
                self._channels[topic] = self._writer.register_channel(topic, "json", sid)
            fg = foxglove_messages()
            fg_schema_ids: dict[str, int] = {}
            for topic, cls_name in PROTOBUF_CHANNELS.items():
                if cls_name not in fg_schema_ids:
                    s = getattr(fg, cls_name).get_schema()
                    fg_schema_ids[cls_name] = self._writer.register_schema(s.name, s.encoding, s.data)
                self._channels[topic] = self._writer.register_channel(topic, "protobuf", fg_schema_ids[cls_name])
            self._writer.add_metadata("trial", meta.metadata_record())
            device = meta.foxglove_record()
            if device is not None:
                self._writer.add_metadata(FOXGLOVE_METADATA_NAME, device)
            self._writer.add_attachment(meta.start_time_ns, meta.start_time_ns, meta.model_path.name,
                                        "application/xml" if meta.model_path.suffix.lower() in (".xml", ".urdf")
                                        else "application/octet-stream", meta.model_path.read_bytes())
            if meta.policy_card is not None:
                self._writer.add_attachment(meta.start_time_ns, meta.start_time_ns, "policy_card.json",
                                            "application/json", dumps_json(meta.policy_card).encode())
            self._write_start()
            self._flush()
        except BaseException:
            self._file.close()
            raise

    # --------------------------------------------------------------- helpers
    def _time_ns(self, t_s: float) -> int:
        return self.meta.start_time_ns + int(round(max(t_s, 0.0) * NS_PER_S))

    def _add(self, topic: str, t_s: float, data: bytes, sequence: int = 0) -> None:
        if self.closed:
            raise ArchiveStateError(self.path, f"write {topic}")
        t = self._time_ns(t_s)
        self._writer.add_message(self._channels[topic], t, data, t, sequence)
        self.messages_written += 1
        self._unflushed += 1

    def _add_json(self, topic: str, t_s: float, obj: dict, sequence: int = 0) -> None:
        self._add(topic, t_s, dumps_json(obj).encode(), sequence)

    def _stamp(self, t_s: float):
        ns = self._time_ns(t_s)
        return foxglove_messages().Timestamp(sec=ns // NS_PER_S, nsec=ns % NS_PER_S)

    @staticmethod
    def _pose(fg, p: Any, q_xyzw: Any):
        return fg.Pose(position=fg.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                       orientation=fg.Quaternion(x=float(q_xyzw[0]), y=float(q_xyzw[1]), z=float(q_xyzw[2]),
                                                 w=float(q_xyzw[3])))

    @staticmethod
    def _transform(fg, stamp, child: str, p: Any, q_xyzw: Any):
        return fg.FrameTransform(timestamp=stamp, parent_frame_id=PELVIS_FRAME, child_frame_id=child,
                                 translation=fg.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                 rotation=fg.Quaternion(x=float(q_xyzw[0]), y=float(q_xyzw[1]),
                                                        z=float(q_xyzw[2]), w=float(q_xyzw[3])))

    def _write_start(self) -> None:
        fg, m = foxglove_messages(), self.meta
        stamp = self._stamp(0.0)
        w, x, y, z = m.target_quat_wxyz
        self._add("/ee/target", 0.0, fg.PoseInFrame(timestamp=stamp, frame_id=PELVIS_FRAME,
                                                     pose=self._pose(fg, m.target_p_m, (x, y, z, w))).encode())
        self._add("/tf_static", 0.0, fg.FrameTransforms(transforms=[
            self._transform(fg, stamp, TARGET_FRAME, m.target_p_m, (x, y, z, w))]).encode())
        self.write_event(0.0, "info", f"trial {m.trial_id} started: controller {m.controller}, target "
                         f"p={list(m.target_p_m)} m", name="g1reach.trial")

    def _flush(self) -> None:
        self._writer.flush()
        if self.fsync:
            os.fsync(self._file.fileno())
        self.flushes += 1
        self._unflushed = 0

    # ----------------------------------------------------------------- public
    def write_tick(self, rec: "TickRecord", link_poses_xyzw: Mapping[str, tuple[Any, Any]] | None = None) -> None:
        """Write one tick's messages.

        Args:
            rec: the tick.
            link_poses_xyzw: body name -> (p [m], quat (x, y, z, w)) in the pelvis frame, for ``/tf``.
        """
        t, k = float(rec.t_s), int(rec.tick)
        add = self._add
        add("/joint_state", t, _dumps_clean({"tick": k, "t_s": t, "q_rad": _vec(rec.q_rad),
                                             "dq_rad_s": _vec(rec.dq_rad_s), "tau_nm": _vec(rec.tau_nm)}), k)
        add("/command", t, _dumps_clean({
            "tick": k, "t_s": t, "q_target_rad": _vec(rec.q_target_rad), "dq_cmd_rad_s": _vec(rec.dq_cmd_rad_s),
            "kp_nm_per_rad": _vec(rec.kp_nm_per_rad), "kd_nm_s_per_rad": _vec(rec.kd_nm_s_per_rad),
            "tau_ff_nm": _vec(rec.tau_ff_nm), "clamped": [bool(c) for c in np.asarray(rec.clamped).ravel()]}), k)
        if rec.observation is not None:
            add("/policy/observation", t, _dumps_clean({"tick": k, "t_s": t, "observation": _vec(rec.observation)}), k)
        if rec.action is not None:
            add("/policy/action", t, _dumps_clean({"tick": k, "t_s": t, "action": _vec(rec.action)}), k)
        add("/power", t, _dumps_clean({
            "tick": k, "t_s": t, "terms_w": {str(n): _f(v) for n, v in rec.power_terms_w.items()},
            "total_w": _f(rec.power_w), "measured_w": _f(rec.measured_power_w), "energy_j": _f(rec.energy_j)}), k)
        add("/tracking", t, _dumps_clean({"tick": k, "t_s": t, "position_error_m": _f(rec.position_error_m),
                                          "orientation_error_rad": _f(rec.orientation_error_rad)}), k)
        add("/loop_timing", t, _dumps_clean({"tick": k, "t_s": t, "lateness_s": _f(rec.lateness_s),
                                             "compute_s": _f(rec.compute_s)}), k)
        fg = foxglove_messages()
        stamp = self._stamp(t)
        q = np.asarray(rec.quat_ee_wxyz, dtype=float)
        add("/ee/pose", t, fg.PoseInFrame(timestamp=stamp, frame_id=PELVIS_FRAME,
                                          pose=self._pose(fg, rec.p_ee_m, (q[1], q[2], q[3], q[0]))).encode(), k)
        if link_poses_xyzw:
            add("/tf", t, fg.FrameTransforms(transforms=[
                self._transform(fg, stamp, name, p, qq) for name, (p, qq) in link_poses_xyzw.items()
                if name != PELVIS_FRAME]).encode(), k)
        self._last_t_s = max(self._last_t_s, t)

    def write_health(self, t_s: float, sample: Mapping[str, Any]) -> None:
        """One ``/health`` message from the service's health sample (arrays, the robot's
        ``RobotHealth`` or None, the latest ``BatterySample`` or None)."""
        robot, battery = sample.get("robot"), sample.get("battery")
        msg = {"tick": sample.get("tick"), "t_s": float(t_s), "winding_c": _vec(sample["winding_c"]), "casing_c": _vec(sample["casing_c"]),
               "source": str(sample["source"]), "model_winding_c": _vec(sample["model_winding_c"]),
               "motorstate": None, "mode_machine": None, "waist_q_rad": None, "pelvis_tilt_rad": None, "battery": None}
        if robot is not None:
            msg.update(motorstate=[int(v) for v in robot.motorstate], mode_machine=int(robot.mode_machine),
                       waist_q_rad=_vec(robot.waist_q_rad), pelvis_tilt_rad=_f(robot.tilt_rad))
        if battery is not None:
            msg["battery"] = {"soc_pct": _f(battery.soc_pct), "voltage_v": _f(battery.voltage_v),
                              "current_a": _f(battery.current_a)}
        self._add("/health", t_s, _dumps_clean(msg))

    def write_battery(self, samples: list) -> None:
        """``/battery`` messages from [t_s, voltage_v, current_a, soc_pct] rows (trial time [s])."""
        for t, v, a, soc in samples:
            t = max(0.0, float(t))
            self._add("/battery", t, _dumps_clean({"tick": None, "t_s": t, "voltage_v": _f(v), "current_a": _f(a), "soc_pct": _f(soc)}))

    def write_event(self, t_s: float, level: str, message: str, name: str = "g1reach.safety") -> None:
        """A ``foxglove.Log`` on ``/events``; ``level`` is debug | info | warning | error | fatal."""
        fg = foxglove_messages()
        lv = {"debug": fg.LogLevel.Debug, "info": fg.LogLevel.Info, "warning": fg.LogLevel.Warning,
              "error": fg.LogLevel.Error, "fatal": fg.LogLevel.Fatal}.get(level, fg.LogLevel.Unknown)
        self._add("/events", t_s, fg.Log(timestamp=self._stamp(t_s), level=lv, message=message, name=name).encode())

    def maybe_flush(self, force: bool = False) -> bool:
        """Flush when a flush period of trial time or wall time has passed; True if it flushed."""
        now = time.monotonic()
        due = (self._last_t_s - self._last_flush_t_s >= self.flush_period_s
               or now - self._last_flush_wall_s >= self.flush_period_s)
        if self._unflushed and (force or due):
            self._flush()
            self._last_flush_t_s, self._last_flush_wall_s = self._last_t_s, now
            return True
        return False

    @property
    def last_t_s(self) -> float:
        """Largest trial time written so far [s]."""
        return self._last_t_s

    def close(self, result: Mapping[str, Any] | None) -> None:
        """Write the result (``/result`` and a ``result`` metadata record), finish and close the file."""
        if self.closed:
            raise ArchiveStateError(self.path, "close")
        try:
            if result is not None:
                t = self._last_t_s
                self._add_json("/result", t, {"tick": int(result.get("ticks", 0) or 0), "t_s": t, **result})
                self._writer.add_metadata("result", {str(k): v if isinstance(v, str) else dumps_json(v)
                                                     for k, v in result.items()})
            self._writer.finish()
            self._file.flush()
            if self.fsync:
                os.fsync(self._file.fileno())
        finally:
            self.closed = True
            self._file.close()

    def abandon(self) -> None:
        """Close the file without finishing it (after a write error); recover it with :func:`recover_archive`."""
        if not self.closed:
            self.closed = True
            try:
                self._file.close()
            except OSError:
                pass
