"""The runtime proximity guard: the measured arm must not close in on the body or the scene.

Every tick, on every backend, in every state of the controller manager: the signed
distance (``arm.collision``) of every pair at the measured configuration, d, and at the
configuration one tick ahead at the measured joint speeds (q + dq dt), d1. Per pair, the
difference is the closing speed v = (d - d1) / dt [m/s] and the distance predicted
``lookahead_s`` ahead is d - v lookahead (a distance extrapolated, not a configuration, so
a small obstacle cannot be jumped over; per pair, so an obstacle approached fast is seen
while another pair is still the closest). It trips (``collision_imminent``) when a pair is
closing in (v above :data:`CLOSING_SPEED_MIN_M_S`) and the smaller of its d and predicted
distance is below ``margin_m``. An arm held still next to an obstacle (its holding jitter
closes no pair at a measurable speed), or one moving away from it, is not stopped, so an
operator can reset and retreat.

Defaults:
- ``margin_m`` = 5 mm: admission plans every step of a path at least
  :data:`safety.admission.COLLISION_MARGIN_M` (15 mm) clear, so the guard only acts on
  what the plan did not foresee (an obstacle that appeared, a plant that strays from the
  plan by more than 10 mm);
- ``lookahead_s`` = 0.1 s: twice the safe stop's braking, measured on the MuJoCo plant
  (``tests/test_collision.py``: a hand at 0.51 m/s stops within 23 mm, i.e. v x 0.045 s).
"""

from __future__ import annotations

import math

import numpy as np

from arm.collision import Clearance, CollisionModel
from safety.events import SafetyTrip

#: Trip below this signed distance while closing in [m] (see the module docstring).
GUARD_MARGIN_M = 0.005
#: Prediction horizon at the measured joint speeds [s] (the safe stop's braking time).
GUARD_LOOKAHEAD_S = 0.1
#: A pair closes in only above this closing speed [m/s]. A still arm's holding jitter is
#: no approach: on the MuJoCo plant a held arm's closing speeds are below 1e-6 m/s
#: (issue 25 measured 4.8e-08 m/s and 1.2e-11 m/s, ``tests/test_scene_guard.py`` measures
#: the hold), on the kinematic backend exactly 0. 1 mm/s gains 0.1 mm in the 0.1 s
#: lookahead (2 % of the 5 mm margin) and needs 5 s to cross the whole margin, so the
#: guard's stops of a moving arm are unchanged to 0.1 mm. Not a filter of sensor noise:
#: the robot's dq noise (sigma 0.05 rad/s on the foreign plant, ~25 mm/s at a pair) is
#: far above it; a scene change is therefore refused inside the admission margin of the
#: arm's current pose (``service.trials.TrialManager.put_scene``) instead.
CLOSING_SPEED_MIN_M_S = 1e-3
#: Broad phase: a pair is computed exactly while its distance's lower bound is within this
#: much of the distance where it could trip [m] (hysteresis: chosen so that a pair near the
#: trip region is computed every tick, and one that moves away is dropped after a few
#: centimetres; soundness does not depend on it, only how often far pairs are refreshed).
BROAD_PHASE_BUFFER_M = 0.05


class CollisionImminentTrip(SafetyTrip):
    """The arm is closing in on the body or the scene.

    Attributes: pair (left-arm primitive, other), distance_m (measured configuration) [m],
    closing_speed_m_s [m/s], predicted_distance_m (``lookahead_s`` ahead) [m], margin_m [m],
    kind (``self`` or ``obstacle``).
    """

    reason = "collision_imminent"

    def __init__(self, now: Clearance, predicted_m: float, closing_m_s: float, margin_m: float,
                 lookahead_s: float) -> None:
        self.pair, self.kind = now.pair, now.kind
        self.distance_m, self.predicted_distance_m = float(now.distance_m), float(predicted_m)
        self.closing_speed_m_s = float(closing_m_s)
        self.margin_m, self.lookahead_s = float(margin_m), float(lookahead_s)
        super().__init__(f"{self.reason}: {self.pair[0]} - {self.pair[1]} at {self.distance_m * 1e3:.1f} mm, "
                         f"closing at {self.closing_speed_m_s:.2f} m/s: {self.predicted_distance_m * 1e3:.1f} mm in "
                         f"{self.lookahead_s:.2f} s "
                         f"(margin {self.margin_m * 1e3:.1f} mm)")

    def details(self) -> dict:
        return {"pair": list(self.pair), "kind": self.kind, "distance_m": self.distance_m,
                "predicted_distance_m": self.predicted_distance_m, "closing_speed_m_s": self.closing_speed_m_s,
                "margin_m": self.margin_m,
                "lookahead_s": self.lookahead_s}


