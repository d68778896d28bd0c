"""The admission side of :class:`service.trials.TrialManager`: ``submit`` (idempotency,
the queue's and the admissions' bounds, the health and fault refusals), the admission
worker process and the queue of admitted reaches. A mixin: it runs on the manager's
state (its store, latch, scene, queue and locks, set up in ``TrialManager.__init__``)."""

from __future__ import annotations

import dataclasses
import multiprocessing
import logging
import math
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from concurrent.futures.process import BrokenProcessPool

import numpy as np

from arm.collision import CollisionModelError
from power.metrics import energy_metrics
from policy_runtime.admission import plans_from_dict
from policy_runtime.controllers import ReachTarget
from policy_runtime.loop import LoopConfig
from safety.admission import AdmissionError, check_ik_seed
from service.admission_worker import admission_init, admission_job
from service import health as health_view
from service.errors import Conflict, InsufficientStorage, QueueFull, ServiceError, Unavailable
from service.requests import Job, ReachRequest
from service.scene import SceneError, parse_obstacles
from service.store import TrialRecord


log = logging.getLogger("g1reach.trials")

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


class AdmissionQueue:
    """Admission and the queue (see the module docstring)."""

    def _new_admission_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=1, mp_context=multiprocessing.get_context("spawn"), initializer=admission_init,
            initargs=(self.settings.model_path, self.settings.power_params_path, self.limits, self.base_config.dt_s,
                      os.getpid(), self.numpy_actor, self.settings.hand_volume, self.thermal_params,
                      self._optimal_options(), self.settings.min_energy_goal_posture))

    def _optimal_options(self):
        """The optimal controller's planning options (built in the worker at its first use):
        it minimises the battery energy when a standby power is configured, else the
        absolute arm energy (``power.metrics``)."""
        s = self.settings
        metric = {"metric": "battery", "standby_w": s.standby_power_w} if s.standby_power_w > 0 else {}
        return {**metric, "intervals": s.optimal_intervals, "max_wall_time_s": s.optimal_budget_s,
                "compile_dir": None if s.oracle_compile_dir is None else str(s.oracle_compile_dir)}

    # ------------------------------------------------------------- requests
    def submit(self, req: ReachRequest, idempotency_key: str | None = None) -> tuple[dict, bool]:
        """Admit and enqueue; returns (response body, created). Raises ServiceError/AdmissionError."""
        if idempotency_key is not None and not (
                0 < len(idempotency_key) <= 128 and idempotency_key.isascii() and idempotency_key.isprintable()):
            raise ServiceError("malformed", "Idempotency-Key must be 1-128 printable ASCII characters")
        prev = self._idempotent(req, idempotency_key)
        if prev is not None:
            return self._body(prev), False
        if req.ik_seed_rad is not None:
            check_ik_seed(self.arm, req.ik_seed_rad)  # before any admission work or record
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

    def _expected_start(self, req: ReachRequest, controller: str) -> tuple[np.ndarray, np.ndarray]:
        """Where the reach will start [rad], [rad/s]: a min_energy reach queued behind others
        starts where the last of them ends (its IK goal, at rest); otherwise (and for the
        other controllers, whose paths are checked from the measured state as before) the
        measured state now, moving as measured (a preempt)."""
        latest = self.controller.latest
        q_now = np.asarray(latest.q_rad if latest is not None else self.arm.q_centre_rad, dtype=float)
        dq_now = np.asarray(latest.dq_rad_s, dtype=float) if latest is not None else np.zeros(len(q_now))
        if controller != "min_energy":
            return q_now, np.zeros(len(q_now))
        if not req.preempt:
            with self._jobs_lock:
                pending = [j for j in self._jobs.values() if not j.cancel.is_set()]
            if pending and pending[-1].target.q_ik_rad is not None:
                return np.asarray(pending[-1].target.q_ik_rad, dtype=float), np.zeros(len(q_now))
        return q_now, dq_now

    def _refuse_too_long(self, req: ReachRequest, controller: str, report: dict) -> None:
        """A min-jerk reach whose planned path with its settling lasts longer than the request's
        ``max_duration_s`` is refused (422 ``duration_infeasible``): min-jerk has one duration."""
        from policy_runtime.energy_plan import SETTLE_ALLOWANCE_S

        path = report.get("planned_path")
        if req.max_duration_s is None or controller != "minjerk" or not path:
            return
        need_s = float(path["duration_s"]) + SETTLE_ALLOWANCE_S
        if need_s > req.max_duration_s:
            raise AdmissionError("duration_infeasible", f"min-jerk needs {need_s:.2f} s to settle, more than "
                                 f"max_duration_s {req.max_duration_s} s", needed_s=need_s,
                                 max_duration_s=req.max_duration_s, controller=controller)

    def _queue_occupancy(self) -> tuple[int, int]:
        """(admitted jobs waiting, how many may wait): ``queue_size`` behind a running
        trial, one more when none runs (it starts at the next tick)."""
        with self._jobs_lock:
            running = self.running
            waiting = sum(1 for j in self._jobs.values() if j is not running and not j.cancel.is_set())
        return waiting, self.settings.queue_size + (0 if running is not None else 1)

    def _admit_and_enqueue(self, req: ReachRequest, idempotency_key: str | None, controller: str, request_doc: dict,
                           extra: list, obstacles: list[dict], config: LoopConfig, generation: int) -> tuple[dict, bool]:
        q_now, dq_now = self._expected_start(req, controller)
        max_duration_s = req.max_duration_s or self.settings.default_max_duration_s
        try:
            winding_c, casing_c, _ = self.health.temperatures()
            out = self._admission.submit(admission_job, list(req.position_m), list(req.orientation_wxyz), req.frame,
                                         np.asarray(q_now), controller, config, obstacles, winding_c.tolist(),
                                         casing_c.tolist(), dq_now.tolist(), max_duration_s,
                                         None if req.ik_seed_rad is None else list(req.ik_seed_rad)
                                         ).result(timeout=ADMISSION_TIMEOUT_S)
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
            trajectory, energy_plan = plans_from_dict(plan)
            self._refuse_too_long(req, controller, report)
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
            job = Job(rec.id, req, ReachTarget(p_t, R_t, q_ik, trajectory, energy_plan), controller,
                      fault_generation=generation)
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
            self.events.publish(rec.id, {"event": "queued", "trial_id": rec.id})
            if self.latch.snapshot()[0] != generation:
                # a fault latched after the check above and before the job was in the queue:
                # the fault's sweep of the queue ran before it was there, and the job would wait,
                # queued, for a reset that then aborts it: abort it now (only it: a reach
                # admitted after a reset in the same gap is of the new generation and runs)
                with self.queue.mutex:
                    try:
                        self.queue.queue.remove(job)
                        self.queue.not_full.notify()
                        removed = True
                    except ValueError:  # the control thread took it: it aborts another generation's job
                        removed = False
                if removed:
                    self._abort_job(job, f"fault_latched:{self._fault_reason_since()}", "fault_latched")
            self.controller.wake()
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
