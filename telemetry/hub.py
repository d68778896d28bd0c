"""Per-trial telemetry of the reach service: MCAP archive and live rerun, off the control loop.

The control loop hands one :class:`policy_runtime.loop.TickRecord` per tick to
:meth:`TelemetryHub.sink`, which only does ``queue.put_nowait`` (a full queue drops the
record and counts it; the 100 Hz loop never blocks). One background thread drains the
queue in batches, writes the trial's MCAP archive (:mod:`service.archive`) and feeds
rerun with ``send_columns`` batches (:class:`RerunSink`, optional).

Trial life cycle, all queued in order with the ticks::

    hub.begin_trial(TrialMeta(...))   # opens runs/archives/<trial_id>.mcap
    loop = ControlLoop(..., sink=hub.sink)
    outcome = loop.run_trial(...)
    hub.end_trial(outcome.to_dict())  # writes /result and closes the file
    hub.close()                       # flushes and joins the thread

Safety events are taken from ``result["safety_events"]`` at :meth:`end_trial` (each a
``SafetyTrip.to_dict()`` plus ``tick``) and may also be sent as they happen with
:meth:`TelemetryHub.event`.

Caveat: the telemetry thread shares the GIL with the control loop. Its work per tick,
measured on a shared 2-core machine, is ~0.3 ms for the archive (JSON, protobuf, one FK
for the link frames) and ~0.5 ms with rerun, small against the 10 ms period; but a loop
thread may wait up to one interpreter switch interval (5 ms) for the GIL while a batch
is being written.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import queue
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from arm.kinematics import constellation_points, matrix_to_quat_wxyz, quat_wxyz_to_matrix
from arm.model import JOINT_NAMES
from service.archive import (
    ARCHIVE_CHUNK_SIZE_BYTES,
    ARCHIVE_COMPRESSION,
    ARCHIVE_FLUSH_PERIOD_S,
    POWER_TERMS,
    ArchiveError,
    TrialArchive,
    TrialMeta,
    dumps_json,
)

from policy_runtime.tick_record import TickRecord

if TYPE_CHECKING:
    from arm import ArmModel
    from power import PowerModel

#: Queue capacity [items]: 1024 ticks = 10.24 s of a 100 Hz trial (paper sec:mdp, dt 0.01 s)
#: of backlog before records are dropped.
TELEMETRY_QUEUE_SIZE = 1024
#: Most items the thread takes from the queue per batch [items] (1 s at 100 Hz).
TELEMETRY_BATCH_MAX = 100
#: How long the thread waits for an item before it flushes what it holds [s].
TELEMETRY_IDLE_S = 0.05
#: How long begin_trial / end_trial / close may wait for queue space [s] (they are not
#: called from the control loop's tick).
TELEMETRY_CONTROL_TIMEOUT_S = 2.0
#: Most recent telemetry errors kept for inspection [errors].
TELEMETRY_ERRORS_KEPT = 16
#: Rerun batch period [s]: ticks are sent with one ``send_columns`` per entity at most
#: this often (0.1 s = 10 ticks at 100 Hz; ~4 ms of thread time per batch, measured).
RERUN_BATCH_PERIOD_S = 0.1
#: Rerun application id.
RERUN_APP_ID = "g1reach"
#: Rerun's default gRPC port (rerun docs: ``rerun+http://127.0.0.1:9876/proxy``).
RERUN_GRPC_PORT = 9876
#: Where the rerun server listens unless told otherwise: loopback, as the service (rerun's
#: own ``serve_grpc`` listens on 0.0.0.0 and takes no address; ``GrpcServerSink`` does).
#: The service passes its own ``host``.
RERUN_GRPC_HOST = "127.0.0.1"
#: Buffer of the live rerun server for a viewer that connects late (rerun syntax) (chosen:
#: ~100 recent reaches at ~0.4 MB each, measured; the process RSS with rerun on then stays
#: flat, see ``RerunSink``). Setting ``rerun_memory_limit_mb``.
RERUN_SERVER_MEMORY_LIMIT = "64MiB"
#: Capsule radius of the arm's primitive geometry [m] (G1 upper-arm links are ~5 cm thick).
ARM_CAPSULE_RADIUS_M = 0.025
#: Frame axes lengths drawn in rerun [m].
LINK_AXIS_LENGTH_M = 0.04
EE_AXIS_LENGTH_M = 0.08


# ------------------------------------------------------------------------- errors
class TelemetryError(Exception):
    """Base of every telemetry failure."""


class TelemetryClosedError(TelemetryError):
    """The hub was used after :meth:`TelemetryHub.close`. Attributes: operation."""

    def __init__(self, operation: str) -> None:
        self.operation = operation
        super().__init__(f"telemetry hub is closed; cannot {operation}")


class TelemetryBackpressureError(TelemetryError):
    """A control item (begin/end trial, close) found the queue full for ``timeout_s``.

    Attributes: operation, queue_size, timeout_s.
    """

    def __init__(self, operation: str, queue_size: int, timeout_s: float) -> None:
        self.operation, self.queue_size, self.timeout_s = operation, queue_size, timeout_s
        super().__init__(f"telemetry queue full ({queue_size} items) for {timeout_s} s; cannot {operation}")


class TelemetryCloseTimeout(TelemetryError):
    """The telemetry thread did not finish within ``timeout_s``. Attributes: timeout_s, pending_items."""

    def __init__(self, timeout_s: float, pending_items: int) -> None:
        self.timeout_s, self.pending_items = timeout_s, pending_items
        super().__init__(f"telemetry thread still running after {timeout_s} s with {pending_items} items queued")


class TelemetryWriteError(TelemetryError):
    """The telemetry thread failed to write (kept in :attr:`TelemetryHub.errors`; never raised
    into the control loop). Attributes: target (``archive`` | ``rerun``), trial_id, operation, cause.
    """

    def __init__(self, target: str, trial_id: str | None, operation: str, cause: BaseException) -> None:
        self.target, self.trial_id, self.operation, self.cause = target, trial_id, operation, cause
        super().__init__(f"{target} {operation} failed for trial {trial_id}: {type(cause).__name__}: {cause}")


class TrialSequenceError(TelemetryError):
    """begin/end out of order (kept in :attr:`TelemetryHub.errors`). Attributes: operation,
    open_trial_id (the trial open at the time, or None)."""

    def __init__(self, operation: str, open_trial_id: str | None) -> None:
        self.operation, self.open_trial_id = operation, open_trial_id
        super().__init__(f"{operation} with open trial {open_trial_id!r}")


class RerunPortTaken(TelemetryError, OSError):
    """The rerun server's address is taken (another process listens there). Attributes:
    host, port, reason."""

    def __init__(self, host: str, port: int, reason: str) -> None:
        self.host, self.port, self.reason = host, port, reason
        super().__init__(f"rerun gRPC port {host}:{port} is taken: {reason}")


def grpc_bind_ip(host: str) -> str:
    """The address the rerun server binds for the service's ``host`` (an IP address;
    ``localhost`` is loopback)."""
    return "127.0.0.1" if host == "localhost" else host


def check_rerun_port(host: str, port: int) -> None:
    """Raise :class:`RerunPortTaken` when ``host:port`` cannot be bound: another listener
    is there (rerun's server logs a Rust error and goes on serving nothing when its port
    is taken, so the service asks first). SO_REUSEADDR as the server's own listener: a
    port in TIME_WAIT is free, a listening one (on this address or on every interface) is
    not. A listener that appears between this check and the server's bind is not seen."""
    ip = grpc_bind_ip(host)
    family = socket.AF_INET6 if ":" in ip else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((ip, port))
        except OSError as exc:
            raise RerunPortTaken(ip, port, exc.strerror or str(exc)) from exc


