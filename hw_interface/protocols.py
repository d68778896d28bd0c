"""What a backend is (:class:`Backend`) and what some backends can do besides, as Protocols.

Backends (kinematic, MuJoCo, the Zenoh robot link) implement them structurally, without
importing anything above this package. The code above asks for a capability with
``isinstance(backend, BlendBackend)`` and so on (every protocol here is
``runtime_checkable``), never with ``hasattr``/``getattr`` on a name
(``tests/test_layering.py`` checks it).

Which backend has what:

| protocol | kinematic | MuJoCo | robot link |
|---|---|---|---|
| :class:`Backend` | yes | yes | yes |
| :class:`StreamingBackend` (its state arrives on the robot's clock) | | | yes |
| :class:`BlendBackend` (an arm_sdk blend weight) | | | yes (``has_blend`` false on rt/lowcmd) |
| :class:`BatteryBackend` (``rt/lf/bmsstate``) | | | yes |
| :class:`LinkStatsBackend` (message counters for /metrics) | | | yes |
| :class:`SimulatedPlant` (a plant whose truth can be read) | | yes | |

An ``isinstance`` check of a protocol with data members reads them (Python 3.11 checks
with ``hasattr``), so properties listed here are cheap and safe to read from any thread.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from hw_interface.types import JointCommand, JointState


@runtime_checkable
class Backend(Protocol):
    """What the 100 Hz loop needs from a robot or a simulator.

    Simulated backends advance their physics by one control period ``dt_s`` inside
    ``write_command`` (lock-step); the robot link returns at once and the robot moves
    on its own clock. ``read_state`` never blocks: it returns the latest sample.
    ``write_command`` accepts a :class:`JointCommand` or any object with its five array
    attributes (e.g. ``safety.PdCommand``).
    """

    name: str
    dt_s: float

    def read_state(self) -> JointState: ...

    def write_command(self, command: JointCommand) -> None: ...

    def reset(self, q_rad: np.ndarray) -> None: ...

    def close(self) -> None: ...


@runtime_checkable
class StreamingBackend(Protocol):
    """A backend whose samples arrive on their own (the robot link's ~500 Hz LowState):
    they age whether or not the loop commands, and a first one can be waited for."""

    def wait_for_state(self, timeout_s: float) -> JointState:
        """Block until a fresh sample is there, then read it (``BackendError`` when none
        comes within ``timeout_s``)."""
        ...

    def state_age_s(self) -> float:
        """Age of the latest sample [s] (time since it was received); nan if none."""
        ...


@runtime_checkable
class BlendBackend(Protocol):
    """A backend whose commands blend into the robot's built-in controller with a weight
    (rt/arm_sdk): the controller manager ramps the weight in and out one tick at a time.
    ``has_blend`` is false where the same backend commands without a blend (rt/lowcmd)."""

    @property
    def has_blend(self) -> bool: ...

    @property
    def arm_sdk_weight(self) -> float:
        """Blend weight of the last published command [1]."""
        ...

    def write_blend(self, command: JointCommand, weight: float) -> None:
        """Publish one command at blend weight ``weight`` in [0, 1]."""
        ...


@runtime_checkable
class BatteryBackend(Protocol):
    """A backend that hears the robot's battery (``rt/lf/bmsstate``); the samples are
    ``robot_link.bms_codec.BatterySample`` (not imported: a layer above this one)."""

    def battery(self) -> Any | None:
        """The latest battery reading, None before one."""
        ...

    def battery_samples(self, t0_s: float, t1_s: float) -> list[Any]:
        """Battery readings received between ``t0_s`` and ``t1_s`` [s, ``time.monotonic()``]."""
        ...


@runtime_checkable
class LinkStatsBackend(Protocol):
    """A backend that counts its messages (received, malformed, late, ...) for /metrics."""

    def stats(self) -> dict[str, int]: ...


@runtime_checkable
class SimulatedPlant(Protocol):
    """A simulated plant (the MuJoCo backend): its true state, its contacts and torque
    saturation, a per-episode plant realisation and a slot for a simulated power sensor."""

    #: the realised plant of the current episode (``sim_backend.plant.PlantSpec``)
    plant: Any
    #: an attached simulated power sensor that fills ``JointState.power_w``, or None
    power_sensor: Any

    @property
    def contacts(self) -> dict:
        """Contacts of the arm since the last reset: ``{"substeps": n, "pairs": {...}}``."""
        ...

    @property
    def saturation_fraction(self) -> float:
        """Fraction of substeps since the last reset in which a joint's torque was clipped [-]."""
        ...

    def true_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The plant's true (q [rad], dq [rad/s]), without measurement noise."""
        ...

    def seek_episode(self, episode: int) -> None:
        """Realise the plant of ``episode`` (the next reset places the arm)."""
        ...
