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

The parts: the regressor and its windows in :mod:`power.regressor`, the refusals in
:mod:`power.identify_errors`, a trial and its ``.npz`` format in :mod:`power.trial_data`,
synthetic trials with known parameters in :mod:`power.synthetic`; this module fits.

Pure numpy/scipy; imports nothing from other project packages except :mod:`power`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import lsq_linear

from power.identify_errors import (
    MIN_TRIALS_FOR_HOLDOUT,
    MIN_WINDOWS_PER_PARAMETER,
    NotEnoughData,
    RankDeficient,
    TooFewTrials,
    TrialDataError,
)
from power.model import PowerParams
from power.regressor import regressor_names, resolve_pairs
from power.trial_data import TrialData, window_trial

# --------------------------------------------------------------------------- constants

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
