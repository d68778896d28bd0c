"""The plant specification: how the simulated robot differs from the controller's model.

A :class:`PlantSpec` describes the *plant* (the simulated G1 arm) only. The controller
side (IK, the gravity model of the feed-forward, the observation, the energy model)
never reads it: it keeps using the embedded MJCF, as it would on a real robot whose
payload, masses, friction and drivers it does not know.

Keys (each optional; the default is the nominal plant, i.e. the controller's own MJCF):

==========================  =====================================================  ==========
key                         meaning                                                default
==========================  =====================================================  ==========
``payload_kg``              mass carried by the hand [kg]                           0
``payload_com_m``           payload centre of mass in the EE frame [m], 3 floats    (0, 0, 0)
``payload_radius_m``        radius of the payload's solid-sphere inertia [m]       0.035
``link_mass_scale``         every arm link's mass and inertia x s [-]               1
``damping_scale``           joint viscous damping x s [-]                           1
``frictionloss_scale``      joint dry friction (friction loss) x s [-]              1
``armature_scale``          reflected rotor inertia x s [-]                         1
``torque_scale``            the motor delivers s * tau [-]                          1
``kp_scale``, ``kd_scale``  realised driver gains: s * commanded kp, kd [-]        1
``command_delay_ticks``     control periods a command arrives late [-]              0
``q_noise_rad``             std of white noise on the reported q [rad]             0
``dq_noise_rad_s``          std of white noise on the reported dq [rad/s]          0
==========================  =====================================================  ==========

The payload radius default is an apple of ~7 cm diameter (the harvesting use case).

A ``[randomize]`` table draws a fresh plant for every episode (every backend reset):
each key maps to ``[low, high]`` (uniform; ``command_delay_ticks`` an integer in
``low..high`` inclusive), plus ``payload_com_radius_m = [low, high]`` (the payload
centre at a uniform random direction, radius uniform in the range) and ``seed``. A key
present in ``[randomize]`` replaces the fixed value of that key.

Example (the combined randomised plant of issue 10)::

    [randomize]
    seed = 7
    payload_kg = [0.0, 0.5]
    payload_com_radius_m = [0.0, 0.05]
    link_mass_scale = [0.85, 1.15]
    damping_scale = [0.5, 3.0]
    frictionloss_scale = [0.5, 3.0]
    torque_scale = [0.9, 1.0]
    kp_scale = [0.8, 1.2]
    kd_scale = [0.8, 1.2]
    command_delay_ticks = [0, 2]
    q_noise_rad = [0.001, 0.001]
    dq_noise_rad_s = [0.05, 0.05]
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: Default payload radius for its inertia (solid sphere) [m]: an apple of ~7 cm diameter.
DEFAULT_PAYLOAD_RADIUS_M = 0.035
#: Longest command delay a plant may model [control periods] (chosen: 10 = 100 ms, far
#: beyond a healthy robot link; more is a broken link, not a plant).
MAX_COMMAND_DELAY_TICKS = 10

_SCALES = ("link_mass_scale", "damping_scale", "frictionloss_scale", "armature_scale", "torque_scale",
           "kp_scale", "kd_scale")
_NONNEG = ("payload_kg", "q_noise_rad", "dq_noise_rad_s")
#: Keys a ``[randomize]`` table may range over (``payload_com_radius_m`` is its own rule).
RANDOMIZABLE = _SCALES + _NONNEG + ("command_delay_ticks", "payload_com_radius_m")


class PlantSpecError(ValueError):
    """A plant specification is invalid.

    Attributes:
        key: the offending key (``"randomize.kp_scale"`` for a range).
        value: the value given.
        reason: what is wrong.
    """

    def __init__(self, key: str, value: object, reason: str) -> None:
        self.key, self.value, self.reason = key, value, reason
        super().__init__(f"plant {key} = {value!r}: {reason}")


def _finite(key: str, v: object) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise PlantSpecError(key, v, "need a finite number")
    return float(v)


@dataclass(frozen=True)
class Randomization:
    """Per-episode ranges: ``ranges[key] = (low, high)``; ``seed`` of the draws."""

    ranges: dict = field(default_factory=dict)
    seed: int = 0

    def __post_init__(self) -> None:
        for key, rng in self.ranges.items():
            k = f"randomize.{key}"
            if key not in RANDOMIZABLE:
                raise PlantSpecError(k, rng, f"not a randomizable key; known: {', '.join(RANDOMIZABLE)}")
            if not (isinstance(rng, (list, tuple)) and len(rng) == 2):
                raise PlantSpecError(k, rng, "need [low, high]")
            lo, hi = _finite(k, rng[0]), _finite(k, rng[1])
            if lo > hi:
                raise PlantSpecError(k, rng, "low > high")
            if key == "command_delay_ticks" and not (float(lo).is_integer() and float(hi).is_integer()):
                raise PlantSpecError(k, rng, "need integer bounds")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise PlantSpecError("randomize.seed", self.seed, "need an integer >= 0")


@dataclass(frozen=True)
class PlantSpec:
    """One plant (see the module docstring for the keys and units).

    ``randomize``: when set, :meth:`sample` draws a realised plant per episode; the
    fixed fields are the values of the keys it does not range over.
    """

    payload_kg: float = 0.0
    payload_com_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    payload_radius_m: float = DEFAULT_PAYLOAD_RADIUS_M
    link_mass_scale: float = 1.0
    damping_scale: float = 1.0
    frictionloss_scale: float = 1.0
    armature_scale: float = 1.0
    torque_scale: float = 1.0
    kp_scale: float = 1.0
    kd_scale: float = 1.0
    command_delay_ticks: int = 0
    q_noise_rad: float = 0.0
    dq_noise_rad_s: float = 0.0
    randomize: Randomization | None = None

    def __post_init__(self) -> None:
        for key in _SCALES:
            if _finite(key, getattr(self, key)) < 0:
                raise PlantSpecError(key, getattr(self, key), "a scale must be >= 0")
        if self.torque_scale <= 0 or self.link_mass_scale <= 0:
            raise PlantSpecError("torque_scale/link_mass_scale", (self.torque_scale, self.link_mass_scale),
                                 "must be > 0")
        for key in _NONNEG:
            if _finite(key, getattr(self, key)) < 0:
                raise PlantSpecError(key, getattr(self, key), "must be >= 0")
        if _finite("payload_radius_m", self.payload_radius_m) <= 0:
            raise PlantSpecError("payload_radius_m", self.payload_radius_m, "must be > 0")
        com = self.payload_com_m
        if not (isinstance(com, (list, tuple)) and len(com) == 3):
            raise PlantSpecError("payload_com_m", com, "need 3 numbers [m]")
        object.__setattr__(self, "payload_com_m", tuple(_finite("payload_com_m", c) for c in com))
        d = self.command_delay_ticks
        if isinstance(d, bool) or not float(d).is_integer() or not 0 <= d <= MAX_COMMAND_DELAY_TICKS:
            raise PlantSpecError("command_delay_ticks", d, f"need an integer in 0..{MAX_COMMAND_DELAY_TICKS}")
        object.__setattr__(self, "command_delay_ticks", int(d))

    # ----------------------------------------------------------------- derived
    @property
    def is_nominal(self) -> bool:
        """True when this plant is the controller's own model (no key differs, nothing randomised)."""
        return self == PlantSpec()

    @property
    def changes_model(self) -> bool:
        """True when the MuJoCo model itself differs (payload, masses, passive joint terms)."""
        return (self.payload_kg > 0 or self.link_mass_scale != 1 or self.damping_scale != 1
                or self.frictionloss_scale != 1 or self.armature_scale != 1)

    def realised(self) -> "PlantSpec":
        """This plant without its randomisation (the fixed values)."""
        return dataclasses.replace(self, randomize=None)

    def sample(self, rng: np.random.Generator) -> "PlantSpec":
        """A realised plant: the fixed values with every randomised key drawn from ``rng``."""
        if self.randomize is None:
            return self
        values: dict = {}
        for key, (lo, hi) in self.randomize.ranges.items():
            if key == "command_delay_ticks":
                values[key] = int(rng.integers(int(lo), int(hi) + 1))
            elif key == "payload_com_radius_m":
                direction = rng.normal(size=3)
                direction /= max(float(np.linalg.norm(direction)), 1e-12)
                values["payload_com_m"] = tuple(float(c) for c in direction * rng.uniform(lo, hi))
            else:
                values[key] = float(rng.uniform(lo, hi))
        return dataclasses.replace(self, randomize=None, **values)

    def sample_episode(self, episode: int) -> "PlantSpec":
        """The realised plant of episode ``episode`` (>= 0): drawn from a generator seeded
        with (``randomize.seed``, episode), so any episode is reproducible on its own (and
        episodes can be split across processes)."""
        if self.randomize is None:
            return self
        return self.sample(np.random.default_rng([self.randomize.seed, int(episode)]))

    def to_dict(self) -> dict:
        """Plain-data form (JSON/TOML friendly), ``randomize`` included when set."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "randomize"}
        d["payload_com_m"] = list(self.payload_com_m)
        if self.randomize is not None:
            d["randomize"] = {"seed": self.randomize.seed,
                              **{k: list(v) for k, v in self.randomize.ranges.items()}}
        return d

    @classmethod
    def from_dict(cls, doc: dict, source: str = "plant") -> "PlantSpec":
        """Build from a parsed TOML/JSON document; unknown keys are an error."""
        if not isinstance(doc, dict):
            raise PlantSpecError(source, doc, "need a table")
        doc = dict(doc)
        rand = doc.pop("randomize", None)
        known = {f.name for f in dataclasses.fields(cls)} - {"randomize"}
        unknown = sorted(set(doc) - known)
        if unknown:
            raise PlantSpecError(unknown[0], doc[unknown[0]], f"unknown key; known: {', '.join(sorted(known))}")
        randomization = None
        if rand is not None:
            if not isinstance(rand, dict):
                raise PlantSpecError("randomize", rand, "need a table")
            rand = dict(rand)
            seed = rand.pop("seed", 0)
            randomization = Randomization({k: tuple(v) if isinstance(v, list) else v for k, v in rand.items()},
                                          seed)
        if "payload_com_m" in doc and isinstance(doc["payload_com_m"], list):
            doc["payload_com_m"] = tuple(doc["payload_com_m"])
        try:
            return cls(**doc, randomize=randomization)
        except TypeError as exc:  # e.g. a string where a number belongs
            raise PlantSpecError(source, doc, str(exc)) from exc


def load_plant(path: str | Path) -> PlantSpec:
    """Read a plant TOML file (see the module docstring); :class:`PlantSpecError` on a
    bad key or value, ``FileNotFoundError`` when missing."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise PlantSpecError(str(p), "", f"not valid TOML: {exc}") from exc
    return PlantSpec.from_dict(doc, source=str(p))


