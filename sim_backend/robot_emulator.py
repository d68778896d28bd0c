"""A MuJoCo G1 left arm that speaks the robot's wire protocol (unitree_hg over Zenoh).

Stand-in for the robot behind zenoh-bridge-dds, for end-to-end tests of
``robot_link.robot_backend.ZenohRobotBackend`` and for ``g1reach sim``:

* physics: the embedded arm MJCF (``sim_backend.mujoco_backend.MujocoBackend`` with one
  2 ms substep per step), stepped in real time on absolute deadlines t0 + k * 2 ms;
* ``rt/lowstate``: a LowState_ after every step (500 Hz, reference README: "about
  500 Hz"), ``tick`` = simulated time in ms (2 per step, uint32), left-arm motors at
  indices 15..21 (q, dq, tau_est = the torque applied in that step), ``mode_machine`` 5
  (29-DOF), IMU at identity;
* health (``robot_link.health``): arm motor winding and casing temperatures from the
  thermal model (``power.thermal``, the service's default parameters) driven by the torque
  applied in each step, ``motorstate`` error bits on a schedule
  (:attr:`EmulatorConfig.motorstate_events`), the configured ``mode_machine``, waist q
  (motors 12..14) and pelvis IMU orientation;
* ``rt/lf/bmsstate``: a BmsState_ every :data:`BMS_PERIOD_S` (20 Hz, reference README),
  ``bmsvoltage[0]`` in mV (:data:`BATTERY_VOLTAGE_V`), ``current`` in mA, discharge
  positive (``robot_link.bms_codec.EMULATOR_SCALE``): the arm's absolute electrical power
  from the power model (eq:power without the q = 0 baseline) averaged over the period,
  plus a standby power of the rest of the robot (default 0 W), over the voltage; ``soc``
  from the configured start, drawn down by that energy from :data:`BATTERY_CAPACITY_WH`;
* ``rt/arm_sdk`` and ``rt/lowcmd``: LowCmd_ payloads are decoded and their CRC checked;
  bad CRCs and malformed payloads are dropped and counted. The latest accepted command
  is used from the next step on and kept until another arrives (the drivers keep their
  last set-point).

Driver law per 2 ms step, at the step's measured (q, dq) (reference README)::

    tau_cmd     = kp (q_cmd - q) + kd (dq_cmd - dq) + tau_ff      (0 for a motor with mode 0)
    tau_builtin = kp_b (q_hold - q) - kd_b dq                     (the built-in controller)
    tau         = clip(w tau_cmd + (1 - w) tau_builtin, actuator limits)

``w`` is the arm_sdk blend weight ``motor_cmd[29].q`` (clipped to [0, 1]) of the latest
command; 1 for a command from ``rt/lowcmd`` (built-in controller released); 0 before any
command. The built-in controller is a stiff joint hold (:data:`BUILTIN_HOLD_KP_NM_PER_RAD`,
:data:`BUILTIN_HOLD_KD_NM_S_PER_RAD`, no gravity compensation) of ``q_hold``: ``q0`` at
start, re-latched to the measured pose each time the weight returns to 0 after having been
above 0, i.e. the built-in controller keeps the arm where arm_sdk let go of it (its pose
"when the weight was last 0"), and while 0 < w < 1 it keeps holding that pose.

Counters (:meth:`RobotEmulator.stats`): ``received`` command payloads, ``bad_crc``,
``malformed``, ``non_finite`` (a non-finite arm field or weight: dropped), ``applied``
(accepted commands used by at least one step), ``replaced`` (accepted, superseded before
any step used them), ``steps``, ``late_steps`` (a step started more than one period after
its deadline), ``resyncs`` (deadlines reset after a lag of :data:`MAX_LAG_S`).

For latency measurements (``benchmarks/bench_robot_link.py``), ``record_commands`` > 0
keeps (``LowCmd_.reserve[0]``, receive time, apply time) of the last accepted commands;
times are ``time.monotonic_ns()`` (system-wide CLOCK_MONOTONIC, comparable across
processes on one machine). Apply time = start of the first step that uses the command.

The settings and constants are in :mod:`sim_backend.emulator_config`; ``g1reach sim`` is
:mod:`sim_backend.emulator_cli`.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from hw_interface import JointCommand
from power.model import PowerModel, load_power_params
from power.thermal import ThermalModel, ThermalParams
from robot_link import bms_codec as bms
from robot_link import hg_codec as hg
from robot_link.health import WAIST_MOTOR_INDICES
from robot_link.transport import BytesPublisher, open_session
from sim_backend.emulator_config import (
    ARM_MOTORS,
    BATTERY_CAPACITY_WH,
    BATTERY_VOLTAGE_V,
    BMS_PERIOD_S,
    CONTROL_PERIOD_NS,
    MAX_LAG_S,
    N_ARM,
    STEP_PERIOD_S,
    TICK_PER_STEP_MS,
    EmulatorConfig,
)
from sim_backend.mujoco_backend import MujocoBackend
from sim_backend.plant import PlantNoise, PlantSpec

_ARM_MOTOR_MODE = 1


class StopEvent(Protocol):
    """``threading.Event`` or ``multiprocessing.Event``."""

    def is_set(self) -> bool: ...



@dataclass(frozen=True)
class _ArmCommand:
    """Left-arm slice of an accepted LowCmd_ (float64 (7,) arrays) and its blend weight."""

    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    tau_nm: np.ndarray
    kp_nm_per_rad: np.ndarray
    kd_nm_s_per_rad: np.ndarray
    enabled: np.ndarray  # bool (7,): motor mode != 0
    weight: float
    marker: int  # LowCmd_.reserve[0]
    received_ns: int


@dataclass(frozen=True)
class CommandRecord:
    """Timing of one accepted command (``time.monotonic_ns()`` values).

    Attributes:
        marker: ``LowCmd_.reserve[0]`` (the backend's command sequence number).
        received_ns: in the subscriber callback, after decoding and the CRC check.
        applied_ns: start of the first physics step that used it (0 if replaced unused).
    """

    marker: int
    received_ns: int
    applied_ns: int


class RobotEmulator:
    """The emulated robot; :meth:`run` serves it until a stop event is set.

    :meth:`step` (one 2 ms physics step and the LowState_ payload) can also be driven
    directly, without Zenoh.
    """

    def __init__(self, config: EmulatorConfig = EmulatorConfig()) -> None:
        self.config = config
        q0 = np.zeros(N_ARM) if config.q0_rad is None else np.asarray(config.q0_rad, float)
        self.plant = (config.plant or PlantSpec()).sample_episode(0)
        mechanical = PlantSpec(**{k: getattr(self.plant, k) for k in (
            "payload_kg", "payload_com_m", "payload_radius_m", "link_mass_scale", "damping_scale",
            "frictionloss_scale", "armature_scale", "torque_scale")})
        self.sim = MujocoBackend(config.model_path, dt_s=STEP_PERIOD_S, q0_rad=q0, plant=mechanical)
        self._delay_ns = int(round(self.plant.command_delay_ticks * CONTROL_PERIOD_NS))
        self._delayed: collections.deque[_ArmCommand] = collections.deque()
        self._noise = PlantNoise(self.plant.q_noise_rad, self.plant.dq_noise_rad_s, np.random.default_rng(
            [config.plant.randomize.seed if config.plant and config.plant.randomize else 0, 0, 1])) \
            if (self.plant.q_noise_rad > 0 or self.plant.dq_noise_rad_s > 0) else None
        self.kp_b = np.full(N_ARM, config.builtin_kp_nm_per_rad)
        self.kd_b = np.full(N_ARM, config.builtin_kd_nm_s_per_rad)
        self.q_hold_rad = self.sim.read_state().q_rad.copy()
        self.ready = threading.Event()  # set once the subscriptions are declared
        self._lock = threading.Lock()
        self._pending: _ArmCommand | None = None
        self._active: _ArmCommand | None = None
        self._prev_weight = 0.0
        self._steps = 0
        self._counts = {"received": 0, "bad_crc": 0, "malformed": 0, "non_finite": 0, "applied": 0,
                        "replaced": 0, "steps": 0, "late_steps": 0, "resyncs": 0}
        self._records: collections.deque[CommandRecord] = collections.deque(maxlen=max(config.record_commands, 1))
        self._recording = config.record_commands > 0
        # LowState_ template: constant fields written once, per-step fields in place.
        motor_mode = np.zeros(hg.NUM_MOTORS, np.uint8)
        motor_mode[ARM_MOTORS] = _ARM_MOTOR_MODE
        self._payload = bytearray(hg.encode_low_state(hg.LowState(mode_machine=config.mode_machine,
                                                                   motor_mode=motor_mode)))
        body = np.frombuffer(self._payload, np.uint8)[hg.HEADER_SIZE_BYTES:].view(hg.LOW_STATE_CDR_DTYPE)
        self._body = body  # shape (1,), a view of self._payload
        self._motor = body["motor_state"][0]  # (35,) structured view
        self._motor["q"][list(WAIST_MOTOR_INDICES)] = config.waist_rad
        body["imu_state"][0]["quaternion"] = _quat_wxyz_from_rpy(*config.pelvis_rpy_rad)
        body["imu_state"][0]["rpy"] = config.pelvis_rpy_rad
        # health: thermal model, motor errors, battery
        params = load_power_params()
        self.thermal = ThermalModel(config.thermal or ThermalParams(tuple(float(v) for v in params.b)))
        p = self.thermal.params
        for i, c in config.winding_c:
            self.thermal.winding_c[int(i)] = float(c)
        self.thermal.casing_c = p.ambient_c + p.casing_fraction * (self.thermal.winding_c - p.ambient_c)
        self._absolute_power = PowerModel(params, np.zeros(N_ARM))  # the arm's electrical power, no baseline
        self._events = sorted(config.motorstate_events, key=lambda e: e[2])
        self._motorstate = np.zeros(N_ARM, np.uint32)
        self._soc_pct = float(config.soc_pct)
        self._bms_energy_j = 0.0  # arm energy since the last BmsState_ [J]
        self._bms_steps = 0
        self._bms_every = max(1, int(round(BMS_PERIOD_S / STEP_PERIOD_S)))
        self._bms_payload: bytes | None = None  # the latest BmsState_, published by run()
        self.energy_j = 0.0  # arm + standby energy drawn since start [J]

    # ------------------------------------------------------------------ commands
    def _on_command(self, topic: str, payload: bytes) -> None:
        """Decode one LowCmd_ payload (never raises: failures are counted)."""
        now_ns = time.monotonic_ns()
        try:
            cmd = hg.decode_low_cmd(payload, verify_crc=True)
        except hg.CrcMismatch:
            self._count("received", "bad_crc")
            return
        except hg.CodecError:
            self._count("received", "malformed")
            return
        if topic == hg.TOPIC_ARM_SDK:
            weight = float(cmd.q_rad[hg.ARM_SDK_WEIGHT_INDEX])
        else:
            weight = 1.0
        arrays = [cmd.q_rad[ARM_MOTORS], cmd.dq_rad_s[ARM_MOTORS], cmd.tau_nm[ARM_MOTORS], cmd.kp_nm_per_rad[ARM_MOTORS],
                  cmd.kd_nm_s_per_rad[ARM_MOTORS]]
        if not (np.isfinite(weight) and all(np.all(np.isfinite(a)) for a in arrays)):
            self._count("received", "non_finite")
            return
        arm = _ArmCommand(*(a.astype(np.float64) for a in arrays), enabled=cmd.motor_mode[ARM_MOTORS] != 0,
                          weight=min(max(weight, 0.0), 1.0), marker=int(cmd.reserve[0]), received_ns=now_ns)
        with self._lock:
            self._counts["received"] += 1
            if self._delay_ns > 0:  # the plant's command delay: released in step()
                self._delayed.append(arm)
                return
            self._promote(arm)

    def _promote(self, arm: _ArmCommand) -> None:
        """Make ``arm`` the command the next step applies (lock held)."""
        if self._pending is not None:
            self._counts["replaced"] += 1
            self._record(self._pending, 0)
        self._pending = arm

    def _count(self, *names: str) -> None:
        with self._lock:
            for name in names:
                self._counts[name] += 1

    def _record(self, cmd: _ArmCommand, applied_ns: int) -> None:
        if self._recording:
            self._records.append(CommandRecord(cmd.marker, cmd.received_ns, applied_ns))

    # ------------------------------------------------------------------ physics
    def step(self) -> bytes:
        """One 2 ms step under the latest command; returns the LowState_ payload after it."""
        now_ns = time.monotonic_ns()
        with self._lock:
            while self._delayed and self._delayed[0].received_ns + self._delay_ns <= now_ns:
                self._promote(self._delayed.popleft())
            pending, self._pending = self._pending, None
            if pending is not None:
                self._active = pending
                self._counts["applied"] += 1
                self._record(pending, now_ns)
            self._counts["steps"] += 1
        cmd = self._active
        s = self.sim.read_state()
        q, dq = s.q_rad, s.dq_rad_s
        w = 0.0 if cmd is None else cmd.weight
        if w == 0.0 and self._prev_weight > 0.0:
            self.q_hold_rad = q.copy()  # the built-in controller takes over where arm_sdk let go
        self._prev_weight = w
        tau = (1.0 - w) * (self.kp_b * (self.q_hold_rad - q) - self.kd_b * dq)
        if cmd is not None and w > 0.0:
            kp, kd = cmd.kp_nm_per_rad * self.plant.kp_scale, cmd.kd_nm_s_per_rad * self.plant.kd_scale
            tau_cmd = kp * (cmd.q_rad - q) + kd * (cmd.dq_rad_s - dq) + cmd.tau_nm
            tau += w * np.where(cmd.enabled, tau_cmd, 0.0)
        # Pure feed-forward command: MujocoBackend clips it to the actuator limits and
        # integrates one substep (n_substeps = 1 at dt_s = STEP_PERIOD_S).
        zero = np.zeros(N_ARM)
        self.sim.write_command(JointCommand(q, zero, zero, zero, tau))
        self._steps += 1
        self._health_step(self.sim.last_tau_applied_nm, dq)
        return self._state_payload()

    def _health_step(self, tau_nm: np.ndarray, dq_rad_s: np.ndarray) -> None:
        """Temperatures, scheduled motor errors and the battery after one step."""
        self.thermal.step(tau_nm, STEP_PERIOD_S)
        t_s = self._steps * STEP_PERIOD_S
        while self._events and self._events[0][2] <= t_s:
            i, bits, _ = self._events.pop(0)
            self._motorstate[int(i)] = int(bits)
        p_w = self._absolute_power.step_power_w(tau_nm, dq_rad_s) + self.config.standby_w
        self._bms_energy_j += p_w * STEP_PERIOD_S
        self._bms_steps += 1
        if self._bms_steps >= self._bms_every:
            e, dt = self._bms_energy_j, self._bms_steps * STEP_PERIOD_S
            self._bms_energy_j, self._bms_steps = 0.0, 0
            self.energy_j += e
            self._soc_pct = max(0.0, self._soc_pct - 100.0 * e / (BATTERY_CAPACITY_WH * 3600.0))
            current_a = (e / dt) / BATTERY_VOLTAGE_V
            self._bms_payload = bms.encode_bms_state(bms.BmsState(
                bmsvoltage=[int(round(BATTERY_VOLTAGE_V * 1000)), 0, 0], current=int(round(current_a * 1000)),
                soc=int(round(self._soc_pct)), soh=100))

    def _state_payload(self) -> bytes:
        s = self.sim.read_state()
        self._body["tick"] = (self._steps * TICK_PER_STEP_MS) & 0xFFFFFFFF
        m = self._motor
        q, dq = (s.q_rad, s.dq_rad_s) if self._noise is None else self._noise.apply(s.q_rad, s.dq_rad_s)
        m["q"][ARM_MOTORS] = q
        m["dq"][ARM_MOTORS] = dq
        m["tau_est"][ARM_MOTORS] = self.sim.last_tau_applied_nm
        m["temperature"][ARM_MOTORS, 0] = np.rint(self.thermal.casing_c)
        m["temperature"][ARM_MOTORS, 1] = np.rint(self.thermal.winding_c)
        m["motorstate"][ARM_MOTORS] = self._motorstate
        return bytes(self._payload)

    def take_bms_payload(self) -> bytes | None:
        """The BmsState_ payload made since the last call, or None (one per :data:`BMS_PERIOD_S`)."""
        out, self._bms_payload = self._bms_payload, None
        return out

    @property
    def tick_ms(self) -> int:
        """Tick of the latest published state [ms]."""
        return (self._steps * TICK_PER_STEP_MS) & 0xFFFFFFFF

    # ------------------------------------------------------------------ serving
    def run(self, stop_event: StopEvent, report_every_s: float | None = None,
            report: Callable[[dict], None] | None = None) -> dict:
        """Serve until ``stop_event.is_set()``: open the session, subscribe the command
        topics, then step and publish on absolute deadlines. Returns the final counters.

        ``report(stats)`` is called every ``report_every_s`` seconds when both are given.
        """
        session = open_session(self.config.link)
        subs = []
        pub = bms_pub = None
        try:
            for topic in (hg.TOPIC_ARM_SDK, hg.TOPIC_LOWCMD):
                subs.append(session.declare_subscriber(
                    self.config.key(topic), lambda sample, t=topic: self._on_command(t, sample.payload.to_bytes())))
            pub = BytesPublisher(session, self.config.key(hg.TOPIC_LOWSTATE))
            bms_pub = BytesPublisher(session, self.config.key(bms.TOPIC_BMSSTATE))
            self.ready.set()
            self._serve(stop_event, pub, report_every_s, report, bms_pub)
        finally:
            self.ready.clear()
            for sub in subs:
                sub.undeclare()
            if pub is not None:
                pub.close()
            if bms_pub is not None:
                bms_pub.close()
            session.close()
        return self.stats()

    def _serve(self, stop_event: StopEvent, pub: BytesPublisher, report_every_s: float | None,
               report: Callable[[dict], None] | None, bms_pub: BytesPublisher | None = None) -> None:
        t_next = time.monotonic()
        t_report = t_next + report_every_s if (report is not None and report_every_s) else float("inf")
        while not stop_event.is_set():
            remaining = t_next - time.monotonic()
            if remaining > 0:
                time.sleep(remaining)
            now = time.monotonic()
            lag = now - t_next
            if lag > MAX_LAG_S:
                self._count("late_steps", "resyncs")
                t_next = now
            elif lag > STEP_PERIOD_S:
                self._count("late_steps")
            pub.put(self.step())
            battery = self.take_bms_payload()
            if battery is not None and bms_pub is not None:
                bms_pub.put(battery)
            t_next += STEP_PERIOD_S
            if now >= t_report:
                report(self.stats())
                t_report += report_every_s

    # ------------------------------------------------------------------ introspection
    def stats(self) -> dict[str, int]:
        """Copy of the counters (see the module docstring)."""
        with self._lock:
            return dict(self._counts)

    def health(self) -> dict:
        """Emulated temperatures [degC], motor error bits, state of charge [%] and energy drawn [J]."""
        return {"winding_c": [float(v) for v in self.thermal.winding_c],
                "casing_c": [float(v) for v in self.thermal.casing_c],
                "motorstate": [int(v) for v in self._motorstate], "soc_pct": self._soc_pct,
                "energy_j": self.energy_j}

    def command_records(self) -> list[CommandRecord]:
        """Timing records of the last ``record_commands`` accepted commands, oldest first."""
        with self._lock:
            return list(self._records) if self._recording else []


def _quat_wxyz_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])

