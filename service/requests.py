"""What a reach request is, and the backend a service runs on (``service.trials`` uses both).

:class:`ReachRequest` is a validated ``POST /reach`` (the HTTP schema is
``service.schemas.ReachBody``); ``Job`` is an admitted one waiting for, or owning, the
control thread; :func:`build_backend` makes the backend the settings name.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import threading
from dataclasses import dataclass, field
from pathlib import Path

from arm import load_arm_model
from hw_interface import Backend
from policy_runtime.controllers import ReachTarget
from service.settings import ServiceSettings


@dataclass(frozen=True)
class ReachRequest:
    """A validated reach request (see ``service.schemas.ReachBody`` for the HTTP schema)."""

    position_m: list[float]
    orientation_wxyz: list[float]
    frame: str = "pelvis"
    controller: str | None = None
    position_tolerance_m: float | None = None
    orientation_tolerance_rad: float | None = None
    timeout_s: float | None = None
    dry_run: bool = False
    settle: bool | None = None
    settle_position_tolerance_m: float | None = None
    settle_orientation_tolerance_rad: float | None = None
    settle_timeout_s: float | None = None
    preempt: bool = False
    obstacles: tuple = ()  # scene primitives' JSON (with optional ttl_s), put into the scene when admitted
    purpose: str = "client"  # "cool_down": the service's own reach to its cool-down pose (service.cooling)
    max_duration_s: float | None = None  # to settled [s]; None: the setting default_max_duration_s
    ik_seed_rad: tuple | None = None  # the IK's first guess [rad] (7,); None: the arm's state at the start

    def fingerprint(self) -> str:
        d = dataclasses.asdict(self)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


@dataclass
class Job:
    trial_id: str
    request: ReachRequest
    target: ReachTarget
    controller: str
    cancel: threading.Event = field(default_factory=threading.Event)
    interrupt_requested_tick: int | None = None  # last tick handed to telemetry when cancel/stop came
    preempted_by: str | None = None  # the trial that replaced this one (POST /reach with preempt)
    archive: Path | None = None  # its MCAP file, set when it starts
    telemetry_errors: list = field(default_factory=list)
    fault_generation: int = 0  # FaultLatch.generation at the request: another one at its start aborts it


def build_backend(settings: ServiceSettings) -> Backend:
    if settings.backend == "mujoco":
        from sim_backend.mujoco_backend import MujocoBackend

        plant = None
        if settings.plant_path is not None:
            from sim_backend.plant import load_plant

            plant = load_plant(settings.plant_path)
        return MujocoBackend(settings.model_path, plant=plant)
    if settings.backend == "kinematic":
        from sim_backend.kinematic import KinematicBackend

        return KinematicBackend(load_arm_model(settings.model_path))
    if settings.backend == "zenoh":
        from robot_link.bms_codec import BatteryScale
        from robot_link.link_config import RobotLinkConfig
        from robot_link.robot_backend import ZenohRobotBackend

        cfg = RobotLinkConfig(connect_endpoints=tuple(settings.zenoh_connect), listen_endpoints=tuple(settings.zenoh_listen),
                              key_prefix=settings.zenoh_key_prefix or None,  # "" (the default): no prefix
                              command_topic=settings.zenoh_command_topic,
                              weight_path=str(settings.runs_dir / "arm_sdk_weight.bin"),
                              battery_scale=BatteryScale(settings.battery_voltage_v_per_count,
                                                         settings.battery_current_a_per_count))
        return ZenohRobotBackend(cfg)
    raise ValueError(f"unknown backend {settings.backend!r}")
