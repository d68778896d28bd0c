"""State guards: finite values, joint limits, joint speed, stale state.

Each guard is a small object holding its limits with a ``check(...)`` method that returns
a :class:`safety.events.SafetyTrip` or ``None`` (it never raises for a tripped check).
Guards work on plain numpy arrays in ``arm.JOINT_NAMES`` order, so the same guards run on
every backend (kinematic, MuJoCo, robot). Only :class:`StaleStateWatchdog` has state.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from arm.model import JOINT_NAMES
from safety.events import (
    JointLimitTrip,
    JointVelocityTrip,
    MalformedArrayTrip,
    NonFiniteTrip,
    SafetyConfigError,
    StaleStateTrip,
)

#: Joint-limit watchdog margin [rad] (chosen, not identified). The drivers, the kinematic
#: tracker and the action mapping keep targets inside the paper's limits (tab:joint_limits),
#: but the measured q may overshoot them slightly: MuJoCo's soft limit constraint and a real
#: driver let a joint penetrate by mrad under load, encoders quantise. 0.05 rad (2.9 deg)
#: is well above that and small against every joint range (>= 3.1 rad), so a trip means the
#: arm is really outside its commanded envelope (collision, lost control), not noise.
JOINT_LIMIT_MARGIN_RAD = 0.05

#: Joint-speed trip limit [rad/s] (chosen): commands are clipped to DQ_MAX_RAD_S = 2.5 rad/s
#: (paper tab:joint_limits), but the soft deployment PD (k_p 50, k_d 1.5) lets measured
#: speeds overshoot: the paper's 30 successful hardware trials peaked at 8.79 rad/s
#: (tab:hw_perjoint, |dq| max) and our MuJoCo model reaches ~5 rad/s on the shoulder. A trip
#: at 12 rad/s (4.8 x the command limit) means the arm is not following its commands.
JOINT_VELOCITY_LIMIT_RAD_S = 12.0

#: Stale-state limit [s]: 3 control periods of the 100 Hz loop (paper sec:mdp, dt 0.01 s).
#: Missing one or two samples is tolerated (jitter); a third means the state link is gone.
STALE_STATE_MAX_AGE_S = 0.030
#: Float tolerance of the stale-state comparison [s] (1 ns, far below any loop period).
STALE_AGE_TOLERANCE_S = 1e-9


def joint_vector(name: str, value: object, n_joints: int) -> np.ndarray | MalformedArrayTrip:
    """``value`` as a float array of shape (n_joints,), or a :class:`MalformedArrayTrip`."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return MalformedArrayTrip(name, None, (n_joints,))
    if arr.shape != (n_joints,):
        return MalformedArrayTrip(name, arr.shape, (n_joints,))
    return arr


def first_non_finite(name: str, values: np.ndarray) -> NonFiniteTrip | None:
    """A trip for the first nan/inf entry of ``values`` (flat index), else ``None``."""
    flat = np.asarray(values, dtype=float).ravel()
    bad = np.flatnonzero(~np.isfinite(flat))
    return NonFiniteTrip(name, int(bad[0]), float(flat[bad[0]])) if bad.size else None


class FiniteGuard:
    """Trips on the first non-finite entry of any named array (observation, action, state,
    command), checked in the order given."""

    def check(self, arrays: Mapping[str, object]) -> NonFiniteTrip | MalformedArrayTrip | None:
        """``arrays``: name -> array-like. Returns the first trip (array order, then index)."""
        for name, value in arrays.items():
            try:
                arr = np.asarray(value, dtype=float)
            except (TypeError, ValueError):
                return MalformedArrayTrip(name, None, None)
            trip = first_non_finite(name, arr)
            if trip is not None:
                return trip
        return None


def _check_limits(name: str, q_min: np.ndarray, q_max: np.ndarray) -> None:
    if q_min.shape != q_max.shape or q_min.ndim != 1:
        raise SafetyConfigError(name, (q_min.shape, q_max.shape), "need two (n,) arrays")
    if not (np.all(np.isfinite(q_min)) and np.all(np.isfinite(q_max)) and np.all(q_max > q_min)):
        raise SafetyConfigError(name, (q_min, q_max), "need finite limits with q_max > q_min")


class JointLimitWatchdog:
    """Trips when a joint position leaves [q_min - margin, q_max + margin].

    Args:
        q_min_rad, q_max_rad: joint limits [rad], (n,) (e.g. ``ArmModel.q_min_rad``).
        margin_rad: widening of the limits before a trip [rad]; default
            :data:`JOINT_LIMIT_MARGIN_RAD` (0.05 rad, see there why).
        joint_names: names reported in the trip; default ``arm.JOINT_NAMES``.

    Of several joints outside, the one furthest outside is reported; ``limit`` is the
    widened bound it crossed.
    """

    def __init__(self, q_min_rad: np.ndarray, q_max_rad: np.ndarray, margin_rad: float = JOINT_LIMIT_MARGIN_RAD,
                 joint_names: Sequence[str] = JOINT_NAMES) -> None:
        q_min, q_max = np.asarray(q_min_rad, float), np.asarray(q_max_rad, float)
        _check_limits("q_min_rad/q_max_rad", q_min, q_max)
        if not (np.isfinite(margin_rad) and margin_rad >= 0):
            raise SafetyConfigError("margin_rad", margin_rad, "need a finite margin >= 0 rad")
        if len(joint_names) != q_min.size:
            raise SafetyConfigError("joint_names", joint_names, f"need {q_min.size} names")
        self.margin_rad = float(margin_rad)
        self.lower_rad = q_min - self.margin_rad
        self.upper_rad = q_max + self.margin_rad
        self.joint_names = tuple(joint_names)

    def check(self, q_rad: np.ndarray) -> JointLimitTrip | None:
        """``q_rad``: finite joint positions [rad], (n,)."""
        below = self.lower_rad - q_rad
        above = q_rad - self.upper_rad
        excess = np.maximum(below, above)
        i = int(np.argmax(excess))
        if excess[i] <= 0.0:
            return None
        limit = self.lower_rad[i] if below[i] > 0 else self.upper_rad[i]
        return JointLimitTrip(i, self.joint_names[i], q_rad[i], limit)


