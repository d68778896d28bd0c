"""Robot health guards: motor temperatures, motor error bits, robot type, posture, battery.

Two kinds of answer, both from the same state (``robot_link.health.RobotHealth`` carried
by every robot sample; ``None`` on the simulators) and the same thermal estimate:

* **stop** (:meth:`HealthGuard.check`, every tick, raises through the safety pipeline):
  a non-zero ``motorstate`` on an arm motor (trip named by its first bit, e.g.
  ``winding_overheat``), a winding or casing at its stop level (``motor_overheat``), a
  robot type other than the configured one while engaged (``robot_type_mismatch``), and
  during a reach the waist or the pelvis away from what the arm model assumes
  (``waist_deviation``, ``pelvis_tilt``);
* **refuse** (:meth:`HealthGuard.refusal`, for admission, ``/ready`` and engage): a
  winding or casing at its warning level (``motor_hot``, with hysteresis), a motor error,
  the wrong robot type, the waist or the pelvis off, the battery low (``battery_low``).

Temperatures: the robot's own (``MotorState_.temperature``) when it reports them (a
sample whose winding temperatures are not all 0), else the thermal model
(``power.thermal``) driven by the measured torque every tick. The model runs open loop
from the first measured temperatures (a prediction, compared against the measurement in
``/state`` and ``/metrics``), or from ambient on a simulator.

Default limits (:class:`HealthLimits`), against the Unitree SDK's own G1 terminations
(reference README: 85 degC casing, 120 degC winding, SoC 20 %) and NVIDIA's G1 deployment
(warns at 90 degC, clears below 85 degC):

* winding: warning 90 degC (NVIDIA's warning), stop 110 degC (10 K below the SDK's stop,
  so our safe stop, which keeps the arm held, comes before the robot's own termination);
* casing: warning 75 degC, stop 80 degC (5 K below the SDK's 85 degC);
* a warning clears 5 K below its level (NVIDIA's 90 / 85 hysteresis);
* battery: refuse below 25 % (5 points above the SDK's 20 % termination: a reach never
  starts that the robot's own stop would cut);
* waist: 0.01 rad from the model's 0 (the hand sits up to ~0.5 m from the waist axes, so
  0.01 rad moves it by ~5 mm, the settle tolerance of a reach);
* pelvis tilt: 0.1 rad from the vertical (beyond it the gravity feed-forward, computed
  for an upright pelvis, errs by more than sin 0.1 = 10 % of the arm's gravity torque).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from power.thermal import ThermalModel, ThermalParams
from robot_link.health import MODE_MACHINE_NAMES, WAIST_JOINT_NAMES, RobotHealth, motorstate_names
from safety.events import JointTrip, SafetyConfigError, SafetyTrip

#: Longest time step the thermal estimate integrates at once [s] (a longer gap between
#: ticks, e.g. a paused process, is integrated as this: the torque over it is unknown).
MAX_THERMAL_STEP_S = 1.0
#: The thermal estimate integrates the ticks' mean copper loss in steps of this length [s]
#: (the winding's time constant is minutes, power.thermal: a 0.1 s step of the mean of
#: b tau^2 differs from ten 10 ms steps by < 1e-6 K; it keeps the model off most ticks).
THERMAL_STEP_S = 0.1


@dataclass(frozen=True)
class HealthLimits:
    """Limits of the health guards (defaults justified in the module docstring).

    Attributes:
        winding_warn_c, winding_stop_c: winding warning (refuse) and stop levels [degC].
        casing_warn_c, casing_stop_c: casing warning and stop levels [degC].
        clear_margin_c: a warning clears this far below its level [K].
        battery_min_soc_pct: refuse reaches below this state of charge [%].
        mode_machine: the robot type the arm model is for (5 = 29-DoF G1).
        waist_tolerance_rad: largest |waist angle| (the model assumes 0) [rad].
        tilt_tolerance_rad: largest pelvis tilt from the vertical [rad].
    """

    winding_warn_c: float = 90.0
    winding_stop_c: float = 110.0
    casing_warn_c: float = 75.0
    casing_stop_c: float = 80.0
    clear_margin_c: float = 5.0
    battery_min_soc_pct: float = 25.0
    mode_machine: int = 5
    waist_tolerance_rad: float = 0.01
    tilt_tolerance_rad: float = 0.1

    def __post_init__(self) -> None:
        for warn, stop in (("winding_warn_c", "winding_stop_c"), ("casing_warn_c", "casing_stop_c")):
            w, s = getattr(self, warn), getattr(self, stop)
            if not (math.isfinite(w) and math.isfinite(s) and w < s):
                raise SafetyConfigError(warn, (w, s), f"need finite {warn} < {stop}")
        for name in ("clear_margin_c", "waist_tolerance_rad", "tilt_tolerance_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise SafetyConfigError(name, v, "need a finite value > 0")
        if not (0.0 <= self.battery_min_soc_pct <= 100.0):
            raise SafetyConfigError("battery_min_soc_pct", self.battery_min_soc_pct, "need a percentage")
        if not (0 <= int(self.mode_machine) <= 255):
            raise SafetyConfigError("mode_machine", self.mode_machine, "need a uint8")


# --------------------------------------------------------------------------------------
# Trips
# --------------------------------------------------------------------------------------


class MotorErrorTrip(SafetyTrip):
    """An arm motor reports a non-zero ``motorstate``; ``reason`` is the name of its lowest
    set bit (``winding_overheat``, ``output_encoder_error``, ...).

    Attributes:
        joint_index, joint: the motor's joint (the first one in error).
        motorstate: its error word; bits: the names of every set bit.
        latency_s: time from the first sample that carried the error to this check [s]
            (nan when the backend does not know when it arrived).
    """

    reason = "motor_error"

    def __init__(self, joint_index: int, joint: str, motorstate: int, latency_s: float = float("nan")) -> None:
        self.joint_index, self.joint, self.motorstate = int(joint_index), str(joint), int(motorstate)
        self.bits = motorstate_names(self.motorstate)
        self.reason = self.bits[0] if self.bits else "motor_error"
        self.latency_s = float(latency_s)
        super().__init__(f"{self.reason}: {joint} motorstate 0x{self.motorstate:x} ({', '.join(self.bits)})")

    def details(self) -> dict:
        return {"joint_index": self.joint_index, "joint": self.joint, "motorstate": self.motorstate,
                "motorstate_hex": f"0x{self.motorstate:x}", "bits": list(self.bits),
                "latency_s": None if math.isnan(self.latency_s) else self.latency_s}


class MotorOverheatTrip(JointTrip):
    """A winding or casing temperature reached its stop level; ``value`` and ``limit`` in
    [degC]; ``sensor``: ``winding`` or ``casing``; ``source``: ``measured`` or ``model``."""

    reason = "motor_overheat"
    unit = "degC"
    quantity = "temperature"

    def __init__(self, joint_index: int, joint: str, value: float, limit: float, sensor: str, source: str) -> None:
        self.sensor, self.source = sensor, source
        super().__init__(joint_index, joint, value, limit)

    def details(self) -> dict:
        return {**super().details(), "sensor": self.sensor, "source": self.source}


class RobotTypeTrip(SafetyTrip):
    """The robot reports a ``mode_machine`` other than the configured one while engaged.

    Attributes:
        value: the reported type; expected: the configured one.
    """

    reason = "robot_type_mismatch"

    def __init__(self, value: int, expected: int) -> None:
        self.value, self.expected = int(value), int(expected)
        super().__init__(f"{self.reason}: robot reports mode_machine {self.value} "
                         f"({MODE_MACHINE_NAMES.get(self.value, 'unknown')}), the arm model is for {self.expected} "
                         f"({MODE_MACHINE_NAMES.get(self.expected, 'unknown')})")

    def details(self) -> dict:
        return {"value": self.value, "expected": self.expected}


class WaistDeviationTrip(JointTrip):
    """A waist joint is further from 0 (the arm model's assumption) than the tolerance
    during a reach; ``value`` [rad], ``limit`` the tolerance [rad]."""

    reason = "waist_deviation"
    unit = "rad"
    quantity = "angle"


class PelvisTiltTrip(SafetyTrip):
    """The pelvis is tilted from the vertical beyond the tolerance during a reach.

    Attributes:
        value: tilt [rad]; limit: tolerance [rad].
    """

    reason = "pelvis_tilt"

    def __init__(self, value: float, limit: float) -> None:
        self.value, self.limit = float(value), float(limit)
        super().__init__(f"{self.reason}: pelvis tilted {self.value:.4f} rad, limit {self.limit:.4f} rad")

    def details(self) -> dict:
        return {"value": self.value, "limit": self.limit, "unit": "rad"}


# --------------------------------------------------------------------------------------
# The guard
# --------------------------------------------------------------------------------------


class HealthGuard:
    """Health limits, the thermal estimate and the warning hysteresis (module docstring).

    Args:
        limits: the limits.
        thermal: the thermal model's parameters (its ``copper_w_per_nm2`` from the power model).
        joint_names: the arm's joint names (trips and refusals name them).

    Thread-safety: :meth:`update` and :meth:`check` run on the control thread; the
    read-only views (:meth:`refusal`, :meth:`snapshot`) may be called from any thread and
    read the latest values the control thread left.
    """

    def __init__(self, limits: HealthLimits, thermal: ThermalParams, joint_names: tuple[str, ...]) -> None:
        if thermal.n_joints != len(joint_names):
            raise SafetyConfigError("thermal", thermal.n_joints, f"need {len(joint_names)} joints")
        self.limits, self.joint_names = limits, tuple(joint_names)
        self.model = ThermalModel(thermal)
        self.latest: RobotHealth | None = None
        self._t_last_s = float("nan")
        self._anchored = False  # the model started from measured temperatures
        self._hot: dict[tuple[int, str], float] = {}  # (joint, sensor) -> level crossed [degC]
        self._winding_c = self.model.winding_c.copy()
        self._casing_c = self.model.casing_c.copy()
        self._source = "model"
        self.last_tau_nm = np.zeros(len(joint_names))
        self._tau_sq_dt = np.zeros(len(joint_names))  # sum of tau^2 dt since the last model step [N^2 m^2 s]
        self._sq = np.zeros(len(joint_names))
        self._acc_s = 0.0  # time since the last model step [s]
        self._winding_max_c = float(self._winding_c.max())
        self._casing_max_c = float(self._casing_c.max())

    # ------------------------------------------------------------ per tick
    @staticmethod
    def reports_temperature(health: RobotHealth | None) -> bool:
        """The sample carries temperatures (a robot that fills them: not all windings 0)."""
        return health is not None and bool(health.winding_c.any())

    def update(self, now_s: float, health: RobotHealth | None, tau_nm: np.ndarray) -> None:
        """One tick: advance the thermal model by the time since the previous tick with
        the measured torque [N m], take the latest health sample, update the hysteresis
        (only near a warning level: the common tick is a few array operations)."""
        measured = self.reports_temperature(health)
        stepped = False
        if measured and not self._anchored:
            self.model.set(health.winding_c, health.casing_c)
            self._anchored = stepped = True
        elif math.isfinite(self._t_last_s):
            dt = min(max(now_s - self._t_last_s, 0.0), MAX_THERMAL_STEP_S)
            np.multiply(tau_nm, tau_nm, out=self._sq)
            self._sq *= dt
            self._tau_sq_dt += self._sq
            self._acc_s += dt
            if self._acc_s >= THERMAL_STEP_S:  # the mean copper loss over the step: tau_rms
                self.model.step(np.sqrt(self._tau_sq_dt / self._acc_s), self._acc_s)
                self._tau_sq_dt[:] = 0.0
                self._acc_s = 0.0
                stepped = True
        self._t_last_s = float(now_s)
        self.last_tau_nm = tau_nm  # a sample's own array: never written to afterwards
        self.latest = health
        if not (measured or stepped or self._source == "measured"):
            return  # nothing the guards read has changed
        self._refresh(health if measured else None)

    def set_model_temperatures(self, winding_c=None, casing_c=None) -> None:
        """Overwrite the thermal model's temperatures [degC] (``ThermalModel.set``; e.g. a
        service restarted on a warm robot that reports none) and refresh what the guards
        read; on the control thread (or before it runs)."""
        self.model.set(winding_c, casing_c)
        self._refresh(self.latest if self._source == "measured" else None)

    def _refresh(self, measured: RobotHealth | None) -> None:
        """The temperatures the guards read (``measured``'s, else the model's), their
        maxima, and the warning hysteresis."""
        # the sample's arrays (immutable records) or the model's (updated in place on this
        # thread; the read-only views copy them)
        health = measured
        if measured is not None:
            winding, casing, self._source = health.winding_c, health.casing_c, "measured"
        else:
            winding, casing, self._source = self.model.winding_c, self.model.casing_c, "model"
        self._winding_c, self._casing_c = winding, casing
        self._winding_max_c, self._casing_max_c = float(winding.max()), float(casing.max())
        lim = self.limits
        if self._hot or self._winding_max_c >= lim.winding_warn_c or self._casing_max_c >= lim.casing_warn_c:
            hot = dict(self._hot)
            for sensor, temps, warn in (("winding", winding, lim.winding_warn_c), ("casing", casing, lim.casing_warn_c)):
                for i, t in enumerate(temps):
                    key = (i, sensor)
                    if t >= warn:
                        hot[key] = warn
                    elif key in hot and t < warn - lim.clear_margin_c:
                        del hot[key]
            self._hot = hot  # one assignment: readers see the old or the new set

    def check(self, now_s: float, engaged: bool, reaching: bool) -> SafetyTrip | None:
        """The stop conditions on the latest sample (module docstring); a trip or None."""
        h, lim = self.latest, self.limits
        if h is not None:
            if h.motorstate.any():
                i = int(np.flatnonzero(h.motorstate)[0])
                since = h.motor_error_since_s
                return MotorErrorTrip(i, self.joint_names[i], int(h.motorstate[i]),
                                      now_s - since if math.isfinite(since) else float("nan"))
            if engaged and int(h.mode_machine) != int(lim.mode_machine):
                return RobotTypeTrip(h.mode_machine, lim.mode_machine)
        if self._winding_max_c < lim.winding_stop_c and self._casing_max_c < lim.casing_stop_c:
            pass  # the common tick
        else:
            for sensor, temps, stop in (("winding", self._winding_c, lim.winding_stop_c),
                                        ("casing", self._casing_c, lim.casing_stop_c)):
                if temps.max() < stop:
                    continue
                i = int(np.argmax(temps))
                return MotorOverheatTrip(i, self.joint_names[i], float(temps[i]), stop, sensor, self._source)
        if reaching and h is not None:
            trip = self._posture(h)
            if trip is not None:
                return trip
        return None

    def _posture(self, h: RobotHealth) -> SafetyTrip | None:
        lim = self.limits
        w = np.abs(h.waist_q_rad)
        i = int(np.argmax(w))
        if w[i] > lim.waist_tolerance_rad:
            return WaistDeviationTrip(i, WAIST_JOINT_NAMES[i], float(h.waist_q_rad[i]), lim.waist_tolerance_rad)
        tilt = h.tilt_rad
        if math.isfinite(tilt) and tilt > lim.tilt_tolerance_rad:
            return PelvisTiltTrip(tilt, lim.tilt_tolerance_rad)
        return None

    # ------------------------------------------------------------ any thread
    def temperatures(self) -> tuple[np.ndarray, np.ndarray, str]:
        """(winding [degC], casing [degC], source ``measured`` | ``model``) the guards use."""
        return self._winding_c.copy(), self._casing_c.copy(), self._source

    def engage_refusal(self) -> dict | None:
        """Why the arm may not be engaged (the robot type), or None."""
        h = self.latest
        if h is not None and int(h.mode_machine) != int(self.limits.mode_machine):
            return {"error": "robot_type_mismatch", "message": str(RobotTypeTrip(h.mode_machine, self.limits.mode_machine)),
                    "value": int(h.mode_machine), "expected": int(self.limits.mode_machine)}
        return None

    def refusal(self, battery_soc_pct: float | None = None) -> dict | None:
        """Why a new reach is refused now (the first reason, in the order: robot type,
        motor error, motor hot, posture, battery), or None. ``battery_soc_pct``: the
        latest state of charge [%], None when unknown."""
        refused = self.engage_refusal()
        if refused is not None:
            return refused
        h = self.latest
        if h is not None and np.any(h.motorstate):
            i = int(np.flatnonzero(h.motorstate)[0])
            trip = MotorErrorTrip(i, self.joint_names[i], int(h.motorstate[i]))
            return {"error": "motor_error", "message": str(trip), **trip.details()}
        hot = dict(self._hot)
        if hot:
            temps = {"winding": self._winding_c, "casing": self._casing_c}
            (i, sensor), level = max(hot.items(), key=lambda kv: temps[kv[0][1]][kv[0][0]] - kv[1])
            value = float(temps[sensor][i])
            clear = level - self.limits.clear_margin_c
            cool_s = self._cooling_s(i, sensor, clear)
            return {"error": "motor_hot", "message": f"{self.joint_names[i]} {sensor} at {value:.1f} degC "
                    f"(warning level {level:.1f} degC; clears below {clear:.1f} degC)",
                    "joint": self.joint_names[i], "joint_index": i, "sensor": sensor, "source": self._source,
                    "temperature_c": value, "limit_c": level, "clear_below_c": clear,
                    "cooled_in_s": None if not math.isfinite(cool_s) else cool_s}
        if h is not None:
            trip = self._posture(h)
            if trip is not None:
                return {"error": trip.reason, "message": str(trip), **trip.details()}
        if battery_soc_pct is not None and battery_soc_pct < self.limits.battery_min_soc_pct:
            return {"error": "battery_low", "message": f"battery at {battery_soc_pct:.0f} %, below "
                    f"{self.limits.battery_min_soc_pct:.0f} %", "soc_pct": float(battery_soc_pct),
                    "limit_pct": float(self.limits.battery_min_soc_pct)}
        return None

    def _cooling_s(self, i: int, sensor: str, clear_c: float) -> float:
        """Estimated time until joint ``i``'s ``sensor`` is below ``clear_c`` while the arm
        keeps its present load [s] (the thermal model's time constants; the casing's is
        its lag); +inf when that load keeps it above."""
        model = self.model.copy()
        if sensor == "winding":
            model.set(winding_c=self._winding_c.copy())
            return float(model.cooling_time_s(clear_c, self.last_tau_nm)[i])
        # casing: follows the winding's steady state with its own lag
        p = model.params
        t_ss = p.ambient_c + p.casing_fraction * (model.steady_winding_c(self.last_tau_nm)[i] - p.ambient_c)
        value = float(self._casing_c[i])
        if value <= clear_c:
            return 0.0
        if t_ss >= clear_c:
            return float("inf")
        return p.casing_time_constant_s * math.log((value - t_ss) / (clear_c - t_ss))

    def snapshot(self) -> dict:
        """Per joint: the temperatures the guards use, the model's, the measured ones and the
        motor error bits; the robot type, waist and tilt (JSON-ready)."""
        h = self.latest
        winding, casing, source = self.temperatures()
        joints = []
        for i, name in enumerate(self.joint_names):
            j = {"joint": name, "winding_c": float(winding[i]), "casing_c": float(casing[i]), "source": source,
                 "model_winding_c": float(self.model.winding_c[i]), "model_casing_c": float(self.model.casing_c[i])}
            if h is not None:
                j.update(measured_winding_c=float(h.winding_c[i]), measured_casing_c=float(h.casing_c[i]),
                         motorstate=int(h.motorstate[i]), motorstate_bits=list(motorstate_names(int(h.motorstate[i]))))
            joints.append(j)
        out = {"joints": joints, "hot": [{"joint": self.joint_names[i], "sensor": s} for (i, s) in self._hot]}
        if h is not None:
            out["robot"] = {"mode_machine": int(h.mode_machine), "expected_mode_machine": int(self.limits.mode_machine),
                            "waist_q_rad": [float(v) for v in h.waist_q_rad],
                            "imu_quaternion_wxyz": [float(v) for v in h.imu_quaternion_wxyz],
                            "pelvis_tilt_rad": float(h.tilt_rad), "tick_ms": int(h.tick_ms)}
        return out
