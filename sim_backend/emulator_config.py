"""Settings of the robot emulator (:class:`EmulatorConfig`), its timing and battery
constants, and its errors."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hw_interface import BackendError
from power.thermal import ThermalParams
from robot_link import hg_codec as hg
from robot_link.transport import LinkConfig
from sim_backend.plant import PlantSpec

#: Period of a physics step and of the LowState_ stream [s]: the MJCF timestep (0.002 s,
#: arm/models/g1_left_arm.xml) = the robot's ~500 Hz state rate (reference README).
STEP_PERIOD_S = 0.002
#: The service's control period in ns, the unit of a plant's ``command_delay_ticks`` (10 ms).
CONTROL_PERIOD_NS = 10_000_000
#: ``tick`` advance per step [ms] (tick counts milliseconds, reference README).
TICK_PER_STEP_MS = 2
#: Stiff hold of the emulated built-in controller (chosen, not identified): 150 N m/rad
#: gives < 0.03 rad of gravity sag on the shoulder; with 2 N m s/rad it is well damped and
#: stable at the 2 ms step (k_d dt / I < 1 for the wrist's ~0.005 kg m^2).
BUILTIN_HOLD_KP_NM_PER_RAD = 150.0
BUILTIN_HOLD_KD_NM_S_PER_RAD = 2.0
#: After falling this far behind its deadlines (CPU starvation) the emulator restarts its
#: schedule instead of bursting steps to catch up [s] (chosen: 10 steps).
MAX_LAG_S = 0.020
#: Default listen locator: loopback, zenoh's default port 7447.
DEFAULT_LISTEN_ENDPOINT = "tcp/127.0.0.1:7447"
#: Records kept for ``--record-out`` (chosen: 10 minutes of 100 Hz commands).
CLI_RECORD_COMMANDS = 60_000
#: Period of the emulated BmsState_ [s] (reference README: probes saw ~20 Hz).
BMS_PERIOD_S = 0.05
#: Emulated pack voltage [V] (an assumption of the emulator, not a G1 fact: a 12-cell
#: lithium pack at 4.2 V per cell).
BATTERY_VOLTAGE_V = 50.4
#: Emulated pack capacity [Wh] (assumption, 9 Ah at the voltage above).
BATTERY_CAPACITY_WH = 453.6
#: Default state of charge at start [%] (assumption: a charged robot).
DEFAULT_SOC_PCT = 90.0
#: MotorState_.mode written for the arm motors (1 = enabled, as commanded by the SDK).

#: The left arm's motor indices in LowState_/LowCmd_, and their number [-].
ARM_MOTORS = list(hg.LEFT_ARM_MOTOR_INDICES)
N_ARM = len(ARM_MOTORS)


class EmulatorError(BackendError):
    """Base class of the emulator's errors."""


class EmulatorConfigError(EmulatorError, ValueError):
    """An emulator setting is invalid.

    Attributes:
        setting: its name; value: the rejected value; reason: why.
    """

    def __init__(self, setting: str, value: object, reason: str) -> None:
        self.setting, self.value, self.reason = setting, value, reason
        super().__init__(f"{setting}={value!r}: {reason}")



