"""The regressor of eq:power: one row per time step,

    phi(t) = [tau_i dq_i | tau_i^2 - tau0_i^2 | |dq_i| | dq_i^2 | |dq_i||dq_j| (selected pairs)],

with P_net(t) = phi(t) . theta; the pairs (the paper's six, all, or a list), the column
names, and the average of the rows over each power sample's window.

Column order: ``a[0..n-1], b[0..n-1], c[0..n-1], d[0..n-1], e[i,j]`` for the pairs in
the given order.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np

from power.identify_errors import InvalidPairs

#: The six pairs whose e_ij the paper lists (tab:energy_params); "all other e_ij < 0.12".
PAPER_PAIRS: tuple[tuple[int, int], ...] = ((0, 3), (1, 3), (0, 6), (1, 6), (2, 6), (2, 3))
#: Number of joints of the G1 left arm (paper sec:robot); :data:`PAPER_PAIRS` refers to it.
PAPER_N_JOINTS = 7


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
