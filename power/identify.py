"""Identification of the power model (paper eq:power) from measured trials.

eq:power is linear in its parameters

    theta = (a_i, b_i, c_i, d_i for every joint i; e_ij for a chosen subset of pairs i < j),

so one regressor row per time step,

    phi(t) = [tau_i dq_i | tau_i^2 - tau0_i^2 | |dq_i| | dq_i^2 | |dq_i||dq_j| (selected pairs)],

gives P_net(t) = phi(t) . theta.  The G1 reports main-board power at 1 Hz (paper
sec:robot) while torques and velocities arrive at 500 Hz, so regressor rows are averaged
over each power sample's window (:func:`window_average`) and theta is fitted to the
windowed rows by least squares (:func:`identify`).  Because the model is linear,
averaging the rows is exact when the power sensor reports the window's mean power; if the
sensor reports an instantaneous sample instead, the averaged rows are an approximation
whose error grows with the variation of the power within a window.

Column order of the regressor (and of :attr:`IdentificationResult.names`):
``a[0..n-1], b[0..n-1], c[0..n-1], d[0..n-1], e[i,j]`` for the pairs in the given order.

Measured power vs. model: the measurement is main-board power, so any constant offset
not explained by the model (idle electronics) must be subtracted by the caller (the
paper's model has no intercept; ``-b_i tau0_i^2`` is its only constant).

Also here: :func:`synthesize_trials` (plausible synthetic trials with a known parameter
set, numpy only; also used by emulator test sources) and the ``.npz`` trial format
(:func:`load_npz_trials`, :func:`save_npz_trial`).

Pure numpy/scipy; imports nothing from other project packages except :mod:`power`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import lsq_linear

from power.model import PowerModel, PowerParams

# --------------------------------------------------------------------------- constants

#: The six pairs whose e_ij the paper lists (tab:energy_params); "all other e_ij < 0.12".
PAPER_PAIRS: tuple[tuple[int, int], ...] = ((0, 3), (1, 3), (0, 6), (1, 6), (2, 6), (2, 3))
#: Number of joints of the G1 left arm (paper sec:robot); :data:`PAPER_PAIRS` refers to it.
PAPER_N_JOINTS = 7

#: Minimum number of training windows per fitted parameter (design choice: a floor
#: against fits that merely interpolate noise, not a guarantee of accuracy; at 1 Hz and
#: 27 parameters this is 135 s of training data).
MIN_WINDOWS_PER_PARAMETER = 5
#: Minimum trials for a split by trial: one to fit, one to hold out.
MIN_TRIALS_FOR_HOLDOUT = 2

#: A joint whose window-averaged speed has an RMS below this does not move [rad/s]
#: (design choice: well below any deliberate motion, above typical encoder-velocity noise
#: after 1 s averaging).  Velocity columns are tested against powers of it.
MIN_EXCITATION_SPEED_RAD_S = 1e-2
#: A joint whose squared torque varies (std over windows) less than this does not excite
#: its copper term [(N m)^2] (design choice: a 0.03 N m variation around 0, or 0.00025 N m
#: around 2 N m; only catches joints held still, weak excitation shows in the SEs).
MIN_EXCITATION_TORQUE_SQ_NM2 = 1e-3
#: Relative singular-value threshold below which the column-equilibrated regressor counts
#: as rank-deficient [1] (far below the condition numbers of a usable fit, ~1e2..1e4).
RANK_RCOND = 1e-9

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


# --------------------------------------------------------------------------- errors

class IdentificationError(ValueError):
    """Identification refused: the data cannot give a meaningful fit (values carried)."""


class NotEnoughData(IdentificationError):
    """Fewer windows than ``MIN_WINDOWS_PER_PARAMETER`` per fitted parameter."""

    def __init__(self, windows: int, parameters: int, required: int) -> None:
        self.windows, self.parameters, self.required = windows, parameters, required
        super().__init__(f"{windows} training windows for {parameters} parameters; need at least {required} "
                         f"({MIN_WINDOWS_PER_PARAMETER} per parameter): record longer or more trials")


class RankDeficient(IdentificationError):
    """The regressor does not excite every parameter (a joint that never moves, collinear columns).

    Attributes:
        rank: numerical rank of the column-equilibrated regressor.
        parameters: number of columns.
        columns_without_excitation: names of columns below the excitation thresholds.
        collinear_columns: names dominating the (near) null-space direction, if any.
    """

    def __init__(self, rank: int, parameters: int, columns_without_excitation: Sequence[str],
                 collinear_columns: Sequence[str] = ()) -> None:
        self.rank, self.parameters = rank, parameters
        self.columns_without_excitation = tuple(columns_without_excitation)
        self.collinear_columns = tuple(collinear_columns)
        parts = [f"regressor rank {rank} of {parameters} parameters"]
        if self.columns_without_excitation:
            parts.append("no excitation of " + ", ".join(self.columns_without_excitation))
        if self.collinear_columns:
            parts.append("collinear: " + ", ".join(self.collinear_columns))
        super().__init__("; ".join(parts) + " (move every joint, independently, at varying speeds and loads, "
                                            "or drop those pairs)")


class TooFewTrials(IdentificationError):
    """Fewer trials than ``required`` (a hold-out split by trial needs 2; a fit needs 1)."""

    def __init__(self, n: int, required: int, purpose: str = "a hold-out split by trial") -> None:
        self.n, self.required, self.purpose = n, required, purpose
        hint = " (or use holdout_fraction=0)" if required == MIN_TRIALS_FOR_HOLDOUT else ""
        super().__init__(f"{n} trial(s): {purpose} needs at least {required}{hint}")


class TrialDataError(IdentificationError):
    """A trial's arrays are malformed (shapes, non-finite values, time not increasing)."""

    def __init__(self, trial_id: str, reason: str) -> None:
        self.trial_id, self.reason = trial_id, reason
        super().__init__(f"trial {trial_id!r}: {reason}")