class RerunConfigError(TelemetryError, ValueError):
    """A :class:`RerunSink` with no destination. Attributes: serve, rrd_dir."""

    def __init__(self, serve: bool, rrd_dir: Path | None) -> None:
        self.serve, self.rrd_dir = serve, rrd_dir
        super().__init__(f"RerunSink needs serve=True or an rrd_dir (serve={serve}, rrd_dir={rrd_dir})")


def refuse_rerun(exc: RerunPortTaken) -> dict:
    """Log a taken rerun port (``rerun_port_taken``, a warning: the service runs on without
    a live viewer) and return what :attr:`TelemetryHub.rerun_refused` says."""
    why = {"host": exc.host, "port": exc.port, "reason": exc.reason}
    logging.getLogger("g1reach.telemetry").warning(
        "rerun_port_taken", extra={**why, "action": "rerun disabled: no live viewer; free the port or set rerun_grpc_port"})
    return why


# -------------------------------------------------------------------------- items
@dataclass(frozen=True)
class _Begin:
    meta: TrialMeta


@dataclass(frozen=True)
class _End:
    result: dict


@dataclass(frozen=True)
class _Event:
    t_s: float | None
    level: str
    message: str


@dataclass(frozen=True)
class _Health:
    t_s: float
    sample: dict


@dataclass(frozen=True)
class _Barrier:
    done: threading.Event


_CLOSE = object()


@dataclass(frozen=True)
class TelemetryStats:
    """Counters of a :class:`TelemetryHub`.

    Attributes:
        queued_records: tick records accepted by :meth:`TelemetryHub.sink`.
        dropped_records: tick records dropped because the queue was full (or the hub closed).
        orphan_records: records that arrived with no trial open (not written).
        written_messages: MCAP messages written, all trials.
        trials_started, trials_finished: trials begun / ended with a result.
        rerun_rows: tick rows sent to rerun.
        write_errors: archive or rerun failures (details in :attr:`TelemetryHub.errors`).
        pending_items: items in the queue now.
    """

    queued_records: int
    dropped_records: int
    orphan_records: int
    written_messages: int
    trials_started: int
    trials_finished: int
    rerun_rows: int
    write_errors: int
    pending_items: int


# ---------------------------------------------------------------- arm geometry
def _quat_z_to(u: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) rotating +z onto the unit vector u."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, u))
    if c < -1.0 + 1e-9:
        return np.array([1.0, 0.0, 0.0, 0.0])  # 180 deg about x
    axis = np.cross(z, u)
    q = np.array([axis[0], axis[1], axis[2], 1.0 + c])
    return q / np.linalg.norm(q)