class ProximityGuard:
    """Args:
        model: the collision model (its own copy: the guard runs on the control thread).
        margin_m: trip distance [m] (:data:`GUARD_MARGIN_M`).
        lookahead_s: prediction horizon [s] (:data:`GUARD_LOOKAHEAD_S`).
        dt_s: the tick period, the one-tick prediction's step [s] (paper: 0.01 s).

    A new scene is a new model handed over with :meth:`set_model` (any thread: one
    reference assignment, read once per check).

    Broad phase: each pair keeps a lower bound of its distance: the exact distance where it
    was last computed, less sum_i B_i |dq_i| of every step since (``CollisionModel.motion_bounds``
    B [m/rad]: the distance changes by at most that), and its closing speed is at most
    v = sum_i B_i |dq_i|, so it cannot trip while that lower bound is at least
    margin + v lookahead. Only the other pairs (plus :data:`BROAD_PHASE_BUFFER_M`) are
    computed exactly, at q and at q + dq dt: the same trips as computing every pair
    (``tests/test_collision.py`` compares them), at a few pairs' cost per tick.
    """

    def __init__(self, model: CollisionModel, margin_m: float = GUARD_MARGIN_M,
                 lookahead_s: float = GUARD_LOOKAHEAD_S, dt_s: float = 0.01) -> None:
        if not (math.isfinite(margin_m) and margin_m >= 0.0):
            raise ValueError(f"margin_m must be finite and >= 0 m, got {margin_m!r}")
        if not (math.isfinite(lookahead_s) and lookahead_s >= 0.0):
            raise ValueError(f"lookahead_s must be finite and >= 0 s, got {lookahead_s!r}")
        self.model = model
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be finite and > 0 s, got {dt_s!r}")
        self.margin_m, self.lookahead_s, self.dt_s = float(margin_m), float(lookahead_s), float(dt_s)
        self.last: Clearance | None = None  # the closest exactly computed pair, of the latest check
        self.exact_pairs = 0  # pairs computed exactly at the latest check [-]
        self._q_pred = np.zeros(7)
        self._bp_model: CollisionModel | None = None  # the model the broad-phase state is for

    def set_model(self, model: CollisionModel) -> None:
        self.model = model

    def _reset_broad_phase(self, model: CollisionModel) -> None:
        n = len(model.pair_names)
        self._bounds = model.motion_bounds()  # (pairs, 7) [m/rad]
        self._lower = np.full(n, -np.inf)  # per pair: a lower bound of its distance now [m] (unknown)
        self._q_prev: np.ndarray | None = None  # the configuration of the previous check [rad]
        self._motion = np.zeros((2, 7))  # |q - q_prev| [rad], |dq| [rad/s]
        self._bp_model = model

    def check(self, q_rad: np.ndarray, dq_rad_s: np.ndarray) -> CollisionImminentTrip | None:
        """Measured q [rad] and dq [rad/s], (7,) -> a trip, or None."""
        model = self.model
        if model is not self._bp_model:
            self._reset_broad_phase(model)
        if not len(self._lower):
            return None
        m = self._motion
        if self._q_prev is None:
            self._q_prev = np.array(q_rad, dtype=float)
        np.subtract(q_rad, self._q_prev, out=m[0])
        np.copyto(m[1], dq_rad_s)
        np.abs(m, out=m)
        np.copyto(self._q_prev, q_rad)
        bound = self._bounds @ m.T  # (pairs, 2): motion since the last check [m], closing speed [m/s]
        lower = self._lower
        lower -= bound[:, 0]
        idx = np.flatnonzero(lower < self.margin_m + BROAD_PHASE_BUFFER_M + bound[:, 1] * self.lookahead_s)
        self.exact_pairs = len(idx)
        if not len(idx):
            return None
        d_now = model.distances_of(q_rad, idx)
        lower[idx] = d_now
        k_min = int(np.argmin(d_now))
        self.last = model.clearance_of(int(idx[k_min]), float(d_now[k_min]))
        np.multiply(dq_rad_s, self.dt_s, out=self._q_pred)
        self._q_pred += q_rad
        closing = (d_now - model.distances_of(self._q_pred, idx)) / self.dt_s  # per pair [m/s]
        predicted = d_now - np.maximum(closing, 0.0) * self.lookahead_s
        bad = (closing > CLOSING_SPEED_MIN_M_S) & (np.minimum(d_now, predicted) < self.margin_m)
        if not bad.any():
            return None
        j = int(np.flatnonzero(bad)[np.argmin(predicted[bad])])
        now = model.clearance_of(int(idx[j]), float(d_now[j]))
        return CollisionImminentTrip(now, float(predicted[j]), float(closing[j]), self.margin_m, self.lookahead_s)