class InvalidPairs(IdentificationError):
    """The pair selection is not a set of distinct (i, j), 0 <= i < j < n."""

    def __init__(self, pairs: object, n_joints: int, reason: str) -> None:
        self.pairs, self.n_joints, self.reason = pairs, n_joints, reason
        super().__init__(f"pairs {pairs!r} for {n_joints} joints: {reason}")


# --------------------------------------------------------------------------- regressor

def resolve_pairs(pairs: str | Sequence[tuple[int, int]], n_joints: int) -> tuple[tuple[int, int], ...]:
    """``"paper"`` (:data:`PAPER_PAIRS`, 7 joints only), ``"all"`` (every i < j) or a list of pairs.

    Pairs given as (j, i) are reordered to (i, j); duplicates and i == j are refused.
    """
    if isinstance(pairs, str):
        if pairs == "paper":
            if n_joints != PAPER_N_JOINTS:
                raise InvalidPairs(pairs, n_joints, f"the paper's pairs refer to {PAPER_N_JOINTS} joints")
            return PAPER_PAIRS
        if pairs == "all":
            return tuple((i, j) for i in range(n_joints) for j in range(i + 1, n_joints))
        raise InvalidPairs(pairs, n_joints, 'expected "paper", "all" or a list of (i, j)')
    out: list[tuple[int, int]] = []
    for p in pairs:
        try:
            i, j = (int(v) for v in p)
        except (TypeError, ValueError) as exc:
            raise InvalidPairs(pairs, n_joints, f"{p!r} is not a pair of joint indices") from exc
        i, j = min(i, j), max(i, j)
        if i == j or i < 0 or j >= n_joints:
            raise InvalidPairs(pairs, n_joints, f"({i}, {j}) is not 0 <= i < j < {n_joints}")
        if (i, j) in out:
            raise InvalidPairs(pairs, n_joints, f"({i}, {j}) given twice")
        out.append((i, j))
    return tuple(out)


def parse_pairs(text: str) -> str | tuple[tuple[int, int], ...]:
    """``"paper"``, ``"all"``, ``""`` (no pairs) or ``"0-3,1-3"`` -> argument for :func:`resolve_pairs`."""
    text = text.strip()
    if text in ("paper", "all"):
        return text
    if text in ("", "none"):
        return ()
    out = []
    for item in text.split(","):
        m = re.fullmatch(r"\s*(\d+)\s*-\s*(\d+)\s*", item)
        if m is None:
            raise InvalidPairs(text, -1, f"{item!r} is not i-j (e.g. 0-3,1-3)")
        out.append((int(m.group(1)), int(m.group(2))))
    return tuple(out)


def regressor_names(n_joints: int, pairs: Sequence[tuple[int, int]]) -> tuple[str, ...]:
    """Column names: ``a[i]``, ``b[i]``, ``c[i]``, ``d[i]`` per joint, then ``e[i,j]`` per pair."""
    names = [f"{k}[{i}]" for k in "abcd" for i in range(n_joints)]
    return tuple(names + [f"e[{i},{j}]" for i, j in pairs])


