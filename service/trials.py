"""Trial lifecycle: admission, a bounded queue, one trial at a time on the control thread.

The arm belongs to one thread, the controller manager's
(:class:`policy_runtime.manager.ControllerManager`): it ticks at 100 Hz in every state
(released, engaging, holding, reaching, settling, stopping, faulted, releasing) and is
never blocked by HTTP handling, telemetry or disk. HTTP handlers only enqueue, set flags
and read cached state; telemetry is a non-blocking hand-off; SQLite writes, archive-close
waits and events run on the recorder thread (:class:`service.recording.Recorder`).

:class:`TrialManager` runs what :func:`service.composition.compose` built; its admission and
queue are :class:`service.admission_queue.AdmissionQueue`, its records
:class:`service.trial_records.TrialRecords` (mixins on the manager's state).
"""

from __future__ import annotations

import dataclasses
import functools
import gc
import logging
import math
import os
import queue
import threading
import time

import numpy as np

from arm.kinematics import matrix_to_quat_wxyz
from hw_interface import Backend, BackendError, BlendBackend, StreamingBackend
from policy_runtime.controllers import MinEnergyController, MinJerkController, OptimalController, PolicyController
from policy_runtime.loop import LoopConfig
from policy_runtime.manager import BRAKE_TIMEOUT_S, RAMP_S, ControllerManager, Reach, Transition
from policy_runtime.settle import SettleConfig
from policy_runtime.trial import ENERGY_ACCOUNT_TICKS
from safety.pipeline import LatchedFault
from service.admission_queue import AdmissionQueue
from service import health as health_view
from service.composition import Composition, compose
from service.cooling import CoolDown
from service.errors import Conflict, NotFound, QueueFull, ServiceError  # noqa: F401 - QueueFull, ServiceError: re-exported
from service.recording import LatenessHistogram, Recorder, TrialEvents
from service.requests import Job, ReachRequest
from service.scene import Scene
from service.settings import ServiceSettings
from service.store import TERMINAL, TrialRecord
from service.trial_records import ARCHIVE_CLOSE_TIMEOUT_S, TrialRecords

log = logging.getLogger("g1reach.trials")

#: GIL switch interval of the service process [s] (CPython default 5 ms): a thread holding
#: the GIL (HTTP, telemetry) delays the control thread by up to this much; 0.5 ms bounds it
#: at 5 % of the 10 ms control period.
GIL_SWITCH_INTERVAL_S = 0.0005
#: Start-up of the admission worker process (imports Pinocchio) [s].
ADMISSION_START_TIMEOUT_S = 120.0
#: Progress events for SSE every this many ticks [ticks] (10 Hz at the 100 Hz loop): the
#: ticks on which the run integrates its energy (``policy_runtime.trial``).
PROGRESS_EVERY_TICKS = ENERGY_ACCOUNT_TICKS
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


class TrialManager(AdmissionQueue, TrialRecords):
    """Owns the backend, the loop, the worker thread, the store and telemetry."""

    def __init__(self, settings: ServiceSettings, backend: Backend | None = None, telemetry=None,
                 composition: Composition | None = None) -> None:
        """``composition``: the parts to run (:func:`service.composition.compose`; default: built
        here from ``settings``, with ``backend`` and ``telemetry`` when given)."""
        parts = composition if composition is not None else compose(settings, backend, telemetry)
        self.settings = settings
        self.arm, self.power, self.latch = parts.arm, parts.power, parts.latch
        self.hand, self.collision, self.thermal_params = parts.hand, parts.collision, parts.thermal_params
        self.safety = parts.safety
        self.health = self.safety.health
        self.scene = Scene(on_change=self._scene_changed)
        self.backend = parts.backend
        self.base_config = parts.base_config
        self.loop = parts.loop
        self.loop.sink = self._sink  # the manager's tick hand-off: progress events and telemetry
        self.limits = parts.limits
        self.actor, self.actor_error = parts.actor, parts.actor_error
        # the control tick's and the admission worker's actor: numpy float64, no torch (picklable)
        self.numpy_actor = self.actor
        self.store = parts.store
        self.telemetry = parts.telemetry
        self.sync = parts.sync  # the fleet archive's uploader process, or None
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
        self.start_sync()
        if not control_thread:
            self.cooling = None  # its reaches wait for an idle arm that only the control thread reports
            return
        gc.collect()
        gc.freeze()  # start-up objects (models, modules, torch) out of every later collection
        self._worker = threading.Thread(target=self._work, name="g1reach-control", daemon=True)
        self._worker.start()
        if self.cooling is not None:
            self.cooling.start()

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
        if self.sync is not None:
            self.sync.close()
        self.records.close(timeout_s=ARCHIVE_CLOSE_TIMEOUT_S + 5.0)  # the last trial's records
        self.telemetry.close()
        self.scene.close()
        self._admission.shutdown(wait=True, cancel_futures=True)
        self.store.close()
        if self._worker is None or not self._worker.is_alive():  # never close under a commanding thread
            self.backend.close()

    def battery(self):
        """The latest battery reading (the robot link's), else None."""
        return health_view.battery(self.backend)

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
        elif job.controller == "min_energy":
            controller = MinEnergyController(float(self.arm.dq_max_rad_s[0]), dt, self.arm)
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
            # without a timeout of its own, a reach may take its whole duration cap to arrive
            max_ticks=int(round((req.timeout_s or max(s.default_timeout_s, req.max_duration_s
                                                      or s.default_max_duration_s)) / dt)),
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


