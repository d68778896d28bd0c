"""Telemetry and archives, off the control loop: the per-trial MCAP archive
(:mod:`telemetry.archive`, its channels :mod:`telemetry.archive_schemas`, recovery
:mod:`telemetry.recovery`), the in-process hub (:mod:`telemetry.hub`) with live rerun
(:mod:`telemetry.rerun_sink`), the telemetry process (:mod:`telemetry.process`, its ring
:mod:`telemetry.ring` and child :mod:`telemetry.child`), the exceptions
(:mod:`telemetry.errors`) and the sink protocol the service uses (:mod:`telemetry.sink`).

Layer 3: imports ``arm``, ``power`` and ``policy_runtime.tick_record`` only.
"""
