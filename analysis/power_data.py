"""Archives with measured power as :class:`power.trial_data.TrialData` for ``g1reach power identify --format mcap``."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from analysis.errors import ArchiveWithoutPowerWarning
from analysis.mcap_reader import load_trial_archive

if TYPE_CHECKING:
    from power.trial_data import TrialData


# ------------------------------------------------------------------ identification
def load_mcap_trials(directory: str | Path, dedup_repeats: bool = True) -> list["TrialData"]:
    """Trial archives of a directory as :class:`power.trial_data.TrialData` (``--format mcap``).

    Torques and velocities come from ``/joint_state``; the measured power from
    ``/power.measured_w``. Archives whose measured power is null throughout (backends
    without power sensing: every simulated backend and the Zenoh bridge today) are skipped
    with an :class:`ArchiveWithoutPowerWarning`.

    Power samples: ticks with a measured value. With ``dedup_repeats`` a value equal to the
    previous tick's is taken as the same sensor sample held by the backend (the G1 reports
    power at 1 Hz, joint state at 100 Hz here), so a sample is stamped at the tick where it
    first appears and covers the window preceding it (power.regressor.window_average);
    ``window_s`` is left to the median sample spacing.

    Raises:
        FileNotFoundError: ``directory`` is not a directory.
        power.identify_errors.TooFewTrials: no archive, or none with measured power.
        TrialArchiveReadError, TrialArchiveContentError: an unreadable archive.
    """
    from power.identify_errors import TooFewTrials

    d = Path(directory)
    if not d.is_dir():
        raise FileNotFoundError(f"trial directory not found: {d}")
    files = sorted(d.glob("*.mcap"))
    if not files:
        raise TooFewTrials(0, 1, f"identification (no *.mcap files in {d})")
    return load_mcap_files(files, f"in {d}", dedup_repeats)


def mcap_trial_data(path: str | Path, dedup_repeats: bool = True) -> "TrialData | None":
    """One archive as :class:`power.trial_data.TrialData` (see :func:`load_mcap_trials`), or
    None with an :class:`ArchiveWithoutPowerWarning` when it has no measured power.

    Raises: as :func:`analysis.mcap_reader.load_trial_archive`.
    """
    from power.trial_data import TrialData

    f = Path(path)
    s = load_trial_archive(f)
    if s.measured_power_w is None:
        warnings.warn(ArchiveWithoutPowerWarning(f, s.trial_id), stacklevel=3)
        return None
    ok = np.isfinite(s.t_s) & np.isfinite(s.tau_nm).all(axis=1) & np.isfinite(s.dq_rad_s).all(axis=1)
    pw, t = s.measured_power_w[ok], s.t_s[ok]
    sample = np.isfinite(pw)
    if dedup_repeats:
        prev = np.concatenate([[np.nan], pw[:-1]])
        sample &= ~(pw == prev)
    return TrialData(s.trial_id, t, s.tau_nm[ok], s.dq_rad_s[ok], t[sample], pw[sample])


def load_mcap_files(files: Sequence[str | Path], where: str, dedup_repeats: bool = True) -> list["TrialData"]:
    """The archives ``files`` as :class:`power.trial_data.TrialData` (:func:`mcap_trial_data`);
    ``where`` names them in errors (e.g. ``"in runs/archives"``).

    Raises:
        power.identify_errors.TooFewTrials: no file, or none with measured power.
        TrialArchiveReadError, TrialArchiveContentError: an unreadable archive.
    """
    from power.identify_errors import TooFewTrials

    if not files:
        raise TooFewTrials(0, 1, f"identification (no *.mcap files {where})")
    trials = [tr for tr in (mcap_trial_data(f, dedup_repeats) for f in files) if tr is not None]
    if not trials:
        raise TooFewTrials(0, 1, f"identification (none of the {len(files)} archives {where} has measured power)")
    return trials
