"""Service settings: a TOML file and ``G1REACH_*`` environment variables (pydantic-settings).

Precedence: explicit overrides (CLI flags) > environment > TOML file > defaults.
Every field carries its unit and default in its description; ``g1reach serve --help``
and ``deploy/g1reach.example.toml`` list them.
"""

from __future__ import annotations

import ipaddress
import json
import os
import typing
from pathlib import Path
from typing import Literal

from policy_runtime.energy_plan import DEFAULT_MAX_DURATION_S
from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict, TomlConfigSettingsSource


class UnsafeSettingsError(ValueError):
    """Settings that are refused outside local use (carries the setting and the reason)."""

    def __init__(self, setting: str, reason: str) -> None:
        self.setting, self.reason = setting, reason
        super().__init__(f"refusing setting {setting}: {reason}")


#: Shortest accepted bearer token [characters] (16 characters of a random token: >= 64
#: bits from a hex alphabet; OWASP's session-id guidance asks for at least 64 bits).
MIN_TOKEN_CHARS = 16


def _is_secret(annotation) -> bool:
    """A field whose value is a secret (``SecretStr``, optional or not): kept out of dumps."""
    return annotation is SecretStr or SecretStr in typing.get_args(annotation)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class ServiceSettings(BaseSettings):
    """Settings of ``g1reach serve``."""

    # hide_input_in_errors: a refused start-up names the setting and the reason, never the
    # values given (pydantic prints ``input_value=`` otherwise: the tokens, into journald)
    model_config = SettingsConfigDict(env_prefix="G1REACH_", extra="forbid", validate_default=True,
                                      hide_input_in_errors=True)

    # --- network and security
    host: str = Field("127.0.0.1", description="bind address; loopback unless a token is set")
    port: int = Field(8000, ge=1, le=65535, description="HTTP port")
    token: SecretStr | None = Field(None, description="client bearer token for every endpoint that moves the arm or changes state (and, off loopback, the read endpoints); default none: loopback only, and any local process may move the arm")
    operator_token: SecretStr | None = Field(None, description="operator bearer token, needed for /reset, /engage and /release (a client cannot clear its own trips); also accepted by /stop and the read endpoints; required when token is set")
    max_body_bytes: int = Field(16_384, ge=256, description="largest accepted request body [bytes]")
    # --- robot / simulation
    backend: Literal["mujoco", "kinematic", "zenoh"] = Field("mujoco", description="robot backend")
    realtime: bool = Field(True, description="100 Hz wall-clock loop (false: lock-step simulation as fast as possible)")
    model_path: Path | None = Field(None, description="arm model (MJCF/URDF); default: the embedded G1 left arm")
    power_params_path: Path | None = Field(None, description="power-model parameter file; default: the paper's tab:energy_params")
    zenoh_connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"], description="Zenoh endpoints to connect to")
    zenoh_listen: list[str] = Field(default_factory=list, description="Zenoh endpoints to listen on")
    zenoh_key_prefix: str = Field("", description="zenoh-bridge-dds partition/scope prefix of the rt/* keys")
    zenoh_command_topic: Literal["arm_sdk", "lowcmd"] = Field("arm_sdk", description="rt/arm_sdk (blended) or rt/lowcmd")
    plant_path: Path | None = Field(None, description="MuJoCo backend: plant specification TOML (payload, model error, driver, delay, noise; sim_backend.plant); default: the nominal plant")
    auto_engage: bool | None = Field(None, description="engage the arm without POST /engage (default: true on the simulation backends, false on the robot)")
    control_cpus: list[int] | None = Field(None, min_length=1, description="CPUs the control thread is pinned to (sched_setaffinity of that thread only; e.g. one isolated with isolcpus= on the robot PC, the rest of the service elsewhere via the unit's CPUAffinity=); default: not pinned")
    realtime_priority: int | None = Field(None, ge=1, le=99, description="SCHED_FIFO priority of the control thread (needs LimitRTPRIO in the unit, deploy/g1reach.service; refused: logged, normal priority); default: none")
    sim_power_sensor: bool = Field(False, description="MuJoCo: report a synthetic measured power (1 Hz, 1.07 W noise) as an identification test source")
    # --- control
    policy_path: Path | None = Field(None, description="frozen actor (.pt with its .json card); default: the shipped policy")
    default_controller: Literal["policy", "minjerk", "optimal", "min_energy"] = Field("min_energy", description="controller when a request names none (min_energy: the minimum-energy plan, policy_runtime.energy_plan; README, Energy against time)")
    min_energy_goal_posture: bool = Field(True, description="a min_energy reach ends in the cheapest posture of the target pose's self-motion (the motion to it plus 0.3 s of holding it, by the planner's estimate; policy_runtime.energy_plan.goal_posture) where it saves >= 2 %; false: the IK's posture nearest the start, as every other controller")
    default_max_duration_s: float = Field(DEFAULT_MAX_DURATION_S, ge=0.5, le=30, description="a reach's longest duration to settled when the request names none [s] (chosen from the energy-duration curve: policy_runtime.energy_plan.planner.DEFAULT_MAX_DURATION_S)")
    optimal_budget_s: float = Field(5.0, gt=0, le=25, description="the optimal controller's planning budget at admission [s]: IPOPT's wall-time cap; without a plan in time the reach runs min-jerk and says so (chosen: the oracle's solves take 0.8-12 s at 20 intervals on this 2-core VM, median ~3 s; below the 30 s admission timeout)")
    optimal_intervals: int = Field(12, ge=4, le=60, description="shooting intervals of the optimal controller's plan [-] (policy_runtime.oracle; fewer: faster, coarser)")
    oracle_compile_dir: Path | None = Field(None, description="compile the optimal planner's functions once and keep them here (a C compiler, ~3 min the first time; ~5x faster solves); none: CasADi's virtual machine")
    kp_nm_per_rad: float = Field(50.0, ge=0, description="driver position gain [N m/rad] (paper: 50)")
    kd_nm_s_per_rad: float = Field(1.5, ge=0, description="driver velocity gain [N m s/rad] (paper: 1.5)")
    gravity_feedforward: bool = Field(True, description="add the model gravity torque as feed-forward (paper: no; ours: yes, removes the k_p = 50 sag)")
    default_timeout_s: float = Field(3.0, gt=0, le=30, description="trial timeout [s] (paper: T = 300 steps = 3 s)")
    default_position_tolerance_m: float = Field(0.04, gt=0, le=0.2, description="success position tolerance [m] (paper: 0.04)")
    default_orientation_tolerance_rad: float = Field(0.15, gt=0, le=1.0, description="success orientation tolerance [rad] (paper: 0.15)")
    settle: bool = Field(True, description="a reach goes on after the first entry until the arm has settled (false: the paper's stop at first entry)")
    settle_position_tolerance_m: float = Field(0.005, gt=0, le=0.2, description="settle position tolerance [m]")
    settle_orientation_tolerance_rad: float = Field(0.02618, gt=0, le=1.0, description="settle orientation tolerance [rad] (1.5 deg)")
    settle_timeout_s: float = Field(3.0, gt=0, le=30, description="longest settle after the first entry [s]")
    integral_gain_nm_per_rad_s: float = Field(150.0, ge=0, le=1000, description="integral action on the joint error to the reference [N m/(rad s)] (0: off; paper: none)")
    gravity_estimate: bool = Field(True, description="fit the carried load (link-mass error, payload and its offset) to the holding torque at each reach's still start and feed its gravity forward (policy_runtime.gravity_estimate; with gravity_feedforward; paper: none)")
    # --- admission
    envelope_lower_m: tuple[float, float, float] = Field((0.05, -0.15, -0.05), description="envelope box lower corner, pelvis frame [m]")
    envelope_upper_m: tuple[float, float, float] = Field((0.55, 0.55, 0.55), description="envelope box upper corner, pelvis frame [m]")
    envelope_min_x_m: float = Field(0.10, description="minimum forward distance x [m] (paper sec:workspace: 0.1)")
    ik_position_limit_m: float = Field(0.02, gt=0, description="largest admitted full-pose IK position residual [m] (paper: 2 cm)")
    ik_orientation_limit_rad: float = Field(0.10, gt=0, description="largest admitted full-pose IK orientation residual [rad]")
    ik_restarts: int = Field(30, ge=0, le=200, description="IK random restarts (paper: 30)")
    quaternion_norm_tolerance: float = Field(0.01, gt=0, le=0.2, description="accepted | ||q|| - 1 | before normalising [-]")
    # --- collisions (arm.collision, safety.proximity)
    collision_margin_m: float = Field(0.015, ge=0, le=0.2, description="admission: clearance of the IK solution and of every step of the planned path from the body and the scene [m] (guard margin + 10 mm of tracking error)")
    guard_margin_m: float = Field(0.005, ge=0, le=0.2, description="runtime proximity guard: safe stop when the arm closes in below this distance [m]")
    guard_lookahead_s: float = Field(0.1, ge=0, le=1.0, description="runtime proximity guard: prediction horizon at the measured joint speeds [s] (the safe stop's braking time)")
    hand_volume: dict | None = Field(None, description="hand/gripper volume on left_wrist_yaw_link, in its frame, as a scene primitive's JSON (e.g. {\"name\": \"gripper\", \"type\": \"capsule\", \"from_m\": [0.07, 0, 0], \"to_m\": [0.2, 0, 0], \"radius_m\": 0.05}); default: the smallest box holding the G1's rubber hand mesh, + 2 mm (arm/models/g1_body_collision.json, scripts/derive_g1_collision.py)")
    # --- robot health (safety.health, power.thermal; defaults justified in safety.health)
    winding_warn_c: float = Field(90.0, gt=0, le=150, description="refuse new reaches (409 motor_hot) when a winding is this hot [degC] (NVIDIA's G1 deployment warns at 90)")
    winding_stop_c: float = Field(110.0, gt=0, le=150, description="safe stop and latch motor_overheat at this winding temperature [degC] (10 K below the SDK's 120 degC termination)")
    casing_warn_c: float = Field(75.0, gt=0, le=150, description="refuse new reaches when a casing is this hot [degC]")
    casing_stop_c: float = Field(80.0, gt=0, le=150, description="safe stop at this casing temperature [degC] (5 K below the SDK's 85 degC termination)")
    temperature_clear_margin_c: float = Field(5.0, gt=0, le=50, description="a temperature warning clears this far below its level [K] (NVIDIA: warn 90, clear 85)")
    battery_min_soc_pct: float = Field(25.0, ge=0, le=100, description="refuse new reaches (409 battery_low) below this state of charge [%] (the SDK stops at 20)")
    robot_mode_machine: int = Field(5, ge=0, le=255, description="robot type the arm model is for (LowState_.mode_machine: 5 = 29-DoF G1); another one is never engaged")
    waist_tolerance_rad: float = Field(0.01, gt=0, le=0.5, description="largest |waist angle| the robot may report (the arm model assumes 0) before reaches are refused / stopped [rad]")
    pelvis_tilt_tolerance_rad: float = Field(0.1, gt=0, le=1.0, description="largest pelvis tilt from the vertical (IMU) before reaches are refused / stopped [rad]")
    thermal_ambient_c: float = Field(25.0, ge=-40, le=80, description="thermal model: ambient temperature [degC] (assumption)")
    thermal_resistance_k_per_w: float = Field(4.0, gt=0, le=100, description="thermal model: winding-to-ambient resistance [K/W] (assumption, power.thermal)")
    thermal_time_constant_s: float = Field(180.0, gt=0, le=36_000, description="thermal model: winding time constant [s] (assumption, power.thermal)")
    thermal_casing_fraction: float = Field(0.6, gt=0, le=1, description="thermal model: casing rise / winding rise at steady state [1] (assumption)")
    thermal_casing_time_constant_s: float = Field(600.0, gt=0, le=36_000, description="thermal model: casing time constant [s] (assumption)")
    cool_down: bool = Field(True, description="when a joint is at its warning level and the pose the arm holds would keep it there, move the arm to cool_down_q_rad (a recorded trial, purpose cool_down) and hold it there while it cools")
    cool_down_q_rad: list[float] = Field([0.2, 0.25, 0.0, 0.0, 0.0, 0.0, 0.0], min_length=7, max_length=7, description="the cool-down pose, 7 joint angles [rad]: upper arm hanging just behind vertical, forearm forward (gravity copper loss 2.46 W, shoulder pitch 0.53 W, vs 13.5 W and 11.2 W at the thermal benchmark's raised pose; 3.6 cm from the torso; hand (0.155, 0.206, 0.069) m pelvis; measured with arm.collision and the power model, service.cooling)")
    standby_power_w: float = Field(0.0, ge=0, le=2000, description="the rest of the robot's draw from the battery while the arm reaches [W]: the battery energy per reach adds it x duration (power.metrics; default 0: the arm alone; measure it on the robot from rt/lf/bmsstate, README Energy metrics)")
    battery_voltage_v_per_count: float = Field(0.001, description="rt/lf/bmsstate: volts per count of bmsvoltage[0] (default: the emulator's mV; read the robot's scale from a recording)")
    battery_current_a_per_count: float = Field(0.001, description="rt/lf/bmsstate: amperes per count of current, signed so that a discharge is positive (default: the emulator's mA)")
    # --- trials and storage
    runs_dir: Path = Field(Path("runs"), description="trial records (SQLite) and MCAP archives, under the working directory")
    queue_size: int = Field(4, ge=0, le=64, description="admitted trials that may wait behind the running one")
    telemetry: bool = Field(True, description="write an MCAP archive per trial")
    telemetry_process: bool = Field(True, description="run telemetry (FK for drawing, encoding, MCAP, rerun) in its own process behind a shared-memory ring (false: a thread of the service process, sharing its GIL; for comparisons)")
    archive_max_mb: float | None = Field(2000.0, gt=0, description="largest total size of the archive directory [MB]; the oldest archives are pruned (None: unbounded)")
    archive_max_age_days: float | None = Field(30.0, gt=0, description="archives older than this are pruned [days] (None: unbounded)")
    trials_max_rows: int | None = Field(100_000, ge=100, description="most trial records kept in SQLite; the oldest finished ones are deleted (None: unbounded)")
    disk_min_free_mb: float = Field(500.0, ge=0, description="admission refuses a reach while the runs directory's file system has less free space [MB]")
    rerun: bool = Field(True, description="serve live telemetry to a rerun viewer over gRPC")
    rerun_grpc_port: int = Field(9876, ge=1, le=65535, description="rerun gRPC server port (on `host`; taken by another process: rerun off, said at start-up)")
    rerun_memory_limit_mb: float = Field(64.0, gt=0, le=4096, description="live rerun server's buffer for a late viewer [MiB]: a window of the most recent trials, oldest dropped first (process memory stays bounded)")
    # --- the fleet archive (telemetry.sync, docs/fleet.md); credentials: boto3's own chain only
    robot_id: str | None = Field(None, description="this robot's id in the fleet archive (bucket keys robots/<robot_id>/..., the archive's foxglove deviceId): 1-64 letters, digits, '.', '_', '-'; required by sync_enabled")
    robot_name: str | None = Field(None, max_length=128, description="this robot's human name (the archive's foxglove deviceName); default: robot_id")
    sync_enabled: bool = Field(False, description="upload every closed MCAP archive to sync_bucket_url in a background process (never on the control thread); local retention then deletes only archives whose upload is verified")
    sync_bucket_url: str | None = Field(None, description="fleet archive, s3://<bucket>[/<prefix>]; required by sync_enabled")
    sync_endpoint_url: str | None = Field(None, description="S3 endpoint of a non-AWS store (MinIO, Ceph, ...), e.g. http://nas:9000; default: boto3's (AWS_ENDPOINT_URL, the profile's, else AWS). Never credentials in it")
    sync_profile: str | None = Field(None, description="named boto3 profile (~/.aws/config) whose credentials the uploader uses; default: boto3's chain (AWS_* environment, AWS_PROFILE, instance role). Credentials are never settings")
    sync_region: str | None = Field(None, description="bucket region; default: the boto3 chain's, else us-east-1")
    sync_interval_s: float = Field(10.0, gt=0, le=3600, description="pause between two scans of the archive folder for closed archives [s]")
    sync_backoff_max_s: float = Field(300.0, gt=0, le=86_400, description="longest pause between retries while the store is unreachable [s] (the pause doubles from sync_interval_s)")
    sync_multipart_threshold_bytes: int = Field(8 * 1024 * 1024, ge=5 * 1024 * 1024, description="archives at least this large are uploaded in parts [bytes] (boto3's TransferConfig default, 8 MiB; S3's smallest part is 5 MiB)")
    sync_multipart_chunk_bytes: int = Field(8 * 1024 * 1024, ge=5 * 1024 * 1024, description="size of one part of a multipart upload [bytes] (boto3's default, 8 MiB)")
    sync_delete_after_verify: bool = Field(False, description="delete a local archive as soon as its upload is verified (false: keep it until the size/age retention wants the room)")

    @field_validator("plant_path")
    @classmethod
    def _plant(cls, v: Path | None) -> Path | None:
        if v is not None:
            from sim_backend.plant import load_plant

            if not Path(v).is_file():
                raise ValueError(f"plant file not found: {v}")
            load_plant(v)  # a bad plant file refuses start-up with its key and reason (PlantSpecError)
        return v

    @field_validator("hand_volume")
    @classmethod
    def _hand(cls, v: dict | None) -> dict | None:
        if v is not None:
            from arm.collision import primitive_from_dict

            primitive_from_dict(v)  # a bad volume refuses start-up with its field and reason
        return v

    @field_validator("runs_dir")
    @classmethod
    def _runs_dir(cls, v: Path) -> Path:
        return v if v.is_absolute() else Path(os.getcwd()) / v

    @model_validator(mode="after")
    def _refuse_unsafe(self) -> "ServiceSettings":
        token, operator = self.secret("token"), self.secret("operator_token")
        if not is_loopback(self.host) and not token:
            raise UnsafeSettingsError("host", f"binding to {self.host} (not loopback) needs a token")
        if token is not None and len(token) < MIN_TOKEN_CHARS:
            raise UnsafeSettingsError("token", f"a bearer token must have at least {MIN_TOKEN_CHARS} characters")
        if token is not None and operator is None:
            raise UnsafeSettingsError("operator_token", "a client token needs a separate operator token for /reset")
        if operator is not None and (len(operator) < MIN_TOKEN_CHARS or operator == token):
            raise UnsafeSettingsError("operator_token", f"need at least {MIN_TOKEN_CHARS} characters, "
                                      "different from the client token")
        if self.plant_path is not None and self.backend != "mujoco":
            raise UnsafeSettingsError("plant_path", f"a plant specification needs the mujoco backend, not {self.backend}")
        if self.winding_stop_c >= 120.0 or self.casing_stop_c >= 85.0:
            raise UnsafeSettingsError("winding_stop_c/casing_stop_c", "our stop must come before the SDK's own "
                                      "termination (120 degC winding, 85 degC casing)")
        for warn, stop in (("winding_warn_c", "winding_stop_c"), ("casing_warn_c", "casing_stop_c")):
            if getattr(self, warn) >= getattr(self, stop):
                raise UnsafeSettingsError(warn, f"must be below {stop} ({getattr(self, warn)} >= {getattr(self, stop)})")
        self._check_sync()
        lo, hi = self.envelope_lower_m, self.envelope_upper_m
        if not all(h > l for l, h in zip(lo, hi)):
            raise UnsafeSettingsError("envelope", f"upper {hi} must exceed lower {lo} on every axis")
        return self

    def _check_sync(self) -> None:
        """The fleet-archive settings: a valid robot id and bucket URL, no credentials in the endpoint."""
        from urllib.parse import urlsplit

        from telemetry.bucket import BucketError, BucketURL, check_robot_id

        try:
            if self.robot_id is not None:
                check_robot_id(self.robot_id)
            if self.sync_bucket_url is not None:
                BucketURL.parse(self.sync_bucket_url)
        except BucketError as exc:
            raise UnsafeSettingsError(exc.field if exc.field != "bucket_url" else "sync_bucket_url", exc.why) from exc
        if self.sync_endpoint_url is not None:
            parts = urlsplit(self.sync_endpoint_url)
            if parts.scheme not in ("http", "https") or not parts.hostname:
                raise UnsafeSettingsError("sync_endpoint_url", "an http(s)://host[:port] URL")
            if parts.username or parts.password:  # would reach the archive's settings record and the logs
                raise UnsafeSettingsError("sync_endpoint_url", "credentials go through boto3's chain (AWS_* "
                                          "environment, a profile), never in the URL")
        if self.sync_enabled and (self.sync_bucket_url is None or self.robot_id is None):
            raise UnsafeSettingsError("sync_enabled", "needs sync_bucket_url and robot_id")

    def secret(self, name: str) -> str | None:
        """The value of the secret setting ``name`` (``token``, ``operator_token``), or None."""
        v = getattr(self, name)
        return None if v is None else v.get_secret_value()

    def public_dict(self) -> dict:
        """The settings as JSON values without any secret field (what an archive records:
        a reader of the archive learns which settings were set, never a token)."""
        secret = {k for k, f in type(self).model_fields.items() if _is_secret(f.annotation)}
        return json.loads(self.model_dump_json(exclude=secret))

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings, file_secret_settings):
        toml = os.environ.get("G1REACH_CONFIG_FILE")
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        if toml:
            sources.append(TomlConfigSettingsSource(settings_cls, toml_file=Path(toml)))
        return tuple(sources)


