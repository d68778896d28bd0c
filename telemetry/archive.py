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
:func:`recover_archive` rewrites a truncated file into a valid MCAP with every intact
message.
"""

from __future__ import annotations

import json
import math
import os
import struct
import time
from dataclasses import dataclass, field
from importlib import metadata as _pkg_metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from arm.model import embedded_model_path, file_sha256

if TYPE_CHECKING:  # the loop imports torch (via the actor); telemetry must not
    from policy_runtime.loop import TickRecord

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
        for key in ("dt_s", "start_time_ns"):
            if d.get(key) is not None:
                kw[key] = d.pop(key)
        d.pop("model_sha256", None)  # recomputed from model_path
        return cls(trial_id, Path(archive) if archive else None, controller, tuple(p), tuple(q), kp, kd,
                   policy_sha256=d.pop("policy_sha256", None), policy_card=card, settings=settings,
                   extra=_scrub({k: v for k, v in d.items() if k not in ("dt_s", "start_time_ns", "model_path",
                                                                        "version")}), **kw)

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


# ------------------------------------------------------------------------ schemas
def _num_array(description: str, n: int | None = None, item: str = "number") -> dict:
    s: dict = {"type": "array", "items": {"type": [item, "null"]}, "description": description}
    if n is not None:
        s["minItems"] = s["maxItems"] = n
    return s


def _nullable(schema: dict) -> dict:
    """``schema`` that also admits null."""
    return {**schema, "type": [schema["type"], "null"]}


def _num(description: str, kind: str = "number") -> dict:
    return {"type": [kind, "null"], "description": description}


_TICK = {"tick": _num("control tick since trial start", "integer"), "t_s": _num("trial time [s]")}


def _object(title: str, props: dict) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
            "properties": {**_TICK, **props}, "required": list(_TICK) + list(props)}


POWER_TERMS = ("mechanical", "copper", "coulomb", "viscous", "interaction")

#: JSON channels: topic -> (schema name, JSON Schema).
JSON_CHANNELS: dict[str, tuple[str, dict]] = {
    "/joint_state": ("g1reach.JointState", _object("g1reach.JointState", {
        "q_rad": _num_array("measured joint positions [rad], arm.JOINT_NAMES order", 7),
        "dq_rad_s": _num_array("measured joint velocities [rad/s]", 7),
        "tau_nm": _num_array("measured joint torques [N m]", 7),
    })),
    "/command": ("g1reach.JointCommand", _object("g1reach.JointCommand", {
        "q_target_rad": _num_array("commanded joint positions after safety shaping [rad]", 7),
        "dq_cmd_rad_s": _num_array("commanded joint velocities [rad/s]", 7),
        "kp_nm_per_rad": _num_array("PD stiffness [N m/rad]", 7),
        "kd_nm_s_per_rad": _num_array("PD damping [N m s/rad]", 7),
        "tau_ff_nm": _num_array("feed-forward torque [N m]", 7),
        "clamped": _num_array("joint command clamped by the safety pipeline", 7, "boolean"),
    })),
    "/policy/observation": ("g1reach.Observation", _object("g1reach.Observation", {
        "observation": _num_array("policy observation vector (policy_runtime.observation layout)"),
    })),
    "/policy/action": ("g1reach.Action", _object("g1reach.Action", {
        "action": _num_array("policy action in [-1, 1] (policy_runtime.action layout)"),
    })),
    "/power": ("g1reach.Power", _object("g1reach.Power", {
        "terms_w": {"type": "object", "description": "power model terms [W]",
                    "properties": {k: _num(f"{k} power [W]") for k in POWER_TERMS}},
        "total_w": _num("total modelled electrical power [W]"),
        "measured_w": _num("measured power [W], null when the backend has no power sensing"),
        "energy_j": _num("cumulative modelled energy since trial start [J]"),
    })),
    "/tracking": ("g1reach.Tracking", _object("g1reach.Tracking", {
        "position_error_m": _num("|p_target - p_ee| [m]"),
        "orientation_error_rad": _num("|Log(R_target R_ee^T)| [rad]"),
    })),
    "/loop_timing": ("g1reach.LoopTiming", _object("g1reach.LoopTiming", {
        "lateness_s": _num("wake-up time minus the tick's absolute deadline [s]"),
        "compute_s": _num("read-to-write compute time of the tick [s]"),
    })),
    "/health": ("g1reach.Health", _object("g1reach.Health", {
        "winding_c": _num_array("winding temperature the guards use per arm joint [degC]", 7),
        "casing_c": _num_array("casing temperature the guards use [degC]", 7),
        "source": {"type": "string", "description": "measured (the robot's MotorState_) or model (power.thermal)"},
        "model_winding_c": _num_array("the thermal model's winding temperature [degC]", 7),
        "motorstate": _nullable(_num_array("arm motors' error bits (MotorState_.motorstate); null without a robot", 7, "integer")),
        "mode_machine": _num("robot type the robot reports; null without a robot", "integer"),
        "waist_q_rad": _nullable(_num_array("waist yaw, roll, pitch [rad]; null without a robot", 3)),
        "pelvis_tilt_rad": _num("pelvis tilt from the vertical (IMU) [rad]; null without a robot"),
        "battery": {"type": ["object", "null"], "description": "latest rt/lf/bmsstate reading (soc_pct [%], voltage_v, current_a, age_s)"},
    })),
    "/battery": ("g1reach.Battery", _object("g1reach.Battery", {
        "voltage_v": _num("pack voltage [V] (BmsState_.bmsvoltage[0] x the configured scale)"),
        "current_a": _num("pack current, discharge positive [A] (BmsState_.current x the configured scale)"),
        "soc_pct": _num("state of charge [%] (BmsState_.soc)"),
    })),
    "/result": ("g1reach.TrialResult", {
        "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "g1reach.TrialResult",
        "type": "object", "description": "policy_runtime.loop.TrialOutcome.to_dict() plus service fields",
    }),
}

#: Protobuf channels: topic -> foxglove message class name (foxglove.messages).
PROTOBUF_CHANNELS: dict[str, str] = {
    "/ee/pose": "PoseInFrame",        # EE pose from FK of the measured q, per tick
    "/ee/target": "PoseInFrame",      # target pose, once at trial start
    "/tf": "FrameTransforms",         # pelvis -> every body frame, per tick
    "/tf_static": "FrameTransforms",  # pelvis -> target, once at trial start
    "/events": "Log",                 # trial start/end and safety events
}


def _fg():
    """The foxglove message module (imported lazily: a Rust extension)."""
    from foxglove import messages

    return messages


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
            fg = _fg()
            fg_schema_ids: dict[str, int] = {}
            for topic, cls_name in PROTOBUF_CHANNELS.items():
                if cls_name not in fg_schema_ids:
                    s = getattr(fg, cls_name).get_schema()
                    fg_schema_ids[cls_name] = self._writer.register_schema(s.name, s.encoding, s.data)
                self._channels[topic] = self._writer.register_channel(topic, "protobuf", fg_schema_ids[cls_name])
            self._writer.add_metadata("trial", meta.metadata_record())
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
        return _fg().Timestamp(sec=ns // NS_PER_S, nsec=ns % NS_PER_S)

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
        fg, m = _fg(), self.meta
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
        fg = _fg()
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
        fg = _fg()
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


# ---------------------------------------------------------------------- recovery
@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover_archive` got back.

    Attributes:
        source, output: input and rewritten files.
        complete: the input's data section was read to its end (DataEnd record): no
            message was lost, though the summary section may have been cut.
        messages: messages rewritten; messages_by_topic: per topic.
        schemas, channels, attachments, metadata: records rewritten.
        first_log_time_ns, last_log_time_ns: range of rewritten messages [ns] (None if none).
        last_t_s: trial time of the last message, relative to the trial's ``start_time_ns``
            metadata [s] (None without it).
        consumed_bytes, source_bytes: bytes of the input read cleanly, and its size.
        stop_reason: why reading stopped early (the first bad record), None if complete.
    """

    source: Path
    output: Path
    complete: bool
    messages: int
    messages_by_topic: dict
    schemas: int
    channels: int
    attachments: int
    metadata: int
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    last_t_s: float | None
    consumed_bytes: int
    source_bytes: int
    stop_reason: str | None

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["source"], d["output"] = str(self.source), str(self.output)
        return d


