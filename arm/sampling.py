"""The initial-state band of the paper's episodes (sec:target_sampling), shared by the
training environment and the hardware-protocol campaign."""

from __future__ import annotations

import numpy as np

from arm.model import ArmModel

#: Half-width of the initial-state band as a fraction of each joint range (sec:target_sampling).
INIT_BAND_FRACTION = 0.15


def sample_initial_states(arm: ArmModel, n: int, rng: np.random.Generator) -> np.ndarray:
    """q_0 ~ U(clip(q_c - 0.15 Dq, q_min), clip(q_c + 0.15 Dq, q_max)) [rad], (n, 7)."""
    lo = np.maximum(arm.q_centre_rad - INIT_BAND_FRACTION * arm.q_range_rad, arm.q_min_rad)
    hi = np.minimum(arm.q_centre_rad + INIT_BAND_FRACTION * arm.q_range_rad, arm.q_max_rad)
    return rng.uniform(lo, hi, size=(n, 7))
