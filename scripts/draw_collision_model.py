"""Draw the collision model (``arm.collision``) for the README: ``results/collision/model.png``.

Three views (front, side, top) of every primitive in the pelvis frame: the body at the
standing pose (grey), the right arm at its default pose (blue), the left arm at q = 0
(red: upper arm down, forearm forward) and at a reach pose (orange), and an example scene
box (green).

    .venv/bin/python scripts/draw_collision_model.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

OUT = REPO / "results" / "collision" / "model.png"


def outline(obj_geometry, M, axes: tuple[int, int], n: int = 40) -> np.ndarray:
    """2-D outline (points) of a coal primitive at placement M, projected on ``axes``."""
    import coal

    g = obj_geometry
    t = np.linspace(0, 2 * np.pi, n)
    R, p = np.asarray(M.rotation), np.asarray(M.translation)
    if isinstance(g, coal.Sphere):
        pts = [p + g.radius * np.array(v) for v in _circle3(t)]
    elif isinstance(g, coal.Capsule):
        a, b = p - R[:, 2] * g.halfLength, p + R[:, 2] * g.halfLength
        pts = [c + g.radius * np.array(v) for c in (a, b) for v in _circle3(t)]
    else:
        h = np.asarray(g.halfSide)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
        pts = [p + R @ c for c in corners]
    P = np.array(pts)[:, list(axes)]
    from scipy.spatial import ConvexHull

    hull = ConvexHull(P)
    return P[np.append(hull.vertices, hull.vertices[0])]


def _circle3(t):
    for a in t:  # points of three great circles: enough for a convex hull in any projection
        yield (np.cos(a), np.sin(a), 0.0)
        yield (np.cos(a), 0.0, np.sin(a))
        yield (0.0, np.cos(a), np.sin(a))


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from arm import load_arm_model
    from arm.collision import Box, CollisionModel

    arm = load_arm_model()
    scene = [Box("branch", (0.35, 0.30, 0.25), (0.12, 0.015, 0.015))]
    cm = CollisionModel(arm, obstacles=scene)
    poses = {"q = 0": np.zeros(7), "reach pose": np.array([-0.6, 0.4, 0.1, 0.8, 0.2, 0.1, 0.0])}
    left = {p.name for _, p in cm.body.left_arm}
    right = {p.name for _, p in cm.body.right_arm}
    views = (((1, 2), "from the front (y, z)", False), ((0, 2), "from the left (x, z)", False),
             ((0, 1), "from above (x, y)", False))
    fig, axes = plt.subplots(1, 3, figsize=(15, 6))
    for ax, (ij, title, flip) in zip(axes, views):
        for k, (label, q) in enumerate(poses.items()):
            placements = dict(cm.placements(q))
            for i, obj in enumerate(cm.geometry.geometryObjects):
                name = obj.name
                if name in left:
                    color, alpha, lw = ("tab:orange", 0.5, 1.2) if k else ("tab:red", 0.25, 0.8)
                elif k:
                    continue  # static parts once
                elif name in right:
                    color, alpha, lw = "tab:blue", 0.25, 0.8
                elif name in {o.name for o in scene}:
                    color, alpha, lw = "tab:green", 0.5, 1.0
                else:
                    color, alpha, lw = "0.5", 0.25, 0.8
                P = outline(obj.geometry, placements[name], ij)
                ax.fill(P[:, 0], P[:, 1], color=color, alpha=alpha, lw=lw, ec=color)
        ax.set_title(title)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_xlabel("xyz"[ij[0]] + " [m]")
        ax.set_ylabel("xyz"[ij[1]] + " [m]")
        if flip:
            ax.invert_xaxis()
    axes[0].plot([], [], color="0.5", lw=6, alpha=0.4, label="body (standing pose)")
    axes[0].plot([], [], color="tab:blue", lw=6, alpha=0.4, label="right arm (default pose)")
    axes[0].plot([], [], color="tab:red", lw=6, alpha=0.4, label="left arm, q = 0 (upper arm down, forearm forward)")
    axes[0].plot([], [], color="tab:orange", lw=6, alpha=0.6, label="left arm, a reach pose")
    axes[0].plot([], [], color="tab:green", lw=6, alpha=0.6, label="a scene box (PUT /scene)")
    axes[0].legend(fontsize=8, loc="lower left")
    fig.suptitle(f"G1 collision model seen from the left arm: {len(cm.geometry.geometryObjects)} primitives, "
                 f"{len(cm.pair_names)} pairs checked (source: {cm.body.source.get('package')})")
    fig.tight_layout()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=100)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
