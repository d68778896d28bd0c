"""Amortised warm starts for the planner: the converged plans of similar reaches.

A library of solved reaches (start q0, goal q1, the free control points' offset from the
straight min-jerk-shaped spline dX, and the duration T), built offline by
``training/energy_plan_library.py`` with the same planner run to convergence. At admission
the k nearest reaches in (q0, q1) [rad] give the start: the straight spline of *this* reach
plus their distance-weighted mean offset, and their mean duration within the cap. The
planner then needs a few iterations instead of tens (``benchmarks/bench_energy_plan.py``).

The file is plain ``.npz`` (``allow_pickle=False``) with a JSON card beside it naming the
planner options it was built with; a library built for other options is refused. Two are
shipped: one solved with the G1 body's clearance rows (for plans with them: the service's)
and one without (the arm alone: the paper's tables, the oracle yardstick); a reach solved
around the body is a poor start for one that may pass through it, and the other way round
(measured: ``docs/energy.md``). The card's ``clearances`` says which a library is.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

LIBRARY_FORMAT = "g1reach.energy-plan-library/1"
#: Neighbours averaged for a start [-] (chosen: 4, by measurement on held-out reaches).
NEIGHBOURS = 4


class WarmStartError(ValueError):
    """A library file is missing, malformed or built for other planner options. Attributes: path, why."""

    def __init__(self, path, why: str) -> None:
        self.path, self.why = str(path), why
        super().__init__(f"{path}: {why}")


def default_library_path(with_body: bool = True) -> Path:
    """The shipped library for plans with the body's clearance rows (``with_body``) or without."""
    name = "energy_plan_library.npz" if with_body else "energy_plan_library_arm_alone.npz"
    return Path(str(resources.files("policy_runtime") / "models" / name)).resolve()


@dataclass(frozen=True)
class WarmStartLibrary:
    """Attributes: q0_rad, q1_rad (N, n); dX_rad (N, F, n); duration_s (N,); card (dict)."""

    q0_rad: np.ndarray
    q1_rad: np.ndarray
    dX_rad: np.ndarray
    duration_s: np.ndarray
    card: dict

    def __len__(self) -> int:
        return len(self.duration_s)

    def guess(self, q0_rad: np.ndarray, q1_rad: np.ndarray, k: int = NEIGHBOURS) -> tuple[np.ndarray, float, float]:
        """(dX [rad] (F, n), duration [s], distance to the nearest reach [rad]) for a reach
        from ``q0_rad`` to ``q1_rad``."""
        d = np.sqrt(np.sum((self.q0_rad - q0_rad) ** 2, axis=1) + np.sum((self.q1_rad - q1_rad) ** 2, axis=1))
        k = min(k, len(d))
        idx = np.argpartition(d, k - 1)[:k]
        w = 1.0 / (d[idx] + 1e-3)
        w /= w.sum()
        return (np.einsum("k,kfn->fn", w, self.dX_rad[idx]), float(w @ self.duration_s[idx]), float(d[idx].min()))


def save_library(path: Path, q0_rad, q1_rad, dX_rad, duration_s, card: dict) -> None:
    """Write the library and its card (``<path>.json``, with the file's sha256)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, q0_rad=np.asarray(q0_rad, np.float32), q1_rad=np.asarray(q1_rad, np.float32),
                        dX_rad=np.asarray(dX_rad, np.float32), duration_s=np.asarray(duration_s, np.float32))
    sha = hashlib.sha256(path.read_bytes()).hexdigest()
    Path(str(path) + ".json").write_text(json.dumps({**card, "format": LIBRARY_FORMAT, "sha256": sha}, indent=2) + "\n")


def load_library(path: Path | None = None, *, n_ctrl: int | None = None,
                 with_body: bool | None = None) -> WarmStartLibrary:
    """Load and check a library (default: the shipped one for ``with_body``, the body's when
    None). ``n_ctrl``: the planner's; refused when the library was built with another.
    ``with_body``: refused when the library was (not) solved with the body's clearance rows
    (its card's ``clearances``; None: not checked)."""
    path = Path(path) if path is not None else default_library_path(with_body is not False)
    card_path = Path(str(path) + ".json")
    try:
        card = json.loads(card_path.read_text())
        raw = path.read_bytes()
    except (OSError, json.JSONDecodeError) as exc:
        raise WarmStartError(path, f"cannot read the library or its card: {exc}") from exc
    if card.get("format") != LIBRARY_FORMAT:
        raise WarmStartError(path, f"format {card.get('format')!r}, need {LIBRARY_FORMAT}")
    if hashlib.sha256(raw).hexdigest() != card.get("sha256"):
        raise WarmStartError(path, "sha256 differs from its card: a corrupted or replaced file")
    with np.load(path, allow_pickle=False) as z:
        lib = WarmStartLibrary(z["q0_rad"].astype(float), z["q1_rad"].astype(float), z["dX_rad"].astype(float),
                               z["duration_s"].astype(float), card)
    if n_ctrl is not None and card.get("n_ctrl") != n_ctrl:
        raise WarmStartError(path, f"built for n_ctrl {card.get('n_ctrl')}, the planner has {n_ctrl}")
    if with_body is not None and (card.get("clearances") is not None) != with_body:
        raise WarmStartError(path, f"solved {'without' if with_body else 'with'} the body's clearance rows, "
                                   f"needed {'with' if with_body else 'without'} them")
    if not (lib.q0_rad.shape == lib.q1_rad.shape and lib.dX_rad.shape[0] == len(lib.duration_s) == len(lib.q0_rad)):
        raise WarmStartError(path, "inconsistent array shapes")
    return lib
