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
``.npz`` (:func:`run_actor_checks`). A failure raises
:class:`~policy_runtime.selfcheck.SelfCheckError` naming the check, the two values and
what to do.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from arm import ArmModel, load_arm_model
from policy_runtime.action import ActionSpec
from policy_runtime.mdp import PAPER_MDP
from policy_runtime.observation import ObservationSpec

from policy_runtime.artifact import (  # noqa: F401 - the artifact's names, re-exported
    CARD_ATOL, CARD_FORMAT, DEFAULT_POLICY_NAME, NPZ_CARD_KEY, PAPER_POLICY_NAME, PolicyCardError, card_path_for,
    default_policy_path, layer_names, models_dir, npz_path_for, sha256_file)
from policy_runtime.selfcheck import (HINT_CARD, REFERENCE_CARD_KEY, U_FLOAT32, U_FLOAT64, CheckResult, SelfCheckError,
                                      compare, importable, rounding_sigma)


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


def run_actor_checks(actor, torch_check: bool | None = None) -> list[CheckResult]:
    """The actor's self-checks (module docstring); raise :class:`SelfCheckError` on the first
    failure, return every result otherwise. ``torch_check``: also the checks against the
    ``.pt`` (None: when torch is importable and the ``.pt`` is there)."""
    card = actor.card
    ref = card.get(REFERENCE_CARD_KEY)
    if not isinstance(ref, dict) or "observations" not in ref or "actions_float64" not in ref:
        raise PolicyCardError(REFERENCE_CARD_KEY, None if ref is None else sorted(ref), "observations, actions_float64",
                              actor.path)
    obs = np.asarray(ref["observations"], dtype=np.float32)
    expected = np.asarray(ref["actions_float64"], dtype=np.float64)
    if obs.ndim != 2 or obs.shape[1] != actor.obs_spec.dim or expected.shape != (obs.shape[0], 7):
        raise PolicyCardError(f"{REFERENCE_CARD_KEY}.shape", [list(obs.shape), list(expected.shape)],
                              f"(N, {actor.obs_spec.dim}) and (N, 7)", actor.path)
    sigma64 = rounding_sigma(actor.layers, obs, U_FLOAT64)
    single = np.array([actor.act1(o) for o in obs.astype(np.float64)])
    results = [
        compare("npz_float64_vs_card_reference", single, expected, sigma64, U_FLOAT64,
                "the tick's float64 actor against the export's float64 actions in the card", HINT_CARD),
        compare("float64_batch_vs_single", actor.act(obs), single, sigma64, U_FLOAT64,
                "the batched float64 path against the tick's single-observation path", HINT_CARD),
    ]
    if torch_check is None:
        torch_check = importable("torch") and actor.path.with_suffix(".pt").is_file()
    if torch_check:
        from policy_runtime.torch_actor import torch_checks  # the train extra

        results += torch_checks(actor, obs, single, sigma64, rounding_sigma(actor.layers, obs, U_FLOAT32))
    for r in results:
        if not r.passed:
            raise SelfCheckError(r, str(actor.path))
    return results
