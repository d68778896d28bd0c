"""Settings of the robot link (:class:`RobotLinkConfig`) and their defaults: endpoints,
topics, the stale/outage limits, the arm_sdk ramp and its hold gains, the reset
tolerance. Validated on construction (``robot_link.transport.LinkConfigError``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from robot_link import bms_codec as bms
from robot_link import hg_codec as hg
from robot_link.transport import LinkConfig, LinkConfigError

# --------------------------------------------------------------------------------------
# Constants
# --------------------------------------------------------------------------------------

#: Zenoh's default port is 7447 (zenoh docs); loopback: nothing leaves the machine.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: Command topics by short name (reference README: rt/arm_sdk blends into the built-in
#: controller, rt/lowcmd needs it released).
COMMAND_TOPICS: dict[str, str] = {"arm_sdk": hg.TOPIC_ARM_SDK, "lowcmd": hg.TOPIC_LOWCMD}
#: MotorCmd_.mode of an enabled motor (Unitree SDK2 G1 examples: 1 = enable, 0 = disable).
MOTOR_MODE_ENABLE = 1
#: Control period of the 100 Hz loop [s] (paper sec:mdp).
CONTROL_PERIOD_S = 0.01
#: Age beyond which the latest sample counts as stale [s]: 3 control periods, the value of
#: ``safety.guards.STALE_STATE_MAX_AGE_S`` (not imported: safety is a layer above).
STALE_LIMIT_S = 0.030
#: A gap in the state stream this long is an outage (robot, bridge or link restarted) after
#: which the arm_sdk weight must be ramped in again [s] (chosen: 10 control periods, well
#: above scheduling jitter, far below a restart).
OUTAGE_S = 0.100
#: arm_sdk weight ramp duration [s] (chosen: slow enough that the hand-over from the
#: built-in controller is smooth, short enough not to delay a trial).
ARM_SDK_RAMP_S = 1.0
#: Hold gains used during the arm_sdk ramps: the paper's deployment gains
#: (sec:mujoco_validation, k_p 50 N m/rad, k_d 1.5 N m s/rad; policy_runtime.loop).
HOLD_KP_NM_PER_RAD = 50.0
HOLD_KD_NM_S_PER_RAD = 1.5
#: reset(q) accepts a measured q this close to the request, per joint [rad] (chosen: the
#: joint-limit watchdog margin of safety.guards, 0.05 rad; larger gaps need a motion).
RESET_TOLERANCE_RAD = 0.05
#: Wildcard addresses that would listen on every interface (refused for the robot link).
_WILDCARD_HOSTS = ("0.0.0.0", "[::]", "::")



def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise LinkConfigError(name, value, "must be a finite number > 0")


@dataclass(frozen=True)
class RobotLinkConfig:
    """Settings of ``robot_link.robot_backend.ZenohRobotBackend``.

    Attributes:
        mode: Zenoh session mode, "peer" or "client".
        listen_endpoints: locators to listen on (a given interface address, or a wildcard
            address bound to one interface with ``#iface=NAME``; a bare wildcard such as
            ``tcp/0.0.0.0:7447`` is refused); default none.
        connect_endpoints: locators to connect to, e.g. the bridge on the robot PC;
            default :data:`DEFAULT_ENDPOINT` (loopback).
        key_prefix: zenoh-bridge-dds partition or ``--scope`` prefixed to every topic
            (``P/rt/lowstate``), or None.
        command_topic: "arm_sdk" (default, blended) or "lowcmd" (built-in released).
        stale_limit_s: a sample older than this counts as stale [s] (stats,
            ``ZenohRobotBackend.wait_for_state``); default :data:`STALE_LIMIT_S`.
        outage_s: a gap in the state stream this long is counted as an outage, and a
            state this old stops a blocking ramp [s]; default :data:`OUTAGE_S`.
        arm_sdk_ramp_s: default ramp duration [s]; default :data:`ARM_SDK_RAMP_S`.
        motor_mode: MotorCmd_.mode of the arm motors; default :data:`MOTOR_MODE_ENABLE`.
        dt_s: control period [s]; also the period of the ramp's hold commands.
        hold_kp_nm_per_rad, hold_kd_nm_s_per_rad: gains of the ramp's hold commands.
        reset_tolerance_rad: accepted gap of ``ZenohRobotBackend.reset`` [rad].
        stamp_command_seq: write the command sequence number to LowCmd_.reserve[0].
        connect_timeout_ms: per-attempt connect timeout (None: zenoh's default).
        weight_path: file that keeps the last sent blend weight across restarts of this
            process (:mod:`robot_link.weight_file`); None: the weight starts at 0.
        battery_scale: raw ``BmsState_`` counts to volts and amperes
            (:class:`robot_link.bms_codec.BatteryScale`; default the emulator's mV / mA, to be
            checked against a recording of the robot).
    """

    mode: str = "peer"
    listen_endpoints: tuple[str, ...] = ()
    connect_endpoints: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    key_prefix: str | None = None
    command_topic: str = "arm_sdk"
    stale_limit_s: float = STALE_LIMIT_S
    outage_s: float = OUTAGE_S
    arm_sdk_ramp_s: float = ARM_SDK_RAMP_S
    motor_mode: int = MOTOR_MODE_ENABLE
    dt_s: float = CONTROL_PERIOD_S
    hold_kp_nm_per_rad: float = HOLD_KP_NM_PER_RAD
    hold_kd_nm_s_per_rad: float = HOLD_KD_NM_S_PER_RAD
    reset_tolerance_rad: float = RESET_TOLERANCE_RAD
    stamp_command_seq: bool = True
    connect_timeout_ms: int | None = None
    weight_path: str | None = None
    battery_scale: bms.BatteryScale = bms.EMULATOR_SCALE
    _link: LinkConfig = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        link = LinkConfig(mode=self.mode, listen_endpoints=self.listen_endpoints,
                          connect_endpoints=self.connect_endpoints, connect_timeout_ms=self.connect_timeout_ms)
        object.__setattr__(self, "listen_endpoints", link.listen_endpoints)
        object.__setattr__(self, "connect_endpoints", link.connect_endpoints)
        object.__setattr__(self, "_link", link)
        for locator in link.listen_endpoints:
            address, _, metadata = locator.partition("/")[2].partition("#")
            if address.rpartition(":")[0] in _WILDCARD_HOSTS and "iface=" not in metadata:
                raise LinkConfigError("listen_endpoints", locator,
                                      "listen on a given interface address (or add #iface=NAME), not all interfaces")
        if self.command_topic not in COMMAND_TOPICS:
            raise LinkConfigError("command_topic", self.command_topic, f"must be one of {tuple(COMMAND_TOPICS)}")
        if self.key_prefix is not None:
            try:
                hg.key_expr(hg.TOPIC_LOWSTATE, scope=self.key_prefix)
            except hg.KeyExprError as exc:
                raise LinkConfigError("key_prefix", self.key_prefix, str(exc)) from exc
        for name in ("stale_limit_s", "outage_s", "dt_s", "reset_tolerance_rad"):
            _positive(name, getattr(self, name))
        if not (math.isfinite(self.arm_sdk_ramp_s) and self.arm_sdk_ramp_s >= 0):
            raise LinkConfigError("arm_sdk_ramp_s", self.arm_sdk_ramp_s, "must be a finite number >= 0")
        for name in ("hold_kp_nm_per_rad", "hold_kd_nm_s_per_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise LinkConfigError(name, value, "must be a finite gain >= 0")
        if not (isinstance(self.motor_mode, int) and 0 <= self.motor_mode <= 255):
            raise LinkConfigError("motor_mode", self.motor_mode, "must be an integer in [0, 255] (uint8)")

    @property
    def link(self) -> LinkConfig:
        """The transport settings (multicast and gossip scouting off)."""
        return self._link

    def key(self, topic: str) -> str:
        """Zenoh key of DDS topic ``topic`` under :attr:`key_prefix`."""
        return hg.key_expr(topic, scope=self.key_prefix)

    @property
    def command_key(self) -> str:
        """Zenoh key the commands are published on."""
        return self.key(COMMAND_TOPICS[self.command_topic])
