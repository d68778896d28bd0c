"""The service's view of the robot's health: refusals as HTTP errors, the battery, and the
measured energy of a trial (``safety.health`` decides; this module words it for the API).

Every function reads what the control thread left (the health guard's latest values, the
robot link's battery readings); none of them runs on the control thread except
:func:`measured_energy` (a few dozen battery samples at a trial's end).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from hw_interface import BatteryBackend
from robot_link.bms_codec import BatterySample, energy_between
from safety.health import HealthGuard
from service.errors import Conflict

log = logging.getLogger("g1reach.health")


def battery(backend) -> BatterySample | None:
    """The latest battery reading of a backend that has one (the robot link), else None."""
    return backend.battery() if isinstance(backend, BatteryBackend) else None


def battery_view(b: BatterySample) -> dict:
    """``/state``'s ``battery``: the latest ``rt/lf/bmsstate`` reading and its age [s]."""
    return {"soc_pct": b.soc_pct, "soh_pct": b.soh_pct, "voltage_v": b.voltage_v, "current_a": b.current_a,
            "power_w": b.power_w, "age_s": time.monotonic() - b.received_s, "source": "rt/lf/bmsstate"}


def refusal(guard: HealthGuard, backend) -> dict | None:
    """Why the robot's health refuses new reaches now (``HealthGuard.refusal`` with the
    backend's state of charge), or None."""
    b = battery(backend)
    return guard.refusal(b.soc_pct if b is not None else None)


def refuse(why: dict | None) -> None:
    """409 with the health guard's reason (motor_hot, battery_low, robot_type_mismatch,
    motor_error, waist_deviation, pelvis_tilt) and its values; nothing when ``why`` is None."""
    if why is None:
        return
    log.warning("reach_refused_health", extra={"error": why["error"], "values": why})
    raise Conflict(why["error"], why["message"], **{k: v for k, v in why.items() if k not in ("error", "message")})


def predicted_hot(thermal: dict | None, warn_c: float, joint_names: tuple[str, ...]) -> dict | None:
    """The refusal (``motor_hot``, ``source: prediction``) when the admission's planned path
    takes a winding to ``warn_c`` [degC] (its ``thermal`` report), else None."""
    if not thermal:
        return None
    peak = np.asarray(thermal["peak_winding_c"])
    i = int(np.argmax(peak))
    if peak[i] < warn_c:
        return None
    joint = joint_names[i]
    return {"error": "motor_hot", "message": f"the planned reach would take {joint}'s winding to {peak[i]:.1f} degC "
            f"(warning level {warn_c:.1f} degC)", "joint": joint, "joint_index": i, "sensor": "winding",
            "source": "prediction", "temperature_c": float(thermal["start_winding_c"][i]),
            "predicted_c": float(peak[i]), "limit_c": warn_c}


def measured_energy(samples: list[BatterySample], t0_s: float, t1_s: float, model_abs_j: float | None,
                    voltage_v_per_count: float, current_a_per_count: float) -> dict:
    """The battery's energy over a trial (``robot_link.bms_codec.energy_between``) beside the
    model's absolute arm energy [J]: what the battery topic says, with its resolution, its
    scale and the samples (trial time [s], V, A, %) for the archive's ``/battery``."""
    out = energy_between(samples, t0_s, t1_s)
    out.update(source="rt/lf/bmsstate", voltage_v_per_count=voltage_v_per_count,
               current_a_per_count=current_a_per_count, model_absolute_energy_j=model_abs_j,
               note="the whole robot's draw from the battery (the arm's plus the rest of the robot's); "
                    "scale assumed until read from a recording of the robot",
               samples_t_v_a_soc=[[round(b.received_s - t0_s, 4), b.voltage_v, b.current_a, b.soc_pct]
                                  for b in samples])
    return out
