"""The frozen actor: numpy weights (.npz) with their JSON card; no torch anywhere here.

The artifact is the deterministic SAC actor (tanh of the Gaussian mean of a ReLU MLP).
It ships as three files side by side:

- ``NAME.json``, the card: observation layout and normalisation, the action mode and
  constants, the joint order and limits it was trained with, and the self-check
  reference (:mod:`policy_runtime.selfcheck`);
- ``NAME.npz``, the weights as float32 arrays named as the torch state dict
  (``latent_pi.0.weight``, ..., ``mu.bias``): what the service, evaluation and the robot
  PC load (``numpy.load(allow_pickle=False)``: no code in the file);
- ``NAME.pt``, the same weights as a torch state dict, for training and export
  (:mod:`policy_runtime.torch_actor`, the ``[train]`` extra).

:func:`load_actor` verifies the weights' sha256 against the card, the card against the
arm model, and runs the self-checks that need no torch (the float64 function against the
card's reference actions); where torch is installed it also checks the ``.pt`` against the
``.npz`` (:func:`policy_runtime.selfcheck.run_actor_checks`). A failure raises
:class:`~policy_runtime.selfcheck.SelfCheckError` naming the check, the two values and
what to do.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from arm import ArmModel, load_arm_model
from policy_runtime.action import ActionSpec
from policy_runtime.mdp import PAPER_MDP
from policy_runtime.observation import ObservationSpec

#: Artifact shipped as the default policy (the best on held-out targets, see its card).
DEFAULT_POLICY_NAME = "g1reach_attractor_gain"
#: The paper-faithful actor (21-dim observation of eq:state, incremental action).
PAPER_POLICY_NAME = "paper21_sac"
CARD_FORMAT = "g1reach.actor-card/1"
#: Tolerance when comparing card constants to the arm model [rad, rad/s, s]: the card
#: stores the model's float64 values through JSON (exact round trip); 1e-6 admits a card
#: written from a model file whose limits were rounded to the micro-radian.
CARD_ATOL = 1e-6
#: The card's key of the torch-free weights file.
NPZ_CARD_KEY = "weights_npz"


class PolicyCardError(ValueError):
    """The card is missing, malformed, or does not match the weights or the arm model.

    Attributes: field, card_value, expected.
    """

    def __init__(self, field: str, card_value, expected, path: Path | None = None) -> None:
        self.field, self.card_value, self.expected, self.path = field, card_value, expected, path
        super().__init__(f"policy card {path or ''} field {field!r}: {card_value!r}, expected {expected!r}")


def models_dir() -> Path:
    return Path(str(resources.files("policy_runtime") / "models")).resolve()


def default_policy_path() -> Path:
    return models_dir() / f"{DEFAULT_POLICY_NAME}.pt"


def sha256_file(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def card_path_for(weights_path: Path) -> Path:
    """The card beside an artifact's weights (``.pt`` or ``.npz``)."""
    return Path(weights_path).with_suffix(".json")


def npz_path_for(weights_path: Path) -> Path:
    return Path(weights_path).with_suffix(".npz")


def layer_names(n_hidden: int) -> list[tuple[str, str]]:
    """State-dict names of the (weight, bias) pairs: hidden layers, then the mean head
    (the torch module interleaves Linear and ReLU, so hidden Linear k is index 2k)."""
    return [(f"latent_pi.{2 * k}.weight", f"latent_pi.{2 * k}.bias") for k in range(n_hidden)] + [("mu.weight", "mu.bias")]


