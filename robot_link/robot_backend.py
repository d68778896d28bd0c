"""The G1 left arm over Zenoh (zenoh-bridge-dds): a backend for the 100 Hz control loop.

:class:`ZenohRobotBackend` implements ``hw_interface.Backend`` and its capabilities
``StreamingBackend``, ``BlendBackend``, ``BatteryBackend`` and ``LinkStatsBackend``
structurally; it returns ``hw_interface.JointState`` samples and every error is a
``hw_interface.BackendError``.

State path: ``rt/lowstate`` (LowState_, ~500 Hz) is decoded in the Zenoh callback with
the fast path :func:`hg_codec.decode_arm_state`; only the latest sample is kept.
Freshness comes from the robot's ``tick`` [ms]: a sample whose tick differs from the
previous one is a *new* sample and increments ``JointState.seq`` (a counter of
distinct ticks, monotonic across robot restarts, unlike the tick itself); a repeated
tick is a duplicate and is ignored. ``stamp_s = tick / 1000``. Malformed payloads are
counted and dropped; nothing raises into the Zenoh thread or the loop.

Command path: :meth:`ZenohRobotBackend.write_command` encodes a LowCmd_ for motors
15..21 (all other motors zero with kp = kd = 0), ``mode_machine`` copied from the latest
state, and publishes it on ``rt/arm_sdk`` (blend weight in ``motor_cmd[29].q``) or on
``rt/lowcmd`` (built-in controller released on the robot). Non-blocking (congestion
control DROP). With ``stamp_command_seq`` the command's sequence number (1, 2, ...) is
written to ``LowCmd_.reserve[0]`` (covered by the CRC, unused by the robot), so commands
can be traced end to end (``benchmarks/bench_robot_link.py``).

arm_sdk blend: the weight starts at 0 and is always the weight of the last published
command (what the robot last received, as far as this side can know). The controller
manager ramps it one tick at a time with :meth:`ZenohRobotBackend.write_blend` (a command
with an explicit weight); :meth:`write_command` sends weight 1 and refuses
(``ArmSdkNotEngagedError``) while the weight is below 1, so the loop cannot silently
command a robot that ignores it. A state outage (a new sample arriving more than
``outage_s`` after the previous one) is counted in ``outages`` but does not change the
weight: the robot keeps the last weight it received, so re-engaging ramps from there, not
from 0 (a step). With ``weight_path`` the weight also survives a restart of this process
(:mod:`robot_link.weight_file`; believed only if the robot did not reboot meanwhile). A robot *restart* (its ``tick`` counter going backwards: a rebooted
robot counts from 0) is different: that robot received nothing, its built-in controller
has the arm, and the weight is 0 again (counted in ``robot_restarts``). :meth:`ramp_in` / :meth:`ramp_out` are blocking ramps for scripts and
link tests, built on :meth:`write_blend`.

Session: configured explicitly with :func:`robot_link.transport.build_config` (mode,
listen/connect endpoints, multicast scouting off); defaults are loopback only, and a
wildcard listen address (all interfaces) is refused.

The parts: the settings in :mod:`robot_link.link_config`, the errors in
:mod:`robot_link.errors`, the command check in :mod:`robot_link.arm_command`.
"""

from __future__ import annotations

import collections
import math
import threading
import time

import numpy as np
import zenoh

from hw_interface import JointState
from robot_link import bms_codec as bms
from robot_link import hg_codec as hg
from robot_link.arm_command import N_ARM, command_arrays, joint_array
from robot_link.errors import (
    ArmSdkNotEngagedError,
    LinkUnavailableError,
    NoStateError,
    ResetRefusedError,
    RobotCommandError,
    RobotLinkClosedError,
    StaleStateError,
)
from robot_link.health import RobotHealth
from robot_link.link_config import RobotLinkConfig
from robot_link.transport import BytesPublisher, SessionOpenError, open_session
from robot_link.weight_file import SavedWeight, WeightFile, same_boot

#: Battery samples kept for per-trial energy (chosen: 4096 samples = 205 s at the ~20 Hz
#: the reference README reports for rt/lf/bmsstate, longer than any trial).
BATTERY_HISTORY = 4096


# --------------------------------------------------------------------------------------
# Backend
# --------------------------------------------------------------------------------------


