"""The frozen actor's torch side (the ``[train]`` extra): the module, the ``.pt`` checks, and
writing the torch-free ``.npz`` with its card entries.

Nothing on the service's or the robot's path imports this module except the optional
cross-check of :func:`policy_runtime.selfcheck.run_actor_checks` where torch is installed.

``python -m policy_runtime.torch_actor --write-npz NAME.pt [...]`` (re)writes ``NAME.npz``
from ``NAME.pt`` and records its digest and the self-check reference in ``NAME.json``.
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from policy_runtime.artifact import (NPZ_CARD_KEY, PolicyCardError, card_path_for, layer_names, npz_path_for,
                                  sha256_file)
from policy_runtime.selfcheck import (HINT_F32, HINT_PT, REFERENCE_CARD_KEY, U_FLOAT32, U_FLOAT64, CheckResult,
                                      compare, reference_observations)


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


def load_torch_net(pt_path: Path, card: dict) -> MLPActor:
    """The ``.pt`` state dict in an :class:`MLPActor` of the card's shape (eval mode, float32)."""
    net = MLPActor(int(card["network"]["obs_dim"]), list(card["network"]["net_arch"]), int(card["network"].get("act_dim", 7)))
    net.load_state_dict(torch.load(pt_path, map_location="cpu", weights_only=True))
    return net.eval()


def torch_float64(net: MLPActor, obs: np.ndarray) -> np.ndarray:
    """The network's exact function (its float32 weights in float64) on float32 observations."""
    net64 = copy.deepcopy(net).double()
    with torch.inference_mode():
        return net64(torch.from_numpy(np.asarray(obs, dtype=np.float32).astype(np.float64))).numpy()


def torch_float32(net: MLPActor, obs: np.ndarray) -> np.ndarray:
    with torch.inference_mode():
        return net(torch.from_numpy(np.asarray(obs, dtype=np.float32))).numpy().astype(np.float64)


def torch_checks(actor, obs: np.ndarray, single: np.ndarray, sigma64: np.ndarray, sigma32: np.ndarray) -> list[CheckResult]:
    """The checks against the ``.pt``: its digest (the card's ``weights_sha256``), torch in
    float64 against the ``.npz`` function, torch's float32 path against it (the tolerance of
    float32 rounding, :mod:`policy_runtime.selfcheck`)."""
    pt = Path(actor.path).with_suffix(".pt")
    digest = sha256_file(pt)
    if actor.card.get("weights_sha256") != digest:
        raise PolicyCardError("weights_sha256", actor.card.get("weights_sha256"), digest, card_path_for(pt))
    net = load_torch_net(pt, actor.card)
    return [
        compare("pt_float64_vs_npz_float64", torch_float64(net, obs), single, sigma64, U_FLOAT64,
                "the .pt in torch float64 against the .npz in numpy float64", HINT_PT),
        compare("pt_float32_vs_npz_float64", torch_float32(net, obs), single, sigma32, U_FLOAT32,
                "torch's float32 batch against the float64 function (float32 rounding)", HINT_F32),
    ]


def write_npz(pt_path: str | Path) -> dict:
    """Write ``NAME.npz`` from ``NAME.pt`` (float32 arrays under the state dict's names) and
    record in the card its sha256 and the self-check reference: :data:`REFERENCE_OBSERVATIONS`
    observations and torch's float64 actions on them. Returns the updated card."""
    pt_path = Path(pt_path)
    cpath = card_path_for(pt_path)
    card = json.loads(cpath.read_text())
    if card.get("weights_sha256") != sha256_file(pt_path):
        raise PolicyCardError("weights_sha256", card.get("weights_sha256"), sha256_file(pt_path), cpath)
    net = load_torch_net(pt_path, card)
    state = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in net.state_dict().items()}
    names = [n for pair in layer_names(len(card["network"]["net_arch"])) for n in pair]
    npz = npz_path_for(pt_path)
    np.savez(npz, **{n: state[n] for n in names})
    obs = reference_observations(int(card["network"]["obs_dim"]))
    card[NPZ_CARD_KEY] = {"file": npz.name, "sha256": sha256_file(npz), "dtype": "float32",
                          "arrays": names, "written_from": pt_path.name}
    card[REFERENCE_CARD_KEY] = {
        "observations_from": "numpy.random.default_rng(0).normal(size=(N, obs_dim)), rounded to float32",
        "actions_from": "torch float64 evaluation of the .pt (the artifact's exact function)",
        "observations": [[float(x) for x in row] for row in obs],
        "actions_float64": torch_float64(net, obs).tolist(),
    }
    cpath.write_text(json.dumps(card, indent=2))
    return card


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m policy_runtime.torch_actor", description=__doc__.splitlines()[0])
    p.add_argument("--write-npz", nargs="+", metavar="PT", required=True, help="actor .pt files to write the .npz of")
    args = p.parse_args(argv)
    for path in args.write_npz:
        card = write_npz(path)
        print(f"{path}: {card[NPZ_CARD_KEY]['file']} sha256 {card[NPZ_CARD_KEY]['sha256'][:16]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
