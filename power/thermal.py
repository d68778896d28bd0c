"""Winding and casing temperatures of the arm motors, driven by the copper loss of eq:power.

Per joint i, the winding is a first-order thermal node heated by the copper term of the
identified power model (paper eq:power: b_i tau_i^2, the Joule heat of the winding) and
cooled towards ambient through a thermal resistance::

    tau_th,i dT_w,i/dt = T_amb + R_i b_i tau_i^2 - T_w,i

and the casing follows the winding with a slower first-order lag towards the fraction
``casing_fraction`` of the winding's rise above ambient::

    tau_c dT_c,i/dt = T_amb + f (T_w,i - T_amb) - T_c,i

Both steps are the exact discretisation for a torque held over the step
(T += (T_ss - T) (1 - exp(-dt / tau))), so the result does not depend on the step.

Parameters (:class:`ThermalParams`) are **assumptions**, not identified on a G1: no
thermal data of the G1 arm motors is public. Defaults: 25 degC ambient; R = 4 K/W and
tau_th = 180 s per winding, so that a held 6 N m shoulder torque (the arm horizontal:
b = 0.42 W/(N m)^2 -> 15 W) settles 60 K above ambient within minutes ("held awkward
postures heat joints within minutes", reference README); casing at 60 % of the winding's
rise with a 600 s lag (the casing's thermal mass is the motor's). The wrist roll and
wrist yaw have b = 0 in the paper's identification (tab:energy_params), so this model
never heats them: on the robot their measured temperatures still guard them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Default ambient temperature [degC] (assumption: an orchard by day; a setting).
AMBIENT_C = 25.0
#: Default winding-to-ambient thermal resistance [K/W] (assumption, module docstring).
WINDING_RESISTANCE_K_PER_W = 4.0
#: Default winding time constant [s] (assumption, module docstring).
WINDING_TIME_CONSTANT_S = 180.0
#: Default casing rise as a fraction of the winding's rise [1] (assumption).
CASING_FRACTION = 0.6
#: Default casing time constant [s] (assumption).
CASING_TIME_CONSTANT_S = 600.0


class ThermalParamsError(ValueError):
    """A thermal parameter is invalid (carries its name and value)."""

    def __init__(self, name: str, value: object, requirement: str) -> None:
        self.name, self.value = name, value
        super().__init__(f"{name} = {value!r}: {requirement}")


def _per_joint(name: str, value: object, n: int) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy() if np.ndim(value) == 0 else \
        np.asarray(value, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)) or not np.all(arr > 0):
        raise ThermalParamsError(name, value, f"need a positive number or {n} positive numbers")
    return arr


@dataclass(frozen=True)
class ThermalParams:
    """Parameters of the thermal model (module docstring; every default an assumption).

    Attributes:
        copper_w_per_nm2: b_i of eq:power [W/(N m)^2], (n,) (the power model's ``b``).
        ambient_c: ambient temperature [degC].
        resistance_k_per_w: winding-to-ambient thermal resistance [K/W], scalar or (n,).
        time_constant_s: winding time constant [s], scalar or (n,).
        casing_fraction: casing rise / winding rise at steady state [1], in (0, 1].
        casing_time_constant_s: casing time constant [s].
    """

    copper_w_per_nm2: tuple[float, ...]
    ambient_c: float = AMBIENT_C
    resistance_k_per_w: float | tuple[float, ...] = WINDING_RESISTANCE_K_PER_W
    time_constant_s: float | tuple[float, ...] = WINDING_TIME_CONSTANT_S
    casing_fraction: float = CASING_FRACTION
    casing_time_constant_s: float = CASING_TIME_CONSTANT_S

    def __post_init__(self) -> None:
        b = np.asarray(self.copper_w_per_nm2, dtype=float)
        if b.ndim != 1 or not np.all(np.isfinite(b)) or np.any(b < 0):
            raise ThermalParamsError("copper_w_per_nm2", self.copper_w_per_nm2, "need n finite numbers >= 0")
        n = b.size
        _per_joint("resistance_k_per_w", self.resistance_k_per_w, n)
        _per_joint("time_constant_s", self.time_constant_s, n)
        if not (math.isfinite(self.ambient_c) and -40.0 <= self.ambient_c <= 80.0):
            raise ThermalParamsError("ambient_c", self.ambient_c, "need a temperature in [-40, 80] degC")
        if not (0.0 < self.casing_fraction <= 1.0):
            raise ThermalParamsError("casing_fraction", self.casing_fraction, "need a fraction in (0, 1]")
        if not (math.isfinite(self.casing_time_constant_s) and self.casing_time_constant_s > 0):
            raise ThermalParamsError("casing_time_constant_s", self.casing_time_constant_s, "need > 0 s")

    @property
    def n_joints(self) -> int:
        return len(self.copper_w_per_nm2)

    @property
    def b(self) -> np.ndarray:
        return np.asarray(self.copper_w_per_nm2, dtype=float)

    @property
    def r_k_per_w(self) -> np.ndarray:
        return _per_joint("resistance_k_per_w", self.resistance_k_per_w, self.n_joints)

    @property
    def tau_s(self) -> np.ndarray:
        return _per_joint("time_constant_s", self.time_constant_s, self.n_joints)


class ThermalModel:
    """The state (winding and casing temperatures [degC], (n,) each) and its exact steps.

    Args:
        params: the parameters.
        winding_c, casing_c: initial temperatures [degC], scalar or (n,); default ambient.
    """

    def __init__(self, params: ThermalParams, winding_c: float | np.ndarray | None = None,
                 casing_c: float | np.ndarray | None = None) -> None:
        self.params = params
        n = params.n_joints
        self._b, self._r, self._tau = params.b, params.r_k_per_w, params.tau_s
        self._rb, self._inv_tau = self._r * self._b, 1.0 / self._tau  # [K/(N m)^2], [1/s]
        self.winding_c = np.full(n, params.ambient_c)
        self.casing_c = np.full(n, params.ambient_c)
        self.set(winding_c, casing_c)

    def set(self, winding_c: float | np.ndarray | None = None, casing_c: float | np.ndarray | None = None) -> None:
        """Overwrite the winding and/or casing temperatures [degC] (e.g. from a measurement)."""
        n = self.params.n_joints
        if winding_c is not None:
            w = np.broadcast_to(np.asarray(winding_c, dtype=float), (n,)).copy()
            if not np.all(np.isfinite(w)):
                raise ThermalParamsError("winding_c", winding_c, "need finite temperatures")
            self.winding_c = w
        if casing_c is not None:
            c = np.broadcast_to(np.asarray(casing_c, dtype=float), (n,)).copy()
            if not np.all(np.isfinite(c)):
                raise ThermalParamsError("casing_c", casing_c, "need finite temperatures")
            self.casing_c = c

    def copper_w(self, tau_nm: np.ndarray) -> np.ndarray:
        """Copper loss b_i tau_i^2 [W] per joint for torques [N m], (..., n)."""
        tau = np.asarray(tau_nm, dtype=float)
        return self._b * tau * tau

    def steady_winding_c(self, tau_nm: np.ndarray) -> np.ndarray:
        """Winding temperature a torque held for ever settles at [degC], (n,)."""
        return self.params.ambient_c + self._r * self.copper_w(tau_nm)

    def step(self, tau_nm: np.ndarray, dt_s: float) -> None:
        """Advance by ``dt_s`` [s] with the torques ``tau_nm`` [N m], (n,), held over it."""
        if not dt_s > 0:
            return
        amb, f = self.params.ambient_c, self.params.casing_fraction
        tau = np.asarray(tau_nm, dtype=float)
        w = self.winding_c
        w += (amb + self._rb * tau * tau - w) * -np.expm1(-dt_s * self._inv_tau)
        c = self.casing_c
        c += (amb + f * (w - amb) - c) * -math.expm1(-dt_s / self.params.casing_time_constant_s)

    def run(self, tau_nm: np.ndarray, dt_s: float) -> np.ndarray:
        """Advance through a torque series (T, n) sampled every ``dt_s`` [s]; returns the
        winding temperature after each step [degC], (T, n)."""
        tau = np.atleast_2d(np.asarray(tau_nm, dtype=float))
        out = np.empty_like(tau)
        for k in range(tau.shape[0]):
            self.step(tau[k], dt_s)
            out[k] = self.winding_c
        return out

    def cooling_time_s(self, clear_c: float, hold_tau_nm: np.ndarray | None = None) -> np.ndarray:
        """Time until each winding is at or below ``clear_c`` [degC] while the arm holds
        ``hold_tau_nm`` [N m] (default: no load) [s], (n,): 0 where it already is, +inf
        where that hold keeps it above (release the arm to cool it)."""
        hold = np.zeros(self.params.n_joints) if hold_tau_nm is None else hold_tau_nm
        t_ss = self.steady_winding_c(hold)
        out = np.zeros(self.params.n_joints)
        hot = self.winding_c > clear_c
        never = hot & (t_ss >= clear_c)
        ok = hot & ~never
        out[never] = np.inf
        out[ok] = self._tau[ok] * np.log((self.winding_c[ok] - t_ss[ok]) / (clear_c - t_ss[ok]))
        return out

    def copy(self) -> "ThermalModel":
        return ThermalModel(self.params, self.winding_c.copy(), self.casing_c.copy())