def build_regressor(tau_nm: np.ndarray, dq_rad_s: np.ndarray, tau0_nm: np.ndarray,
                    pairs: str | Sequence[tuple[int, int]] = "paper") -> tuple[np.ndarray, tuple[str, ...]]:
    """Per-step regressor of eq:power.

    Args:
        tau_nm: joint torques [N m], (T, n).
        dq_rad_s: joint velocities [rad/s], (T, n).
        tau0_nm: static baseline torque at q = 0 [N m], (n,) (eq:delta_tau).
        pairs: pair selection (see :func:`resolve_pairs`).

    Returns:
        ``(Phi, names)``: Phi (T, 4n + len(pairs)) with columns tau_i dq_i [W],
        tau_i^2 - tau0_i^2 [(N m)^2], |dq_i| [rad/s], dq_i^2 [rad^2/s^2],
        |dq_i||dq_j| [rad^2/s^2], so that ``Phi @ theta`` is P_net [W].
    """
    tau = np.atleast_2d(np.asarray(tau_nm, dtype=float))
    dq = np.atleast_2d(np.asarray(dq_rad_s, dtype=float))
    tau0 = np.asarray(tau0_nm, dtype=float)
    if tau.shape != dq.shape or tau.ndim != 2 or tau0.shape != (tau.shape[1],):
        raise ValueError(f"tau {tau.shape} and dq {dq.shape} must be (T, n) and tau0 {tau0.shape} (n,)")
    n = tau.shape[1]
    pr = resolve_pairs(pairs, n)
    adq = np.abs(dq)
    cols = [tau * dq, tau * tau - tau0 * tau0, adq, dq * dq]
    if pr:
        ii, jj = np.array(pr).T
        cols.append(adq[:, ii] * adq[:, jj])
    return np.concatenate(cols, axis=1), regressor_names(n, pr)