@dataclass(frozen=True)
class ArmGeometry:
    """Primitive geometry of the arm for rerun, from :meth:`ArmModel.link_poses`.

    Attributes:
        bodies: body frame names in chain order (pelvis first).
        moving: bodies whose pose depends on q (the rest are logged once, static).
        static_poses: body -> (p [m], quat (x, y, z, w)) for the fixed bodies.
        capsules: body -> (length [m], quat (x, y, z, w)) of the capsule from the body's
            origin to the next body's origin, in the body frame (constant for a serial
            chain of revolute joints: the child origin is fixed in the parent frame).
    """

    bodies: tuple[str, ...]
    moving: tuple[str, ...]
    static_poses: dict
    capsules: dict

    @classmethod
    def from_arm(cls, arm: "ArmModel") -> "ArmGeometry":
        q0 = arm.q_centre_rad
        a, b = arm.link_poses(q0), arm.link_poses(q0 + 0.3)
        bodies = tuple(a)
        moving = tuple(n for n in bodies if not (np.allclose(a[n][0], b[n][0]) and np.allclose(a[n][1], b[n][1])))
        static = {n: (a[n][0], _xyzw(matrix_to_quat_wxyz(a[n][1]))) for n in bodies if n not in moving}
        caps = {}
        for parent, child in zip(bodies[:-1], bodies[1:]):
            d = a[parent][1].T @ (a[child][0] - a[parent][0])
            length = float(np.linalg.norm(d))
            if length > 1e-3:
                caps[parent] = (length, _quat_z_to(d / length))
        return cls(bodies, moving, static, caps)


def _xyzw(q_wxyz: Any) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=float)
    return np.array([q[1], q[2], q[3], q[0]])