class PlantNoise:
    """White measurement noise of one realised plant (q [rad], dq [rad/s] std)."""

    def __init__(self, q_noise_rad: float, dq_noise_rad_s: float, rng: np.random.Generator) -> None:
        self.q_noise_rad, self.dq_noise_rad_s, self.rng = q_noise_rad, dq_noise_rad_s, rng

    def apply(self, q_rad: np.ndarray, dq_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The reported (q, dq): the true values plus noise (new arrays)."""
        if self.q_noise_rad > 0:
            q_rad = q_rad + self.rng.normal(0.0, self.q_noise_rad, q_rad.shape)
        if self.dq_noise_rad_s > 0:
            dq_rad_s = dq_rad_s + self.rng.normal(0.0, self.dq_noise_rad_s, dq_rad_s.shape)
        return q_rad, dq_rad_s


class CommandDelay:
    """A FIFO that hands out each command ``delay_ticks`` control periods after it was
    written. Until ``delay_ticks`` commands have been written, the first one is applied
    (the robot goes on with the oldest command it has)."""

    def __init__(self, delay_ticks: int) -> None:
        self.delay_ticks = int(delay_ticks)
        self._fifo: list = []

    def push(self, command):
        """Queue ``command``; returns the command to apply in this period."""
        self._fifo.append(command)
        if len(self._fifo) > self.delay_ticks:
            return self._fifo.pop(0)
        return self._fifo[0]

    def clear(self) -> None:
        self._fifo.clear()
