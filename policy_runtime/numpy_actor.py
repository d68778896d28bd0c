"""The frozen actor in numpy: the same MLP without torch, for processes that must not load it.

The admission worker rolls the chosen controller out in the kinematic model (issue 12);
importing torch there would cost ~200 MB and seconds per worker. :meth:`NumpyActor.from_frozen`
copies the weights of a loaded :class:`policy_runtime.actor.FrozenActor` and refuses the
copy unless it reproduces the torch outputs within :data:`NUMPY_ACTOR_ATOL` on
:data:`CHECK_OBSERVATIONS` random observations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from policy_runtime.action import ActionSpec
from policy_runtime.observation import ObservationSpec

#: Largest difference to the torch actor's action accepted at load [-] (actions in [-1, 1]).
NUMPY_ACTOR_ATOL = 1e-6
#: Observations the load check compares (normal, scale 1, seed 0) [-].
CHECK_OBSERVATIONS = 64


class NumpyActorMismatch(ValueError):
    """The numpy copy differs from the torch actor. Attributes: max_abs_diff, atol."""

    def __init__(self, max_abs_diff: float, atol: float) -> None:
        self.max_abs_diff, self.atol = max_abs_diff, atol
        super().__init__(f"numpy actor differs from torch by {max_abs_diff:.3g} (tolerance {atol:g})")


@dataclass
class NumpyActor:
    """``act(obs) -> tanh(mu(ReLU MLP(obs)))`` in float32, like the torch module.

    Attributes: name, obs_spec, act_spec (as the frozen actor's), layers: (W (out, in), b (out,))
    of the hidden layers, then the output layer.
    """

    name: str
    obs_spec: ObservationSpec
    act_spec: ActionSpec
    layers: list[tuple[np.ndarray, np.ndarray]]

    def act(self, obs: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(obs, dtype=np.float32))
        if x.shape[-1] != self.obs_spec.dim:
            raise ValueError(f"observation has {x.shape[-1]} dims, actor {self.name} expects {self.obs_spec.dim}")
        single = np.asarray(obs).ndim == 1
        for W, b in self.layers[:-1]:
            x = np.maximum(x @ W.T + b, 0.0)
        W, b = self.layers[-1]
        a = np.tanh(x @ W.T + b).astype(float)
        return a[0] if single else a

    @classmethod
    def from_frozen(cls, frozen, atol: float = NUMPY_ACTOR_ATOL) -> "NumpyActor":
        """Copy a :class:`~policy_runtime.actor.FrozenActor`'s weights; check the copy."""
        net = frozen.net
        layers = [(m.weight.detach().numpy().astype(np.float32).copy(), m.bias.detach().numpy().astype(np.float32).copy())
                  for m in net.latent_pi if hasattr(m, "weight")]
        layers.append((net.mu.weight.detach().numpy().astype(np.float32).copy(),
                       net.mu.bias.detach().numpy().astype(np.float32).copy()))
        actor = cls(frozen.name, frozen.obs_spec, frozen.act_spec, layers)
        obs = np.random.default_rng(0).normal(size=(CHECK_OBSERVATIONS, frozen.obs_spec.dim))
        diff = float(np.abs(actor.act(obs) - frozen.act(obs)).max())
        if not diff <= atol:
            raise NumpyActorMismatch(diff, atol)
        return actor
