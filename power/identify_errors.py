"""Why an identification of eq:power is refused: the error family (each carries its
values) and the data-sufficiency thresholds it names."""

from __future__ import annotations

from collections.abc import Sequence

#: Minimum number of training windows per fitted parameter (design choice: a floor
#: against fits that merely interpolate noise, not a guarantee of accuracy; at 1 Hz and
#: 27 parameters this is 135 s of training data).
MIN_WINDOWS_PER_PARAMETER = 5
#: Minimum trials for a split by trial: one to fit, one to hold out.
MIN_TRIALS_FOR_HOLDOUT = 2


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
