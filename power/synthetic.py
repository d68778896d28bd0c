"""Plausible synthetic trials with a known parameter set (numpy only; also the emulator's
test sources): min-jerk and multi-sine motions, torques from a gravity- and inertia-like
model, power from eq:power averaged over the sensor's windows plus noise."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from power.model import PowerModel, PowerParams
from power.regressor import PAPER_N_JOINTS, window_average
from power.trial_data import TrialData

#: Synthetic trials: sample rate of torques/velocities [Hz] (the G1 streams 500 Hz; 100 Hz
#: keeps tests fast and is far above the 1 Hz power rate).
SYNTH_SAMPLE_RATE_HZ = 100.0
#: Synthetic trials: joint speed limit [rad/s] (paper tab:joint_limits, 2.5 rad/s for all).
SYNTH_DQ_MAX_RAD_S = 2.5
#: Synthetic "sines" trials: speed amplitude levels as fractions of the speed limit, and
#: their probabilities (design choice: three levels are the fewest that separate |dq| from
#: dq^2; the extremes excite most; this halves the data needed vs. uniform levels).
SYNTH_SPEED_LEVELS = (0.0, 0.5, 1.0)
SYNTH_SPEED_LEVEL_PROB = (0.25, 0.25, 0.5)
#: Synthetic trials: peak |torque| per joint for the G1 left arm [N m] (design choice,
#: within the motor limits 25/25/25/25/25/5/5 N m of the embedded model).
SYNTH_TAU_MAX_NM = (20.0, 20.0, 20.0, 20.0, 3.0, 3.0, 3.0)
#: Synthetic trials: amplitude of the configuration-dependent ("gravity-ish") torque per
#: joint [N m] (design choice; shoulder pitch carries the arm, wrists carry the hand).
SYNTH_GRAVITY_NM = (8.0, 6.0, 2.0, 4.0, 1.0, 1.5, 0.8)
#: Synthetic trials: effective inertia per joint incl. reflected rotor inertia [kg m^2]
#: (design choice, order of magnitude of a 2-3 kg arm link at 0.2-0.3 m).
SYNTH_INERTIA_KGM2 = (0.8, 0.7, 0.4, 0.4, 0.05, 0.05, 0.04)


def measure_power(params: PowerParams, tau0_nm: np.ndarray, t_s: np.ndarray, tau_nm: np.ndarray,
                  dq_rad_s: np.ndarray, t_power_s: np.ndarray, window_s: float, noise_w: float,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A simulated power sensor: eq:power averaged over each window + Gaussian noise.

    Uses the window convention of :func:`window_average`.  Returns ``(t_power_s, power_w)``
    for the windows that :func:`window_average` keeps.
    """
    p_true = PowerModel(params, tau0_nm).power_w(tau_nm, dq_rad_s)
    mean_w, keep = window_average(t_s, p_true[:, None], t_power_s, window_s)
    noisy = mean_w[:, 0] + rng.normal(0.0, noise_w, size=mean_w.shape[0]) if noise_w > 0 else mean_w[:, 0]
    return np.asarray(t_power_s, dtype=float)[keep], noisy