class ZenohRobotBackend:
    """The robot behind zenoh-bridge-dds as a control-loop backend.

    Args:
        config: link settings (default: peer, connect tcp/127.0.0.1:7447, arm_sdk).

    Raises:
        LinkUnavailableError: the Zenoh session cannot be opened.

    ``read_state`` never blocks (latest sample); ``write_command`` returns at once (the
    robot moves on its own clock). Thread-safety: the Zenoh callback runs on Zenoh's
    thread; the other methods are meant for one caller thread (the loop), with
    :meth:`stats` and :meth:`state_age_s` readable from any thread.
    """

    name = "robot"

    def __init__(self, config: RobotLinkConfig = RobotLinkConfig()) -> None:
        self.config = config
        self.dt_s = float(config.dt_s)
        self._cond = threading.Condition()
        self._arm: hg.ArmState | None = None  # latest valid sample
        self._recv_ns = 0  # time.monotonic_ns() at which the latest tick was first received
        self._n_samples = 0  # distinct ticks received (= JointState.seq of the latest)
        self._n_read = 0  # _n_samples at the last read_state
        self._state: JointState | None = None  # cached result of the last read
        self._counts = {"received": 0, "malformed": 0, "duplicates": 0, "dropped": 0, "reads": 0,
                        "repeated_reads": 0, "stale_reads": 0, "late": 0, "outages": 0, "robot_restarts": 0,
                        "commands_sent": 0, "motor_error_onsets": 0, "bms_received": 0, "bms_malformed": 0}
        self._restarts_seen = 0  # robot restarts already applied to the weight
        self.last_error: str | None = None  # text of the last malformed payload's rejection
        self._weight = 0.0 if config.command_topic == "arm_sdk" else 1.0
        self._weight_file = WeightFile(config.weight_path) if config.weight_path and self.has_blend else None
        self._saved_weight: SavedWeight | None = self._weight_file.read() if self._weight_file else None
        #: how the start-up weight was decided, once the first state came (for /state, logs)
        self.weight_restored: dict | None = None
        self._error_since_ns = 0  # receive time of the first sample of the current motor-error run (0: none)
        self._battery: collections.deque[bms.BatterySample] = collections.deque(maxlen=BATTERY_HISTORY)
        self._closed = False
        try:
            self._session = open_session(config.link)
        except SessionOpenError as exc:
            raise LinkUnavailableError(config.connect_endpoints, exc.cause) from exc
        try:
            self._sub = self._session.declare_subscriber(config.key(hg.TOPIC_LOWSTATE), self._on_lowstate)
            self._bms_sub = self._session.declare_subscriber(config.key(bms.TOPIC_BMSSTATE), self._on_bmsstate)
            self._pub = BytesPublisher(self._session, config.command_key)
        except zenoh.ZError as exc:
            self._session.close()
            raise LinkUnavailableError(config.connect_endpoints, str(exc)) from exc

    # ------------------------------------------------------------ state path
    def _on_lowstate(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: decode, count, keep the latest new tick. Never raises."""
        now_ns = time.monotonic_ns()
        try:
            arm = hg.decode_arm_state(sample.payload.to_bytes())
        except hg.CodecError as exc:
            with self._cond:
                self._counts["malformed"] += 1
                self.last_error = str(exc)
            return
        with self._cond:
            c = self._counts
            c["received"] += 1
            if self._arm is not None and arm.tick_ms == self._arm.tick_ms:
                c["duplicates"] += 1
                return
            if self._n_samples > self._n_read:
                c["dropped"] += 1  # the previous latest was replaced before anyone read it
            gap_s = (now_ns - self._recv_ns) * 1e-9 if self._arm is not None else 0.0
            if gap_s > self.config.stale_limit_s:
                c["late"] += 1  # the stream itself went quiet for longer than the stale limit
            if gap_s > self.config.outage_s:
                c["outages"] += 1
            if self._arm is not None and arm.tick_ms < self._arm.tick_ms:
                c["robot_restarts"] += 1  # a rebooted robot counts from 0: it holds no arm_sdk weight
            if arm.motorstate is not None and arm.motorstate.any():
                if not self._error_since_ns:
                    self._error_since_ns = now_ns
                    c["motor_error_onsets"] += 1
            else:
                self._error_since_ns = 0
            self._arm, self._recv_ns = arm, now_ns
            self._n_samples += 1
            self._cond.notify_all()

    def _on_bmsstate(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: decode a BmsState_ and keep it (SI units). Never raises."""
        now_s = time.monotonic()
        try:
            state = bms.decode_bms_state(sample.payload.to_bytes())
        except hg.CodecError as exc:
            with self._cond:
                self._counts["bms_malformed"] += 1
                self.last_error = str(exc)
            return
        reading = bms.battery_sample(state, now_s, self.config.battery_scale)
        with self._cond:
            self._battery.append(reading)
            self._counts["bms_received"] += 1

    def battery(self) -> bms.BatterySample | None:
        """The latest battery reading, None before one (any thread)."""
        with self._cond:
            return self._battery[-1] if self._battery else None

    def battery_samples(self, t0_s: float, t1_s: float) -> list[bms.BatterySample]:
        """Battery readings received between ``t0_s`` and ``t1_s`` [s, ``time.monotonic()``]
        (of the last :data:`BATTERY_HISTORY`), oldest first (any thread)."""
        with self._cond:
            return [b for b in self._battery if t0_s <= b.received_s <= t1_s]

    def read_state(self) -> JointState:
        """The latest sample (never blocks).

        Raises:
            NoStateError: no valid LowState has ever been received.
            RobotLinkClosedError: after :meth:`close`.
        """
        self._require_open("read_state")
        now_ns = time.monotonic_ns()
        with self._cond:
            arm, n, recv_ns, since_ns = self._arm, self._n_samples, self._recv_ns, self._error_since_ns
            c = self._counts
            if arm is None:
                raise NoStateError(0.0, c["received"], c["malformed"])
            c["reads"] += 1
            if n == self._n_read:
                c["repeated_reads"] += 1
                new = False
            else:
                self._n_read, new = n, True
            if (now_ns - recv_ns) * 1e-9 > self.config.stale_limit_s:
                c["stale_reads"] += 1
        if new or self._state is None:
            health = RobotHealth(arm.temperature_c, arm.motorstate, arm.mode_machine, arm.waist_q_rad,
                                 arm.imu_quaternion_wxyz, arm.tick_ms, since_ns * 1e-9 if since_ns else float("nan"))
            self._state = JointState(arm.q_rad, arm.dq_rad_s, arm.tau_est_nm, arm.tick_ms / 1000.0, n,
                                          received_s=recv_ns * 1e-9, health=health)
        return self._state

    def wait_for_state(self, timeout_s: float) -> JointState:
        """Block until a fresh sample (age <= ``stale_limit_s``) is there, then read it.

        Raises:
            NoStateError: none within ``timeout_s`` (carries the latest sample's age).
            RobotLinkClosedError: after :meth:`close`.
        """
        self._require_open("wait_for_state")
        t0 = time.monotonic()
        limit_ns = self.config.stale_limit_s * 1e9
        with self._cond:
            while True:
                now = time.monotonic()
                if self._arm is not None and time.monotonic_ns() - self._recv_ns <= limit_ns:
                    break
                remaining = t0 + timeout_s - now
                if remaining <= 0:
                    raise NoStateError(now - t0, self._counts["received"], self._counts["malformed"],
                                       self._age_locked())
                self._cond.wait(min(remaining, self.config.stale_limit_s))
        return self.read_state()

    def state_age_s(self) -> float:
        """Age of the latest sample [s] (time since its tick was first received); nan if none."""
        with self._cond:
            return self._age_locked()

    def _age_locked(self) -> float:
        return float("nan") if self._arm is None else (time.monotonic_ns() - self._recv_ns) * 1e-9

    @property
    def last_sample_monotonic_s(self) -> float:
        """``time.monotonic()`` at which the latest tick was first received [s]; nan if none."""
        with self._cond:
            return float("nan") if self._arm is None else self._recv_ns * 1e-9

    @property
    def mode_machine(self) -> int | None:
        """``mode_machine`` of the latest state (copied into every command), None before one."""
        with self._cond:
            return None if self._arm is None else self._arm.mode_machine

    # ------------------------------------------------------------ command path
    @property
    def has_blend(self) -> bool:
        """Commands blend into the robot's built-in controller (rt/arm_sdk)."""
        return self.config.command_topic == "arm_sdk"

    @property
    def arm_sdk_weight(self) -> float:
        """Blend weight of the last published command [1] (0 before any; an outage does
        not change it; a robot restart resets it to 0, see the module docstring); always
        1.0 on rt/lowcmd."""
        self._sync_weight()
        return self._weight

    def _sync_weight(self) -> None:
        """Apply what the state stream says about the weight: at the first state, the weight
        a previous process saved (only when the robot did not reboot since); after a robot
        restart, 0."""
        with self._cond:
            restarts = self._counts["robot_restarts"]
            arm = self._arm
        if self._saved_weight is not None and arm is not None:
            saved, self._saved_weight = self._saved_weight, None
            same = same_boot(saved, arm.tick_ms)
            self._weight = saved.weight if same else 0.0
            self.weight_restored = {"saved_weight": saved.weight, "saved_tick_ms": saved.tick_ms,
                                    "tick_ms": arm.tick_ms, "same_boot": same, "weight": self._weight}
        if restarts != self._restarts_seen:
            self._restarts_seen = restarts
            if self.has_blend:
                self._weight = 0.0

    def write_blend(self, command: object, weight: float) -> None:
        """Publish one command at blend weight ``weight`` in [0, 1] (rt/arm_sdk; on
        rt/lowcmd, where nothing blends, only weight 1 is accepted). The weight becomes
        :attr:`arm_sdk_weight`.

        Raises:
            RobotCommandError: a malformed field or a weight outside [0, 1] (nothing published).
            NoStateError, RobotLinkClosedError: as :meth:`write_command`.
        """
        self._require_open("write_blend")
        w = float(weight)
        if not (math.isfinite(w) and 0.0 <= w <= 1.0) or (not self.has_blend and w != 1.0):
            raise RobotCommandError("weight", "not in [0, 1]" if self.has_blend else "not 1 on rt/lowcmd", value=w)
        q, dq, kp, kd, tau = command_arrays(command)
        self._publish(q, dq, kp, kd, tau, w)
        self._weight = w

    def write_command(self, command: object) -> None:
        """Publish one command (any object with the five ``JointCommand`` arrays).

        Raises:
            RobotCommandError: a malformed field (nothing published).
            ArmSdkNotEngagedError: on rt/arm_sdk while the weight is below 1 (before a ramp
                in, after a ramp out).
            NoStateError: no state yet (``mode_machine`` unknown).
            RobotLinkClosedError: after :meth:`close`.
        """
        self._require_open("write_command")
        q, dq, kp, kd, tau = command_arrays(command)
        self._sync_weight()
        if self._weight < 1.0:
            raise ArmSdkNotEngagedError(self._weight)
        self._publish(q, dq, kp, kd, tau, 1.0)

    def _publish(self, q: np.ndarray, dq: np.ndarray, kp: np.ndarray, kd: np.ndarray, tau: np.ndarray,
                 weight: float) -> None:
        with self._cond:
            arm = self._arm
            c = self._counts
            if arm is None:
                raise NoStateError(0.0, c["received"], c["malformed"])
            seq = c["commands_sent"] + 1
        cmd = hg.left_arm_command(q, dq, tau, kp, kd, motor_mode=self.config.motor_mode,
                                  mode_machine=arm.mode_machine,
                                  arm_sdk_weight=weight if self.config.command_topic == "arm_sdk" else None)
        if self.config.stamp_command_seq:
            cmd.reserve[0] = seq & 0xFFFFFFFF
        self._pub.put(hg.encode_low_cmd(cmd))
        if self._weight_file is not None:
            self._weight_file.write(weight, arm.tick_ms)
        with self._cond:
            c["commands_sent"] = seq

    def ramp_in(self, duration_s: float | None = None, q_hold_rad: np.ndarray | None = None,
                tau_ff_nm: np.ndarray | None = None) -> int:
        """Ramp the arm_sdk weight to 1 while holding the arm; see :meth:`_ramp`."""
        return self._ramp(1.0, duration_s, q_hold_rad, tau_ff_nm)

    def ramp_out(self, duration_s: float | None = None, q_hold_rad: np.ndarray | None = None,
                 tau_ff_nm: np.ndarray | None = None) -> int:
        """Ramp the arm_sdk weight to 0 while holding the arm; see :meth:`_ramp`."""
        return self._ramp(0.0, duration_s, q_hold_rad, tau_ff_nm)

    def _ramp(self, target: float, duration_s: float | None, q_hold_rad: np.ndarray | None,
              tau_ff_nm: np.ndarray | None) -> int:
        """Publish hold commands every ``dt_s`` while the weight moves linearly from its
        current value to ``target`` over ``duration_s`` (default ``arm_sdk_ramp_s``).

        Hold command: q_target = ``q_hold_rad`` (default: the latest measured q when the
        ramp starts), dq = 0, the config's hold gains, tau_ff = ``tau_ff_nm`` (default 0).
        Blocks for ``duration_s`` (absolute deadlines). Returns the number of commands
        published; on rt/lowcmd (no blend) it publishes nothing and returns 0.

        Raises:
            NoStateError: no state yet. StaleStateError: the latest state is (or becomes)
            older than ``outage_s``; the ramp stops there (the weight keeps its last
            published value).
            RobotCommandError: a malformed ``q_hold_rad`` / ``tau_ff_nm``.
        """
        self._require_open("ramp_in" if target else "ramp_out")
        if self.config.command_topic != "arm_sdk":
            return 0
        duration = self.config.arm_sdk_ramp_s if duration_s is None else float(duration_s)
        if not (math.isfinite(duration) and duration >= 0):
            raise RobotCommandError("duration_s", "non_finite" if not math.isfinite(duration) else "negative",
                                    value=duration)
        self._require_live()
        self._sync_weight()
        q_hold = self.read_state().q_rad.copy() if q_hold_rad is None else joint_array("q_hold_rad", q_hold_rad)
        tau_ff = np.zeros(N_ARM) if tau_ff_nm is None else joint_array("tau_ff_nm", tau_ff_nm)
        kp = np.full(N_ARM, self.config.hold_kp_nm_per_rad)
        kd = np.full(N_ARM, self.config.hold_kd_nm_s_per_rad)
        dq = np.zeros(N_ARM)
        w0 = self._weight
        n = max(1, math.ceil(duration / self.dt_s - 1e-9))
        t0 = time.monotonic()
        for k in range(1, n + 1):
            if k > 1:
                self._require_live()
            w = w0 + (target - w0) * k / n if k < n else target
            self._publish(q_hold, dq, kp, kd, tau_ff, w)
            self._weight = w
            if k < n:
                remaining = t0 + k * self.dt_s - time.monotonic()
                if remaining > 0:
                    time.sleep(remaining)
        return n

    def _require_live(self) -> None:
        """The state stream is alive: a sample no older than ``outage_s`` (a ramp is a slow
        hand-over, so scheduling jitter beyond ``stale_limit_s`` does not stop it)."""
        with self._cond:
            age = self._age_locked()
            if math.isnan(age):
                raise NoStateError(0.0, self._counts["received"], self._counts["malformed"])
        if age > self.config.outage_s:
            raise StaleStateError(age, self.config.outage_s)

    # ------------------------------------------------------------ Protocol rest
    def reset(self, q_rad: np.ndarray) -> None:
        """A robot cannot be teleported: only *confirm* that it is at ``q_rad``.

        Returns when every measured joint is within ``reset_tolerance_rad`` of
        ``q_rad``; moving the arm there is the caller's job (e.g. a min-jerk trial).

        Raises:
            ResetRefusedError: a joint is further away (carries both poses and the gap).
            RobotCommandError: ``q_rad`` is not a finite (7,) array.
            NoStateError: no state yet. RobotLinkClosedError: after :meth:`close`.
        """
        self._require_open("reset")
        q = joint_array("q_rad", q_rad)
        measured = self.read_state().q_rad
        gap = np.abs(measured - q)
        i = int(np.argmax(gap))
        if gap[i] > self.config.reset_tolerance_rad:
            raise ResetRefusedError(q, measured.copy(), i, float(gap[i]), self.config.reset_tolerance_rad)

    def stats(self) -> dict[str, int]:
        """Counters since construction (for /metrics): ``received`` (valid lowstate
        samples), ``malformed``, ``duplicates`` (repeated tick), ``dropped`` (replaced
        before a read), ``reads``, ``repeated_reads`` (no new sample since the previous
        read: the state was late), ``stale_reads`` (latest sample older than
        ``stale_limit_s``), ``late`` (a new sample more than ``stale_limit_s`` after the
        previous one, measured on arrival: the gaps of the stream that the stale-state
        watchdog trips on), ``outages`` (a new sample after a gap > ``outage_s``),
        ``robot_restarts`` (the robot's tick went backwards),
        ``commands_sent`` (ramps included), ``motor_error_onsets`` (samples whose arm
        motorstate turned non-zero), ``bms_received``, ``bms_malformed`` (BmsState_)."""
        with self._cond:
            return dict(self._counts)

    def close(self) -> None:
        """Undeclare the subscription and publisher and close the session. Idempotent;
        later calls raise :class:`RobotLinkClosedError`."""
        if self._closed:
            return
        self._closed = True
        if self._weight_file is not None:
            self._weight_file.close()
        for closer in (self._sub.undeclare, self._bms_sub.undeclare, self._pub.close, self._session.close):
            try:
                closer()
            except zenoh.ZError:
                pass  # already gone with the session; nothing left to release

    def __enter__(self) -> "ZenohRobotBackend":
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _require_open(self, operation: str) -> None:
        if self._closed:
            raise RobotLinkClosedError(operation)
