"""The three energy metrics of a reach, defined once (issue 15).

- **net** [J]: the paper's eq:power integrated over the reach, with eq:delta_tau's baseline
  subtracted (the copper loss of holding the arm at q = 0, sum_i b_i tau0_i^2 = 3.30 W
  with the shipped parameters). Kept for reproducing the paper's tables. It has no
  minimum over the duration: where the arm's copper loss is below the baseline the power
  is negative, so a slower reach is always "cheaper" (measured in issue 15: the optimum ran
  to the 300-step horizon on 20/20 targets).
- **absolute** [J]: the same terms without the baseline subtraction: the energy the battery
  supplies to the arm's drivers (net + baseline x duration). Well posed: holding still
  costs, so does dawdling.
- **battery** [J]: absolute + the standby power of the rest of the robot x duration: what
  a reach costs the battery, the quantity behind reaches per charge. The standby power is
  a setting (``standby_power_w``, default 0 W: the arm alone); on the robot it is the
  battery topic's power (``rt/lf/bmsstate``, V x I) with the arm released and the robot
  standing, averaged over a minute (README, *Energy metrics*).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

#: The metric names, in the order the tables print them.
METRICS = ("net", "absolute", "battery")


class EnergyMetricError(ValueError):
    """A bad input to :func:`energy_metrics`. Attributes: field, value, why."""

    def __init__(self, field: str, value, why: str) -> None:
        self.field, self.value, self.why = field, value, why
        super().__init__(f"{field} = {value!r}: {why}")


@dataclass(frozen=True)
class EnergyMetrics:
    """A reach's energy in the three metrics [J], its duration [s] and the powers used [W]."""

    net_j: float
    absolute_j: float
    battery_j: float
    duration_s: float
    baseline_w: float
    standby_w: float

    def to_dict(self) -> dict:
        return asdict(self)


def energy_metrics(net_j: float, duration_s: float, baseline_w: float, standby_w: float = 0.0) -> EnergyMetrics:
    """The three metrics from the paper's net energy ``net_j`` [J] of a reach lasting
    ``duration_s`` [s]: absolute = net + ``baseline_w`` x duration (``PowerModel.baseline_w``,
    the subtracted copper loss [W]); battery = absolute + ``standby_w`` x duration (the rest
    of the robot's draw [W])."""
    for name, v in (("net_j", net_j), ("duration_s", duration_s), ("baseline_w", baseline_w), ("standby_w", standby_w)):
        if not math.isfinite(v):
            raise EnergyMetricError(name, v, "must be finite")
    if duration_s < 0:
        raise EnergyMetricError("duration_s", duration_s, "must be >= 0 s")
    if baseline_w < 0 or standby_w < 0:
        raise EnergyMetricError("baseline_w" if baseline_w < 0 else "standby_w", min(baseline_w, standby_w),
                                "a power drawn must be >= 0 W")
    absolute = float(net_j) + float(baseline_w) * float(duration_s)
    return EnergyMetrics(float(net_j), absolute, absolute + float(standby_w) * float(duration_s), float(duration_s),
                         float(baseline_w), float(standby_w))


def energy_metric_arrays(net_j, duration_s, baseline_w: float, standby_w: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`energy_metrics` over many reaches: (absolute [J], battery [J]) arrays from the
    net energies [J] and durations [s] (same shapes), for evaluation tables."""
    net, dur = np.asarray(net_j, dtype=float), np.asarray(duration_s, dtype=float)
    if net.shape != dur.shape:
        raise EnergyMetricError("duration_s", dur.shape, f"needs the shape of net_j {net.shape}")
    if not (math.isfinite(baseline_w) and baseline_w >= 0 and math.isfinite(standby_w) and standby_w >= 0):
        raise EnergyMetricError("baseline_w/standby_w", (baseline_w, standby_w), "powers drawn must be finite, >= 0 W")
    absolute = net + baseline_w * dur
    return absolute, absolute + standby_w * dur


def metric_power_w(metric: str, net_power_w, baseline_w: float, standby_w: float = 0.0):
    """The instantaneous power [W] whose integral is ``metric``'s energy, from eq:power's net
    power [W] (array or float): net as is, absolute + ``baseline_w``, battery + ``standby_w``
    on top (the per-step form of :func:`energy_metrics`, e.g. for a reward)."""
    if metric == "net":
        return net_power_w
    if metric == "absolute":
        return net_power_w + baseline_w
    if metric == "battery":
        return net_power_w + (baseline_w + standby_w)
    raise EnergyMetricError("metric", metric, f"must be one of {METRICS}")
