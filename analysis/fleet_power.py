"""Power identification (eq:power) from the fleet archive: the selected archives of a bucket
(:mod:`analysis.fleet`) as identification trials, one fit over all of them and one per
robot, with the spread of each parameter across the robots (``g1reach power identify s3://...``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from telemetry.bucket import BucketURL
from analysis.fleet import FleetBucket, FleetSelection, cache_folder, provenance
from analysis.power_data import mcap_trial_data
from analysis.stats import as_float, summary_stats

if TYPE_CHECKING:
    from power.identify import IdentificationResult
    from power.trial_data import TrialData


@dataclass(frozen=True)
class FleetTrials:
    """The selected archives with measured power, as identification trials.

    Attributes:
        by_robot: robot id -> its trials by trial id (robots whose archives all lack measured
            power are absent).
        provenance: bucket, endpoint, filters and every selected archive (:func:`analysis.fleet.provenance`).
        without_power: (robot id, trial id) of the selected archives without measured power (skipped).
    """

    by_robot: dict[str, list["TrialData"]]
    provenance: dict
    without_power: tuple[tuple[str, str], ...]

    @property
    def all_trials(self) -> list["TrialData"]:
        """Every robot's trials by trial id: the order of a folder holding those archives
        (``<trial_id>.mcap``), so the hold-out split is the folder's."""
        return sorted((tr for r in sorted(self.by_robot) for tr in self.by_robot[r]), key=lambda tr: tr.trial_id)


def load_fleet_trials(url: str | BucketURL, selection: FleetSelection | None = None, *,
                      endpoint_url: str | None = None, region: str | None = None, profile: str | None = None,
                      client: Any = None, cache_dir: str | Path | None = None,
                      dedup_repeats: bool = True) -> FleetTrials:
    """Select, fetch (sha256 verified) and read the bucket's archives for identification
    (:func:`analysis.power_data.mcap_trial_data`; an archive without measured power is
    skipped with an :class:`~analysis.errors.ArchiveWithoutPowerWarning`).

    Raises:
        power.identify_errors.TooFewTrials: no selected archive has measured power.
        The errors of :meth:`analysis.fleet.FleetBucket.select` and ``fetch``.
    """
    from power.identify_errors import TooFewTrials

    sel = selection or FleetSelection()
    bucket = FleetBucket(url, endpoint_url=endpoint_url, region=region, profile=profile, client=client)
    chosen, n_indexed = bucket.select(sel)
    by_robot: dict[str, list] = {}
    skipped = []
    with cache_folder(cache_dir) as cache:
        for f in bucket.fetch(chosen, cache):
            tr = mcap_trial_data(f.path, dedup_repeats)
            if tr is None:
                skipped.append((f.entry.robot_id, f.entry.trial_id))
            else:
                by_robot.setdefault(f.entry.robot_id, []).append(tr)
    for trials in by_robot.values():
        trials.sort(key=lambda tr: tr.trial_id)  # a robot's folder order
    if not by_robot:
        raise TooFewTrials(0, 1, f"identification (none of the {len(chosen)} archives selected in {bucket.url} "
                                 "has measured power)")
    return FleetTrials(by_robot, provenance(bucket, sel, chosen, n_indexed), tuple(skipped))


def fit_summary(r: "IdentificationResult") -> dict:
    """An identification's numbers as JSON: fit statistics, each parameter and its standard error."""
    return {"n_trials": r.n_trials, "n_windows": r.n_windows, "n_holdout_windows": r.n_holdout_windows,
            "r2": as_float(r.r2), "rmse_w": as_float(r.rmse_w), "holdout_r2": as_float(r.holdout_r2),
            "holdout_rmse_w": as_float(r.holdout_rmse_w), "condition_number": as_float(r.condition_number),
            "method": r.method, "fix_a": r.fix_a,
            "parameters": {n: float(v) for n, v in zip(r.names, r.values)},
            "std_errors": {n: as_float(se) for n, se in zip(r.names, r.std_errors)}}


def identify_by_robot(by_robot: Mapping[str, Sequence["TrialData"]], tau0_nm: np.ndarray,
                      **identify_kw: Any) -> dict:
    """eq:power fitted to each robot's trials alone (:func:`power.identify.identify` with
    ``identify_kw``), and the spread of every parameter across the robots that could be fitted.

    Returns ``{"robots": {robot: fit_summary | {"n_trials", "error"}}, "spread": {parameter:
    {"mean", "std", "min", "max", "median", "n"}}, "n_robots_identified"}`` (std: population,
    ddof 0, as every report); a robot whose data cannot be fitted (e.g. too few trials for a
    hold-out) carries its error instead and is left out of the spread.
    """
    from power.identify import identify
    from power.identify_errors import IdentificationError

    robots: dict[str, dict] = {}
    names: list[str] = []
    for robot in sorted(by_robot):
        trials = list(by_robot[robot])
        try:
            r = identify(trials, tau0_nm, **identify_kw)
        except IdentificationError as exc:
            robots[robot] = {"n_trials": len(trials), "error": f"{type(exc).__name__}: {exc}"}
            continue
        robots[robot] = fit_summary(r)
        names += [n for n in r.names if n not in names]
    fitted = [r for r in robots.values() if "parameters" in r]
    spread = {n: summary_stats([r["parameters"].get(n) for r in fitted]) for n in names}
    return {"robots": robots, "spread": spread, "n_robots_identified": len(fitted)}
