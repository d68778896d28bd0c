"""A recorded trial for identification (:class:`TrialData`), reduced to its power windows
(:func:`window_trial`), and its ``.npz`` file format (:func:`save_npz_trial`,
:func:`load_npz_trials`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from power.identify_errors import IdentificationError, TooFewTrials, TrialDataError
from power.regressor import build_regressor, window_average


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