@dataclass(frozen=True)
class EmulatorConfig:
    """Settings of :class:`RobotEmulator`.

    Attributes:
        link: Zenoh session (default: peer listening on :data:`DEFAULT_LISTEN_ENDPOINT`).
        key_prefix: zenoh-bridge-dds partition/scope prefixed to the topics, or None.
        q0_rad: initial pose [rad], (7,); default zeros (arm hanging).
        model_path: MJCF file; default the embedded arm model.
        builtin_kp_nm_per_rad, builtin_kd_nm_s_per_rad: built-in hold gains.
        mode_machine: LowState_.mode_machine (5 = 29-DOF, reference README).
        record_commands: keep timing records of the last N accepted commands (0: none).
        plant: how the emulated robot differs from the controller's model
            (``sim_backend.plant``); a randomised plant is realised once (episode 0).
            Payload, masses, passive joint terms and the torque scale act in the physics;
            the realised driver gains scale the commanded kp, kd; a command is applied
            ``command_delay_ticks`` x 10 ms after it arrived; the noise is on the published
            LowState_ q and dq (the drivers use the true state).
        winding_c: initial winding temperature per arm joint [degC], (joint index, value)
            pairs; the others start at ambient, every casing at its steady share of the
            winding's rise.
        motorstate_events: (joint index, bits, at_s): from ``at_s`` of simulated time on,
            that motor reports ``motorstate`` = bits.
        soc_pct: state of charge at start [%]; standby_w: power of the rest of the robot [W].
        waist_rad: waist yaw, roll, pitch the robot reports [rad].
        pelvis_rpy_rad: roll, pitch, yaw of the pelvis IMU [rad].
        thermal: thermal model parameters (default: the service's defaults on the shipped
            power parameters' copper coefficients).
    """

    link: LinkConfig = field(default_factory=lambda: LinkConfig(mode="peer",
                                                                 listen_endpoints=(DEFAULT_LISTEN_ENDPOINT,)))
    key_prefix: str | None = None
    q0_rad: tuple[float, ...] | None = None
    model_path: str | None = None
    builtin_kp_nm_per_rad: float = BUILTIN_HOLD_KP_NM_PER_RAD
    builtin_kd_nm_s_per_rad: float = BUILTIN_HOLD_KD_NM_S_PER_RAD
    mode_machine: int = hg.MODE_MACHINE_29DOF
    record_commands: int = 0
    plant: PlantSpec | None = None
    winding_c: tuple[tuple[int, float], ...] = ()
    motorstate_events: tuple[tuple[int, int, float], ...] = ()
    soc_pct: float = DEFAULT_SOC_PCT
    standby_w: float = 0.0
    waist_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    pelvis_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    thermal: ThermalParams | None = None

    def __post_init__(self) -> None:
        if self.q0_rad is not None:
            q0 = np.asarray(self.q0_rad, dtype=float)
            if q0.shape != (N_ARM,) or not np.all(np.isfinite(q0)):
                raise EmulatorConfigError("q0_rad", self.q0_rad, f"need {N_ARM} finite joint positions")
            object.__setattr__(self, "q0_rad", tuple(float(v) for v in q0))
        for name in ("builtin_kp_nm_per_rad", "builtin_kd_nm_s_per_rad"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise EmulatorConfigError(name, v, "need a finite gain >= 0")
        if not (0 <= int(self.mode_machine) <= 255):
            raise EmulatorConfigError("mode_machine", self.mode_machine, "uint8")
        if self.record_commands < 0:
            raise EmulatorConfigError("record_commands", self.record_commands, "need >= 0")
        for i, c in self.winding_c:
            if not (0 <= int(i) < N_ARM and np.isfinite(c) and -40.0 <= c <= 200.0):
                raise EmulatorConfigError("winding_c", (i, c), f"need a joint index < {N_ARM} and -40..200 degC")
        for i, bits, at_s in self.motorstate_events:
            if not (0 <= int(i) < N_ARM and 0 <= int(bits) <= 0xFFFFFFFF and np.isfinite(at_s) and at_s >= 0):
                raise EmulatorConfigError("motorstate_events", (i, bits, at_s),
                                          f"need a joint index < {N_ARM}, a uint32 and a time >= 0 s")
        if not (0.0 <= self.soc_pct <= 100.0):
            raise EmulatorConfigError("soc_pct", self.soc_pct, "need a percentage")
        if not (np.isfinite(self.standby_w) and self.standby_w >= 0):
            raise EmulatorConfigError("standby_w", self.standby_w, "need a finite power >= 0 W")
        for name in ("waist_rad", "pelvis_rpy_rad"):
            v = np.asarray(getattr(self, name), float)
            if v.shape != (3,) or not np.all(np.isfinite(v)) or np.any(np.abs(v) > np.pi):
                raise EmulatorConfigError(name, getattr(self, name), "need 3 finite angles in [-pi, pi] rad")
        if self.key_prefix is not None:
            try:
                hg.key_expr(hg.TOPIC_LOWSTATE, scope=self.key_prefix)
            except hg.KeyExprError as exc:
                raise EmulatorConfigError("key_prefix", self.key_prefix, str(exc)) from exc

    def key(self, topic: str) -> str:
        return hg.key_expr(topic, scope=self.key_prefix)

