"""Prometheus exposition of the service's counters (a fresh registry per scrape)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Gauge, generate_latest
from prometheus_client.core import CounterMetricFamily

from hw_interface import LinkStatsBackend
from service.retention import disk_status

#: What ``TrialManager.controller_state()`` can answer.
CONTROLLER_STATES = ("released", "engaging", "holding", "reaching", "settling", "stopping", "faulted", "releasing")


class _Counters:
    """The scrape's counters (``# TYPE ... counter``, exposed as ``<name>_total``): values
    counted since start-up by the service, so a collector of metric families, not
    ``prometheus_client.Counter`` (whose ``_created`` sample would be the scrape's time in
    this fresh-per-scrape registry)."""

    def __init__(self, registry: CollectorRegistry) -> None:
        self.families: list[CounterMetricFamily] = []
        registry.register(self)

    def add(self, name: str, doc: str, value: float | None = None, labels: list[str] | None = None,
            by: dict | None = None) -> None:
        """``name`` without ``_total``; one value, or ``by``: {label value: value} for one label."""
        fam = CounterMetricFamily(name, doc, labels=labels)
        if by is None:
            fam.add_metric([], float(value))
        else:
            for label, v in by.items():
                fam.add_metric([str(label)], float(v))
        self.families.append(fam)

    def collect(self):
        return list(self.families)


def render_metrics(m) -> str:
    reg = CollectorRegistry()
    total = _Counters(reg)
    trials = Gauge("g1reach_trials", "trial records by status", ["status"], registry=reg)
    for status, n in m.store.counts().items():
        trials.labels(status).set(n)
    total.add("g1reach_trials_started", "trials started since start-up", m.counters["trials_started"])
    total.add("g1reach_loop_ticks", "control ticks run in trials", m.counters["ticks"])
    counters = m.counters
    total.add("g1reach_idle_ticks", "hold ticks between trials", counters["idle_ticks"])
    total.add("g1reach_control_ticks", "control-thread ticks since start-up, by controller state", labels=["state"],
              by=dict(m.controller.ticks_by_state))
    total.add("g1reach_control_overruns", "control ticks that started more than one period late (the idle "
              "schedule skipped ahead)", counters["control_overruns"])
    rej = Gauge("g1reach_admission_rejections", "rejected targets by failed check", ["error"], registry=reg)
    for err, n in dict(m.rejections_by_error).items():  # a copy: submit threads insert
        rej.labels(err).set(n)
    Gauge("g1reach_fault_latched", "1 when a fault is latched", registry=reg).set(1 if m.latch.active else 0)
    Gauge("g1reach_queue_depth", "admitted trials waiting", registry=reg).set(m.queue.qsize())
    Gauge("g1reach_last_trial_lateness_p99_seconds", "tick lateness p99 of the last trial [s]", registry=reg).set(m.last_lateness_p99_s)
    Gauge("g1reach_last_trial_compute_p99_seconds", "tick compute time p99 of the last trial [s]", registry=reg).set(m.last_compute_p99_s)
    total.add("g1reach_telemetry_dropped", "telemetry records dropped (queue full)", getattr(m.telemetry, "dropped", 0))
    if hasattr(m.telemetry, "alive"):  # telemetry in its own process (telemetry.process)
        Gauge("g1reach_telemetry_process_alive", "1 while the telemetry process runs", registry=reg).set(
            1 if m.telemetry.alive else 0)
        total.add("g1reach_telemetry_process_restarts", "telemetry process restarts since start-up",
                  getattr(m.telemetry, "restarts", 0))
    total.add("g1reach_faults", "faults latched since start-up, by reason (trips, stops, errors)", labels=["reason"],
              by=dict(m.trips_by_reason))
    state = Gauge("g1reach_controller_state", "1 for the controller's current state", ["state"], registry=reg)
    current = m.controller_state()
    for name in CONTROLLER_STATES:
        state.labels(name).set(1 if name == current else 0)
    buckets = Gauge("g1reach_tick_lateness_seconds_bucket", "trial ticks whose wake-up was at most le late "
                    "(cumulative, since start-up)", ["le"], registry=reg)
    counts = m.lateness_histogram.cumulative()
    for le, n in zip(m.lateness_histogram.edges_s, counts):
        buckets.labels(f"{le:g}").set(n)
    buckets.labels("+Inf").set(m.lateness_histogram.count)
    Gauge("g1reach_tick_lateness_seconds_count", "trial ticks measured", registry=reg).set(m.lateness_histogram.count)
    Gauge("g1reach_tick_lateness_seconds_sum", "sum of the trial ticks' lateness [s]", registry=reg).set(
        m.lateness_histogram.sum_s)
    total.add("g1reach_record_errors", "record-keeping closures that failed", m.records.errors)
    disk = disk_status(m.settings.runs_dir)
    g = Gauge("g1reach_disk_bytes", "disk: archive directory, SQLite store, free and total of the runs file system",
              ["what"], registry=reg)
    for what in ("archives", "store", "free", "total"):
        g.labels(what).set(getattr(disk, what))
    total.add("g1reach_archives_pruned", "archives deleted by the retention policy", m.counters.get("archives_pruned", 0))
    total.add("g1reach_archives_quarantined", "archives start-up recovery could not read, moved to "
              "archives/unrecoverable/", m.counters.get("archives_quarantined", 0))
    unrec = Gauge("g1reach_archives_unrecoverable", "archives in archives/unrecoverable/: never uploaded, pruned "
                  "by their own limits (count, bytes)", ["what"], registry=reg)
    unrec.labels("count").set(m.counters.get("archives_unrecoverable", 0))
    unrec.labels("bytes").set(m.counters.get("archives_unrecoverable_bytes", 0))
    sync = getattr(m, "sync", None)
    if sync is not None:  # the fleet archive's uploader (sync_enabled)
        sc = sync.counters
        total.add("g1reach_sync_uploaded", "archives uploaded to the fleet bucket and verified", sc["uploaded"])
        total.add("g1reach_sync_failed", "archive uploads that failed verification or were refused", sc["failed"])
        total.add("g1reach_sync_offline_passes", "upload passes ended by an unreachable store", sc["offline_passes"])
        total.add("g1reach_sync_process_restarts", "uploader process restarts after it died", sc["restarts"])
        unv = Gauge("g1reach_archives_unverified", "archives kept until their upload is verified (count, bytes)",
                    ["what"], registry=reg)
        unv.labels("count").set(m.counters.get("archives_unverified", 0))
        unv.labels("bytes").set(m.counters.get("archives_unverified_bytes", 0))
    winding, casing, source = m.health.temperatures()
    temp = Gauge("g1reach_motor_temperature_celsius", "arm motor temperatures [degC]: what the guards use "
                 "(source measured or model), the thermal model's, and the robot's measurement",
                 ["joint", "sensor", "source"], registry=reg)
    robot = m.health.latest
    for i, joint in enumerate(m.arm.joint_names):
        temp.labels(joint, "winding", "guard").set(winding[i])
        temp.labels(joint, "casing", "guard").set(casing[i])
        temp.labels(joint, "winding", "model").set(m.health.model.winding_c[i])
        temp.labels(joint, "casing", "model").set(m.health.model.casing_c[i])
        if robot is not None:
            temp.labels(joint, "winding", "measured").set(robot.winding_c[i])
            temp.labels(joint, "casing", "measured").set(robot.casing_c[i])
    Gauge("g1reach_temperature_source_measured", "1 when the robot reports temperatures (else the model guards)",
          registry=reg).set(1 if source == "measured" else 0)
    if robot is not None:
        ms = Gauge("g1reach_motorstate", "arm motors' error bits (MotorState_.motorstate)", ["joint"], registry=reg)
        for i, joint in enumerate(m.arm.joint_names):
            ms.labels(joint).set(int(robot.motorstate[i]))
        Gauge("g1reach_mode_machine", "robot type the robot reports (5 = 29-DoF)", registry=reg).set(robot.mode_machine)
        Gauge("g1reach_pelvis_tilt_radians", "pelvis tilt from the vertical (IMU) [rad]", registry=reg).set(robot.tilt_rad)
    battery = m.battery()
    if battery is not None:
        b = Gauge("g1reach_battery", "latest rt/lf/bmsstate reading (soc [%], voltage [V], current [A], power [W])",
                  ["quantity"], registry=reg)
        for q, v in (("soc_pct", battery.soc_pct), ("voltage_v", battery.voltage_v), ("current_a", battery.current_a),
                     ("power_w", battery.power_w)):
            b.labels(q).set(v)
    refusal = m.health_refusal()
    h = Gauge("g1reach_health_refusal", "1 for the reason new reaches are refused now (none: healthy)", ["error"],
              registry=reg)
    for err in ("none", "motor_hot", "motor_error", "battery_low", "robot_type_mismatch", "waist_deviation",
                "pelvis_tilt"):
        h.labels(err).set(1 if (refusal["error"] if refusal else "none") == err else 0)
    if m.cooling is not None:
        total.add("g1reach_cool_downs", "cool-down reaches to cool_down_q_rad (service.cooling) by outcome",
                  labels=["outcome"], by={"submitted": m.cooling.started, "refused": m.cooling.failed})
    if isinstance(m.backend, LinkStatsBackend):
        link = Gauge("g1reach_robot_link", "robot link message counters", ["counter"], registry=reg)
        for k, v in m.backend.stats().items():
            if isinstance(v, (int, float)):
                link.labels(k).set(v)
    return generate_latest(reg).decode()
