"""Per-step electrical power, its five terms, and energy over a trajectory.

P_net(tau, dq) = sum_i [a_i tau_i dq_i + b_i (tau_i^2 - tau0_i^2) + c_i |dq_i| + d_i dq_i^2]
                 + sum_{i<j} e_ij |dq_i| |dq_j|                      (paper eq:power, eq:delta_tau)

Shapes: torques and velocities are (T, n) arrays over T time steps (a single step
(n,) is accepted); all terms are computed vectorised over time.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

#: The five terms, in the order the paper lists them.
TERM_NAMES = ("mechanical", "copper", "coulomb", "viscous", "interaction")


class PowerParamsError(ValueError):
    """A parameter file is missing, malformed or inconsistent (carries the file path)."""

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path, self.reason = str(path), reason
        super().__init__(f"{path}: {reason}")


def default_params_path() -> Path:
    """Path of the shipped parameter file (paper tab:energy_params)."""
    return Path(str(resources.files("power") / "data" / "g1_left_arm_paper.toml")).resolve()


@dataclass(frozen=True)
class PowerParams:
    """Parameters of eq:power for n joints.

    Attributes:
        a: mechanical-power coefficients [1], shape (n,).
        b: copper-loss coefficients [W/(N m)^2], shape (n,).
        c: Coulomb coefficients [W s/rad], shape (n,).
        d: viscous coefficients [W s^2/rad^2], shape (n,).
        e: pair coefficients [W s^2/rad^2], strictly upper-triangular (n, n).
        joint_order: joint names the columns refer to.
        name: identifier of the parameter set.
        meta: free-form provenance (source, fit statistics).
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    e: np.ndarray
    joint_order: tuple[str, ...]
    name: str = "unnamed"
    meta: dict | None = None

    @property
    def n_joints(self) -> int:
        return len(self.a)

    def to_toml(self) -> str:
        """Serialise in the format :func:`load_power_params` reads."""
        def arr(v) -> str:
            return "[" + ", ".join(f"{float(x):.6g}" for x in v) + "]"

        meta = dict(self.meta or {})
        lines = ["# Power model parameters (eq:power). Pairs not listed are 0.", "", "[meta]",
                 f'name = "{self.name}"']
        for k, v in meta.items():
            if k in ("name", "joint_order"):
                continue
            lines.append(f"{k} = {v!r}" if isinstance(v, (int, float)) else f'{k} = "{v}"')
        lines.append("joint_order = [" + ", ".join(f'"{j}"' for j in self.joint_order) + "]")
        lines += ["", "[per_joint]", f"a = {arr(self.a)}", f"b = {arr(self.b)}", f"c = {arr(self.c)}", f"d = {arr(self.d)}"]
        n = self.n_joints
        for i in range(n):
            for j in range(i + 1, n):
                if self.e[i, j] != 0.0:
                    lines += ["", "[[interaction]]", f"i = {i}", f"j = {j}", f"e = {self.e[i, j]:.6g}"]
        return "\n".join(lines) + "\n"


