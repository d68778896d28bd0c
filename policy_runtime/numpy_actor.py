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
#: The tick's float64 actor against torch's float32 evaluation [-]: torch's own float32
#: results for one observation alone and in a batch differ by 4.2e-6 (measured on the
#: shipped actor, 500 observations), so 1e-5 is float32's reproducibility, not a looser check.
TORCH_FLOAT32_ATOL = 1e-5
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
    check: dict | None = None  # the load check's differences (from_frozen)

    def __post_init__(self) -> None:
        # the tick's single-observation path (act1): float64, transposed, contiguous weights
        self._wt = [(np.ascontiguousarray(W.T, dtype=np.float64), b.astype(np.float64)) for W, b in self.layers]

    def act1(self, obs: np.ndarray) -> np.ndarray:
        """One observation (obs_dim,) (not checked: the control loop built it) -> the action
        (7,) float64 in [-1, 1], the artifact's float32 weights evaluated in float64.

        Why float64: float32 evaluation is not reproducible below ~1e-6 (torch itself gives
        one observation alone and in a batch of 500 actions 4.2e-6 apart, measured); in
        float64 the tick's output is the artifact's exact function to ~1e-15, checked at
        load (:meth:`from_frozen`) against torch in float64, and within
        :data:`TORCH_FLOAT32_ATOL` of torch's own float32 result."""
        x = np.asarray(obs, dtype=np.float64)
        for Wt, b in self._wt[:-1]:
            x = x @ Wt
            x += b
            np.maximum(x, 0.0, out=x)
        Wt, b = self._wt[-1]
        x = x @ Wt
        x += b
        return np.tanh(x, out=x)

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
        diff_batch = float(np.abs(actor.act(obs) - frozen.act(obs)).max())  # float32, batched
        if not diff_batch <= atol:
            raise NumpyActorMismatch(diff_batch, atol)
        # the tick's path, one observation at a time: torch in float64 (the artifact's exact
        # function) within atol, torch in float32 within its own reproducibility
        import copy

        import torch

        net64 = copy.deepcopy(frozen.net).double()
        with torch.inference_mode():
            exact = net64(torch.from_numpy(obs.astype(np.float32).astype(np.float64))).numpy()
        tick = np.array([actor.act1(o) for o in obs.astype(np.float32)])
        diff = float(np.abs(tick - exact).max())
        if not diff <= atol:
            raise NumpyActorMismatch(diff, atol)
        diff32 = float(np.abs(tick - frozen.act(obs)).max())
        if not diff32 <= TORCH_FLOAT32_ATOL:
            raise NumpyActorMismatch(diff32, TORCH_FLOAT32_ATOL)
        actor.check = {"float32_batch_max_abs_diff": diff_batch, "float64_tick_max_abs_diff": diff,
                       "float32_torch_tick_max_abs_diff": diff32}
        return actor
