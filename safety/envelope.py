"""The apple-picking workspace envelope: a box in the pelvis frame plus the paper's x >= 0.1 m.

The paper (sec:workspace) samples a "nominal apple-picking workspace bounding box" without
giving its bounds; ours is a setting with a documented default: in front of and to the
left of the left shoulder (shoulder pitch joint at about (0.00, 0.14, 0.23) m in the pelvis
frame, reach about 0.37 m to the wrist yaw link origin), reaching beyond what the arm can
reach, so that, as in the paper, only part of it is reachable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


#: IK residual below which an envelope point counts as reachable [m] (paper sec:workspace: 2 cm).
REACHABLE_RESIDUAL_M = 0.02


class EnvelopeError(ValueError):
    """A point lies outside the envelope; carries the axis, value and bound [m]."""

    def __init__(self, axis: str, value_m: float, bound_m: float, side: str) -> None:
        self.axis, self.value_m, self.bound_m, self.side = axis, value_m, bound_m, side
        super().__init__(f"{axis} = {value_m:.3f} m is {side} the envelope bound {bound_m:.3f} m")


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned box in the pelvis frame [m] and the minimum forward distance [m].

    Defaults: x in [0.05, 0.55], y in [-0.15, 0.55], z in [-0.05, 0.55] m (ours, see the
    module docstring; 30/80 = 37.5 % of it is reachable within 2 cm with 30-restart position
    IK, against the paper's 30 %); ``min_x_m`` = 0.1 m (paper sec:workspace: targets closer
    to the torso get the arm stuck).
    """

    lower_m: tuple[float, float, float] = (0.05, -0.15, -0.05)
    upper_m: tuple[float, float, float] = (0.55, 0.55, 0.55)
    min_x_m: float = 0.10

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lower_m), np.asarray(self.upper_m)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo)) or not np.all(hi > lo):
            raise ValueError(f"box bounds must be 3 finite numbers with upper > lower, got {self}")

    def check(self, p_m: np.ndarray) -> None:
        """Raise :class:`EnvelopeError` for the first violated bound."""
        p = np.asarray(p_m, dtype=float)
        for i, axis in enumerate("xyz"):
            if p[i] < self.lower_m[i]:
                raise EnvelopeError(axis, float(p[i]), self.lower_m[i], "below")
            if p[i] > self.upper_m[i]:
                raise EnvelopeError(axis, float(p[i]), self.upper_m[i], "above")
        if p[0] < self.min_x_m:
            raise EnvelopeError("x", float(p[0]), self.min_x_m, "below")

    def contains(self, p_m: np.ndarray, restricted: bool = True) -> bool:
        p = np.asarray(p_m, dtype=float)
        inside = bool(np.all(p >= self.lower_m) and np.all(p <= self.upper_m))
        return inside and (not restricted or p[0] >= self.min_x_m)

    def sample(self, rng: np.random.Generator, n: int, restricted: bool = True) -> np.ndarray:
        """n uniform points in the box [m], (n, 3); with x >= min_x_m when ``restricted``."""
        lo = np.array(self.lower_m, dtype=float)
        if restricted:
            lo[0] = max(lo[0], self.min_x_m)
        return rng.uniform(lo, self.upper_m, size=(n, 3))
