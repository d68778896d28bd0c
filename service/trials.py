"""Trial lifecycle: admission, a bounded queue, one trial at a time on the control thread.

The arm belongs to one thread, the controller manager's
(:class:`policy_runtime.manager.ControllerManager`): it ticks at 100 Hz in every state
(released, engaging, holding, reaching, settling, stopping, faulted, releasing) and is
never blocked by HTTP handling, telemetry or disk. HTTP handlers only enqueue, set flags
and read cached state; telemetry is a non-blocking hand-off; SQLite writes, archive-close
waits and events run on the recorder thread (:class:`service.recording.Recorder`).
"""

from __future__ import annotations

import dataclasses
import functools
import gc
import multiprocessing
import logging
import math
import os
import queue
import shutil
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np

from arm import load_arm_model
from arm.collision import CollisionModel, CollisionModelError, primitive_from_dict
from arm.ik import IKOptions
from arm.kinematics import matrix_to_quat_wxyz
from hw_interface import Backend, BackendError, BatteryBackend, BlendBackend, SimulatedPlant, StreamingBackend
from power.metrics import energy_metrics
from policy_runtime.controllers import MinJerkController, OptimalController, PolicyController, ReachTarget
from policy_runtime.trajectory import PiecewiseQuadratic
from policy_runtime.energy import build_power_model
from policy_runtime.loop import ControlLoop, LoopConfig, RealTimeClock, SimulatedClock
from policy_runtime.manager import BRAKE_TIMEOUT_S, RAMP_S, ControllerManager, Reach, Transition
from policy_runtime.settle import IntegralConfig, SettleConfig
from policy_runtime.selfcheck import SelfCheckError
from policy_runtime.trial import ENERGY_ACCOUNT_TICKS, TrialRun
from safety.admission import AdmissionError, AdmissionLimits
from safety.envelope import WorkspaceBox
from safety.pipeline import FaultLatch, LatchedFault, SafetyPipeline, default_health_guard
from service.admission_worker import admission_init, admission_job
from service import health as health_view
from service.cooling import CoolDown
from service.errors import (  # noqa: F401 - re-exported for the API
    Conflict, Forbidden, Gone, InsufficientStorage, NotFound, QueueFull, ServiceError, Unavailable)
from service.recording import LatenessHistogram, NullTelemetry, Recorder, TrialEvents
from service.retention import RetentionPolicy, prune_archives
from service.requests import ReachRequest, Job, build_backend  # noqa: F401 - ReachRequest re-exported for the API
from service.scene import Scene, SceneError, parse_obstacles
from service.settings import ServiceSettings, health_limits, thermal_params
from service.store import TERMINAL, TrialRecord, TrialStore

log = logging.getLogger("g1reach.trials")

VERSION = "0.1.0"
#: GIL switch interval of the service process [s] (CPython default 5 ms): a thread holding
#: the GIL (HTTP, telemetry) delays the control thread by up to this much; 0.5 ms bounds it
#: at 5 % of the 10 ms control period.
GIL_SWITCH_INTERVAL_S = 0.0005
#: Longest admission before 503 [s] (30-restart IK, collision checks and the planned path's
#: rollout: median 0.27 s, p90 0.61 s in the 1000-target collision campaign).
ADMISSION_TIMEOUT_S = 30.0
#: Admission p90 [s] (the 1000-target collision campaign, as above): a refused client's
#: ``Retry-After`` for each admission ahead of it.
ADMISSION_P90_S = 0.61
#: Admissions in progress at once beyond the queue's own slots (``queue_size`` waiting + 1
#: running, whose admissions are counted against the queue) [-]: dry runs and preempting
#: reaches (chosen: with the default queue of 4, 8 admissions at most; the one worker
#: process runs them one after another, so the last waits ~8 x 0.61 s = 4.9 s at the
#: campaign's p90, well inside ``ADMISSION_TIMEOUT_S``). Beyond: 429 ``admission_busy`` at once.
ADMISSIONS_EXTRA_IN_FLIGHT = 3
#: Start-up of the admission worker process (imports Pinocchio) [s].
ADMISSION_START_TIMEOUT_S = 120.0
#: Progress events for SSE every this many ticks [ticks] (10 Hz at the 100 Hz loop): the
#: ticks on which the run integrates its energy (``policy_runtime.trial``).
PROGRESS_EVERY_TICKS = ENERGY_ACCOUNT_TICKS
#: Longest wait for the telemetry thread to close a trial's MCAP file after the trial [s].
ARCHIVE_CLOSE_TIMEOUT_S = 5.0
#: Longest sleep of a ``?wait=true`` waiter between two reads of the store [s] (it wakes at
#: once on the trial's end event; 40 waiters polling SQLite at 100 Hz starved the event loop).
WAIT_POLL_S = 0.25
#: Longest wait at shutdown for the control thread [s]: its worst case after the stop
#: (a running reach brakes, ``BRAKE_TIMEOUT_S``, then the blend ramps out, ``RAMP_S``)
#: plus 1 s for the end-of-trial tick and scheduling.
SHUTDOWN_JOIN_S = BRAKE_TIMEOUT_S + RAMP_S + 1.0
#: How long :meth:`TrialManager.start` waits for the first sample of a backend that
#: streams its state (the robot link's ``wait_for_state``) [s] (chosen: a Zenoh peer on
#: the LAN or loopback connects well within a second; the admission worker's start-up
#: usually gives it several more).
FIRST_STATE_TIMEOUT_S = 5.0
#: Longest wait of ``POST /reset`` for the controller to leave faulted [s] (its next tick:
#: 10 ms; 20 periods leave room for this VM's pauses).
RESET_SETTLE_S = 0.2
#: Most records left ``running`` by a process that died that start-up links archives for
#: [-] (one process runs one trial at a time: more than one means several deaths).
INTERRUPTED_SCAN_MAX_ROWS = 1000
#: A state older than this is not fresh for ``/ready`` [s] (10 control periods).
READY_STATE_MAX_AGE_S = 0.1


def _mcap_summary_readable(path: Path) -> bool:
    """The MCAP file ends in a footer and a summary that mcap's seeking reader reads (a file
    whose writer was killed has neither)."""
    import struct

    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except (McapError, struct.error, ValueError, EOFError, OSError):
        return False