def check_card(card: dict, arm: ArmModel, path: Path | None = None) -> None:
    """Refuse a card whose constants differ from the arm model's or the runtime's."""
    if card.get("format") != CARD_FORMAT:
        raise PolicyCardError("format", card.get("format"), CARD_FORMAT, path)
    if tuple(card.get("joint_order", ())) != tuple(arm.joint_names):
        raise PolicyCardError("joint_order", card.get("joint_order"), list(arm.joint_names), path)
    for key, model_value in (("q_min_rad", arm.q_min_rad), ("q_max_rad", arm.q_max_rad),
                             ("dq_max_rad_s", arm.dq_max_rad_s)):
        v = np.asarray(card.get("limits", {}).get(key, []), dtype=float)
        if v.shape != model_value.shape or not np.allclose(v, model_value, atol=CARD_ATOL):
            raise PolicyCardError(f"limits.{key}", v.tolist(), model_value.tolist(), path)
    act = card.get("action", {})
    obs = card.get("observation", {})
    kp, dq_max = act.get("kp_per_s"), act.get("dq_max_rad_s")
    if kp is None or dq_max is None or abs(act.get("dq_step_max_rad", -1) - dq_max / kp) > CARD_ATOL:
        raise PolicyCardError("action.dq_step_max_rad", act.get("dq_step_max_rad"), "dq_max_rad_s / kp_per_s", path)
    if abs(act.get("dt_s", -1) - PAPER_MDP.dt_s) > CARD_ATOL:
        raise PolicyCardError("action.dt_s", act.get("dt_s"), PAPER_MDP.dt_s, path)
    for key, model_value in (("q_centre_rad", arm.q_centre_rad), ("q_range_rad", arm.q_range_rad)):
        v = np.asarray(obs.get(key, []), dtype=float)
        if v.shape != model_value.shape or not np.allclose(v, model_value, atol=CARD_ATOL):
            raise PolicyCardError(f"observation.{key}", v.tolist(), model_value.tolist(), path)