def window_average(t_s: np.ndarray, Phi: np.ndarray, t_power_s: np.ndarray, window_s: float,
                   require_full: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Average regressor rows over each power sample's window.

    Convention: the power sample stamped ``t_power_s[k]`` covers the window
    ``(t_power_s[k] - window_s, t_power_s[k]]`` (it reports the period *preceding* its
    timestamp, as a sensor that integrates then publishes does); a row at time t belongs
    to it iff ``t_power_s[k] - window_s < t <= t_power_s[k]``.

    Windows with no rows are dropped.  With ``require_full`` (default) windows reaching
    more than 1.5 row periods (median spacing of ``t_s``) outside the recorded span
    ``[t_s[0], t_s[-1]]`` are dropped too, i.e. at most one row may be missing at either end
    (a half-covered window would compare half a second of regressor with a full second of
    power); the half period is slack against rounding of the timestamps.

    Args:
        t_s: row times [s], (T,), non-decreasing.
        Phi: regressor rows, (T, p).
        t_power_s: power timestamps [s], (M,).
        window_s: window length [s], > 0 (usually the power sample period).

    Returns:
        ``(Phi_w, keep)``: Phi_w (m, p) the mean row per kept window, ``keep`` (M,) bool
        mask of kept power samples (select the measured power with ``power_w[keep]``).
    """
    t = np.asarray(t_s, dtype=float)
    tp = np.asarray(t_power_s, dtype=float)
    Phi = np.asarray(Phi, dtype=float)
    if Phi.ndim != 2 or t.shape != (Phi.shape[0],) or tp.ndim != 1:
        raise ValueError(f"t_s {t.shape} must be (T,) for Phi {Phi.shape} (T, p), t_power_s {tp.shape} (M,)")
    if not (np.isfinite(window_s) and window_s > 0):
        raise ValueError(f"window_s must be a positive number of seconds, got {window_s!r}")
    if t.size and np.any(np.diff(t) < 0):
        raise ValueError("t_s must be non-decreasing")
    if t.size == 0:
        return np.zeros((0, Phi.shape[1])), np.zeros(tp.shape, dtype=bool)
    csum = np.vstack([np.zeros((1, Phi.shape[1])), np.cumsum(Phi, axis=0)])
    lo = np.searchsorted(t, tp - window_s, side="right")
    hi = np.searchsorted(t, tp, side="right")
    count = hi - lo
    keep = count > 0
    if require_full:
        dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
        keep &= (tp - window_s >= t[0] - 1.5 * dt) & (tp <= t[-1] + 1.5 * dt)
    sums = csum[hi[keep]] - csum[lo[keep]]
    return sums / count[keep, None], keep


# --------------------------------------------------------------------------- trials

@dataclass(frozen=True)
class TrialData:
    """One recorded trial.

    Attributes:
        trial_id: identifier (the hold-out split is by trial).
        t_s: times of the joint samples [s], (T,), non-decreasing.
        tau_nm: joint torques [N m], (T, n).
        dq_rad_s: joint velocities [rad/s], (T, n).
        t_power_s: power timestamps [s], (M,) (same clock as ``t_s``).
        power_w: measured electrical power [W], (M,).
        window_s: the period each power sample covers [s] (see :func:`window_average`);
            None: the median spacing of ``t_power_s``.
    """

    trial_id: str
    t_s: np.ndarray
    tau_nm: np.ndarray
    dq_rad_s: np.ndarray
    t_power_s: np.ndarray
    power_w: np.ndarray
    window_s: float | None = None

    @property
    def n_joints(self) -> int:
        return int(np.shape(self.tau_nm)[1])

    def resolved_window_s(self) -> float:
        """``window_s``, or the median power sample period [s] when it is None."""
        if self.window_s is not None:
            return float(self.window_s)
        tp = np.asarray(self.t_power_s, dtype=float)
        if tp.size < 2:
            raise TrialDataError(self.trial_id, "window_s not given and fewer than 2 power samples to infer it")
        return float(np.median(np.diff(tp)))

    def validate(self) -> None:
        """Raise :class:`TrialDataError` on malformed arrays."""
        t, tau, dq = (np.asarray(x, dtype=float) for x in (self.t_s, self.tau_nm, self.dq_rad_s))
        tp, pw = np.asarray(self.t_power_s, dtype=float), np.asarray(self.power_w, dtype=float)
        if tau.ndim != 2 or tau.shape != dq.shape or t.shape != (tau.shape[0],):
            raise TrialDataError(self.trial_id, f"t_s {t.shape}, tau_nm {tau.shape}, dq_rad_s {dq.shape} "
                                                "must be (T,), (T, n), (T, n)")
        if tp.ndim != 1 or tp.shape != pw.shape:
            raise TrialDataError(self.trial_id, f"t_power_s {tp.shape} and power_w {pw.shape} must both be (M,)")
        for name, arr in (("t_s", t), ("tau_nm", tau), ("dq_rad_s", dq), ("t_power_s", tp), ("power_w", pw)):
            if not np.all(np.isfinite(arr)):
                raise TrialDataError(self.trial_id, f"{name} has non-finite values")
        if t.size > 1 and np.any(np.diff(t) < 0):
            raise TrialDataError(self.trial_id, "t_s is not non-decreasing")
        w = self.resolved_window_s()
        if not (np.isfinite(w) and w > 0):
            raise TrialDataError(self.trial_id, f"window_s must be > 0 s, got {w!r}")


@dataclass(frozen=True)
class WindowedTrial:
    """A trial reduced to its power windows: ``Phi`` (m, p) mean regressor rows, ``power_w`` (m,)."""

    trial_id: str
    Phi: np.ndarray
    power_w: np.ndarray


def window_trial(trial: TrialData, tau0_nm: np.ndarray, pairs: str | Sequence[tuple[int, int]]) -> WindowedTrial:
    """Regressor of one trial averaged over its power windows (:func:`window_average`)."""
    trial.validate()
    Phi, _ = build_regressor(trial.tau_nm, trial.dq_rad_s, tau0_nm, pairs)
    Phi_w, keep = window_average(trial.t_s, Phi, trial.t_power_s, trial.resolved_window_s())
    return WindowedTrial(trial.trial_id, Phi_w, np.asarray(trial.power_w, dtype=float)[keep])


# --------------------------------------------------------------------------- result

@dataclass(frozen=True)
class IdentificationResult:
    """Outcome of :func:`identify`.

    Attributes:
        names: fitted parameter names (column order, see module docstring).
        values: fitted values, (p,), in the units of :class:`PowerParams`.
        std_errors: standard errors, (p,) (see :func:`identify` for how; NaN for NNLS
            parameters at the bound 0).
        at_bound: NNLS parameters held at 0 by the bound, (p,) bool (all False for OLS).
        n_joints, pairs, tau0_nm, fix_a: the model set-up (``fix_a`` None: a_i fitted).
        method: ``"ols"`` or ``"nnls"``; ``ridge``: the ridge weight used.
        r2, rmse_w: on the training windows, of the total measured power [1], [W].
        holdout_r2, holdout_rmse_w: on the held-out trials' windows (None without hold-out).
        n_windows, n_holdout_windows: windows used to fit / to test.
        train_trial_ids, holdout_trial_ids: the split by trial.
        condition_number: 2-norm condition number of the training regressor with each
            column scaled to unit norm (insensitive to the columns' units) [1].
        rank: numerical rank of that scaled regressor.
        residuals_w: training-window residuals measured - predicted [W], (n_windows,).
    """

    names: tuple[str, ...]
    values: np.ndarray
    std_errors: np.ndarray
    at_bound: np.ndarray
    n_joints: int
    pairs: tuple[tuple[int, int], ...]
    tau0_nm: np.ndarray
    fix_a: float | None
    method: str
    ridge: float
    r2: float
    rmse_w: float
    holdout_r2: float | None
    holdout_rmse_w: float | None
    n_windows: int
    n_holdout_windows: int
    train_trial_ids: tuple[str, ...]
    holdout_trial_ids: tuple[str, ...]
    condition_number: float
    rank: int
    residuals_w: np.ndarray = field(repr=False)

    @property
    def n_trials(self) -> int:
        return len(self.train_trial_ids) + len(self.holdout_trial_ids)

    def value(self, name: str) -> float:
        """A fitted value by name, e.g. ``"b[0]"``, ``"e[0,3]"``; a fixed ``a[i]`` gives ``fix_a``."""
        if name in self.names:
            return float(self.values[self.names.index(name)])
        if self.fix_a is not None and re.fullmatch(r"a\[\d+\]", name):
            return float(self.fix_a)
        raise KeyError(name)

    def table(self) -> list[tuple[str, float, float, bool]]:
        """Rows ``(name, value, std_error, at_bound)`` in column order."""
        return [(n, float(v), float(s), bool(b)) for n, v, s, b in
                zip(self.names, self.values, self.std_errors, self.at_bound)]

    def stats_meta(self) -> dict[str, float | int | str]:
        """Fit statistics as TOML-safe scalars (for :meth:`to_params` ``meta``)."""
        m: dict[str, float | int | str] = {
            "r2": round(float(self.r2), 6), "rmse_w": round(float(self.rmse_w), 6),
            "n_windows": int(self.n_windows), "n_trials": int(self.n_trials),
            "n_holdout_windows": int(self.n_holdout_windows),
            "condition_number": float(f"{self.condition_number:.6g}"),
            "method": self.method,
            "a_fitted": "no, fixed at %g" % self.fix_a if self.fix_a is not None else "yes",
            "pairs": ",".join(f"{i}-{j}" for i, j in self.pairs) or "none",
        }
        if self.holdout_r2 is not None:
            m["holdout_r2"] = round(float(self.holdout_r2), 6)
            m["holdout_rmse_w"] = round(float(self.holdout_rmse_w), 6)
        if self.ridge:
            m["ridge"] = float(self.ridge)
        return m

    def to_params(self, joint_order: Sequence[str] = (), name: str = "identified",
                  meta: dict | None = None) -> PowerParams:
        """The fitted parameters as :class:`PowerParams` (unfitted pairs are 0).

        ``meta`` is merged over :meth:`stats_meta` (r2, rmse_w, holdout_r2, n_windows,
        n_trials, ...); values must be numbers or strings (:meth:`PowerParams.to_toml`).
        """
        n = self.n_joints
        if joint_order and len(joint_order) != n:
            raise ValueError(f"joint_order has {len(joint_order)} names for {n} joints")
        arrays = {k: np.array([self.value(f"{k}[{i}]") for i in range(n)]) for k in "abcd"}
        e = np.zeros((n, n))
        for i, j in self.pairs:
            e[i, j] = self.value(f"e[{i},{j}]")
        full_meta: dict = dict(self.stats_meta())
        full_meta.update(_toml_safe_meta(meta or {}))
        return PowerParams(arrays["a"], arrays["b"], arrays["c"], arrays["d"], e, tuple(joint_order), name,
                           full_meta)


def _toml_safe_meta(meta: dict) -> dict:
    """Numbers as Python int/float, everything else as a quote-free string (to_toml writes them bare)."""
    out = {}
    for k, v in meta.items():
        if not re.fullmatch(r"[A-Za-z0-9_-]+", str(k)):
            raise ValueError(f"meta key {k!r} is not a bare TOML key")
        if isinstance(v, (bool, np.bool_)) or v is None:
            out[k] = str(v)
        elif isinstance(v, (int, np.integer)):
            out[k] = int(v)
        elif isinstance(v, (float, np.floating)) and math.isfinite(float(v)):
            out[k] = float(v)
        else:
            out[k] = str(v).replace("\\", "/").replace('"', "'").replace("\n", " ")
    return out


# --------------------------------------------------------------------------- fit

def _split_by_trial(ids: list[str], holdout_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    if not (0.0 <= holdout_fraction < 1.0):
        raise ValueError(f"holdout_fraction must be in [0, 1), got {holdout_fraction!r}")
    n = len(ids)
    if holdout_fraction == 0.0:
        return list(range(n)), []
    if n < MIN_TRIALS_FOR_HOLDOUT:
        raise TooFewTrials(n, MIN_TRIALS_FOR_HOLDOUT)
    n_hold = min(max(1, int(round(holdout_fraction * n))), n - 1)
    perm = np.random.default_rng(seed).permutation(n)
    return sorted(perm[n_hold:].tolist()), sorted(perm[:n_hold].tolist())


def _excitation(Phi: np.ndarray, names: Sequence[str]) -> list[str]:
    """Names of columns below the excitation thresholds (see the constants)."""
    v = MIN_EXCITATION_SPEED_RAD_S
    low = []
    for k, name in enumerate(names):
        col = Phi[:, k]
        kind = name[0]
        if kind == "b":
            bad = float(np.std(col)) < MIN_EXCITATION_TORQUE_SQ_NM2
        elif kind == "c":
            bad = float(np.sqrt(np.mean(col**2))) < v
        elif kind in "de":
            bad = float(np.sqrt(np.mean(col**2))) < v * v
        else:  # a: tau dq [W]; threshold: MIN_EXCITATION_SPEED_RAD_S times 0.1 N m
            bad = float(np.sqrt(np.mean(col**2))) < v * 0.1
        if bad:
            low.append(name)
    return low


def _r2_rmse(y: np.ndarray, yhat: np.ndarray) -> tuple[float, float]:
    res = y - yhat
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    ss_res = float(np.sum(res**2))
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan")
    return r2, math.sqrt(ss_res / y.size)


def identify(trials: Sequence[TrialData], tau0_nm: np.ndarray, pairs: str | Sequence[tuple[int, int]] = "paper",
             nonneg: bool = False, holdout_fraction: float = 0.3, seed: int = 0, ridge: float = 0.0,
             fix_a: float | None = None) -> IdentificationResult:
    """Fit eq:power to measured trials.

    Steps: every trial's regressor is averaged over its power windows
    (:func:`window_average`); the trials are split *by trial* into training and hold-out
    sets (``round(holdout_fraction * n)`` trials, at least 1, drawn with ``seed``); the
    parameters are fitted on the training windows and R^2/RMSE are reported on both sets,
    always of the *total* measured power (also when ``fix_a`` moves the mechanical term to
    the left-hand side).

    Args:
        trials: the recorded trials (same joint count).
        tau0_nm: static baseline torque at q = 0 [N m], (n,) (eq:delta_tau; the RNEA
            torque of the arm model, ``ArmModel.tau0_nm()``).
        pairs: ``"paper"``, ``"all"`` or a list of (i, j) (:func:`resolve_pairs`).
        nonneg: constrain every fitted parameter to >= 0 (bounded least squares,
            ``scipy.optimize.lsq_linear``); b, c, d, e are losses and a_i a reciprocal
            efficiency, so all are physically non-negative.
        holdout_fraction: share of trials held out, in [0, 1); 0: no hold-out.
        seed: seed of the split.
        ridge: Tikhonov weight lambda >= 0 on the column-scaled problem: minimises
            ``mean(residual^2) + lambda * sum_k (s_k theta_k)^2`` with s_k the RMS of column
            k over the training windows, i.e. each term's RMS power contribution [W] is
            penalised relative to the mean squared residual [W^2]; 0: plain least squares.
        fix_a: None: fit a_i; a number: hold every a_i at it (the paper's table has
            a_i = 1.0, i.e. the mechanical power enters one-to-one) and fit the rest to
            ``P - fix_a * sum_i tau_i dq_i``.

    Standard errors: sigma^2 = SS_res / (m - p_eff) from the training residuals and
    ``cov = sigma^2 (A^T A + L)^-1 A^T A (A^T A + L)^-1`` (the usual OLS
    ``sigma^2 (A^T A)^-1`` when ridge = 0; the ridge bias is not included).  For NNLS the
    same formula is applied to the *active set* (parameters not held at 0), i.e. the SE
    conditional on which parameters the bound zeroed; parameters at the bound get NaN and
    ``at_bound`` True.  They assume independent window noise (non-overlapping windows).

    Raises:
        TrialDataError, InvalidPairs: malformed input.
        TooFewTrials: a hold-out is requested with fewer than 2 trials.
        NotEnoughData: fewer than ``MIN_WINDOWS_PER_PARAMETER`` training windows per parameter.
        RankDeficient: a column is not excited or the regressor is (numerically) rank-deficient.
    """
    if not trials:
        raise TooFewTrials(0, 1, "identification")
    for tr in trials:
        tr.validate()
    tau0 = np.asarray(tau0_nm, dtype=float)
    n = trials[0].n_joints
    if tau0.shape != (n,) or not np.all(np.isfinite(tau0)):
        raise ValueError(f"tau0_nm must be {n} finite numbers [N m] (one per joint), got shape {tau0.shape}")
    if not (np.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"ridge must be >= 0, got {ridge!r}")
    if fix_a is not None and not np.isfinite(fix_a):
        raise ValueError(f"fix_a must be a finite number or None, got {fix_a!r}")
    pr = resolve_pairs(pairs, n)
    ids = [str(tr.trial_id) for tr in trials]
    if len(set(ids)) != len(ids):
        raise TrialDataError(next(i for i in ids if ids.count(i) > 1), "trial_id is not unique")
    for tr in trials:
        if tr.n_joints != n:
            raise TrialDataError(tr.trial_id, f"{tr.n_joints} joints, the first trial has {n}")
    train_idx, hold_idx = _split_by_trial(ids, holdout_fraction, seed)
    windowed = [window_trial(tr, tau0, pr) for tr in trials]
    names_all = regressor_names(n, pr)

    def stack(idx: list[int]) -> tuple[np.ndarray, np.ndarray]:
        if not idx:
            return np.zeros((0, len(names_all))), np.zeros(0)
        return (np.vstack([windowed[k].Phi for k in idx]), np.concatenate([windowed[k].power_w for k in idx]))

    Phi_tr, P_tr = stack(train_idx)
    Phi_ho, P_ho = stack(hold_idx)

    # fixed a: move the mechanical term to the left-hand side
    a_cols = np.arange(n)
    fit_cols = np.arange(n, len(names_all)) if fix_a is not None else np.arange(len(names_all))
    names = tuple(names_all[k] for k in fit_cols)

    def fixed_part(Phi: np.ndarray) -> np.ndarray:
        return fix_a * Phi[:, a_cols].sum(axis=1) if fix_a is not None else np.zeros(Phi.shape[0])

    p = len(names)
    m = Phi_tr.shape[0]
    required = MIN_WINDOWS_PER_PARAMETER * p
    if m < required:
        raise NotEnoughData(m, p, required)
    A = Phi_tr[:, fit_cols]
    y = P_tr - fixed_part(Phi_tr)

    low = _excitation(A, names)
    col_norm = np.linalg.norm(A, axis=0)
    safe_norm = np.where(col_norm > 0, col_norm, 1.0)
    sv, vt = np.linalg.svd(A / safe_norm, full_matrices=False)[1:]
    rank = int(np.sum(sv > RANK_RCOND * sv[0])) if sv.size and sv[0] > 0 else 0
    cond = float(sv[0] / sv[-1]) if sv.size and sv[-1] > 0 else float("inf")
    if low or rank < p:
        collinear = []
        if rank < p and not low:
            v = vt[-1]
            collinear = [names[k] for k in np.flatnonzero(np.abs(v) > 0.3 * np.abs(v).max())]
        raise RankDeficient(rank, p, low, collinear)

    # solve on scaled columns (better conditioned; ridge in the scaled space)
    s = np.sqrt(np.mean(A**2, axis=0))
    As = A / s
    if ridge > 0:
        A_solve = np.vstack([As, math.sqrt(ridge * m) * np.eye(p)])
        y_solve = np.concatenate([y, np.zeros(p)])
    else:
        A_solve, y_solve = As, y
    if nonneg:
        sol = lsq_linear(A_solve, y_solve, bounds=(0.0, np.inf), method="bvls", tol=1e-12)
        theta_s = np.maximum(sol.x, 0.0)
        at_bound = theta_s <= 1e-12 * max(1.0, float(np.abs(theta_s).max()))
        theta_s[at_bound] = 0.0
        method = "nnls"
    else:
        theta_s = np.linalg.lstsq(A_solve, y_solve, rcond=None)[0]
        at_bound = np.zeros(p, dtype=bool)
        method = "ols"
    theta = theta_s / s

    # standard errors on the active set
    res = y - A @ theta
    act = np.flatnonzero(~at_bound)
    dof = max(m - act.size, 1)
    sigma2 = float(res @ res) / dof
    se = np.full(p, np.nan)
    if act.size:
        Aa = As[:, act]
        G = Aa.T @ Aa
        H = np.linalg.inv(G + ridge * m * np.eye(act.size)) if ridge > 0 else np.linalg.inv(G)
        cov_s = sigma2 * (H @ G @ H if ridge > 0 else H)
        se[act] = np.sqrt(np.clip(np.diag(cov_s), 0.0, None)) / s[act]

    def predict(Phi: np.ndarray) -> np.ndarray:
        return Phi[:, fit_cols] @ theta + fixed_part(Phi)

    r2, rmse = _r2_rmse(P_tr, predict(Phi_tr))
    if hold_idx and P_ho.size:
        h_r2, h_rmse = _r2_rmse(P_ho, predict(Phi_ho))
    else:
        h_r2 = h_rmse = None
    return IdentificationResult(
        names=names, values=theta, std_errors=se, at_bound=at_bound, n_joints=n, pairs=pr, tau0_nm=tau0,
        fix_a=None if fix_a is None else float(fix_a), method=method, ridge=float(ridge), r2=r2, rmse_w=rmse,
        holdout_r2=h_r2, holdout_rmse_w=h_rmse, n_windows=m, n_holdout_windows=int(P_ho.size),
        train_trial_ids=tuple(ids[k] for k in train_idx), holdout_trial_ids=tuple(ids[k] for k in hold_idx),
        condition_number=cond, rank=rank, residuals_w=P_tr - predict(Phi_tr))


# --------------------------------------------------------------------------- synthetic data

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


# --------------------------------------------------------------------------- .npz trial files

#: Keys of a ``.npz`` trial file (see :func:`load_npz_trial`).
NPZ_KEYS = ("t_s", "tau_nm", "dq_rad_s", "t_power_s", "power_w")


def save_npz_trial(trial: TrialData, path: str | Path) -> Path:
    """Write a trial in the ``.npz`` format of :func:`load_npz_trial`."""
    path = Path(path)
    extra = {} if trial.window_s is None else {"window_s": np.float64(trial.window_s)}
    np.savez_compressed(path, t_s=trial.t_s, tau_nm=trial.tau_nm, dq_rad_s=trial.dq_rad_s,
                        t_power_s=trial.t_power_s, power_w=trial.power_w, trial_id=np.str_(trial.trial_id), **extra)
    return path


def load_npz_trial(path: str | Path) -> TrialData:
    """Read one ``.npz`` trial file.

    Format (numpy ``.npz``, one trial per file): ``t_s`` (T,) [s], ``tau_nm`` (T, n) [N m],
    ``dq_rad_s`` (T, n) [rad/s], ``t_power_s`` (M,) [s, same clock as t_s], ``power_w``
    (M,) [W]; optional ``trial_id`` (string; default: the file stem) and ``window_s``
    (scalar [s]; default: median spacing of t_power_s).  Each power sample covers the
    window preceding its timestamp (:func:`window_average`).
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in NPZ_KEYS if k not in z.files]
            if missing:
                raise TrialDataError(path.stem, f"{path}: missing keys {missing} (need {list(NPZ_KEYS)})")
            arrays = {k: np.asarray(z[k], dtype=float) for k in NPZ_KEYS}
            trial_id = str(z["trial_id"]) if "trial_id" in z.files else path.stem
            window_s = float(z["window_s"]) if "window_s" in z.files else None
    except (OSError, ValueError) as exc:
        if isinstance(exc, IdentificationError):
            raise
        raise TrialDataError(path.stem, f"{path}: not a readable .npz file ({exc})") from exc
    trial = TrialData(trial_id, arrays["t_s"], arrays["tau_nm"], arrays["dq_rad_s"], arrays["t_power_s"],
                      arrays["power_w"], window_s)
    trial.validate()
    return trial


def load_npz_trials(directory: str | Path) -> list[TrialData]:
    """All ``*.npz`` trial files of a directory, sorted by file name."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"trial directory not found: {directory}")
    files = sorted(directory.glob("*.npz"))
    if not files:
        raise TooFewTrials(0, 1, f"identification (no *.npz files in {directory})")
    return [load_npz_trial(f) for f in files]