class TrialManager:
    """Owns the backend, the loop, the worker thread, the store and telemetry."""

    def __init__(self, settings: ServiceSettings, backend: Backend | None = None, telemetry=None) -> None:
        self.settings = settings
        self.arm = load_arm_model(settings.model_path)
        self.power = build_power_model(self.arm, settings.power_params_path)
        self.latch = FaultLatch()
        self.hand = primitive_from_dict(settings.hand_volume) if settings.hand_volume is not None else None
        self.collision = CollisionModel(self.arm, hand=self.hand)
        self.thermal_params = thermal_params(settings, self.power.params.b)
        self.safety = SafetyPipeline.for_arm(self.arm, collision=self.collision.copy(),
                                             collision_margin_m=settings.guard_margin_m,
                                             collision_lookahead_s=settings.guard_lookahead_s,
                                             health=default_health_guard(tuple(self.arm.joint_names),
                                                                         health_limits(settings), self.thermal_params))
        self.health = self.safety.health
        self.scene = Scene(on_change=self._scene_changed)
        self.backend = backend if backend is not None else build_backend(settings)
        if settings.sim_power_sensor and isinstance(self.backend, SimulatedPlant):
            from sim_backend.power_sensor import SimulatedPowerSensor

            self.backend.power_sensor = SimulatedPowerSensor(self.power)
        clock = RealTimeClock() if settings.realtime else SimulatedClock()
        self.base_config = LoopConfig(
            kp_nm_per_rad=settings.kp_nm_per_rad, kd_nm_s_per_rad=settings.kd_nm_s_per_rad,
            gravity_feedforward=settings.gravity_feedforward,
            integral=IntegralConfig(gain_nm_per_rad_s=settings.integral_gain_nm_per_rad_s))
        self.loop = ControlLoop(self.backend, self.arm, self.safety, self.latch, self.power, self.base_config,
                                clock, sink=self._sink)
        self.limits = AdmissionLimits(
            WorkspaceBox(tuple(settings.envelope_lower_m), tuple(settings.envelope_upper_m), settings.envelope_min_x_m),
            settings.ik_position_limit_m, settings.ik_orientation_limit_rad, settings.quaternion_norm_tolerance,
            IKOptions(restarts=settings.ik_restarts), settings.collision_margin_m, settings.guard_margin_m,
            settings.guard_lookahead_s)
        self.actor = None
        self.actor_error: str | None = None
        try:
            from policy_runtime.actor import load_actor

            self.actor = load_actor(settings.policy_path, self.arm)
        except (FileNotFoundError, ValueError) as exc:  # PolicyCardError, SelfCheckError: ValueErrors
            self.actor_error = str(exc)
            if isinstance(exc, SelfCheckError):  # a wrong copy or broken numerics: never serve without the check
                raise
        # the control tick's and the admission worker's actor: numpy float64, no torch (picklable)
        self.numpy_actor = self.actor
        settings.runs_dir.mkdir(parents=True, exist_ok=True)
        (settings.runs_dir / "archives").mkdir(exist_ok=True)
        self.store = TrialStore(settings.runs_dir / "trials.sqlite")
        if telemetry is not None:
            self.telemetry = telemetry
        elif settings.telemetry:
            if settings.telemetry_process:  # encoding, FK, MCAP, rerun off this process
                from telemetry.process import TelemetryProcess as Telemetry
            else:
                from telemetry.hub import TelemetryHub as Telemetry
            self.telemetry = Telemetry(arm=self.arm, power=self.power, rerun=settings.rerun,
                                       rerun_grpc_host=settings.host, rerun_grpc_port=settings.rerun_grpc_port,
                                       rerun_memory_limit=f"{settings.rerun_memory_limit_mb:g}MiB")
        else:
            self.telemetry = NullTelemetry()
        self.events = TrialEvents()
        self.records = Recorder()
        self.queue: queue.Queue[Job] = queue.Queue()  # bounded by submit(): queue_size waiting + 1 running
        self._jobs: dict[str, Job] = {}
        self._jobs_lock = threading.Lock()
        self._submit_lock = threading.RLock()
        self._admissions_in_flight = 0  # submit() calls between their reservation and their answer [-]
        self._admitting = 0  # of those, reaches that will take a queue slot when admitted [-]
        self.running: Job | None = None
        self._stop = threading.Event()
        self._closed = False
        self._worker: threading.Thread | None = None
        self._counters = {"trials_started": 0, "ticks": 0, "admission_rejections": 0}
        self.rejections_by_error: dict[str, int] = {}
        self.trips_by_reason: dict[str, int] = {}
        self.lateness_histogram = LatenessHistogram()
        self.last_lateness_p99_s = 0.0
        self.last_compute_p99_s = 0.0
        self.interrupted_at_start = 0
        self._trial_tick = -1
        self.worker_error: str | None = None
        # engagement: a simulator is engaged at once; the robot (a blend backend) ramps in on
        # POST /engage, or at start-up with auto_engage (default: off on a blend backend)
        blend = isinstance(self.backend, BlendBackend) and bool(self.backend.has_blend)
        auto = settings.auto_engage if settings.auto_engage is not None else not blend
        self.controller = ControllerManager(self.loop, self._next_reach, on_reach_start=self._on_reach_start,
                                            on_reach_end=self._on_reach_end, on_transition=self._on_transition,
                                            engage=bool(auto), pause_gc=True)
        self._admission = self._new_admission_pool()
        self.cooling = CoolDown(self, settings.cool_down_q_rad) if settings.cool_down else None

    @property
    def counters(self) -> dict:
        """Counters since start-up (a copy): trials, trial ticks, rejections, and the
        controller manager's ticks per state (``idle_ticks``: holding; ``fault_hold_ticks``:
        faulted)."""
        by_state = self.controller.ticks_by_state
        return {**self._counters, "idle_ticks": by_state["holding"], "fault_hold_ticks": by_state["faulted"],
                "control_ticks": self.controller.ticks, "control_overruns": self.controller.overruns,
                "transitions": self.controller.transitions}

    @property
    def engage_wanted(self) -> bool:
        return self.controller.engage_wanted

    def _new_admission_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=1, mp_context=multiprocessing.get_context("spawn"), initializer=admission_init,
            initargs=(self.settings.model_path, self.settings.power_params_path, self.limits, self.base_config.dt_s,
                      os.getpid(), self.numpy_actor, self.settings.hand_volume, self.thermal_params,
                      self._optimal_options()))

    def _optimal_options(self):
        """The optimal controller's planning options (built in the worker at its first use):
        it minimises the battery energy when a standby power is configured, else the
        absolute arm energy (``power.metrics``)."""
        s = self.settings
        metric = {"metric": "battery", "standby_w": s.standby_power_w} if s.standby_power_w > 0 else {}
        return {**metric, "intervals": s.optimal_intervals, "max_wall_time_s": s.optimal_budget_s,
                "compile_dir": None if s.oracle_compile_dir is None else str(s.oracle_compile_dir)}

    # ------------------------------------------------------------- lifecycle
    def start(self, control_thread: bool = True) -> None:
        """Start the admission worker, restore faults, read the first state and start the
        control thread. ``control_thread=False``: no control thread; the caller ticks
        ``self.controller`` itself (``tests/test_interleaving.py``: a seeded scheduler)."""
        import sys

        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        self._admission.submit(int).result(timeout=ADMISSION_START_TIMEOUT_S)  # start the worker (imports) now
        died_running = [r.id for r in self.store.list(INTERRUPTED_SCAN_MAX_ROWS, 0, "running")]
        interrupted = self.store.mark_interrupted_by_status()
        self.interrupted_at_start = sum(interrupted.values())
        for tid in died_running:
            self._link_interrupted_archive(tid)
        restored = self.store.active_fault()
        if restored is not None:  # a fault survives restarts until an operator resets it
            self.latch.latch(restored["reason"], {**(restored["details"] or {}), "restored": True,
                                                  "latched_unix_s": restored["latched_unix_s"]})
            log.error("fault_restored", extra={"reason": restored["reason"], "details": restored["details"]})
        self.latch.add_listener(self._on_fault)
        if interrupted["running"] and not self.latch.active:
            # the last process died with the arm under its command: nothing moves until an operator looks
            self.latch.latch("died_mid_trial", {"interrupted_running_trials": interrupted["running"]})
        try:
            self.controller.latest = self.backend.wait_for_state(FIRST_STATE_TIMEOUT_S) \
                if isinstance(self.backend, StreamingBackend) else self.backend.read_state()  # the robot link
            self.controller.latest_wall_s = time.monotonic()
        except BackendError as exc:
            self.latch.latch("backend_error", {"message": str(exc)})
        if not control_thread:
            self.cooling = None  # its reaches wait for an idle arm that only the control thread reports
            return
        gc.collect()
        gc.freeze()  # start-up objects (models, modules, torch) out of every later collection
        self._worker = threading.Thread(target=self._work, name="g1reach-control", daemon=True)
        self._worker.start()
        if self.cooling is not None:
            self.cooling.start()

    def _link_interrupted_archive(self, trial_id: str) -> None:
        """Start-up: a trial the last process died running (now ``interrupted``,
        ``process_restarted``) gets its archive, ``runs/archives/<id>.mcap``, when the file
        is there: read with mcap's stream reader and rewritten when it was cut
        (:func:`telemetry.recovery.recover_archive`: every intact chunk, a valid summary),
        linked as the record's ``archive_path`` with ``archive_recovered`` in its result."""
        from telemetry.archive import ArchiveRecoveryError
        from telemetry.recovery import recover_archive

        path = self.settings.runs_dir / "archives" / f"{trial_id}.mcap"
        if not path.is_file():
            return
        if _mcap_summary_readable(path):  # whole (the telemetry process may have finished it)
            recovered = {"intact": True, "source_bytes": path.stat().st_size}
        else:
            rewritten = path.with_name(path.name + ".recovering")  # not *.mcap: retention never sees it
            try:
                r = recover_archive(path, rewritten)
            except (ArchiveRecoveryError, OSError) as exc:
                rewritten.unlink(missing_ok=True)
                log.warning("archive_unrecoverable", extra={"trial_id": trial_id, "path": str(path),
                                                            "error": str(exc)})
                return
            os.replace(rewritten, path)
            recovered = {"intact": False, "data_complete": r.complete, "messages": r.messages,
                         "stop_reason": r.stop_reason, "source_bytes": r.source_bytes,
                         "read_bytes": r.consumed_bytes, "last_t_s": r.last_t_s}
        rec = self.store.get(trial_id)
        self.store.update(trial_id, archive_path=str(path),
                          result={**((rec.result if rec else None) or {}), "archive_complete": True,
                                  "archive_path": str(path), "archive_recovered": recovered})
        log.warning("archive_linked_after_restart", extra={"trial_id": trial_id, **recovered})

    def _work(self) -> None:
        """The control thread: the controller manager's ticks until :meth:`close`."""
        def on_error(exc: BaseException) -> None:
            self.worker_error = repr(exc)
            log.error("control_internal_error", extra={"error": repr(exc), "state": self.controller.state.value})

        try:
            self._raise_priority()
            self.controller.run(self._stop, on_error=on_error)
        finally:
            log.info("control_thread_ended", extra={"state": self.controller.state.value,
                                                    "weight": self.controller.weight})

    def _raise_priority(self) -> None:
        """Pin the control thread to ``control_cpus`` and ask for SCHED_FIFO
        (``realtime_priority``) for it; refused (no ``LimitRTPRIO``/CAP_SYS_NICE, a CPU
        outside the unit's ``CPUAffinity``) is logged and the thread goes on as it was."""
        cpus = self.settings.control_cpus
        if cpus and hasattr(os, "sched_setaffinity"):
            try:
                os.sched_setaffinity(0, set(cpus))  # 0: the calling thread (Linux)
                log.info("control_cpus", extra={"cpus": sorted(cpus)})
            except OSError as exc:
                log.warning("control_cpus_refused", extra={"cpus": sorted(cpus), "error": repr(exc)})
        prio = getattr(self.settings, "realtime_priority", None)
        if not prio or not hasattr(os, "sched_setscheduler"):
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(prio)))
            log.info("realtime_priority", extra={"policy": "SCHED_FIFO", "priority": int(prio)})
        except (PermissionError, OSError) as exc:
            log.warning("realtime_priority_refused", extra={"priority": int(prio), "error": repr(exc)})

    def close(self) -> None:
        """Stop the control thread (a running trial is cancelled and held, a blend
        backend's arm is ramped out while the robot talks), finish telemetry and archives,
        stop the admission worker process, close the store and the backend. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self.cooling is not None:
            self.cooling.close()
        self._stop.set()
        self.controller.wake()
        if self._worker is not None:
            self._worker.join(timeout=SHUTDOWN_JOIN_S)
            if self._worker.is_alive():
                log.error("control_thread_join_timeout", extra={"waited_s": SHUTDOWN_JOIN_S,
                                                                "state": self.controller.state.value})
        self.records.close(timeout_s=ARCHIVE_CLOSE_TIMEOUT_S + 5.0)  # the last trial's records
        self.telemetry.close()
        self.scene.close()
        self._admission.shutdown(wait=True, cancel_futures=True)
        self.store.close()
        if self._worker is None or not self._worker.is_alive():  # never close under a commanding thread
            self.backend.close()

    # ------------------------------------------------------------- requests
    def submit(self, req: ReachRequest, idempotency_key: str | None = None) -> tuple[dict, bool]:
        """Admit and enqueue; returns (response body, created). Raises ServiceError/AdmissionError."""
        if idempotency_key is not None and not (
                0 < len(idempotency_key) <= 128 and idempotency_key.isascii() and idempotency_key.isprintable()):
            raise ServiceError("malformed", "Idempotency-Key must be 1-128 printable ASCII characters")
        prev = self._idempotent(req, idempotency_key)
        if prev is not None:
            return self._body(prev), False
        controller = req.controller or self.settings.default_controller
        if controller == "policy" and self.actor is None:
            raise Unavailable("policy_unavailable", "no policy loaded", detail=self.actor_error)
        request_doc = {**dataclasses.asdict(req), "controller": controller, "fingerprint": req.fingerprint()}
        # the fault generation at the request: a fault that latches at any moment from here to
        # the reach's first tick (even one reset meanwhile) changes it, and the reach never runs
        generation, fault = self.latch.snapshot()
        if not req.dry_run and fault is not None:
            raise Conflict("fault_latched", "a fault is latched; POST /reset first", fault=fault.reason)
        if not req.dry_run and not self.engage_wanted:
            raise Conflict("not_engaged", "the arm is released; POST /engage first")
        if not req.dry_run:
            self._refuse(self._health_refusal_for(req))  # before any admission or motion
            free_mb = shutil.disk_usage(self.settings.runs_dir).free / 1e6
            if free_mb < self.settings.disk_min_free_mb:
                raise InsufficientStorage("disk_full", "too little free disk for the trial's records",
                                          free_mb=free_mb, limit_mb=self.settings.disk_min_free_mb)
        try:
            extra = parse_obstacles(req.obstacles)
            obstacles = [p.to_dict() for p in self.scene.primitives(extra)]
        except (CollisionModelError, SceneError) as exc:
            raise ServiceError("malformed", f"obstacles: {exc}") from exc
        self._refuse_obstacles_near_the_arm(extra)  # they join the scene once admitted: as PUT /scene
        try:
            config = self._reach_config(req)
        except ValueError as exc:  # e.g. a timeout shorter than one tick
            raise ServiceError("malformed", "the reach's timeouts or tolerances give no valid loop configuration "
                               f"(each timeout at least one tick, {self.base_config.dt_s} s): {exc}") from exc
        queued_slot = not req.dry_run and not req.preempt
        self._reserve_admission(queued_slot)  # 429 at once: before any IK or path check
        try:
            return self._admit_and_enqueue(req, idempotency_key, controller, request_doc, extra, obstacles, config,
                                           generation)
        finally:
            with self._submit_lock:
                self._admissions_in_flight -= 1
                if queued_slot:
                    self._admitting -= 1

    def _reserve_admission(self, queued_slot: bool) -> None:
        """Backpressure before work: refuse at once (429) a reach that could not be queued
        (the queue's slots, the admissions in flight included, are taken), and any admission
        beyond the queue's slots plus :data:`ADMISSIONS_EXTRA_IN_FLIGHT`; else count this
        one in flight."""
        with self._submit_lock:
            limit = self.settings.queue_size + 1 + ADMISSIONS_EXTRA_IN_FLIGHT
            if self._admissions_in_flight >= limit:
                raise QueueFull("admission_busy", "too many admissions are in progress; retry later",
                                in_flight=self._admissions_in_flight, limit=limit,
                                retry_after_s=max(1, math.ceil(self._admissions_in_flight * ADMISSION_P90_S)))
            if queued_slot:
                waiting, capacity = self._queue_occupancy()
                if waiting + self._admitting >= capacity:
                    raise QueueFull("queue_full", "a trial is running and the queue is full; retry later",
                                    queue_size=self.settings.queue_size, retry_after_s=self._retry_after_s())
                self._admitting += 1
            self._admissions_in_flight += 1

    def _queue_occupancy(self) -> tuple[int, int]:
        """(admitted jobs waiting, how many may wait): ``queue_size`` behind a running
        trial, one more when none runs (it starts at the next tick)."""
        with self._jobs_lock:
            running = self.running
            waiting = sum(1 for j in self._jobs.values() if j is not running and not j.cancel.is_set())
        return waiting, self.settings.queue_size + (0 if running is not None else 1)

    def _admit_and_enqueue(self, req: ReachRequest, idempotency_key: str | None, controller: str, request_doc: dict,
                           extra: list, obstacles: list[dict], config: LoopConfig, generation: int) -> tuple[dict, bool]:
        latest = self.controller.latest
        q_now = latest.q_rad if latest is not None else self.arm.q_centre_rad
        try:
            winding_c, casing_c, _ = self.health.temperatures()
            out = self._admission.submit(admission_job, list(req.position_m), list(req.orientation_wxyz), req.frame,
                                         np.asarray(q_now), controller, config, obstacles, winding_c.tolist(),
                                         casing_c.tolist()).result(timeout=ADMISSION_TIMEOUT_S)
        except BrokenProcessPool as exc:
            self._admission = self._new_admission_pool()
            raise Unavailable("admission_unavailable", "the admission worker died; it was restarted, retry") from exc
        except FutureTimeout as exc:
            raise Unavailable("admission_timeout", "admission took too long", limit_s=ADMISSION_TIMEOUT_S) from exc
        with self._submit_lock:
            prev = self._idempotent(req, idempotency_key)  # a concurrent retry may have won the race
            if prev is not None:
                return self._body(prev), False
            if not req.dry_run:
                self._refuse_if_faulted_since(generation)
            if out[0] == "rejected":
                body = out[1]
                log.info("reach_rejected", extra={"error": body["error"], "values": body,
                                                  "position_m": list(req.position_m)})
                self._counters["admission_rejections"] += 1
                self.rejections_by_error[body["error"]] = self.rejections_by_error.get(body["error"], 0) + 1
                values = {k: v for k, v in body.items() if k not in ("error", "message")}
                if not req.dry_run:
                    rec = self.store.create("rejected", request_doc, controller, idempotency_key,
                                            admission=body, reason=body["error"])
                    values["trial_id"] = rec.id
                raise AdmissionError(body["error"], body["message"], **values)
            _, report, p_t, R_t, q_ik, plan = out
            trajectory = None if plan is None else PiecewiseQuadratic.from_dict(plan)
            pred = report.get("predicted_minjerk")
            if pred and pred.get("energy_j") is not None:  # the three metrics (power.metrics)
                pred["energy"] = energy_metrics(pred["energy_j"], pred["duration_s"], self.power.baseline_w,
                                                self.settings.standby_power_w).to_dict()
            if not req.dry_run and req.purpose != "cool_down":
                self._refuse(health_view.predicted_hot(report.get("thermal"), self.settings.winding_warn_c,
                                                       tuple(self.arm.joint_names)))
            if req.dry_run:
                return {"dry_run": True, "admission": report}, True
            try:
                self.scene.upsert(extra)  # the reach's obstacles join the scene (and the guard) once admitted
            except SceneError as exc:
                raise ServiceError(exc.error, exc.message, **exc.values) from exc
            waiting, capacity = self._queue_occupancy()
            running = self.running
            if not req.preempt and waiting >= capacity:
                raise QueueFull("queue_full", "a trial is running and the queue is full; retry later",
                                queue_size=self.settings.queue_size, retry_after_s=self._retry_after_s())
            rec = self.store.create("queued", request_doc, controller, idempotency_key, admission=report)
            job = Job(rec.id, req, ReachTarget(p_t, R_t, q_ik, trajectory), controller, fault_generation=generation)
            with self._jobs_lock:
                self._jobs[rec.id] = job
            if req.preempt:
                # the new reach goes first; the running one stops where it is (a cancel, not a
                # fault) and the new one starts from the measured state: no torque step
                with self.queue.mutex:
                    self.queue.queue.appendleft(job)
                    self.queue.unfinished_tasks += 1
                    self.queue.not_empty.notify()
                if running is not None:
                    running.preempted_by = rec.id
                    running.interrupt_requested_tick = self._trial_tick
                    running.cancel.set()
                log.info("trial_preempting", extra={"trial_id": rec.id,
                                                    "preempted": running.trial_id if running else None})
            else:
                self.queue.put_nowait(job)
            self.controller.wake()
            self.events.publish(rec.id, {"event": "queued", "trial_id": rec.id})
            return self._body(rec), True

    def _refuse_if_faulted_since(self, generation: int) -> None:
        """409 when a fault latched after the request's fault ``generation`` was read (during
        its admission): the reach was admitted for a world that a fault has ended."""
        now, fault = self.latch.snapshot()
        if now != generation or fault is not None:
            last = fault if fault is not None else self.latch.last
            raise Conflict("fault_latched", "a fault latched while the reach was being admitted; it does not run "
                           "(POST /reset, then send it again)", fault=None if last is None else last.reason,
                           still_latched=fault is not None)
        if not self.engage_wanted:
            raise Conflict("not_engaged", "the arm was released while the reach was being admitted; POST /engage first")

    def battery(self):
        """The latest battery reading (the robot link's), else None."""
        return health_view.battery(self.backend)

    def health_refusal(self) -> dict | None:
        """Why the robot's health refuses new reaches now (``safety.health``), or None."""
        return health_view.refusal(self.health, self.backend)

    def _health_refusal_for(self, req: ReachRequest) -> dict | None:
        """The health refusal for this request: the cool-down reach (``service.cooling``) is
        exempt from ``motor_hot`` only (it is how a hot joint cools)."""
        why = self.health_refusal()
        if why is not None and why["error"] == "motor_hot" and req.purpose == "cool_down":
            return None
        return why

    def _refuse(self, why: dict | None) -> None:
        """409 for a health refusal (counted with the admission rejections)."""
        if why is not None:
            self._count_rejection(why["error"])
        health_view.refuse(why)

    def _count_rejection(self, error: str) -> None:
        self._counters["admission_rejections"] += 1
        self.rejections_by_error[error] = self.rejections_by_error.get(error, 0) + 1

    def _retry_after_s(self) -> int:
        """A client's wait before retrying a full queue [s]: one trial's worst case."""
        s = self.settings
        return int(math.ceil(s.default_timeout_s + (s.settle_timeout_s if s.settle else 0.0)))

    def _idempotent(self, req: ReachRequest, key: str | None) -> TrialRecord | None:
        if not key:
            return None
        with self._submit_lock:
            prev = self.store.by_idempotency_key(key)
        if prev is not None and prev.request.get("fingerprint") != req.fingerprint():
            raise Conflict("idempotency_key_reused", "this Idempotency-Key was used for a different request",
                           trial_id=prev.id)
        return prev

    def _body(self, rec: TrialRecord) -> dict:
        return {"trial_id": rec.id, "status": rec.status, "admission": rec.admission, "result": rec.result}

    def get(self, trial_id: str) -> TrialRecord:
        rec = self.store.get(trial_id)
        if rec is None:
            raise NotFound("trial_not_found", f"no trial {trial_id!r}", trial_id=trial_id)
        return rec

    def wait(self, trial_id: str, timeout_s: float) -> TrialRecord:
        """Block until the trial is terminal or the timeout passes (for ``?wait=true``)."""
        t_end = time.monotonic() + timeout_s
        while True:
            rec = self.get(trial_id)
            archiving = rec.archive_path is not None and "archive_complete" not in (rec.result or {})
            if rec.status in TERMINAL and not (archiving and rec.status != "interrupted"):
                return rec
            left = t_end - time.monotonic()
            if left <= 0:
                return rec
            # sleep on the events (the recorder publishes "end" after the final record), with
            # a store re-check every WAIT_POLL_S in case the end event was already forgotten
            self.events.wait_end(trial_id, min(left, WAIT_POLL_S))

    def cancel(self, trial_id: str) -> TrialRecord:
        rec = self.get(trial_id)
        with self._jobs_lock:
            job = self._jobs.get(trial_id)
        if rec.status in TERMINAL or job is None:
            raise Conflict("not_cancellable", f"trial is {rec.status}", trial_id=trial_id, status=rec.status)
        job.interrupt_requested_tick = self._trial_tick if self.running is job else None
        job.cancel.set()
        if rec.status == "queued":
            updated = self.store.update(trial_id, only_from=("queued",), status="aborted", reason="cancelled")
            if updated.status == "aborted":
                self.events.publish(trial_id, {"event": "end", "status": "aborted", "reason": "cancelled"})
            rec = updated  # else it started meanwhile: the loop sees the cancel at its next tick
        return rec

    def stop(self) -> dict:
        """Stop now (the emergency path): the fault latches here, and at the next tick the
        controller manager safe-stops the arm (a running trial ends ``stopped``) and keeps
        its damped hold of the pose at the stop. Answered without waiting for the thread."""
        job = self.running
        if job is not None:
            job.interrupt_requested_tick = self._trial_tick
        self.loop.stop_event.set()
        self.latch.latch("stopped", {"while": self.controller.state.value if job is None else f"trial {job.trial_id}"})
        self.controller.wake()
        log.warning("stop_requested", extra={"trial_id": job.trial_id if job is not None else None})
        return {"fault": self.latch.reason or "stopped"}

    def reset(self, by: str = "operator") -> dict:
        if self.running is not None:
            raise Conflict("trial_running", "cannot reset while a trial runs; stop it first")
        self.safety.reset()
        self.loop.stop_event.clear()
        self.store.clear_faults(by)
        fault = self.latch.reset()  # last: the manager leaves faulted only once all else is clear
        self.controller.wake()
        # the manager leaves faulted at its next tick: answer once it has (a client reading
        # /state right after the reset sees the new state), at most RESET_SETTLE_S later
        t_end = time.monotonic() + RESET_SETTLE_S
        while self.controller.state.value == "faulted" and not self.latch.active and time.monotonic() < t_end:
            time.sleep(0.002)
        log.warning("fault_reset", extra={"by": by, "reason": None if fault is None else fault.reason})
        return {"cleared": None if fault is None else {"reason": fault.reason, "details": fault.details}}

    def _on_fault(self, fault: LatchedFault) -> None:
        """Latch listener (any thread, often the control thread): persist and log, abort the
        queue (a reach admitted before a fault never runs after the reset); never blocks."""
        self.trips_by_reason[fault.reason] = self.trips_by_reason.get(fault.reason, 0) + 1
        reason, details = fault.reason, dict(fault.details)
        self.records.post(lambda: self.store.persist_fault(reason, details))
        job = self.running
        log.error("fault_latched", extra={"reason": reason, "details": details,
                                          "trial_id": job.trial_id if job is not None else None})
        self._abort_queued(f"fault_latched:{reason}", "fault_latched")

    def _abort_queued(self, reason: str, event_reason: str) -> None:
        """Abort every queued (not running) job: records go to the recorder thread."""
        while True:
            try:
                job = self.queue.get_nowait()
            except queue.Empty:
                return
            if job.cancel.is_set():
                with self._jobs_lock:
                    self._jobs.pop(job.trial_id, None)
                continue  # cancelled while queued: already recorded as aborted
            self._abort_job(job, reason, event_reason)

    def _fault_reason_since(self) -> str:
        last = self.latch.last
        return last.reason if last is not None else "unknown"

    def _abort_job(self, job: Job, reason: str, event_reason: str) -> None:
        """A queued job that never runs: cancelled, forgotten, its record aborted (recorder thread)."""
        with self._jobs_lock:
            self._jobs.pop(job.trial_id, None)
        job.cancel.set()
        tid = job.trial_id
        log.warning("trial_aborted_unstarted", extra={"trial_id": tid, "reason": reason})
        self.records.post(lambda tid=tid: (
            self.store.update(tid, only_from=("queued",), status="aborted", reason=reason),
            self.events.publish(tid, {"event": "end", "status": "aborted", "reason": event_reason})))

    # ------------------------------------------------------------- state
    def state(self) -> dict:
        """The measured state (the control thread's latest tick, live during a trial), EE
        pose from FK of the measured q."""
        c = self.controller
        s, wall = c.latest, c.latest_wall_s
        out = {"fault": self.latch.reason, "fault_details": self.latch.details,
               "running_trial": job.trial_id if (job := self.running) is not None else None,
               "queued": self.queue.qsize(), "backend": self.backend.name,
               "controller_state": self.controller_state(), "arm_state": c.state.value,
               "arm_sdk_weight": c.weight if c.blend else None,
               "health": self.health.snapshot(), "health_refusal": self.health_refusal(),
               "engage_blocked": c.engage_blocked,
               "cool_down": None if self.cooling is None else {
                   "started": self.cooling.started, "refused": self.cooling.failed, "last": self.cooling.last,
                   "q_cool_rad": self.cooling.q_cool_rad.tolist()}}
        b = self.battery()
        if b is not None:
            out["battery"] = health_view.battery_view(b)
        if s is not None:
            p, R = self.arm.copy().fk(s.q_rad)
            out.update(q_rad=np.asarray(s.q_rad).tolist(), dq_rad_s=np.asarray(s.dq_rad_s).tolist(),
                       tau_nm=np.asarray(s.tau_nm).tolist(), stamp_s=s.stamp_s, seq=s.seq, ee_position_m=p.tolist(),
                       ee_orientation_wxyz=matrix_to_quat_wxyz(R).tolist(), state_age_s=time.monotonic() - wall)
        return out

    def controller_state(self) -> str:
        """``faulted`` while a fault is latched, else the controller manager's state
        (``released``, ``engaging``, ``holding``, ``reaching``, ``settling``, ``stopping``,
        ``releasing``)."""
        if self.latch.active:
            return "faulted"
        return self.controller.state.value

    def readiness(self) -> dict:
        c = self.controller
        if isinstance(self.backend, StreamingBackend):  # a live backend: its own receive time, also while a fault is latched
            age = self.backend.state_age_s()
            age = age if math.isfinite(age) else float("inf")
        else:  # the control thread's ticks (a trial's too) keep the state fresh
            age = time.monotonic() - c.latest_wall_s if c.latest is not None else float("inf")
        checks = {
            "backend_connected": c.latest is not None and self.worker_error is None,
            "state_fresh": age < READY_STATE_MAX_AGE_S or (not self.settings.realtime and c.latest is not None),
            "policy_loaded": self.actor is not None,
            "no_fault": not self.latch.active,
            # engaged or engaging (a queued reach waits for the ramp); released: POST /engage
            "engaged": c.engage_wanted,
        }
        refusal = self.health_refusal()
        checks["robot_type"] = self.health.engage_refusal() is None
        checks["healthy"] = refusal is None
        return {"ready": all(checks.values()), "checks": checks, "fault": self.latch.reason, "health": refusal}

    # ------------------------------------------------------------- control thread
    def _sink(self, rec) -> None:
        """Control thread, every reach tick: ``rec`` is the tick's row (``TICK_DTYPE``,
        reused next tick): progress events every 10 ticks, the row to telemetry."""
        self._counters["ticks"] += 1
        tick = int(rec["tick"])
        self._trial_tick = tick
        job = self.running
        progress = job is not None and tick % PROGRESS_EVERY_TICKS == 0
        if progress:  # the run integrates its energy on these ticks (policy_runtime.trial)
            self.records.post(functools.partial(
                self.events.publish, job.trial_id,
                {"event": "progress", "tick": tick, "position_error_m": float(rec["position_error_m"]),
                 "orientation_error_rad": float(rec["orientation_error_rad"]), "energy_j": float(rec["energy_j"])}))
        self.telemetry.sink(rec)
        if progress:
            health = getattr(self.telemetry, "health", None)
            if health is not None:  # references only: the telemetry thread builds the message
                winding, casing, source = self.health.temperatures()
                health(float(rec["t_s"]), {"tick": tick, "winding_c": winding, "casing_c": casing, "source": source,
                                 "model_winding_c": self.health.model.winding_c.copy(),
                                 "robot": self.health.latest, "battery": self.battery()})

    def _on_transition(self, t: Transition) -> None:
        """Every controller state change, logged (control thread: only a queue hand-off)."""
        level = logging.WARNING if t.new.value in ("faulted", "releasing", "released") else logging.INFO
        log.log(level, "controller_transition", extra={"from": t.old.value, "to": t.new.value, "why": t.why,
                                                       "weight": t.weight, "trial_id": t.trial_id})

    # ------------------------------------------------ engagement
    def request_engage(self) -> dict:
        """``POST /engage``: the controller engages (ramps a blend backend in) from its next tick."""
        if self.latch.active:
            raise Conflict("fault_latched", "a fault is latched; an operator resets first", fault=self.latch.reason)
        refused = self.health.engage_refusal()
        if refused is not None:
            raise Conflict(refused["error"], refused["message"], value=refused["value"], expected=refused["expected"])
        self.controller.request_engage()
        log.info("engage_requested")
        return {"controller_state": self.controller_state()}

    def request_release(self) -> dict:
        """``POST /release`` (operator): ramp a blend backend out; nothing is commanded until
        ``POST /engage``. Refused while a trial runs (stop or cancel it first); allowed
        while faulted (the operator hands the arm to the robot's own controller)."""
        if not self.controller.blend:
            raise Conflict("release_unsupported", f"the {self.backend.name} backend has no built-in controller to "
                           "hand the arm to (only the robot's arm_sdk blend can release)")
        if self.running is not None:
            raise Conflict("trial_running", "a trial runs; cancel or stop it first", trial_id=self.running.trial_id)
        self.controller.request_release()
        self._abort_queued("not_engaged", "not_engaged")
        log.warning("release_requested")
        return {"controller_state": "releasing" if self.controller.weight > 0 else "released"}

    # ------------------------------------------------ trials on the control thread
    def _next_reach(self) -> Reach | None:
        """Control thread, at a holding tick: the next queued job as a :class:`Reach`."""
        while True:
            try:
                job = self.queue.get_nowait()
            except queue.Empty:
                return None
            if job.cancel.is_set():
                with self._jobs_lock:  # cancelled while queued: already recorded as aborted
                    self._jobs.pop(job.trial_id, None)
                continue
            if job.fault_generation != self.latch.generation:
                # a fault latched after this reach was requested (and was reset since): it was
                # admitted for a world the fault ended, and never runs
                self._abort_job(job, f"fault_latched:{self._fault_reason_since()}", "fault_latched")
                continue
            break
        s = self.settings
        dt = self.base_config.dt_s
        config = self._reach_config(job.request)
        if job.controller == "policy":
            controller = PolicyController(self.numpy_actor)
        elif job.controller == "optimal":
            controller = OptimalController(float(self.arm.dq_max_rad_s[0]), dt)
        else:
            controller = MinJerkController(float(self.arm.dq_max_rad_s[0]), dt)
        job.archive = s.runs_dir / "archives" / f"{job.trial_id}.mcap" if s.telemetry else None
        self._trial_tick = -1
        self.running = job
        self._counters["trials_started"] += 1
        try:
            self.telemetry.begin_trial(self._trial_meta(job, job.archive))  # before the first tick (ordered queue)
        except Exception as exc:  # telemetry never decides a trial's outcome
            job.telemetry_errors.append(f"begin_trial: {exc!r}")
        return Reach(job.trial_id, controller, job.target, config, job.cancel, payload=job)

    def _reach_config(self, req: ReachRequest) -> LoopConfig:
        """The loop configuration of a reach: the service's, with the request's tolerances,
        timeouts and settling."""
        s, dt = self.settings, self.base_config.dt_s
        return dataclasses.replace(
            self.base_config,
            max_ticks=int(round((req.timeout_s or s.default_timeout_s) / dt)),
            success_position_m=req.position_tolerance_m or s.default_position_tolerance_m,
            success_orientation_rad=req.orientation_tolerance_rad or s.default_orientation_tolerance_rad,
            settle=SettleConfig(
                enabled=s.settle if req.settle is None else req.settle,
                position_m=req.settle_position_tolerance_m or s.settle_position_tolerance_m,
                orientation_rad=req.settle_orientation_tolerance_rad or s.settle_orientation_tolerance_rad,
                timeout_ticks=int(round((req.settle_timeout_s or s.settle_timeout_s) / dt))))

    def put_scene(self, obstacles: list) -> dict:
        """``PUT /scene``: replace the scene, unless an obstacle is inside the admission
        margin of the arm's current pose (409 ``obstacle_too_close``, nothing changes):
        a scene change never faults a still arm. Raises :class:`SceneError` on a bad scene."""
        self._refuse_obstacles_near_the_arm(obstacles)
        self.scene.replace(obstacles)
        return self.scene.to_dict()

    def _refuse_obstacles_near_the_arm(self, obstacles: list) -> None:
        """409 ``obstacle_too_close`` when one of ``obstacles`` (:class:`service.scene.SceneObstacle`)
        is closer than ``collision_margin_m`` to the arm at its latest measured pose: where
        admission plans nothing, and where the runtime guard's margin plus its lookahead at
        the robot's velocity noise (0.1 s at ~25 mm/s, ``safety.proximity``) would stop a
        still arm. The arm may retreat from an obstacle that is farther than that."""
        latest = self.controller.latest
        if not obstacles or latest is None:
            return
        margin_m = self.settings.collision_margin_m
        model = self.collision.with_obstacles([o.primitive for o in obstacles])
        distances = model.distances(np.asarray(latest.q_rad, float))
        worst = None
        for k, d in enumerate(distances):
            c = model.clearance_of(k, float(d))
            if c.obstacle and d < margin_m and (worst is None or d < worst.distance_m):
                worst = c
        if worst is not None:
            raise Conflict("obstacle_too_close",
                           f"obstacle {worst.pair[1]!r} is {worst.distance_m * 1e3:.1f} mm from {worst.pair[0]} at the "
                           f"arm's current pose, inside the {margin_m * 1e3:.1f} mm margin; move the arm away first "
                           "(the scene is unchanged)",
                           obstacle=worst.pair[1], pair=list(worst.pair), distance_m=worst.distance_m,
                           margin_m=margin_m, q_rad=np.asarray(latest.q_rad, float).tolist())

    def _scene_changed(self, primitives: tuple) -> None:
        """A new scene: a new collision model for the runtime guard, built here (the
        caller's thread) and handed over in one assignment (the control thread reads it
        once per tick)."""
        self.safety.proximity.set_model(self.collision.with_obstacles(primitives))

    def _on_reach_start(self, reach: Reach) -> None:
        job, tid = reach.payload, reach.trial_id
        self.records.post(lambda: (self.store.update(tid, only_from=("queued",), status="running"),
                                   self.events.publish(tid, {"event": "running"})))
        log.info("trial_started", extra={"trial_id": tid, "controller": job.controller,
                                         "target_m": job.target.p_target_m.tolist()})

    def _on_reach_end(self, reach: Reach, run: TrialRun) -> None:
        """Control thread, at the trial's last tick (after its command): the outcome to
        telemetry (ordered before the next trial) and everything else to the recorder."""
        job: Job = reach.payload
        tid, archive = job.trial_id, job.archive
        try:
            out = run.outcome()
            reason = out.reason
            if reason == "cancelled" and job.preempted_by is not None:
                reason = "preempted"
            result = out.to_dict()
            result["reason"] = reason
            result["archive_path"] = str(archive) if archive else None
            result["interrupt_requested_tick"] = job.interrupt_requested_tick
            if job.preempted_by is not None:
                result["preempted_by"] = job.preempted_by
            if isinstance(reach.controller, OptimalController):  # did the plan run, or min-jerk, and why
                result["optimal"] = {"ran": "minjerk" if reach.controller.fallback else "plan",
                                     "fallback": reach.controller.fallback}
            dt, baseline, standby = self.base_config.dt_s, self.power.baseline_w, self.settings.standby_power_w
            result["energy"] = energy_metrics(out.energy_j, out.ticks * dt, baseline, standby).to_dict()
            result["energy_model_absolute_j"] = result["energy"]["absolute_j"]
            for snap in (result.get("first_entry"), result.get("settled")):
                if snap:
                    snap["energy"] = energy_metrics(snap["energy_j"], snap["duration_s"], baseline, standby).to_dict()
            if isinstance(self.backend, BatteryBackend):  # the robot's battery topic: a few dozen samples, cheap here
                t1 = self.loop.clock.now()
                result["measured_energy"] = health_view.measured_energy(
                    self.backend.battery_samples(run.t0_s, t1), run.t0_s, t1, result["energy_model_absolute_j"],
                    self.settings.battery_voltage_v_per_count, self.settings.battery_current_a_per_count)
            self.last_lateness_p99_s = out.lateness_s["p99"] or 0.0
            self.last_compute_p99_s = out.compute_s["p99"] or 0.0
            lateness = out.trace.get("lateness")
            if lateness is not None:
                self.records.post(functools.partial(self.lateness_histogram.add, lateness))
            closed_event = None
            try:
                self.telemetry.end_trial(result)
                barrier = getattr(self.telemetry, "barrier", None)  # never waited for on this thread
                closed_event = barrier() if barrier is not None and archive else None
            except Exception as exc:
                job.telemetry_errors.append(f"end_trial: {exc!r}")
            log.log(logging.INFO if out.status == "succeeded" else logging.WARNING, "trial_ended",
                    extra={"trial_id": tid, "status": out.status, "reason": reason, "ticks": out.ticks,
                           "energy_j": out.energy_j, "events": out.safety_events,
                           "final_position_error_m": out.final_position_error_m})
            self.records.post(functools.partial(self._record_end, tid, out.status, reason, out.energy_j, result,
                                                archive, closed_event, job.telemetry_errors))
        finally:
            self.running = None
            with self._jobs_lock:
                self._jobs.pop(tid, None)

    def _record_end(self, tid: str, status: str, reason: str, energy_j: float, result: dict, archive: Path | None,
                    closed_event: threading.Event | None, telemetry_errors: list[str]) -> None:
        """Recorder thread: store the outcome, wait for the archive to close, publish the end."""
        self.store.update(tid, status=status, reason=reason, result=result,
                          archive_path=str(archive) if archive else None)
        if archive is not None:
            result["archive_complete"] = bool(closed_event.wait(ARCHIVE_CLOSE_TIMEOUT_S)) if closed_event else False
        if telemetry_errors:
            self._counters["telemetry_errors"] = self._counters.get("telemetry_errors", 0) + len(telemetry_errors)
            result["telemetry_errors"] = telemetry_errors
        if archive is not None or telemetry_errors:
            self.store.update(tid, result=result)
        self.events.publish(tid, {"event": "end", "status": status, "reason": reason, "energy_j": energy_j})
        self.events.forget()
        self._retain()

    def _retain(self) -> None:
        """Recorder thread, after each trial: prune archives and records (``service.retention``)."""
        s = self.settings
        job = self.running
        keep = {job.trial_id} if job is not None else set()
        for p in prune_archives(s.runs_dir / "archives", RetentionPolicy(s.archive_max_mb, s.archive_max_age_days),
                                keep):
            self.store.mark_archive_pruned(p.trial_id, p.reason)
            self._counters["archives_pruned"] = self._counters.get("archives_pruned", 0) + 1
            log.info("archive_pruned", extra={"trial_id": p.trial_id, "reason": p.reason, "size_bytes": p.size_bytes})
        if s.trials_max_rows is not None:
            n = self.store.prune_rows(s.trials_max_rows)
            if n:
                log.info("records_pruned", extra={"rows": n})

    def _trial_meta(self, job: Job, archive: Path | None) -> dict:
        a = self.actor
        return {
            "trial_id": job.trial_id, "archive_path": str(archive) if archive else None,
            "controller": job.controller, "target": {"position_m": job.target.p_target_m.tolist(),
                                                      "orientation_wxyz": matrix_to_quat_wxyz(job.target.R_target).tolist(),
                                                      "q_ik_rad": job.target.q_ik_rad.tolist()},
            "policy_sha256": a.sha256 if a else None, "policy_card": a.card if a else None,
            "policy_card_path": str(a.path.with_suffix(".json")) if a else None,
            "model_path": str(self.arm.source_path), "model_sha256": self.arm.source_sha256,
            "gains": {"kp_nm_per_rad": self.loop.config.kp_nm_per_rad, "kd_nm_s_per_rad": self.loop.config.kd_nm_s_per_rad},
            "settings": self.settings.public_dict(),  # no secret field
            "version": VERSION, "backend": self.backend.name,
        }