class JointVelocityWatchdog:
    """Trips when |dq| of a joint exceeds ``limit_rad_s``.

    Args:
        limit_rad_s: trip speed [rad/s], scalar or (n,); default
            :data:`JOINT_VELOCITY_LIMIT_RAD_S` (12 rad/s, see there why).
        joint_names: names reported in the trip; default ``arm.JOINT_NAMES``.

    Of several joints too fast, the one with the largest |dq| / limit is reported.
    """

    def __init__(self, limit_rad_s: float | np.ndarray = JOINT_VELOCITY_LIMIT_RAD_S,
                 joint_names: Sequence[str] = JOINT_NAMES) -> None:
        limit = np.broadcast_to(np.asarray(limit_rad_s, float), (len(joint_names),)).copy()
        if not (np.all(np.isfinite(limit)) and np.all(limit > 0)):
            raise SafetyConfigError("limit_rad_s", limit_rad_s, "need finite limits > 0 rad/s")
        self.limit_rad_s = limit
        self.joint_names = tuple(joint_names)

    def check(self, dq_rad_s: np.ndarray) -> JointVelocityTrip | None:
        """``dq_rad_s``: finite joint velocities [rad/s], (n,)."""
        ratio = np.abs(dq_rad_s) / self.limit_rad_s
        i = int(np.argmax(ratio))
        if ratio[i] <= 1.0:
            return None
        return JointVelocityTrip(i, self.joint_names[i], dq_rad_s[i], self.limit_rad_s[i])


class StaleStateWatchdog:
    """Trips when the state is older than ``max_age_s``.

    Fed every loop tick with the loop clock ``now_s`` and the latest sample's ``seq`` and
    ``stamp_s`` (and, optionally, its ``received_s``). Two ways to measure the age:

    * ``received_s`` finite (a real-time backend that knows when it received the sample,
      on the loop's clock, ``time.monotonic()``): age = ``now_s - received_s``. This is the
      true age of the sample, independent of the loop's phase, so the watchdog trips at
      the first tick at least ``max_age_s`` after the last sample *arrived*, and also when
      the very first sample after a reset is already old.
    * otherwise (simulators, lock-step clocks): a sample is new when its ``seq`` differs
      from the previous one; the age is ``now_s`` minus the loop time at which the last new
      sample was first seen (the backend stamp is only reported: the backend clock need not
      match the loop clock). The first call after construction or :meth:`reset` counts as
      a new sample.

    Args:
        max_age_s: maximum age [s]; default :data:`STALE_STATE_MAX_AGE_S` (30 ms).
    """

    def __init__(self, max_age_s: float = STALE_STATE_MAX_AGE_S) -> None:
        if not (np.isfinite(max_age_s) and max_age_s > 0):
            raise SafetyConfigError("max_age_s", max_age_s, "need a positive number of seconds")
        self.max_age_s = float(max_age_s)
        self.reset()

    def reset(self) -> None:
        """Forget the last sample (after a backend reset or reconnect)."""
        self._last_seq: int | None = None
        self._last_new_s = float("nan")

    def deadline_s(self, received_s: float) -> float:
        """Time at which a sample received at ``received_s`` goes stale [s] (the clock of
        ``received_s``); +inf when the receive time is unknown (nan): then only a tick can
        tell a new sample from an old one."""
        return float(received_s) + self.max_age_s if np.isfinite(received_s) else float("inf")

    def check(self, now_s: float, seq: int, stamp_s: float,
              received_s: float = float("nan")) -> StaleStateTrip | None:
        """Record this tick's sample and return a trip when it is too old.

        Args:
            now_s: loop clock [s].
            seq, stamp_s: the sample's sequence number and backend stamp [s].
            received_s: receive time of the sample on the same clock as ``now_s`` [s], or
                nan (unknown: the age counts from the tick that first saw ``seq``).
        """
        new = self._last_seq is None or seq != self._last_seq
        if new:
            self._last_seq, self._last_new_s = int(seq), float(now_s)
        if np.isfinite(received_s):
            age_s = float(now_s) - float(received_s)
        elif new:
            return None
        else:
            age_s = float(now_s) - self._last_new_s
        # "no new state within 30 ms" trips at 30 ms; 1 ns absorbs float error of k * dt sums
        if age_s >= self.max_age_s - STALE_AGE_TOLERANCE_S:
            return StaleStateTrip(age_s, self.max_age_s, seq, stamp_s)
        return None