def _minjerk_dq(n_joints: int, duration_s: float, t: np.ndarray, vmax: np.ndarray, q_lo: np.ndarray,
                q_hi: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint-space reaches: min-jerk segments between random targets, with random rests."""
    q = np.zeros((t.size, n_joints))
    dq = np.zeros_like(q)
    ddq = np.zeros_like(q)
    q_cur = rng.uniform(q_lo, q_hi)
    q[:] = q_cur
    t0 = 0.0
    while t0 < duration_s:
        q_new = rng.uniform(q_lo, q_hi)
        # only some joints move in a segment, so joint speeds vary independently
        moving = rng.random(n_joints) < 0.7
        q_new = np.where(moving, q_new, q_cur)
        dqv = q_new - q_cur
        # min-jerk peak speed is 1.875 |dq| / T; pick T so each joint stays under its vmax
        speed_scale = rng.uniform(0.3, 1.0)
        T = max(0.4, float(np.max(1.875 * np.abs(dqv) / (vmax * speed_scale))))
        sel = (t >= t0) & (t < t0 + T)
        tau_ = (t[sel] - t0) / T
        s = 10 * tau_**3 - 15 * tau_**4 + 6 * tau_**5
        ds = (30 * tau_**2 - 60 * tau_**3 + 30 * tau_**4) / T
        dds = (60 * tau_ - 180 * tau_**2 + 120 * tau_**3) / T**2
        q[sel] = q_cur + np.outer(s, dqv)
        dq[sel] = np.outer(ds, dqv)
        ddq[sel] = np.outer(dds, dqv)
        q[t >= t0 + T] = q_new
        q_cur = q_new
        t0 += T + rng.uniform(0.0, 1.5)  # rest between reaches [s]
    return q, dq, ddq


def _sines_dq(n_joints: int, t: np.ndarray, vmax: np.ndarray, q_mid: np.ndarray,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Oscillations whose speed amplitude changes every few seconds (rest included).

    Per joint: dq_i(t) = V_i(t) sin(2 pi f_i t + phi_i) with f_i in 0.4-1.2 Hz and V_i(t)
    a random level of :data:`SYNTH_SPEED_LEVELS` * vmax_i held for 2-6 s and cross-faded
    (cosine, 0.5 s); levels
    are drawn per joint, so joint speeds vary independently.  q is the integral of dq
    around ``q_mid``, ddq its derivative.
    """
    dt = float(t[1] - t[0]) if t.size > 1 else 1.0
    dq = np.zeros((t.size, n_joints))
    for i in range(n_joints):
        level = np.zeros(t.size)
        t0, v_prev = 0.0, rng.uniform(0.0, vmax[i])
        while t0 < t[-1] + dt:
            hold = rng.uniform(2.0, 6.0)  # [s]
            v_new = vmax[i] * rng.choice(SYNTH_SPEED_LEVELS, p=SYNTH_SPEED_LEVEL_PROB)
            sel = (t >= t0) & (t < t0 + hold)
            ramp = np.clip((t[sel] - t0) / 0.5, 0.0, 1.0)  # 0.5 s cross-fade
            level[sel] = v_prev + (v_new - v_prev) * 0.5 * (1 - np.cos(np.pi * ramp))
            t0, v_prev = t0 + hold, v_new
        f, ph = rng.uniform(0.4, 1.2), rng.uniform(0, 2 * np.pi)  # [Hz], [rad]
        dq[:, i] = level * np.sin(2 * np.pi * f * t + ph)
    q = q_mid + np.cumsum(dq, axis=0) * dt
    q -= q.mean(axis=0) - q_mid
    ddq = np.gradient(dq, dt, axis=0)
    return q, dq, ddq


def synthesize_trials(params: PowerParams, tau0_nm: np.ndarray, n_trials: int, rng: np.random.Generator,
                      noise_w: float = 1.0, power_rate_hz: float = 1.0, duration_s: float = 60.0,
                      sample_rate_hz: float = SYNTH_SAMPLE_RATE_HZ, dq_max_rad_s: float = SYNTH_DQ_MAX_RAD_S,
                      tau_max_nm: Sequence[float] | None = None, motion: str = "mixed",
                      still_joints: Sequence[int] = ()) -> list[TrialData]:
    """Plausible synthetic trials with power from a known parameter set.

    Motion (``motion``): ``"minjerk"`` joint-space reaches (min-jerk segments between random
    targets, a random subset of joints per reach, random speeds and rests), ``"sines"``
    (per-joint oscillations at 0.4-1.2 Hz whose speed amplitude steps between rest, half
    and full speed every 2-6 s: an identification-style excitation, the richest per second
    of data), or
    ``"mixed"`` (alternating); speeds stay within ``dq_max_rad_s``.  Joints in
    ``still_joints`` never move (for degenerate-data tests).

    Torque: ``tau_i = tau0_i + G_i (sin(q_i + phi_i) - sin(phi_i)) + I_i ddq_i``, clipped
    to ``tau_max_nm`` (a configuration-dependent "gravity-ish" offset equal to tau0 at q = 0,
    plus an inertia-ish term; :data:`SYNTH_GRAVITY_NM`, :data:`SYNTH_INERTIA_KGM2`,
    :data:`SYNTH_TAU_MAX_NM` for 7 joints; scaled defaults otherwise).

    Power: :func:`measure_power`, i.e. eq:power of ``params`` averaged over windows of
    1 / ``power_rate_hz`` stamped at their end, plus N(0, ``noise_w``^2) noise [W].

    Returns:
        ``n_trials`` :class:`TrialData` with ids ``"synth-000"``, ...
    """
    n = params.n_joints
    tau0 = np.asarray(tau0_nm, dtype=float)
    if tau0.shape != (n,):
        raise ValueError(f"tau0_nm must have {n} entries, got {tau0.shape}")
    if motion not in ("minjerk", "sines", "mixed"):
        raise ValueError(f'motion must be "minjerk", "sines" or "mixed", got {motion!r}')
    if not (duration_s > 0 and sample_rate_hz > 0 and power_rate_hz > 0 and noise_w >= 0):
        raise ValueError("duration_s, sample_rate_hz, power_rate_hz must be > 0 and noise_w >= 0")
    if n == PAPER_N_JOINTS:
        g, inertia = np.array(SYNTH_GRAVITY_NM), np.array(SYNTH_INERTIA_KGM2)
        tmax = np.array(tau_max_nm if tau_max_nm is not None else SYNTH_TAU_MAX_NM, dtype=float)
    else:
        g, inertia = np.full(n, 2.0), np.full(n, 0.2)
        tmax = np.array(tau_max_nm if tau_max_nm is not None else np.full(n, 10.0), dtype=float)
    q_lim = np.full(n, 1.5)  # [rad] half range of the random reach targets (inside all G1 limits)
    window_s = 1.0 / power_rate_hz
    # rows at dt, 2 dt, ..., duration; power stamped at window_s, 2 window_s, ...: every
    # window (t_k - window_s, t_k] holds whole samples
    t = np.arange(1, int(round(duration_s * sample_rate_hz)) + 1) / sample_rate_hz
    t_power = np.arange(1, int(math.floor(duration_s * power_rate_hz + 1e-9)) + 1) * window_s
    still = np.zeros(n, dtype=bool)
    still[list(still_joints)] = True
    trials = []
    for k in range(n_trials):
        vmax = np.full(n, float(dq_max_rad_s))
        kind = motion if motion != "mixed" else ("minjerk" if k % 2 == 0 else "sines")
        if kind == "minjerk":
            q, dq, ddq = _minjerk_dq(n, duration_s, t, vmax, -q_lim, q_lim, rng)
        else:
            q, dq, ddq = _sines_dq(n, t, vmax, rng.uniform(-0.5, 0.5, size=n), rng)
        q[:, still], dq[:, still], ddq[:, still] = 0.0, 0.0, 0.0
        phi = rng.uniform(-0.5, 0.5, size=n)
        tau = tau0 + g * (np.sin(q + phi) - np.sin(phi)) + inertia * ddq
        tau = np.clip(tau, -tmax, tmax)
        tp, pw = measure_power(params, tau0, t, tau, dq, t_power, window_s, noise_w, rng)
        trials.append(TrialData(f"synth-{k:03d}", t, tau, dq, tp, pw, window_s))
    return trials
