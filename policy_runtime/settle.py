"""Settle-and-hold: what makes a reach *arrive and stay* on a plant that is not the model.

Two small parts used by :class:`policy_runtime.loop.ControlLoop`:

* :class:`JointIntegrator`: bounded integral action on the joint error to the
  controller's reference, added to the feed-forward torque. It removes the steady-state
  error that an unknown payload, link-mass error or weaker motors leave under the PD law
  and the model's gravity feed-forward (kp 50 N m/rad: 1 N m of unmodelled gravity is
  0.02 rad of sag). It integrates only while the reference is (nearly) at rest, so the
  tracking lag of a fast motion does not wind it up, and only while the arm itself is
  (nearly) at rest, so an oscillation does not wind it up either (a motor weaker than its
  specification saturates unseen by the torque clamp); a joint whose last command the torque
  clamp shaped does not integrate further in the same direction (conditional-integration
  anti-windup); each joint's integral torque is bounded. The integral is kept from the hold
  into the next reach (the arm carries the same payload: no torque step at the start) and
  is frozen while the reference moves.
* :class:`SettleDetector`: a reach has *settled* when, for a dwell time, the EE is within
  the settle tolerances of the target, the low-pass filtered joint speeds are below a
  threshold, the controller's reference has come to rest, and the arm sits on that
  reference (filtered joint error, seen at the hand through the EE Jacobian): only then has
  the integral action nothing left to move, so the arm stays where it settled. The filters keep sensor noise (0.001 rad,
  0.05 rad/s white) from resetting the dwell.

Gains and bounds are chosen by measurement (``g1reach robustness``, README).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Integral gain [N m/(rad s)]: kp / Ki = 50 / 150 = 0.33 s integral time at the
#: deployment kp 50 N m/rad. Chosen by measurement on the combined randomised plant
#: (README, "Settle and hold"); the shoulder's third-order loop I s^3 + kd s^2 + kp s + Ki
#: stays stable for Ki < kd kp / I (Routh), i.e. for I < 0.5 kg m^2 at kd 1.5.
INTEGRAL_GAIN_NM_PER_RAD_S = 150.0
#: Bound of each joint's integral torque as a fraction of its torque limit [-]
#: (chosen: 0.3 x 25 = 7.5 N m covers 0.5 kg at the 0.5 m reach (2.5 N m) plus a 15 %
#: link-mass error (~1.5 N m) twice over; 0.3 x 5 = 1.5 N m at the wrist pitch/yaw).
INTEGRAL_LIMIT_FRACTION = 0.3
#: The integral runs only while every joint of the reference moves slower than this
#: [rad/s] (chosen: 0.2 rad/s, a tenth of the 2.5 rad/s speed limit).
INTEGRAL_GATE_SPEED_RAD_S = 0.2
#: ... and only while every low-pass filtered *measured* joint speed is below this [rad/s]
#: (same 0.2 rad/s). Measured (issue 15, README "Settle and hold"): on the foreign plant
#: (``results/collision/foreign_plant.toml``: motors at 90 % of their torque, 80 % gains,
#: 2 ticks of delay, 0.5 kg payload) a hold released 0.1 rad off its pose, or the optimal
#: controller's arrival, wound the integral up against the motor's hidden saturation into a
#: +-0.45 rad shoulder limit cycle that never decayed (6 of 50 reaches unsettled); with this
#: gate all 6 settle and the hold converges. The reference gate alone cannot see it: in a
#: hold the reference is at rest.
INTEGRAL_ARM_SPEED_GATE_RAD_S = 0.2
#: Time constant of that speed filter [s] (the settle detector's, 5 control periods: the
#: filtered 0.05 rad/s white sensor noise is ~0.016 rad/s, far below the gate).
INTEGRAL_SPEED_FILTER_S = 0.05

#: Settle tolerances (issue 10 defaults): 5 mm, 1.5 deg.
SETTLE_POSITION_M = 0.005
SETTLE_ORIENTATION_RAD = math.radians(1.5)
#: Largest low-pass filtered joint speed of a settled arm [rad/s] (chosen: 0.05 rad/s moves
#: the EE < 3 mm/s at a 0.6 m lever; the filtered noise of 0.05 rad/s white noise is ~0.016).
SETTLE_SPEED_RAD_S = 0.05
#: Time constant of the joint-speed low-pass filter [s] (chosen: 5 control periods).
SETTLE_SPEED_FILTER_S = 0.05
#: Largest reference speed of a settled reach [rad/s] (chosen: the attractor's tail; 0.02
#: rad/s is < 1 cm/s at the EE).
SETTLE_REFERENCE_SPEED_RAD_S = 0.02
#: Largest filtered joint error to the reference of a settled arm, seen at the hand:
#: |J_p (q_ref - q)| [m] and |J_w (q_ref - q)| [rad], J the EE Jacobian. Chosen: 2 mm and
#: 0.5 deg, what the integral action could still move the hand; per joint in rad (0.002)
#: this refused 4/200 combined-plant reaches whose hands sat within 1.3 mm / 0.16 deg while
#: the shoulders hunted ~0.002 rad on 2.6-2.9x dry friction (measured, README).
SETTLE_TRACKING_ERROR_M = 0.002
SETTLE_TRACKING_ERROR_RAD = math.radians(0.5)
#: How long the arm must stay inside before it counts as settled [ticks] (0.2 s).
SETTLE_DWELL_TICKS = 20
#: Longest settle after the first entry into the success tolerance [s] (chosen: 3 s, the
#: slowest attractor (2.5 rad/s) needs ~2 s to bring its reference to rest).
SETTLE_TIMEOUT_S = 3.0


@dataclass(frozen=True)
class IntegralConfig:
    """Attributes:
    gain_nm_per_rad_s: Ki [N m/(rad s)]; 0 turns the integral off.
    limit_fraction: per-joint bound as a fraction of the torque limit [-].
    gate_speed_rad_s: integrate only while max |dq_ref| is below this [rad/s].
    arm_speed_gate_rad_s: ... and max |filtered dq| of the measured joints below this [rad/s]
        (``math.inf``: no such gate, as before issue 15).
    speed_filter_s: low-pass time constant of that measured speed [s].
    """

    gain_nm_per_rad_s: float = INTEGRAL_GAIN_NM_PER_RAD_S
    limit_fraction: float = INTEGRAL_LIMIT_FRACTION
    gate_speed_rad_s: float = INTEGRAL_GATE_SPEED_RAD_S
    arm_speed_gate_rad_s: float = INTEGRAL_ARM_SPEED_GATE_RAD_S
    speed_filter_s: float = INTEGRAL_SPEED_FILTER_S

    def __post_init__(self) -> None:
        if not (self.gain_nm_per_rad_s >= 0 and 0 <= self.limit_fraction <= 1 and self.gate_speed_rad_s >= 0
                and self.arm_speed_gate_rad_s > 0 and math.isfinite(self.speed_filter_s)
                and self.speed_filter_s >= 0):
            raise ValueError(f"invalid integral configuration {self}")


class JointIntegrator:
    """tau_i += Ki (q_ref - q) dt, bounded, gated and with conditional anti-windup.

    Args:
        config: gains and bounds.
        torque_limit_nm: per-joint torque limits [N m], (n,).
    """

    def __init__(self, config: IntegralConfig, torque_limit_nm: np.ndarray) -> None:
        self.config = config
        self.limit_nm = config.limit_fraction * np.asarray(torque_limit_nm, float)
        self.tau_nm = np.zeros(len(self.limit_nm))
        self.dq_filtered_rad_s = np.zeros(len(self.limit_nm))  # low-pass measured joint speeds [rad/s]
        self._alpha_dt: tuple[float, float] = (math.nan, 1.0)   # (dt [s], filter weight [-]) cached

    def reset(self) -> None:
        """A new plant at rest: nothing integrated, no motion."""
        self.tau_nm[:] = 0.0
        self.dq_filtered_rad_s[:] = 0.0

    def update(self, q_ref_rad: np.ndarray, dq_ref_rad_s: np.ndarray, q_rad: np.ndarray, dq_rad_s: np.ndarray,
               dt_s: float, clamped: np.ndarray | None = None) -> np.ndarray:
        """One control period; returns the integral torque [N m] (the internal array: copy to keep).

        Args:
            q_ref_rad, dq_ref_rad_s: the controller's reference (before the clamp) [rad], [rad/s].
            q_rad, dq_rad_s: measured joint positions [rad] and speeds [rad/s].
            dt_s: control period [s].
            clamped: bool (n,): the torque clamp shaped the joint's previous command.
        """
        cfg = self.config
        if self._alpha_dt[0] != dt_s:
            tau_f = cfg.speed_filter_s
            self._alpha_dt = (dt_s, 1.0 if tau_f == 0 else 1.0 - math.exp(-dt_s / tau_f))
        f = self.dq_filtered_rad_s
        f += self._alpha_dt[1] * (dq_rad_s - f)
        if (cfg.gain_nm_per_rad_s == 0.0 or np.maximum.reduce(np.abs(dq_ref_rad_s)) >= cfg.gate_speed_rad_s
                or np.maximum.reduce(np.abs(f)) >= cfg.arm_speed_gate_rad_s):
            return self.tau_nm
        step = cfg.gain_nm_per_rad_s * (q_ref_rad - q_rad) * dt_s
        if clamped is not None and np.logical_or.reduce(clamped):
            # do not push a shaped joint further into its limit
            step = np.where(clamped & (np.sign(step) == np.sign(self.tau_nm)), 0.0, step)
        self.tau_nm += step
        return self._bound()

    def rebase(self, tau_nm: np.ndarray) -> np.ndarray:
        """Set the integral torque [N m], (n,) (within its bound): what the integral keeps once
        another feed-forward took over the rest (``ControlLoop.begin_reach``)."""
        self.tau_nm[:] = tau_nm
        return self._bound()

    def _bound(self) -> np.ndarray:
        tau = self.tau_nm
        np.minimum(np.maximum(tau, -self.limit_nm, out=tau), self.limit_nm, out=tau)  # np.clip's values
        return tau


@dataclass(frozen=True)
class SettleConfig:
    """Attributes:
    enabled: settle after the first entry (False: the paper's stop at first entry).
    position_m, orientation_rad: settle tolerances [m], [rad].
    speed_rad_s: largest filtered joint speed [rad/s].
    speed_filter_s: low-pass time constant of the joint speeds and errors [s].
    reference_speed_rad_s: largest reference speed [rad/s].
    tracking_error_m, tracking_error_rad: largest filtered joint error to the reference seen
        at the hand, position [m] and rotation [rad].
    dwell_ticks: consecutive ticks inside [ticks].
    timeout_ticks: longest settle after the first entry [ticks].
    """

    enabled: bool = True
    position_m: float = SETTLE_POSITION_M
    orientation_rad: float = SETTLE_ORIENTATION_RAD
    speed_rad_s: float = SETTLE_SPEED_RAD_S
    speed_filter_s: float = SETTLE_SPEED_FILTER_S
    reference_speed_rad_s: float = SETTLE_REFERENCE_SPEED_RAD_S
    tracking_error_m: float = SETTLE_TRACKING_ERROR_M
    tracking_error_rad: float = SETTLE_TRACKING_ERROR_RAD
    dwell_ticks: int = SETTLE_DWELL_TICKS
    timeout_ticks: int = int(round(SETTLE_TIMEOUT_S / 0.01))

    def __post_init__(self) -> None:
        if not (self.position_m > 0 and self.orientation_rad > 0 and self.speed_rad_s > 0
                and self.speed_filter_s >= 0 and self.dwell_ticks >= 1 and self.timeout_ticks >= 1):
            raise ValueError(f"invalid settle configuration {self}")


class SettleDetector:
    """Counts consecutive ticks inside the settle tolerances at low filtered speed."""

    def __init__(self, config: SettleConfig, dt_s: float, n_joints: int = 7) -> None:
        self.config = config
        self.alpha = 1.0 if config.speed_filter_s == 0 else 1.0 - math.exp(-dt_s / config.speed_filter_s)
        self.dq_filtered = np.zeros(n_joints)
        self.error_filtered = np.full(6, np.inf)  # J (q_ref - q): hand position [m], rotation [rad]
        self._error_finite = False  # error_filtered holds no inf/nan
        self.dwell = 0

    def reset(self, dq_rad_s: np.ndarray) -> None:
        self.dq_filtered[:] = dq_rad_s
        self.error_filtered[:] = np.inf
        self._error_finite = False
        self.dwell = 0

    def update(self, position_error_m: float, orientation_error_rad: float, dq_rad_s: np.ndarray,
               tracking_error_ee: np.ndarray | None = None, dq_ref_rad_s: np.ndarray | None = None) -> bool:
        """Feed one tick; True once the dwell is complete.

        Args:
            position_error_m, orientation_error_rad: EE error to the target [m], [rad].
            dq_rad_s: measured joint speeds [rad/s].
            tracking_error_ee: J (q_ref - q) of the previous command, (6,): hand position [m]
                and rotation [rad] (None before the first command).
            dq_ref_rad_s: the previous command's reference speed [rad/s] (None before the first).
        """
        a = self.alpha
        self.dq_filtered += a * (dq_rad_s - self.dq_filtered)
        if tracking_error_ee is None:
            return False
        if not self._error_finite:
            self.error_filtered[:] = tracking_error_ee
            self._error_finite = math.isfinite(self.error_filtered.sum())
        else:
            self.error_filtered += a * (tracking_error_ee - self.error_filtered)
            self._error_finite = math.isfinite(self.error_filtered.sum())
        c = self.config
        inside = (position_error_m < c.position_m and orientation_error_rad < c.orientation_rad
                  and float(np.max(np.abs(self.dq_filtered))) < c.speed_rad_s
                  and float(np.max(np.abs(dq_ref_rad_s))) < c.reference_speed_rad_s
                  and float(np.linalg.norm(self.error_filtered[:3])) < c.tracking_error_m
                  and float(np.linalg.norm(self.error_filtered[3:])) < c.tracking_error_rad)
        self.dwell = self.dwell + 1 if inside else 0
        return self.dwell >= c.dwell_ticks

    @property
    def speed_rad_s(self) -> float:
        """Largest filtered joint speed [rad/s]."""
        return float(np.max(np.abs(self.dq_filtered)))
