"""The composition root: what one service is made of, built once from its settings.

:func:`compose` builds the arm model, the power model, the fault latch, the collision
model, the safety pipeline (its health guard with the thermal model), the backend (with
a simulated power sensor where asked), the control loop and its clock, the admission
limits, the actor, the trial store, telemetry and the fleet archive's uploader (off by
default); :class:`service.trials.TrialManager`
receives the result and runs it (it attaches its own tick sink to the loop).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from arm import load_arm_model
from arm.collision import CollisionModel, primitive_from_dict
from arm.ik import IKOptions
from hw_interface import Backend, SimulatedPlant
from policy_runtime.energy import build_power_model
from policy_runtime.gravity_estimate import GravityEstimateConfig
from policy_runtime.loop import ControlLoop, LoopConfig, RealTimeClock, SimulatedClock
from policy_runtime.selfcheck import SelfCheckError
from policy_runtime.settle import IntegralConfig
from safety.admission import ADMISSION_IK_STALL_WINDOW, AdmissionLimits
from safety.envelope import WorkspaceBox
from safety.pipeline import FaultLatch, SafetyPipeline, default_health_guard
from service.recording import NullTelemetry
from service.requests import build_backend
from service.settings import ServiceSettings, health_limits, thermal_params
from service.store import TrialStore
from service.sync import build_sync
from telemetry.sink import TelemetrySink


@dataclass
class Composition:
    """The parts of one service (see the module docstring)."""

    settings: ServiceSettings
    arm: Any
    power: Any
    latch: FaultLatch
    hand: Any
    collision: CollisionModel
    thermal_params: Any
    safety: SafetyPipeline
    backend: Backend
    clock: Any
    base_config: LoopConfig
    loop: ControlLoop
    limits: AdmissionLimits
    actor: Any
    actor_error: str | None
    store: TrialStore
    telemetry: TelemetrySink
    sync: Any = None  # service.sync.SyncSupervisor (not started) when sync_enabled, else None


def load_service_actor(settings: ServiceSettings, arm) -> tuple[Any, str | None]:
    """The actor the settings name, or (None, why) when it is missing or has no valid card; a
    failed self-check raises (a wrong copy or broken numerics: never serve without the check)."""
    try:
        from policy_runtime.actor import load_actor

        return load_actor(settings.policy_path, arm), None
    except (FileNotFoundError, ValueError) as exc:  # PolicyCardError, SelfCheckError: ValueErrors
        if isinstance(exc, SelfCheckError):
            raise
        return None, str(exc)


def build_telemetry(settings: ServiceSettings, arm, power) -> TelemetrySink:
    """The telemetry the settings ask for: its own process, an in-process hub, or none."""
    if not settings.telemetry:
        return NullTelemetry()
    if settings.telemetry_process:  # encoding, FK, MCAP, rerun off this process
        from telemetry.process import TelemetryProcess as Telemetry
    else:
        from telemetry.hub import TelemetryHub as Telemetry
    return Telemetry(arm=arm, power=power, rerun=settings.rerun,
                     rerun_grpc_host=settings.host, rerun_grpc_port=settings.rerun_grpc_port,
                     rerun_memory_limit=f"{settings.rerun_memory_limit_mb:g}MiB")


def compose(settings: ServiceSettings, backend: Backend | None = None, telemetry: TelemetrySink | None = None) -> Composition:
    """Build the service's parts; ``backend`` and ``telemetry``: given ones instead of the
    settings' (tests, benchmarks). The loop's sink is left to the manager."""
    arm = load_arm_model(settings.model_path)
    power = build_power_model(arm, settings.power_params_path)
    latch = FaultLatch()
    hand = primitive_from_dict(settings.hand_volume) if settings.hand_volume is not None else None
    collision = CollisionModel(arm, hand=hand)
    thermal = thermal_params(settings, power.params.b)
    safety = SafetyPipeline.for_arm(arm, collision=collision.copy(),
                                    collision_margin_m=settings.guard_margin_m,
                                    collision_lookahead_s=settings.guard_lookahead_s,
                                    health=default_health_guard(tuple(arm.joint_names),
                                                                health_limits(settings), thermal))
    backend = backend if backend is not None else build_backend(settings)
    if settings.sim_power_sensor and isinstance(backend, SimulatedPlant):
        from sim_backend.power_sensor import SimulatedPowerSensor

        backend.power_sensor = SimulatedPowerSensor(power)
    clock = RealTimeClock() if settings.realtime else SimulatedClock()
    base_config = LoopConfig(
        kp_nm_per_rad=settings.kp_nm_per_rad, kd_nm_s_per_rad=settings.kd_nm_s_per_rad,
        gravity_feedforward=settings.gravity_feedforward,
        integral=IntegralConfig(gain_nm_per_rad_s=settings.integral_gain_nm_per_rad_s),
        gravity_estimate=GravityEstimateConfig(enabled=settings.gravity_estimate))
    loop = ControlLoop(backend, arm, safety, latch, power, base_config, clock, sink=None)
    limits = AdmissionLimits(
        WorkspaceBox(tuple(settings.envelope_lower_m), tuple(settings.envelope_upper_m), settings.envelope_min_x_m),
        settings.ik_position_limit_m, settings.ik_orientation_limit_rad, settings.quaternion_norm_tolerance,
        IKOptions(restarts=settings.ik_restarts, stall_window=ADMISSION_IK_STALL_WINDOW), settings.collision_margin_m, settings.guard_margin_m,
        settings.guard_lookahead_s)
    actor, actor_error = load_service_actor(settings, arm)
    settings.runs_dir.mkdir(parents=True, exist_ok=True)
    (settings.runs_dir / "archives").mkdir(exist_ok=True)
    store = TrialStore(settings.runs_dir / "trials.sqlite")
    telemetry = telemetry if telemetry is not None else build_telemetry(settings, arm, power)
    return Composition(settings, arm, power, latch, hand, collision, thermal, safety, backend, clock, base_config,
                       loop, limits, actor, actor_error, store, telemetry, build_sync(settings))
