"""The records side of :class:`service.trials.TrialManager`: what a finished reach leaves
(its SQLite record, the archive's close and its metadata, retention) and the archives of
trials a dead process left ``running``. A mixin on the manager's state, as
:mod:`service.admission_queue`."""

from __future__ import annotations

import functools
import logging
import os
import threading
from pathlib import Path


from arm.kinematics import matrix_to_quat_wxyz
from hw_interface import BatteryBackend
from power.metrics import energy_metrics
from policy_runtime.controllers import MinEnergyController, OptimalController
from policy_runtime.manager import Reach
from policy_runtime.trial import TrialRun
from service import health as health_view
from service.retention import (RetentionPolicy, prune_archives, prune_quarantine, prune_verified, quarantine_archive,
                               quarantine_status, unverified_backlog)
from service.requests import Job
from telemetry.sync import verified_archives


log = logging.getLogger("g1reach.trials")

VERSION = "0.1.0"
#: Longest wait for the telemetry thread to close a trial's MCAP file after the trial [s].
ARCHIVE_CLOSE_TIMEOUT_S = 5.0


def mcap_summary_readable(path: Path) -> bool:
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


class TrialRecords:
    """Trial records (see the module docstring)."""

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
        if mcap_summary_readable(path):  # whole (the telemetry process may have finished it)
            recovered = {"intact": True, "source_bytes": path.stat().st_size}
        else:
            rewritten = path.with_name(path.name + ".recovering")  # not *.mcap: retention never sees it
            try:
                r = recover_archive(path, rewritten)
            except (ArchiveRecoveryError, OSError) as exc:
                rewritten.unlink(missing_ok=True)
                self._quarantine(trial_id, path, exc)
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

    def _quarantine(self, trial_id: str, path: Path, exc: Exception) -> None:
        """Start-up: an archive recovery could not read is moved to ``runs/archives/unrecoverable/``
        (never uploaded, never an unverified backlog; pruned by its own limits:
        :func:`service.retention.quarantine_policy`), logged once, and named in the record."""
        why = str(exc)
        try:
            size_bytes = path.stat().st_size
            moved = quarantine_archive(path)
        except OSError as move_exc:  # stays where it is: the uploader skips it as not closed
            log.error("archive_unrecoverable", extra={"trial_id": trial_id, "path": str(path), "error": why,
                                                      "quarantine_error": repr(move_exc)})
            return
        self._counters["archives_quarantined"] = self._counters.get("archives_quarantined", 0) + 1
        self._counters["archives_unrecoverable"], self._counters["archives_unrecoverable_bytes"] = \
            quarantine_status(path.parent)
        log.error("archive_unrecoverable", extra={"trial_id": trial_id, "path": str(path), "error": why,
                                                  "error_type": type(exc).__name__, "size_bytes": size_bytes,
                                                  "quarantined_path": str(moved)})
        rec = self.store.get(trial_id)
        self.store.update(trial_id, result={**((rec.result if rec else None) or {}), "archive_unrecoverable": {
            "error": why, "error_type": type(exc).__name__, "size_bytes": size_bytes, "quarantined_path": str(moved)}})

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
            if isinstance(reach.controller, MinEnergyController):
                result["min_energy"] = {"ran": "minjerk" if reach.controller.fallback else "plan",
                                        "fallback": reach.controller.fallback}
            result["duration"] = self._durations(job, reach, result)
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
                           "final_position_error_m": out.final_position_error_m,
                           "gravity_estimate": out.gravity_estimate})  # the load the loop assumed
            self.records.post(functools.partial(self._record_end, tid, out.status, reason, out.energy_j, result,
                                                archive, closed_event, job.telemetry_errors))
        finally:
            self.running = None
            with self._jobs_lock:
                self._jobs.pop(tid, None)

    def _durations(self, job: Job, reach: Reach, result: dict) -> dict:
        """Planned against actual [s]: the request's cap (to settled), the controller's planned
        motion and settle (where it has a plan), the first entry and the settle as they happened."""
        from policy_runtime.energy_plan import SETTLE_ALLOWANCE_S

        planned = getattr(reach.controller, "planned_duration_s", None)
        try:
            planned = None if planned is None else float(planned)
        except (TypeError, AttributeError):  # a controller that has not started
            planned = None
        first, settled = result.get("first_entry") or {}, result.get("settled") or {}
        return {"max_duration_s": job.request.max_duration_s or self.settings.default_max_duration_s,
                "planned_motion_s": planned,
                "planned_settled_s": None if planned is None else planned + SETTLE_ALLOWANCE_S,
                "actual_first_entry_s": first.get("duration_s"), "actual_settled_s": settled.get("duration_s")}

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

    def start_sync(self) -> None:
        """Start the fleet archive's uploader process (``sync_enabled``); after each of its
        passes the recorder thread runs retention (the newly verified may go)."""
        if self.sync is not None:
            self.sync.on_pass = lambda report: self.records.post(self._retain)
            self.sync.start()

    def _retain(self) -> None:
        """Recorder thread, after each trial and each upload pass: prune archives and records
        (``service.retention``); with sync on, only archives whose upload is verified."""
        s = self.settings
        job = self.running
        keep = {job.trial_id} if job is not None else set()
        archives = s.runs_dir / "archives"
        policy = RetentionPolicy(s.archive_max_mb, s.archive_max_age_days)
        keys = verified_archives(archives) if s.sync_enabled else None
        verified = None if keys is None else set(keys)
        pruned = prune_archives(archives, policy, keep, deletable=verified)
        if verified is not None and s.sync_delete_after_verify:
            pruned += prune_verified(archives, verified - {p.trial_id for p in pruned}, keep)
        for p in pruned:
            where = {} if keys is None else {"bucket_url": s.sync_bucket_url, "bucket_key": keys[p.trial_id]}
            self.store.mark_archive_pruned(p.trial_id, p.reason, **where)
            self._counters["archives_pruned"] = self._counters.get("archives_pruned", 0) + 1
            log.info("archive_pruned", extra={"trial_id": p.trial_id, "reason": p.reason, "size_bytes": p.size_bytes})
        for p in prune_quarantine(archives, policy):
            log.info("archive_unrecoverable_pruned", extra={"trial_id": p.trial_id, "reason": p.reason,
                                                            "size_bytes": p.size_bytes})
        n_quarantined, quarantined_bytes = quarantine_status(archives)
        self._counters["archives_unrecoverable"] = n_quarantined
        self._counters["archives_unrecoverable_bytes"] = quarantined_bytes
        if verified is not None:
            backlog = unverified_backlog(archives, policy, verified)
            self._counters["archives_unverified"] = backlog.unverified
            self._counters["archives_unverified_bytes"] = backlog.unverified_bytes
            if backlog.over_budget_bytes > 0:  # never deleted unverified; the disk floor refuses reaches
                log.warning("archive_budget_exceeded_unverified",
                            extra={"over_budget_bytes": backlog.over_budget_bytes, "unverified": backlog.unverified,
                                   "unverified_bytes": backlog.unverified_bytes,
                                   "archive_max_mb": s.archive_max_mb, "disk_min_free_mb": s.disk_min_free_mb})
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
            "robot_id": self.settings.robot_id, "robot_name": self.settings.robot_name,  # the foxglove record
        }