def load_settings(config_file: str | Path | None = None, **overrides) -> ServiceSettings:
    """Settings from defaults, an optional TOML file, the environment and explicit overrides."""
    clean = {k: v for k, v in overrides.items() if v is not None}
    if config_file is not None:
        if not Path(config_file).is_file():
            raise FileNotFoundError(f"config file not found: {config_file}")
        os.environ["G1REACH_CONFIG_FILE"] = str(config_file)
    try:
        return ServiceSettings(**clean)
    finally:
        if config_file is not None:
            os.environ.pop("G1REACH_CONFIG_FILE", None)


def health_limits(settings: ServiceSettings):
    """The :class:`safety.health.HealthLimits` of ``settings``."""
    from safety.health import HealthLimits

    return HealthLimits(settings.winding_warn_c, settings.winding_stop_c, settings.casing_warn_c, settings.casing_stop_c,
                        settings.temperature_clear_margin_c, settings.battery_min_soc_pct, settings.robot_mode_machine,
                        settings.waist_tolerance_rad, settings.pelvis_tilt_tolerance_rad)


def thermal_params(settings: ServiceSettings, copper_w_per_nm2):
    """The :class:`power.thermal.ThermalParams` of ``settings`` on the power model's b [W/(N m)^2]."""
    from power.thermal import ThermalParams

    return ThermalParams(tuple(float(v) for v in copper_w_per_nm2), settings.thermal_ambient_c,
                         settings.thermal_resistance_k_per_w, settings.thermal_time_constant_s,
                         settings.thermal_casing_fraction, settings.thermal_casing_time_constant_s)
