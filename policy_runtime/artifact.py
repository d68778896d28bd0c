"""The frozen actor's files and card: names, digests, paths (no numerics, no torch).

An artifact ``NAME`` is ``NAME.json`` (the card), ``NAME.npz`` (float32 weights, what the
service loads) and ``NAME.pt`` (the same weights for torch, the ``[train]`` extra); see
:mod:`policy_runtime.actor`.
"""

from __future__ import annotations

import hashlib
from importlib import resources
from pathlib import Path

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