def load_power_params(path: str | Path | None = None) -> PowerParams:
    """Read a parameter file (TOML); default: the shipped paper parameters."""
    path = Path(path) if path is not None else default_params_path()
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise PowerParamsError(path, "file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise PowerParamsError(path, f"not valid TOML: {exc}") from exc
    meta = doc.get("meta", {})
    order = tuple(meta.get("joint_order", ()))
    pj = doc.get("per_joint")
    if pj is None:
        raise PowerParamsError(path, "missing [per_joint] table")
    arrays = {}
    for key in "abcd":
        if key not in pj:
            raise PowerParamsError(path, f"missing per_joint.{key}")
        v = np.asarray(pj[key], dtype=float)
        if v.ndim != 1 or not np.all(np.isfinite(v)):
            raise PowerParamsError(path, f"per_joint.{key} must be a list of finite numbers")
        arrays[key] = v
    n = len(arrays["a"])
    if any(len(v) != n for v in arrays.values()):
        raise PowerParamsError(path, "per_joint arrays differ in length")
    if order and len(order) != n:
        raise PowerParamsError(path, f"joint_order has {len(order)} names for {n} joints")
    e = np.zeros((n, n))
    for row in doc.get("interaction", []):
        i, j, val = int(row["i"]), int(row["j"]), float(row["e"])
        if not (0 <= i < j < n) or not np.isfinite(val):
            raise PowerParamsError(path, f"bad interaction entry {row} (need 0 <= i < j < {n})")
        e[i, j] = val
    return PowerParams(arrays["a"], arrays["b"], arrays["c"], arrays["d"], e, order, str(meta.get("name", path.stem)), meta)


@dataclass(frozen=True)
class PowerTerms:
    """Per-step power terms [W] over T steps.

    Per-joint terms have shape (T, n); ``interaction_w`` has shape (T,), and
    ``interaction_per_joint_w`` (T, n) splits each pair term equally between its joints.
    """

    mechanical_w: np.ndarray
    copper_w: np.ndarray
    coulomb_w: np.ndarray
    viscous_w: np.ndarray
    interaction_w: np.ndarray
    interaction_per_joint_w: np.ndarray

    @property
    def total_w(self) -> np.ndarray:
        """P_net per step [W], shape (T,)."""
        return (self.mechanical_w + self.copper_w + self.coulomb_w + self.viscous_w).sum(axis=-1) + self.interaction_w

    def by_term_w(self) -> dict[str, np.ndarray]:
        """Each term summed over joints [W], shape (T,) each, keyed by :data:`TERM_NAMES`."""
        return {
            "mechanical": self.mechanical_w.sum(axis=-1),
            "copper": self.copper_w.sum(axis=-1),
            "coulomb": self.coulomb_w.sum(axis=-1),
            "viscous": self.viscous_w.sum(axis=-1),
            "interaction": self.interaction_w,
        }

    @property
    def per_joint_w(self) -> np.ndarray:
        """Power attributed to each joint [W], (T, n); pair terms split equally."""
        return self.mechanical_w + self.copper_w + self.coulomb_w + self.viscous_w + self.interaction_per_joint_w


@dataclass(frozen=True)
class EnergyBreakdown:
    """Energy over a trajectory [J].

    Attributes:
        total_j: integral of P_net.
        by_term_j: each of the five terms.
        per_joint_j: energy attributed to each joint (pair terms split equally), (n,).
        duration_s: integrated time [s].
    """

    total_j: float
    by_term_j: dict[str, float]
    per_joint_j: np.ndarray
    duration_s: float

    @property
    def mean_power_w(self) -> float:
        return self.total_j / self.duration_s if self.duration_s > 0 else 0.0


class PowerModel:
    """eq:power with parameters and the static baseline torque tau_0.

    Args:
        params: the identified parameters.
        tau0_nm: torque holding the arm at q = 0 [N m], shape (n,) (eq:delta_tau).
    """

    def __init__(self, params: PowerParams, tau0_nm: np.ndarray) -> None:
        tau0 = np.asarray(tau0_nm, dtype=float)
        if tau0.shape != (params.n_joints,) or not np.all(np.isfinite(tau0)):
            raise ValueError(f"tau0_nm must be {params.n_joints} finite numbers [N m], got {tau0_nm!r}")
        self.params = params
        self.tau0_nm = tau0
        self._tau0_sq = tau0**2
        self._e = params.e
        self._e_sym = params.e + params.e.T

    def _check(self, tau_nm: np.ndarray, dq_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tau = np.asarray(tau_nm, dtype=float)
        dq = np.asarray(dq_rad_s, dtype=float)
        if tau.shape != dq.shape or tau.shape[-1] != self.params.n_joints:
            raise ValueError(f"tau {tau.shape} and dq {dq.shape} must both be (T, {self.params.n_joints})")
        return tau, dq

    def terms(self, tau_nm: np.ndarray, dq_rad_s: np.ndarray) -> PowerTerms:
        """The five power terms per step [W] for torques [N m] and velocities [rad/s]."""
        tau, dq = self._check(tau_nm, dq_rad_s)
        p = self.params
        adq = np.abs(dq)
        # pair term: sum_{i<j} e_ij |dq_i||dq_j|; per joint i: 1/2 sum_j (e+e^T)_ij |dq_i||dq_j|
        coupling = adq @ self._e_sym  # (..., n): sum_j e_sym[i, j] |dq_j|
        inter_joint = 0.5 * adq * coupling
        return PowerTerms(
            mechanical_w=p.a * tau * dq,
            copper_w=p.b * (tau * tau - self._tau0_sq),
            coulomb_w=p.c * adq,
            viscous_w=p.d * dq * dq,
            interaction_w=inter_joint.sum(axis=-1),
            interaction_per_joint_w=inter_joint,
        )

    @property
    def baseline_w(self) -> float:
        """sum_i b_i tau0_i^2 [W]: the copper loss of holding the arm at q = 0 that
        eq:delta_tau subtracts; the absolute arm energy is the net energy plus this times
        the duration."""
        return float(np.sum(self.params.b * self._tau0_sq))

    def step_power_w(self, tau_nm: np.ndarray, dq_rad_s: np.ndarray) -> float:
        """P_net of one step [W] for (n,) torques [N m] and velocities [rad/s]: the sum of
        :meth:`terms` without building them (a hot loop's form; equal to :meth:`power_w`)."""
        p = self.params
        tau, dq = np.asarray(tau_nm, dtype=float), np.asarray(dq_rad_s, dtype=float)
        adq = np.abs(dq)
        per = p.a * tau * dq + p.b * (tau * tau - self._tau0_sq) + p.c * adq + p.d * dq * dq
        return float(per.sum() + 0.5 * adq @ self._e_sym @ adq)

    def power_w(self, tau_nm: np.ndarray, dq_rad_s: np.ndarray) -> np.ndarray:
        """P_net per step [W]."""
        return self.terms(tau_nm, dq_rad_s).total_w

    def energy(self, tau_nm: np.ndarray, dq_rad_s: np.ndarray, dt_s: float) -> EnergyBreakdown:
        """Energy of a trajectory sampled every ``dt_s`` [s]: rectangle rule, E = sum P_k dt."""
        if not (dt_s > 0 and np.isfinite(dt_s)):
            raise ValueError(f"dt_s must be a positive number of seconds, got {dt_s!r}")
        terms = self.terms(np.atleast_2d(tau_nm), np.atleast_2d(dq_rad_s))
        by_term = {k: float(v.sum() * dt_s) for k, v in terms.by_term_w().items()}
        steps = terms.total_w.shape[0]
        return EnergyBreakdown(
            total_j=float(terms.total_w.sum() * dt_s),
            by_term_j=by_term,
            per_joint_j=terms.per_joint_w.sum(axis=0) * dt_s,
            duration_s=steps * dt_s,
        )