# ----------------------------------------------------------------------- rerun
def rerun_blueprint():
    """The viewer layout: 3D arm on the left; joints, commands, power, energy and events on the right."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="Arm (pelvis frame)"),
            rrb.Vertical(
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="joints/q", name="q [rad]"),
                    rrb.TimeSeriesView(origin="joints/dq", name="dq [rad/s]"),
                    rrb.TimeSeriesView(origin="joints/tau", name="tau [N m]"),
                    rrb.TimeSeriesView(origin="commands", name="commands"),
                    rrb.TimeSeriesView(origin="tracking", name="tracking error"),
                    rrb.TimeSeriesView(origin="timing", name="loop timing [s]"),
                ),
                rrb.Horizontal(
                    rrb.TimeSeriesView(origin="power", name="power by term [W]"),
                    rrb.TimeSeriesView(origin="energy", name="energy [J]"),
                ),
                rrb.TextLogView(origin="events", name="events"),
                row_shares=[3, 2, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


_RERUN_LEVEL = {"debug": "DEBUG", "info": "INFO", "warning": "WARN", "error": "ERROR", "fatal": "CRITICAL"}
_JOINT_SHORT = tuple(n.replace("left_", "").replace("_joint", "") for n in JOINT_NAMES)


class RerunSink:
    """Live rerun output with bounded memory, and optional per-trial ``.rrd`` files.

    Live (``serve``): the service hosts a rerun gRPC server and streams every trial into
    *one* long-lived recording (``<app_id>-live``), on the timelines ``time`` (wall clock),
    ``tick`` (counted across trials) and ``trial_time`` (since the trial's start). Its
    static data (arm geometry, series names, blueprint) is sent once; everything per trial
    (target, constellation, events, series) is temporal, so the server's buffer for a late
    viewer is a window of the most recent trials bounded by ``server_memory_limit``: once
    reached the server drops the oldest data, whether a viewer watches or not. (A
    recording per trial, as before, grew without bound: rerun never drops static data,
    and each recording kept its own: +120 MB per minute of reaching, issue 16; a synthetic
    test of 400 recordings of 300 ticks grew 1.5 MB per recording, one recording with a
    64 MiB limit stayed flat after ~150 trials.)

    Files (``rrd_dir``): ``<rrd_dir>/<trial_id>.rrd`` per trial, recording id = trial id.

    Args:
        app_id: rerun application id.
        serve: host a rerun gRPC server (``GrpcServerSink``); :attr:`url` is the connect
            string for ``rerun <url>``.
        grpc_host: the server's address (the service's host; default loopback).
        grpc_port: server port [TCP port].
        rrd_dir: also write one ``.rrd`` per trial.
        server_memory_limit: the server's buffer for late viewers (rerun syntax, e.g.
            ``64MiB``; default :data:`RERUN_SERVER_MEMORY_LIMIT`).

    Only the telemetry thread calls the logging methods. Raises :class:`RerunPortTaken`
    when the server's address is taken.
    """

    def __init__(self, app_id: str = RERUN_APP_ID, *, serve: bool = False, grpc_port: int = RERUN_GRPC_PORT,
                 grpc_host: str = RERUN_GRPC_HOST, rrd_dir: str | Path | None = None,
                 server_memory_limit: str = "") -> None:
        import rerun as rr

        self._rr = rr
        self.app_id = app_id
        self.rrd_dir = Path(rrd_dir) if rrd_dir is not None else None
        if not serve and self.rrd_dir is None:
            raise RerunConfigError(serve, self.rrd_dir)
        self.url: str | None = None
        self._live = None
        self._live_static_sent = False
        self._live_tick_base = 0  # ticks of the live recording before this trial [ticks]
        if serve:
            check_rerun_port(grpc_host, grpc_port)
            # The server lives as long as this recording (rerun 0.41: dropping or
            # disconnecting the recording, or replacing its sinks, shuts its server down);
            # it is also the live stream. GrpcServerSink, not serve_grpc: only the sink
            # takes the address to bind.
            self._live = rr.RecordingStream(app_id, recording_id=f"{app_id}-live")
            server = rr.GrpcServerSink(bind_ip=grpc_bind_ip(grpc_host), port=grpc_port,
                                       server_memory_limit=server_memory_limit or RERUN_SERVER_MEMORY_LIMIT)
            self._live.set_sinks(server, default_blueprint=rerun_blueprint())
            self.url = server.uri
            self._live.send_recording_name(f"{app_id} live (recent trials)")
        self._file = None  # this trial's .rrd recording
        self._active = False  # between begin_trial and end_trial
        self._geom: ArmGeometry | None = None
        self._dt_s = 0.01
        self._t0_unix_s = 0.0
        self._trial_ticks = 0
        self.rrd_path: Path | None = None
        self.rows_sent = 0

    # ---------------------------------------------------------------- recordings
    def _recs(self) -> list:
        """(recording, tick offset) of the trial's destinations."""
        out = []
        if self._live is not None and self._active:
            out.append((self._live, self._live_tick_base))
        if self._file is not None:
            out.append((self._file, 0))
        return out

    def _idx(self, ticks, t_s, base: int) -> list:
        rr = self._rr
        t = np.asarray(t_s, dtype=float)
        return [rr.TimeColumn("tick", sequence=np.asarray(ticks, dtype=np.int64) + base),
                rr.TimeColumn("trial_time", duration=t),
                rr.TimeColumn("time", timestamp=self._t0_unix_s + t)]

    # ---------------------------------------------------------------- trial
    def begin_trial(self, meta: TrialMeta, geometry: ArmGeometry | None) -> None:
        rr = self._rr
        self._geom, self._dt_s = geometry, meta.dt_s
        self._t0_unix_s = time.time()
        self._trial_ticks = 0
        self.rrd_path = None
        if self.rrd_dir is not None:
            self.rrd_dir.mkdir(parents=True, exist_ok=True)
            self.rrd_path = self.rrd_dir / f"{meta.trial_id}.rrd"
            rec = rr.RecordingStream(self.app_id, recording_id=meta.trial_id)
            rec.set_sinks(rr.FileSink(self.rrd_path), default_blueprint=rerun_blueprint())
            rec.send_recording_name(f"trial {meta.trial_id} ({meta.controller})")
            self._static(rec)
            self._file = rec
        if self._live is not None:
            if not self._live_static_sent:
                self._static(self._live)
                self._live_static_sent = True
        self._active = True
        self._trial_start(meta)

    def _static(self, rec) -> None:
        """What never changes: coordinates, arm geometry, series names (sent once per recording)."""
        rr, g = self._rr, self._geom
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if g is not None:
            for body in g.bodies:
                path = f"world/arm/{body}"
                if body in g.static_poses:
                    p, q = g.static_poses[body]
                    rec.log(path, rr.Transform3D(translation=p, quaternion=q), static=True)
                rec.log(path, rr.TransformAxes3D(LINK_AXIS_LENGTH_M), static=True)
                if body in g.capsules:
                    length, q = g.capsules[body]
                    rec.log(f"{path}/geometry", rr.Capsules3D(lengths=[length], radii=[ARM_CAPSULE_RADIUS_M],
                                                               quaternions=[q], colors=[(160, 170, 185)]),
                            static=True)
        rec.log("world/target", rr.TransformAxes3D(EE_AXIS_LENGTH_M), static=True)
        rec.log("world/ee", rr.TransformAxes3D(EE_AXIS_LENGTH_M), static=True)
        names = list(_JOINT_SHORT)
        for path in ("joints/q", "joints/dq", "joints/tau", "commands/q_target", "commands/dq_cmd",
                     "commands/tau_ff", "commands/clamped", "commands/kp", "commands/kd"):
            rec.log(path, rr.SeriesLines(names=names), static=True)
        rec.log("power/terms", rr.SeriesLines(names=list(POWER_TERMS)), static=True)
        rec.log("power/total", rr.SeriesLines(names=["model total", "measured"]), static=True)
        rec.log("energy/cumulative", rr.SeriesLines(names=["energy [J]"]), static=True)
        rec.log("tracking", rr.SeriesLines(names=["position error [m]", "orientation error [rad]"]), static=True)
        rec.log("timing", rr.SeriesLines(names=["lateness [s]", "compute [s]"]), static=True)

    def _trial_start(self, meta: TrialMeta) -> None:
        """The trial's target and its start event, at tick 0 (temporal: dropped with the window)."""
        rr = self._rr
        p_t = np.asarray(meta.target_p_m)
        q_t = np.asarray(meta.target_quat_wxyz)
        pts = constellation_points(p_t, quat_wxyz_to_matrix(q_t))
        for rec, base in self._recs():
            idx = self._idx([0], [0.0], base)
            rec.send_columns("world/target", indexes=idx, columns=rr.Transform3D.columns(
                translation=p_t[None], quaternion=_xyzw(q_t)[None]))
            rec.send_columns("world/constellation/target", indexes=idx, columns=rr.Points3D.columns(
                positions=pts, radii=np.full(len(pts), 0.008), colors=np.tile([40, 200, 80], (len(pts), 1))).partition(
                [len(pts)]))
            rec.send_columns("events", indexes=idx, columns=rr.TextLog.columns(
                text=[f"trial {meta.trial_id} started: {meta.controller}"], level=["INFO"]))

    def log_ticks(self, records: list, link_quats: list | None) -> None:
        """Send a batch of ticks, one ``send_columns`` per entity and destination.

        Args:
            records: TickRecords.
            link_quats: per record, body -> (p [m], quat (x, y, z, w)), or None.
        """
        recs = self._recs()
        if not recs or not records:
            return
        rr = self._rr
        n = len(records)
        ticks = [r.tick for r in records]
        t_s = [float(r.t_s) for r in records]
        self._trial_ticks = max(self._trial_ticks, ticks[-1] + 1)

        def stack(attr: str) -> np.ndarray:
            return np.asarray([np.asarray(getattr(r, attr), dtype=float) for r in records])

        columns: list[tuple[str, object, list | None]] = []  # (path, columns, (ticks, t_s) or None: all)
        for path, attr in (("joints/q", "q_rad"), ("joints/dq", "dq_rad_s"), ("joints/tau", "tau_nm"),
                           ("commands/q_target", "q_target_rad"), ("commands/dq_cmd", "dq_cmd_rad_s"),
                           ("commands/tau_ff", "tau_ff_nm"), ("commands/clamped", "clamped"),
                           ("commands/kp", "kp_nm_per_rad"), ("commands/kd", "kd_nm_s_per_rad")):
            columns.append((path, rr.Scalars.columns(scalars=stack(attr)), None))
        columns.append(("power/terms", rr.Scalars.columns(scalars=np.asarray(
            [[float(r.power_terms_w.get(k, math.nan)) for k in POWER_TERMS] for r in records])), None))
        columns.append(("power/total", rr.Scalars.columns(scalars=np.asarray(
            [[r.power_w, r.measured_power_w] for r in records], dtype=float)), None))
        columns.append(("energy/cumulative", rr.Scalars.columns(scalars=np.asarray(
            [[r.energy_j] for r in records], dtype=float)), None))
        columns.append(("tracking", rr.Scalars.columns(scalars=np.asarray(
            [[r.position_error_m, r.orientation_error_rad] for r in records], dtype=float)), None))
        columns.append(("timing", rr.Scalars.columns(scalars=np.asarray(
            [[r.lateness_s, r.compute_s] for r in records], dtype=float)), None))
        acts = [r for r in records if r.action is not None]
        if acts:
            columns.append(("policy/action", rr.Scalars.columns(scalars=np.asarray([r.action for r in acts], dtype=float)),
                            [[r.tick for r in acts], [float(r.t_s) for r in acts]]))
        p_ee, q_ee = stack("p_ee_m"), stack("quat_ee_wxyz")
        columns.append(("world/ee", rr.Transform3D.columns(translation=p_ee, quaternion=q_ee[:, [1, 2, 3, 0]]), None))
        pts = constellation_points(p_ee, quat_wxyz_to_matrix(q_ee))  # (n, N_c, 3)
        columns.append(("world/constellation/current", rr.Points3D.columns(
            positions=pts.reshape(-1, 3), radii=np.full(pts.shape[0] * pts.shape[1], 0.008)).partition(
            [pts.shape[1]] * n), None))
        g = self._geom
        if g is not None and link_quats is not None and all(lq is not None for lq in link_quats):
            for body in g.moving:
                p = np.asarray([lq[body][0] for lq in link_quats])
                q = np.asarray([lq[body][1] for lq in link_quats])
                columns.append((f"world/arm/{body}", rr.Transform3D.columns(translation=p, quaternion=q), None))
            columns.append(("world/skeleton", rr.LineStrips3D.columns(
                strips=[np.asarray([lq[b][0] for b in g.bodies]) for lq in link_quats]), None))
        for rec, base in recs:
            idx = self._idx(ticks, t_s, base)
            for path, cols, own in columns:
                rec.send_columns(path, indexes=idx if own is None else self._idx(own[0], own[1], base), columns=cols)
        self.rows_sent += n

    def log_event(self, t_s: float, level: str, text: str) -> None:
        rr = self._rr
        tick = int(round(t_s / self._dt_s))
        for rec, base in self._recs():
            rec.send_columns("events", indexes=self._idx([tick], [float(t_s)], base),
                             columns=rr.TextLog.columns(text=[text], level=[_RERUN_LEVEL.get(level, "INFO")]))

    def end_trial(self, flush_timeout_s: float = 5.0) -> None:
        """Close the trial: its ``.rrd`` file is flushed and closed (footer written); the
        live recording goes on (its tick counter moves past this trial)."""
        if self._active:
            self._live_tick_base += self._trial_ticks + 1
        self._active = False
        rec, self._file = self._file, None
        if rec is not None:
            rec.flush(timeout_sec=flush_timeout_s)
            rec.disconnect()

    def close(self) -> None:
        self.end_trial()
        if self._live is not None:
            self._live.disconnect()
            self._live = None


