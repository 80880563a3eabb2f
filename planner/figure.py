"""The paper's Figures 2-3 for a plan: spheres to scale, start/goal cubes, both curves.

matplotlib is an optional extra, imported here only, with the Agg backend (no display).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from planner import bezier
from planner.plan import Plan
from planner.scene import Scene

CUBE_CM = 2.0  # the paper's start and goal markers: 2 cm cubes


def _cube_faces(center: np.ndarray[Any, Any], size: float) -> list[list[np.ndarray[Any, Any]]]:
    h = 0.5 * size
    c = np.asarray(center, dtype=float)
    corners = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)]) + c
    idx = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    return [[corners[i] for i in face] for face in idx]


def save_figure(scene: Scene, plan: Plan, path: str | Path) -> None:
    """Write a PNG with a 3D view and a top (x-y) view."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    t = np.linspace(0.0, 1.0, 300)
    curves = []
    if plan.initial is not None:
        curves.append(
            (
                "without optimisation",
                bezier.evaluate(plan.initial.control_points_cm, t),
                "tab:red",
                "--",
            )
        )
    curves.append((f"optimised ({plan.preset})", plan.points_at(t), "tab:blue", "-"))

    fig = plt.figure(figsize=(12, 5.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    u, v = np.mgrid[0 : 2 * np.pi : 24j, 0 : np.pi : 12j]
    for i, o in enumerate(scene.obstacles):
        c, r = o.center_cm, o.radius_cm
        ax3.plot_surface(
            c[0] + r * np.cos(u) * np.sin(v),
            c[1] + r * np.sin(u) * np.sin(v),
            c[2] + r * np.cos(v),
            color="tab:gray",
            alpha=0.35,
            linewidth=0,
        )
        ax2.add_patch(Circle((c[0], c[1]), r, color="tab:gray", alpha=0.4))
        ax2.annotate(str(i + 1), (c[0], c[1]), ha="center", va="center", fontsize=8)
    for p, colour, name in (
        (scene.start_cm, "gold", "start"),
        (scene.goal_cm, "tab:green", "goal"),
    ):
        ax3.add_collection3d(
            Poly3DCollection(_cube_faces(p, CUBE_CM), facecolor=colour, edgecolor="k")
        )
        ax2.add_patch(
            Rectangle(
                (p[0] - CUBE_CM / 2, p[1] - CUBE_CM / 2),
                CUBE_CM,
                CUBE_CM,
                facecolor=colour,
                edgecolor="k",
                label=name,
            )
        )
    for label, pts, colour, style in curves:
        ax3.plot(pts[:, 0], pts[:, 1], pts[:, 2], style, color=colour, label=label)
        ax2.plot(pts[:, 0], pts[:, 1], style, color=colour, label=label)
    cp = plan.control_points_cm
    ax3.plot(cp[:, 0], cp[:, 1], cp[:, 2], ":", color="tab:blue", alpha=0.5, marker="o", ms=3)
    # Equal scale on all axes, so spheres look like spheres ("to scale").
    allpts = np.vstack(
        [pts for _, pts, _, _ in curves]
        + [scene.start_cm, scene.goal_cm]
        + [o.center_cm + s * o.radius_cm for o in scene.obstacles for s in (-1, 1)]
    )
    lo, hi = allpts.min(axis=0) - 1.0, allpts.max(axis=0) + 1.0
    ax3.set_xlim(lo[0], hi[0])
    ax3.set_ylim(lo[1], hi[1])
    ax3.set_zlim(lo[2], hi[2])
    ax3.set_box_aspect(tuple(hi - lo))
    ax3.set_xlabel("x (cm)")
    ax3.set_ylabel("y (cm)")
    ax3.set_zlabel("z (cm)")
    ax3.set_title(f"3D: length {plan.length_cm:.3f} cm")
    ax2.set_aspect("equal")
    ax2.set_xlabel("x (cm)")
    ax2.set_ylabel("y (cm)")
    ax2.set_title("top view")
    ax2.legend(loc="best", fontsize=8)
    ax3.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
