"""The rerun side of telemetry: the live viewer's sink (``send_columns`` batches), the
arm's primitive geometry and the blueprint; the rerun server's address checks."""

from __future__ import annotations

import logging
import math
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from arm.kinematics import constellation_points, matrix_to_quat_wxyz, quat_wxyz_to_matrix
from arm.model import JOINT_NAMES
from telemetry.archive import TrialMeta
from telemetry.archive_schemas import POWER_TERMS
from telemetry.errors import RerunConfigError, RerunPortTaken

if TYPE_CHECKING:
    from arm import ArmModel

log = logging.getLogger("g1reach.telemetry")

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


def refuse_rerun(exc: RerunPortTaken) -> dict:
    """Log a taken rerun port (``rerun_port_taken``, a warning: the service runs on without
    a live viewer) and return what :attr:`TelemetryHub.rerun_refused` says."""
    why = {"host": exc.host, "port": exc.port, "reason": exc.reason}
    logging.getLogger("g1reach.telemetry").warning(
        "rerun_port_taken", extra={**why, "action": "rerun disabled: no live viewer; free the port or set rerun_grpc_port"})
    return why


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