# -------------------------------------------------------------------------- hub
class TelemetryHub:
    """Bounded queue + one background thread writing MCAP archives and feeding rerun.

    Args:
        arm: arm model for the link frames (``/tf``, rerun arm geometry); None: the
            embedded model (:func:`arm.load_arm_model`). Pass the model the loop uses.
        link_frames: write ``/tf`` link frames and the rerun arm (one FK per tick on the
            telemetry thread); False: EE pose only.
        rerun: a :class:`RerunSink`; True: a serving one on ``rerun_grpc_host:rerun_grpc_port``
            (:attr:`rerun_url` is its connect string; when that address is taken, no rerun,
            logged ``rerun_port_taken`` and said in :attr:`rerun_refused`); None/False: no
            rerun (the default).
        rerun_grpc_host: address of the rerun server when ``rerun`` is True (the service's host).
        rerun_grpc_port: port of the rerun server when ``rerun`` is True [TCP port].
        rerun_memory_limit: the live server's buffer when ``rerun`` is True (rerun syntax).
        queue_size: queue capacity [items] (:data:`TELEMETRY_QUEUE_SIZE`).
        flush_period_s: archive flush period [s] (:data:`service.archive.ARCHIVE_FLUSH_PERIOD_S`).
        chunk_size_bytes: archive chunk bound [bytes].
        compression: archive chunk compression (``zstd`` | ``lz4`` | ``none``).
        fsync: fsync the archive at every flush.
        rerun_batch_period_s: rerun batch period [s].
        control_timeout_s: how long begin/end/close wait for queue space [s].
    """

    def __init__(self, arm: "ArmModel | None" = None, *, power: "PowerModel | None" = None, link_frames: bool = True,
                 rerun: RerunSink | bool | None = None, rerun_grpc_port: int = RERUN_GRPC_PORT,
                 rerun_memory_limit: str = RERUN_SERVER_MEMORY_LIMIT, rerun_grpc_host: str = RERUN_GRPC_HOST,
                 queue_size: int = TELEMETRY_QUEUE_SIZE, flush_period_s: float = ARCHIVE_FLUSH_PERIOD_S,
                 chunk_size_bytes: int = ARCHIVE_CHUNK_SIZE_BYTES, compression: str = ARCHIVE_COMPRESSION,
                 fsync: bool = False, rerun_batch_period_s: float = RERUN_BATCH_PERIOD_S,
                 control_timeout_s: float = TELEMETRY_CONTROL_TIMEOUT_S) -> None:
        if queue_size < 1:
            raise ValueError(f"queue_size {queue_size} must be >= 1")
        if link_frames:
            if arm is None:
                from arm import load_arm_model

                arm = load_arm_model()
            self._arm: "ArmModel | None" = arm.copy()  # own pin.Data: used on the thread only
        else:
            self._arm = None
        self._geom = ArmGeometry.from_arm(self._arm) if self._arm is not None else None
        self._power = power  # eq:power of each row's torque and speed (the loop leaves it to telemetry)
        self._energy_j = 0.0  # the open trial's energy integrated from its rows [J]
        self.rerun_refused: dict | None = None  # why a requested rerun server is not there
        if rerun is True:
            try:
                rerun = RerunSink(serve=True, grpc_host=rerun_grpc_host, grpc_port=rerun_grpc_port,
                                  server_memory_limit=rerun_memory_limit)
            except RerunPortTaken as exc:
                rerun = None
                self.rerun_refused = refuse_rerun(exc)
        self._rerun: RerunSink | None = rerun or None
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._archive_kw = dict(chunk_size_bytes=chunk_size_bytes, flush_period_s=flush_period_s,
                                compression=compression, fsync=fsync)
        self._rerun_period_s = rerun_batch_period_s
        self._control_timeout_s = control_timeout_s
        self._drop_lock = threading.Lock()
        self._closed = False
        # counters (each written by one thread only, except dropped under _drop_lock)
        self._queued = 0
        self._dropped = 0
        self._orphans = 0
        self._written_done = 0
        self._started = 0
        self._finished = 0
        self._errors_total = 0
        self.errors: collections.deque = collections.deque(maxlen=TELEMETRY_ERRORS_KEPT)
        # thread state
        self._archive: TrialArchive | None = None
        self._meta: TrialMeta | None = None
        self._rerun_open = False
        self._rr_buf: list = []
        self._rr_poses: list = []
        self._rr_last = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="telemetry", daemon=True)
        self._thread.start()

    # ----------------------------------------------------------- producers
    def sink(self, record: "TickRecord | np.record") -> bool:
        """Queue one tick without blocking; a full queue drops it (counted). Returns True if
        queued. ``record``: a :data:`policy_runtime.tick_record.TICK_DTYPE` row (copied
        here: the control loop reuses it) or a :class:`TickRecord`."""
        if not self._closed:
            try:
                self._q.put_nowait(record if isinstance(record, TickRecord) else record.copy())
                self._queued += 1
                return True
            except queue.Full:
                pass
        with self._drop_lock:
            self._dropped += 1
        return False

    def _put_control(self, item: Any, operation: str) -> None:
        if self._closed:
            raise TelemetryClosedError(operation)
        try:
            self._q.put(item, timeout=self._control_timeout_s)
        except queue.Full as exc:
            raise TelemetryBackpressureError(operation, self._q.maxsize, self._control_timeout_s) from exc

    def begin_trial(self, meta: TrialMeta | Mapping[str, Any]) -> None:
        """Queue the start of a trial: the thread opens ``meta.archive_path`` (and a rerun recording).

        ``meta`` may be a dict (see :meth:`TrialMeta.from_mapping`); it is validated here,
        in the caller's thread (raises :class:`service.archive.TrialMetaError`).
        """
        if not isinstance(meta, TrialMeta):
            meta = TrialMeta.from_mapping(meta)
        self._put_control(_Begin(meta), "begin_trial")

    def end_trial(self, result: Mapping[str, Any]) -> None:
        """Queue the end of the trial: safety events and ``/result`` are written and the file closed."""
        self._put_control(_End(dict(result)), "end_trial")

    def event(self, message: str, level: str = "warning", t_s: float | None = None) -> bool:
        """Queue a text event (``/events``, rerun TextLog) without blocking; True if queued.

        Args:
            message: the text.
            level: debug | info | warning | error | fatal.
            t_s: trial time [s]; None: the time of the last tick written.
        """
        if self._closed:
            return False
        try:
            self._q.put_nowait(_Event(t_s, level, message))
            return True
        except queue.Full:
            with self._drop_lock:
                self._dropped += 1
            return False

    def health(self, t_s: float, sample: dict) -> bool:
        """Queue a health sample (``/health``: temperatures, motor errors, robot type, waist,
        IMU, battery; see ``TrialArchive.write_health``) without blocking; True if queued."""
        if self._closed:
            return False
        try:
            self._q.put_nowait(_Health(t_s, sample))
            return True
        except queue.Full:
            with self._drop_lock:
                self._dropped += 1
            return False

    def barrier(self) -> threading.Event:
        """Queue a barrier without waiting: the event is set once everything queued before
        it is processed (e.g. the trial's archive closed). For a thread that must not block."""
        done = threading.Event()
        self._put_control(_Barrier(done), "barrier")
        return done

    def wait_idle(self, timeout_s: float = 5.0) -> bool:
        """Block until everything queued so far is processed; False on timeout."""
        return self.barrier().wait(timeout_s)

    def close(self, timeout_s: float = 10.0) -> TelemetryStats:
        """Process everything queued, close an open trial (without result), stop the thread."""
        if not self._closed:
            self._put_control(_CLOSE, "close")
            self._closed = True
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise TelemetryCloseTimeout(timeout_s, self._q.qsize())
        return self.stats

    def __enter__(self) -> "TelemetryHub":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------ counters
    @property
    def dropped_records(self) -> int:
        return self._dropped

    dropped = dropped_records  # the trial manager's NullTelemetry name

    @property
    def written_messages(self) -> int:
        a = self._archive
        return self._written_done + (a.messages_written if a is not None else 0)

    @property
    def rerun_url(self) -> str | None:
        """The rerun gRPC connect string, when a serving :class:`RerunSink` is attached."""
        return self._rerun.url if self._rerun is not None else None

    @property
    def stats(self) -> TelemetryStats:
        return TelemetryStats(self._queued, self._dropped, self._orphans, self.written_messages, self._started,
                              self._finished, self._rerun.rows_sent if self._rerun is not None else 0,
                              self._errors_total, self._q.qsize())

    # -------------------------------------------------------------- thread
    def _error(self, err: TelemetryError) -> None:
        self._errors_total += 1
        self.errors.append(err)

    def _run(self) -> None:
        q = self._q
        while True:
            try:
                items = [q.get(timeout=TELEMETRY_IDLE_S)]
            except queue.Empty:
                self._flush_all(rerun_now=True)
                continue
            try:
                while len(items) < TELEMETRY_BATCH_MAX:
                    items.append(q.get_nowait())
            except queue.Empty:
                pass
            for item in items:
                if item is _CLOSE:
                    self._shutdown()
                    return
                self._handle(item)
            self._flush_all(rerun_now=False)

    def _handle(self, item: Any) -> None:
        if isinstance(item, _Begin):
            self._begin(item.meta)
        elif isinstance(item, _End):
            self._end(item.result)
        elif isinstance(item, _Event):
            self._event(item)
        elif isinstance(item, _Health):
            if self._archive is not None:
                try:
                    self._archive.write_health(item.t_s, item.sample)
                except (OSError, ArchiveError, ValueError, TypeError) as exc:
                    self._archive_failed("write_health", exc)
        elif isinstance(item, _Barrier):
            self._flush_all(rerun_now=True)
            item.done.set()
        else:
            self._tick(item if isinstance(item, TickRecord) else self._from_row(item))

    def _from_row(self, row) -> TickRecord:
        """A loop row as a record; with a power model, its eq:power terms [W] and the trial's
        energy through it [J] (integrated here, at the trial's dt)."""
        rec = TickRecord.from_row(row)
        if self._power is None:
            return rec
        t = self._power.terms(rec.tau_nm[None], rec.dq_rad_s[None])
        p_w = float(t.total_w[0])
        dt = self._meta.dt_s if self._meta is not None else 0.0
        self._energy_j += p_w * dt
        return dataclasses.replace(rec, power_terms_w={n: float(v[0]) for n, v in t.by_term_w().items()},
                                   power_w=p_w, energy_j=self._energy_j)

    def _link_quats(self, q_rad: np.ndarray) -> dict | None:
        """body -> (p [m], quat (x, y, z, w)) in the pelvis frame (``ArmModel.link_poses_xyzw``)."""
        if self._arm is None:
            return None
        return self._arm.link_poses_xyzw(q_rad)

    def _begin(self, meta: TrialMeta) -> None:
        if self._meta is not None:
            self._error(TrialSequenceError(f"begin_trial {meta.trial_id}", self._meta.trial_id))
            self._close_trial(None, "superseded by trial " + meta.trial_id)
        self._meta = meta
        self._archive = None
        self._energy_j = 0.0
        self._started += 1
        if meta.archive_path is not None:
            try:
                self._archive = TrialArchive(meta, **self._archive_kw)
            except (OSError, ArchiveError, ValueError, TypeError) as exc:
                self._error(TelemetryWriteError("archive", meta.trial_id, "open", exc))
        if self._rerun is not None:
            try:
                self._rerun.begin_trial(meta, self._geom)
                self._rerun_open = True
            except Exception as exc:  # rerun raises bare Rust exceptions; rerun is optional
                self._rerun_open = False
                self._error(TelemetryWriteError("rerun", meta.trial_id, "begin_trial", exc))
        self._rr_last = time.monotonic()

    def _tick(self, rec: "TickRecord") -> None:
        if self._archive is None and not self._rerun_open:
            self._orphans += 1
            return
        poses = self._link_quats(rec.q_rad)
        if self._archive is not None:
            try:
                self._archive.write_tick(rec, poses)
            except (OSError, ArchiveError, ValueError, TypeError) as exc:
                self._archive_failed("write_tick", exc)
        if self._rerun_open:
            self._rr_buf.append(rec)
            self._rr_poses.append(poses)

    def _event(self, ev: _Event) -> None:
        t = ev.t_s if ev.t_s is not None else (self._archive.last_t_s if self._archive is not None else 0.0)
        if self._archive is not None:
            try:
                self._archive.write_event(t, ev.level, ev.message)
            except (OSError, ArchiveError, ValueError, TypeError) as exc:
                self._archive_failed("write_event", exc)
        if self._rerun_open:
            self._send_rerun()
            self._rerun_call("log_event", t, ev.level, ev.message)

    def _end(self, result: dict) -> None:
        if self._meta is None:
            self._error(TrialSequenceError("end_trial", None))
            return
        dt = self._meta.dt_s
        for e in result.get("safety_events", None) or []:
            e = dict(e)
            t = float(e.get("tick", 0)) * dt
            level = "warning" if e.get("reason") in ("cancelled", "stopped") else "error"
            self._event(_Event(t, level, f"{e.get('reason', 'event')}: {dumps_json(e)}"))
        measured = result.get("measured_energy") or {}
        if self._archive is not None and measured.get("samples_t_v_a_soc"):
            try:
                self._archive.write_battery(measured["samples_t_v_a_soc"])
            except (OSError, ArchiveError, ValueError, TypeError) as exc:
                self._archive_failed("write_battery", exc)
        self._close_trial(result, None)

    def _close_trial(self, result: dict | None, note: str | None) -> None:
        meta, a = self._meta, self._archive
        status = (f"trial {meta.trial_id} ended: {result.get('status')} ({result.get('reason')})"
                  if result is not None else f"trial {meta.trial_id} closed without result: {note}")
        if a is not None:
            self._archive = None
            try:
                a.write_event(a.last_t_s, "info" if result is not None else "warning", status, name="g1reach.trial")
                a.close(result)
            except (OSError, ArchiveError, ValueError, TypeError) as exc:
                self._error(TelemetryWriteError("archive", meta.trial_id, "close", exc))
                a.abandon()
            self._written_done += a.messages_written
        if result is not None:
            self._finished += 1
        if self._rerun_open:
            self._send_rerun()
            self._rerun_call("log_event", a.last_t_s if a is not None else 0.0,
                             "info" if result is not None else "warning", status)
            self._rerun_call("end_trial")
        self._archive, self._meta, self._rerun_open = None, None, False
        self._rr_buf, self._rr_poses = [], []

    def _archive_failed(self, operation: str, exc: BaseException) -> None:
        a, self._archive = self._archive, None
        self._error(TelemetryWriteError("archive", self._meta.trial_id if self._meta else None, operation, exc))
        if a is not None:
            self._written_done += a.messages_written
            a.abandon()

    def _rerun_call(self, name: str, *args: Any) -> None:
        try:
            getattr(self._rerun, name)(*args)
        except Exception as exc:  # rerun raises bare Rust exceptions; rerun is optional
            self._rerun_open = False
            self._rr_buf, self._rr_poses = [], []
            self._error(TelemetryWriteError("rerun", self._meta.trial_id if self._meta else None, name, exc))

    def _send_rerun(self) -> None:
        if self._rr_buf and self._rerun_open:
            buf, poses = self._rr_buf, self._rr_poses
            self._rr_buf, self._rr_poses = [], []
            self._rerun_call("log_ticks", buf, poses)
        self._rr_last = time.monotonic()

    def _flush_all(self, rerun_now: bool) -> None:
        if self._archive is not None:
            try:
                self._archive.maybe_flush()
            except (OSError, ArchiveError, ValueError) as exc:
                self._archive_failed("flush", exc)
        if self._rr_buf and (rerun_now or time.monotonic() - self._rr_last >= self._rerun_period_s):
            self._send_rerun()

    def _shutdown(self) -> None:
        if self._meta is not None:
            self._close_trial(None, "telemetry closed before end_trial")
        if self._rerun is not None:
            try:
                self._rerun.close()
            except Exception as exc:  # rerun raises bare Rust exceptions
                self._error(TelemetryWriteError("rerun", None, "close", exc))
