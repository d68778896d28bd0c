"""A simulated power sensor for the MuJoCo backend (``MujocoBackend.power_sensor``)."""

from __future__ import annotations

import numpy as np


class SimulatedPowerSensor:
    """A test source of measured power, like the G1's main-board sensor (paper sec:robot: 1 Hz).

    Integrates a ground-truth power model over each ``period_s`` window of simulated time and
    reports the window mean plus Gaussian noise, held until the next window closes (nan
    before the first). Used to exercise identification from archives end to end.

    Args:
        model: the ground-truth power model (any object with ``power_w(tau, dq)``).
        period_s: sensor period [s] (default 1 s, the G1's main-board power rate).
        noise_w: standard deviation of the noise [W] (default 1.07 W, the paper's RMSE).
        seed: noise seed.
    """

    def __init__(self, model, period_s: float = 1.0, noise_w: float = 1.07, seed: int = 0) -> None:
        if not (period_s > 0 and noise_w >= 0):
            raise ValueError(f"need period_s > 0 and noise_w >= 0, got {period_s}, {noise_w}")
        self.model, self.period_s, self.noise_w = model, period_s, noise_w
        self.rng = np.random.default_rng(seed)
        self._sum_w, self._n, self._window_end_s, self.value_w = 0.0, 0, period_s, float("nan")

    def update(self, t_s: float, tau_nm: np.ndarray, dq_rad_s: np.ndarray) -> float:
        """Add one control period's sample at simulated time ``t_s`` [s]; returns the held reading [W]."""
        self._sum_w += float(self.model.power_w(tau_nm[None], dq_rad_s[None])[0])
        self._n += 1
        if t_s >= self._window_end_s - 1e-12:
            self.value_w = self._sum_w / self._n + float(self.rng.normal(0.0, self.noise_w))
            self._sum_w, self._n = 0.0, 0
            self._window_end_s += self.period_s
        return self.value_w
