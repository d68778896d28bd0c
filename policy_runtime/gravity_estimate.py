"""What a still arm's holding torque says about the load the model does not know.

At rest the motors hold the plant's gravity g_true(q), up to what the joints' dry friction
takes (anything within +-F). The loop commands the model's g(q), the estimate's Y(q) theta_hat,
the integral torque tau_i and the PD law's kp (q_ref - q): everything beyond g(q) is the
gravity error at that posture, seen through the stiction band. For an arm whose links weigh
(1 + sigma) x the model's and whose hand carries a point mass m at c (an apple, a gripper),
the error is Y(q) theta exactly, theta = (sigma, m, m c)
(:meth:`arm.model.ArmModel.gravity_error_regressor`); motors weaker by a common factor s
leave it so too (theta then holds ((1 + sigma) / s - 1, m / s, m c / s)).

One still posture gives 7 equations for 5 unknowns with the wrist's barely informative, so
:class:`GravityEstimator` fits theta as a ridge (maximum a posteriori) estimate:
theta_hat = argmin |N^-1/2 (Y theta - z)|^2 + |P^-1/2 theta|^2, N the stiction band's
variance per joint, P a prior from the load the product is built for, and bounds it to a
physical box. The fit is memoryless (the last still posture only): a grasp changes the load
between two reaches. The loop (:class:`policy_runtime.loop.ControlLoop`) fits it at the first
tick of every reach that starts from rest and then feeds Y(q) theta_hat forward along the
whole motion, so the goal meets the load it will hold instead of the start's integral torque.

Measured offline (400 random start/goal posture pairs, issue 10's randomised loads and
motors, stiction uniform within +-F, F 0.05-0.3 N m): the gravity torque still missing at
the goal is 0.17 N m mean (p95 0.40) with the estimate, against 0.86 (p95 1.87) carrying the
start's integral torque to the goal (the loop before) and 1.03 (p95 2.25) with neither; the
fit's residual carried to the goal as well: 0.28 (p95 0.53), hence only the residual beyond
the stiction band is carried (:meth:`GravityEstimator.fit`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from arm.model import GRAVITY_ERROR_PARAMETERS, ArmModel

#: Prior standard deviations of theta (:data:`arm.model.GRAVITY_ERROR_PARAMETERS`): sigma 0.1
#: [-] (issue 10's link masses +-15 % uniform, RMS 0.087, and motors down to 90 %); m 0.3 kg
#: (the RMS of issue 10's 0-0.5 kg payload: an apple of 0.1-0.3 kg and its grip); m c 0.01
#: kg m per axis (0.5 kg at issue 10's largest 5 cm offset is 0.025 kg m).
PRIOR_STD = (0.1, 0.3, 0.01, 0.01, 0.01)
#: Bounds of theta: sigma +-0.3 [-], m -0.5..1.5 kg (the model may be heavier than the arm;
#: 1.5 kg is 3 x issue 10's largest payload), |m c| <= 0.1 kg m per axis (1 kg at 10 cm).
THETA_MIN = (-0.3, -0.5, -0.1, -0.1, -0.1)
THETA_MAX = (0.3, 1.5, 0.1, 0.1, 0.1)
#: Floor of the per-joint noise standard deviation [N m] where the model names no friction
#: (chosen: half the embedded MJCF's 0.1 N m frictionloss).
NOISE_FLOOR_NM = 0.05
#: A reach's start is still (a posture the fit may use) while every low-pass filtered joint
#: speed is below this [rad/s] (the settle detector's 0.05 rad/s, ``policy_runtime.settle``).
REST_SPEED_RAD_S = 0.05


class GravityEstimateError(ValueError):
    """An estimate input that cannot be used (shape or non-finite values), with the values."""

    def __init__(self, what: str, value) -> None:
        super().__init__(f"gravity estimate: {what} = {value!r}")
        self.what, self.value = what, value


@dataclass(frozen=True)
class GravityEstimateConfig:
    """Attributes:
    enabled: fit and feed forward (False: the loop as before, integral torque only).
    prior_std: theta's prior standard deviations, in :data:`GRAVITY_ERROR_PARAMETERS` order
        ([-], [kg], [kg m] x 3).
    theta_min, theta_max: theta's bounds, same order and units.
    noise_floor_nm: smallest per-joint noise standard deviation [N m].
    rest_speed_rad_s: largest filtered joint speed of a start the fit uses [rad/s].
    """

    enabled: bool = True
    prior_std: tuple[float, ...] = PRIOR_STD
    theta_min: tuple[float, ...] = THETA_MIN
    theta_max: tuple[float, ...] = THETA_MAX
    noise_floor_nm: float = NOISE_FLOOR_NM
    rest_speed_rad_s: float = REST_SPEED_RAD_S

    def __post_init__(self) -> None:
        n = len(GRAVITY_ERROR_PARAMETERS)
        lo, hi, std = (np.asarray(v, float) for v in (self.theta_min, self.theta_max, self.prior_std))
        if not (lo.shape == hi.shape == std.shape == (n,) and np.all(np.isfinite(np.r_[lo, hi, std]))
                and np.all(lo <= 0) and np.all(hi >= 0) and np.all(std > 0)
                and self.noise_floor_nm > 0 and self.rest_speed_rad_s > 0):
            raise ValueError(f"invalid gravity estimate configuration {self}")


class GravityEstimator:
    """The bounded ridge estimate of theta from one still posture, and its torque.

    Args:
        arm: the controller's model (a copy is kept: its own Pinocchio data).
        config: prior, bounds, noise.
    """

    def __init__(self, arm: ArmModel, config: GravityEstimateConfig = GravityEstimateConfig()) -> None:
        self.arm = arm.copy()
        self.config = config
        n = len(GRAVITY_ERROR_PARAMETERS)
        self.theta = np.zeros(n)
        self._prior_precision = np.diag(1.0 / np.asarray(config.prior_std, float) ** 2)
        self._lo, self._hi = np.asarray(config.theta_min, float), np.asarray(config.theta_max, float)
        #: per-joint stiction band [N m]: the fit's noise scale and what is not carried
        self.band_nm = np.maximum(arm.joint_friction_nm, config.noise_floor_nm)
        self._noise_precision = 1.0 / self.band_nm ** 2
        self.fits = 0  # postures fitted since the last reset [-]

    @property
    def active(self) -> bool:
        """True once a fit left a non-zero estimate (its torque is then computed each tick)."""
        return bool(np.any(self.theta))

    def reset(self) -> None:
        """A new plant: nothing known."""
        self.theta[:] = 0.0
        self.fits = 0

    def torque_nm(self, q_rad: np.ndarray) -> np.ndarray:
        """Y(q) theta_hat [N m], (7,): the gravity the model misses at q, as estimated."""
        if not self.active:
            return np.zeros(len(self.band_nm))
        return self.arm.gravity_error_regressor(q_rad) @ self.theta

    def fit(self, q_rad: np.ndarray, z_nm: np.ndarray) -> np.ndarray:
        """Fit theta to the torque ``z_nm`` [N m], (7,), that holds the arm still at ``q_rad``
        [rad] beyond the model's gravity; returns the residual z - Y theta_hat beyond the
        stiction band (soft-thresholded by :attr:`band_nm`) [N m], (7,): the part no load
        explains and friction cannot take, which the integral keeps. Raises
        :class:`GravityEstimateError` on a non-finite or mis-shaped input (nothing changes)."""
        q, z = np.asarray(q_rad, float), np.asarray(z_nm, float)
        if q.shape != self.band_nm.shape or not np.all(np.isfinite(q)):
            raise GravityEstimateError("q_rad", q_rad)
        if z.shape != self.band_nm.shape or not np.all(np.isfinite(z)):
            raise GravityEstimateError("z_nm", z_nm)
        Y = self.arm.gravity_error_regressor(q)
        YtN = Y.T * self._noise_precision
        theta = np.linalg.solve(YtN @ Y + self._prior_precision, YtN @ z)
        np.clip(theta, self._lo, self._hi, out=theta)
        self.theta[:] = theta
        self.fits += 1
        r = z - Y @ theta
        return np.sign(r) * np.maximum(np.abs(r) - self.band_nm, 0.0)

    def to_dict(self) -> dict:
        """The estimate by parameter name (units in the names), and the fits made."""
        return {**{k: float(v) for k, v in zip(GRAVITY_ERROR_PARAMETERS, self.theta)}, "fits": self.fits}


def still(dq_filtered_rad_s: np.ndarray, config: GravityEstimateConfig) -> bool:
    """True when every filtered joint speed [rad/s] is below the config's rest speed."""
    return bool(np.max(np.abs(dq_filtered_rad_s)) < config.rest_speed_rad_s) and \
        math.isfinite(float(np.sum(dq_filtered_rad_s)))
