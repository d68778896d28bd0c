"""The frozen actor: a torch-only artifact (.pt state dict) with its JSON card.

The artifact holds the deterministic SAC actor (tanh of the Gaussian mean). The card
declares the observation layout and normalisation, the action mode and constants, the
joint order and limits it was trained with; :func:`load_actor` refuses a card that does
not match the arm model.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import torch
from torch import nn

from arm import ArmModel, load_arm_model
from policy_runtime.action import ActionSpec
from policy_runtime.mdp import PAPER_MDP
from policy_runtime.observation import ObservationSpec

#: Artifact shipped as the default policy (the best on held-out targets, see its card).
DEFAULT_POLICY_NAME = "g1reach_attractor_gain"
#: The paper-faithful actor (21-dim observation of eq:state, incremental action).
PAPER_POLICY_NAME = "paper21_sac"
CARD_FORMAT = "g1reach.actor-card/1"
#: Tolerance when comparing card constants to the arm model [rad, rad/s, s].
CARD_ATOL = 1e-6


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


class MLPActor(nn.Module):
    """latent = ReLU MLP(obs); action = tanh(mu(latent)) (SB3 SAC actor, deterministic)."""

    def __init__(self, obs_dim: int, net_arch: list[int], act_dim: int = 7) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        last = obs_dim
        for width in net_arch:
            layers += [nn.Linear(last, width), nn.ReLU()]
            last = width
        self.latent_pi = nn.Sequential(*layers)
        self.mu = nn.Linear(last, act_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.mu(self.latent_pi(obs)))


def sha256_file(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def card_path_for(pt_path: Path) -> Path:
    return Path(pt_path).with_suffix(".json")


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


@dataclass
class FrozenActor:
    """A loaded, checked actor: ``act(obs) -> action`` in [-1, 1]^7, batched.

    Attributes:
        name, path, sha256: artifact identity.
        card: the card as loaded.
        obs_spec, act_spec: the observation and action contracts from the card.
    """

    name: str
    path: Path
    sha256: str
    card: dict
    obs_spec: ObservationSpec
    act_spec: ActionSpec
    net: MLPActor

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Observation(s) (obs_dim,) or (N, obs_dim) -> deterministic action(s) in [-1, 1]."""
        x = np.asarray(obs, dtype=np.float32)
        single = x.ndim == 1
        if x.shape[-1] != self.obs_spec.dim:
            raise ValueError(f"observation has {x.shape[-1]} dims, actor {self.name} expects {self.obs_spec.dim}")
        with torch.inference_mode():
            a = self.net(torch.from_numpy(np.atleast_2d(x))).numpy().astype(float)
        return a[0] if single else a


def load_actor(path: str | Path | None = None, arm: ArmModel | None = None) -> FrozenActor:
    """Load an artifact and its card, verify the weights' sha256 and the card against ``arm``."""
    path = Path(path) if path is not None else default_policy_path()
    if not path.is_file():
        raise FileNotFoundError(f"policy artifact not found: {path}")
    cpath = card_path_for(path)
    if not cpath.is_file():
        raise PolicyCardError("card", None, str(cpath), path)
    card = json.loads(cpath.read_text())
    digest = sha256_file(path)
    if card.get("weights_sha256") != digest:
        raise PolicyCardError("weights_sha256", card.get("weights_sha256"), digest, cpath)
    arm = arm or load_arm_model()
    check_card(card, arm, cpath)
    o, a = card["observation"], card["action"]
    obs_spec = ObservationSpec(o["layout"], np.asarray(o["q_centre_rad"]), np.asarray(o["q_range_rad"]),
                               float(o["dq_max_rad_s"]), float(o["d_norm_m"]), int(o["horizon_steps"]))
    act_spec = ActionSpec(a["mode"], arm.q_min_rad, arm.q_max_rad, float(a["dq_max_rad_s"]), float(a["kp_per_s"]),
                          float(a["kd"]), float(a["dt_s"]), float(a.get("attractor_omega_rad_s", 5.0)),
                          float(a.get("residual_scale", 0.5)))
    net = MLPActor(obs_spec.dim, list(card["network"]["net_arch"]))
    state = torch.load(path, map_location="cpu", weights_only=True)
    net.load_state_dict(state)
    net.eval()
    return FrozenActor(card.get("name", path.stem), path, digest, card, obs_spec, act_spec, net)