class _CorruptRecord(Exception):
    """A record refers to a schema or channel that was never read (internal to recovery)."""


def _read_errors() -> tuple[type[BaseException], ...]:
    """What reading a damaged MCAP raises: truncation (EndOfFile, an McapError; struct.error),
    CRC mismatch (CRCValidationError, a ValueError), garbage (UnicodeDecodeError, zstd errors)."""
    errs: list[type[BaseException]] = [McapError, struct.error, ValueError, EOFError, _CorruptRecord]
    try:
        import zstandard

        errs.append(zstandard.ZstdError)
    except ImportError:  # zstd chunks then fail with UnsupportedCompressionError (an McapError)
        pass
    return tuple(errs)


def recover_archive(path: str | Path, out_path: str | Path | None = None) -> RecoveryReport:
    """Rewrite a (possibly truncated) MCAP file into a valid one with every intact message.

    Reads records in file order with mcap's streaming reader (CRCs checked) and stops at
    the first record that cannot be read: a chunk is atomic, so the chunk in progress at
    a crash is lost and every earlier one is kept. Schemas, channels, metadata and
    attachments read before that point are kept too.

    Args:
        path: the damaged file.
        out_path: where to write; default ``<stem>.recovered.mcap`` beside ``path``.
    Returns:
        a :class:`RecoveryReport` with the counts.
    Raises:
        FileNotFoundError: ``path`` does not exist.
        ArchiveRecoveryError: not an MCAP file, or ``out_path`` is ``path``.
    """
    src = Path(path)
    if not src.is_file():
        raise FileNotFoundError(f"no archive at {src}")
    out = Path(out_path) if out_path is not None else src.with_name(src.stem + ".recovered.mcap")
    if out.resolve() == src.resolve():
        raise ArchiveRecoveryError(src, f"output {out} is the input file")
    errors = _read_errors()
    source_bytes = src.stat().st_size
    tmp = out.with_name(out.name + ".tmp")
    out.parent.mkdir(parents=True, exist_ok=True)
    schemas: dict[int, Schema] = {}
    new_schema: dict[int, int] = {}
    channels: dict[int, int] = {}
    topics: dict[int, str] = {}
    by_topic: dict[str, int] = {}
    n_msg = n_att = n_meta = 0
    first_ns = last_ns = None
    start_ns: int | None = None
    complete = False
    stop_reason: str | None = None
    consumed = 0
    with open(src, "rb") as f, open(tmp, "wb") as g:
        reader = StreamReader(f, validate_crcs=True, record_size_limit=RECOVERY_RECORD_LIMIT_BYTES)
        records = reader.records
        try:
            first = next(records)
        except StopIteration:
            first = None
        except errors as exc:
            g.close()
            tmp.unlink(missing_ok=True)
            raise ArchiveRecoveryError(src, f"not an MCAP file ({type(exc).__name__}: {exc})") from exc
        profile, library = (first.profile, first.library) if isinstance(first, Header) else ("", "")
        writer = Writer(g, chunk_size=ARCHIVE_CHUNK_SIZE_BYTES)
        writer.start(profile=profile, library=library or "g1reach recover_archive")
        consumed = f.tell()

        def handle(rec: Any) -> None:
            nonlocal n_msg, n_att, n_meta, first_ns, last_ns, start_ns, complete
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                if rec.id in channels:
                    return
                sid = 0
                if rec.schema_id:
                    if rec.schema_id not in schemas:
                        raise _CorruptRecord(f"channel {rec.topic} refers to unknown schema {rec.schema_id}")
                    if rec.schema_id not in new_schema:
                        s = schemas[rec.schema_id]
                        new_schema[rec.schema_id] = writer.register_schema(s.name, s.encoding, s.data)
                    sid = new_schema[rec.schema_id]
                channels[rec.id] = writer.register_channel(rec.topic, rec.message_encoding, sid, dict(rec.metadata))
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                if rec.channel_id not in channels:
                    raise _CorruptRecord(f"message on unknown channel {rec.channel_id}")
                writer.add_message(channels[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                n_msg += 1
                topic = topics[rec.channel_id]
                by_topic[topic] = by_topic.get(topic, 0) + 1
                first_ns = rec.log_time if first_ns is None else min(first_ns, rec.log_time)
                last_ns = rec.log_time if last_ns is None else max(last_ns, rec.log_time)
            elif isinstance(rec, Metadata):
                writer.add_metadata(rec.name, dict(rec.metadata))
                n_meta += 1
                if rec.name == "trial" and rec.metadata.get("start_time_ns", "").isdigit():
                    start_ns = int(rec.metadata["start_time_ns"])
            elif isinstance(rec, Attachment):
                writer.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
                n_att += 1
            elif isinstance(rec, (DataEnd, Footer)):
                complete = True
            # chunk/message/attachment/metadata indexes, statistics, summary offsets: rebuilt by the writer

        rec = first if (first is not None and not isinstance(first, Header)) else None
        while True:
            try:
                if rec is None:
                    rec = next(records)
                handle(rec)  # writing errors (OSError) propagate; only reading errors stop recovery
            except StopIteration:
                break
            except errors as exc:
                stop_reason = (f"{type(exc).__name__} after byte {consumed}: {exc}" if str(exc)
                               else f"{type(exc).__name__} after byte {consumed} (truncated record)")
                break
            consumed = f.tell()
            rec = None
        writer.finish()
    os.replace(tmp, out)
    last_t = (last_ns - start_ns) / NS_PER_S if (last_ns is not None and start_ns is not None) else None
    return RecoveryReport(src, out, complete, n_msg, by_topic, len(new_schema), len(channels), n_att, n_meta,
                          first_ns, last_ns, last_t, min(consumed, source_bytes), source_bytes, stop_reason)