def read_npz_layers(path: Path, net_arch: list[int], obs_dim: int, act_dim: int,
                    card_path: Path | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """The (W (out, in), b (out,)) float32 pairs of an ``.npz`` weights file, shapes checked
    against the card's network (a missing or extra layer, or a transposed matrix, is refused)."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    names = layer_names(len(net_arch))
    expected_names = {n for pair in names for n in pair}
    if set(arrays) != expected_names:
        raise PolicyCardError("weights_npz.arrays", sorted(arrays), sorted(expected_names), card_path)
    widths = [obs_dim, *net_arch, act_dim]
    layers = []
    for k, (wn, bn) in enumerate(names):
        W, b = arrays[wn], arrays[bn]
        shape_w, shape_b = (widths[k + 1], widths[k]), (widths[k + 1],)
        if W.shape != shape_w or b.shape != shape_b:
            raise PolicyCardError(f"weights_npz.{wn}", [list(W.shape), list(b.shape)], [list(shape_w), list(shape_b)],
                                  card_path)
        if W.dtype != np.float32 or b.dtype != np.float32:
            raise PolicyCardError(f"weights_npz.{wn}.dtype", str(W.dtype), "float32", card_path)
        layers.append((W, b))
    return layers


@dataclass
class FrozenActor:
    """A loaded, checked actor: ``act(obs) -> action`` in [-1, 1]^7 (batched), and ``act1``
    for the control tick's single observation. Both evaluate the artifact's float32
    weights in float64: the result is the artifact's exact function to ~1e-14, the same on
    every CPU kernel (float32 evaluations differ between kernels by ~1e-6; see
    :mod:`policy_runtime.selfcheck`).

    Attributes:
        name, path: artifact identity (path: the ``.pt`` or ``.npz`` the caller named).
        sha256: the card's ``weights_sha256`` (of the ``.pt``, the artifact's historical id).
        weights_path, weights_file_sha256: the ``.npz`` actually loaded and its digest.
        card: the card as loaded.
        obs_spec, act_spec: the observation and action contracts from the card.
        layers: (W (out, in), b (out,)) float32, hidden layers then the mean head.
        checks: the self-checks run at load (:class:`policy_runtime.selfcheck.CheckResult`).
    """

    name: str
    path: Path
    sha256: str
    card: dict
    obs_spec: ObservationSpec
    act_spec: ActionSpec
    layers: list[tuple[np.ndarray, np.ndarray]]
    weights_path: Path | None = None
    weights_file_sha256: str | None = None
    checks: list = field(default_factory=list)

    def __post_init__(self) -> None:
        # float64, transposed, contiguous: x @ Wt is one BLAS call per layer
        self._wt = [(np.ascontiguousarray(W.T, dtype=np.float64), b.astype(np.float64)) for W, b in self.layers]

    def __getstate__(self) -> dict:  # picklable to the admission worker without the derived copies
        state = dict(self.__dict__)
        state.pop("_wt", None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.__post_init__()

    def act1(self, obs: np.ndarray) -> np.ndarray:
        """One observation (obs_dim,) (not checked: the control loop built it) -> the action
        (7,) float64 in [-1, 1]."""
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
        """Observation(s) (obs_dim,) or (N, obs_dim) -> deterministic action(s) in [-1, 1]
        (float64). The observation is rounded to float32 first, as the trained network saw it."""
        x = np.asarray(obs, dtype=np.float32)
        single = x.ndim == 1
        if x.shape[-1] != self.obs_spec.dim:
            raise ValueError(f"observation has {x.shape[-1]} dims, actor {self.name} expects {self.obs_spec.dim}")
        x = np.atleast_2d(x).astype(np.float64)
        for Wt, b in self._wt[:-1]:
            x = np.maximum(x @ Wt + b, 0.0)
        Wt, b = self._wt[-1]
        a = np.tanh(x @ Wt + b)
        return a[0] if single else a


def specs_from_card(card: dict, arm: ArmModel) -> tuple[ObservationSpec, ActionSpec]:
    o, a = card["observation"], card["action"]
    obs_spec = ObservationSpec(o["layout"], np.asarray(o["q_centre_rad"]), np.asarray(o["q_range_rad"]),
                               float(o["dq_max_rad_s"]), float(o["d_norm_m"]), int(o["horizon_steps"]))
    act_spec = ActionSpec(a["mode"], arm.q_min_rad, arm.q_max_rad, float(a["dq_max_rad_s"]), float(a["kp_per_s"]),
                          float(a["kd"]), float(a["dt_s"]), float(a.get("attractor_omega_rad_s", 5.0)),
                          float(a.get("residual_scale", 0.5)))
    return obs_spec, act_spec


def load_actor(path: str | Path | None = None, arm: ArmModel | None = None, torch_check: bool | None = None) -> FrozenActor:
    """Load an artifact (its ``.pt`` or ``.npz`` path; default: the shipped policy) and its
    card; verify the ``.npz`` weights' sha256 and the card against ``arm``; run the self-checks.

    ``torch_check``: also compare the ``.pt`` with torch (None: when torch is importable).
    Raises FileNotFoundError, :class:`PolicyCardError`, or
    :class:`policy_runtime.selfcheck.SelfCheckError`."""
    from policy_runtime.selfcheck import run_actor_checks

    path = Path(path) if path is not None else default_policy_path()
    npz = npz_path_for(path)
    if path.suffix not in (".pt", ".npz"):
        raise PolicyCardError("path", str(path), "an actor's .pt or .npz file")
    if not path.is_file() and not npz.is_file():
        raise FileNotFoundError(f"policy artifact not found: {path}")
    cpath = card_path_for(path)
    if not cpath.is_file():
        raise PolicyCardError("card", None, str(cpath), path)
    card = json.loads(cpath.read_text())
    arm = arm or load_arm_model()
    check_card(card, arm, cpath)
    entry = card.get(NPZ_CARD_KEY)
    if not isinstance(entry, dict) or "sha256" not in entry:
        raise PolicyCardError(NPZ_CARD_KEY, entry, "{'file': NAME.npz, 'sha256': ...}: re-export the actor "
                              "(python -m policy_runtime.torch_actor --write-npz PATH.pt, needs g1reach[train])", cpath)
    if not npz.is_file():
        raise FileNotFoundError(f"policy weights not found: {npz} (the card {cpath} names them)")
    digest = sha256_file(npz)
    if entry["sha256"] != digest:
        raise PolicyCardError(f"{NPZ_CARD_KEY}.sha256", entry["sha256"], digest, cpath)
    net = card.get("network", {})
    obs_spec, act_spec = specs_from_card(card, arm)
    layers = read_npz_layers(npz, list(net["net_arch"]), obs_spec.dim, int(net.get("act_dim", 7)), cpath)
    actor = FrozenActor(card.get("name", path.stem), path, card.get("weights_sha256", ""), card, obs_spec, act_spec,
                        layers, weights_path=npz, weights_file_sha256=digest)
    actor.checks = run_actor_checks(actor, torch_check=torch_check)
    return actor
