"""The paper's Figures 2-3 for a plan: spheres to scale, start and goal cubes, both curves, in
3D and in the two views a reader needs to see where the path passes an obstacle (a top view
alone shows it crossing a sphere that it passes above).

matplotlib is an optional extra, imported here only, with the Agg backend (no display).
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from planner import bezier
from planner.bezier import FloatArray
from planner.plan import Plan
from planner.scene import Scene

CUBE_CM = 2.0  # the paper's start and goal markers: 2 cm cubes
SAMPLES = 400
SEGMENTS_3D = 80  # the 3D curve in pieces, each depth-sorted against the spheres on its own


class _Curve(NamedTuple):
    label: str
    points_cm: FloatArray
    colour: str
    style: str


class _View(NamedTuple):
    """A projection: the two axes drawn and the one the viewer looks along (toward -sign)."""

    title: str
    axes: tuple[int, int]
    depth: int
    toward_viewer: float  # +1: larger coordinates are nearer the viewer


TOP = _View("top view (from above)", (0, 1), 2, +1.0)
SIDE = _View("side view (from -y)", (0, 2), 1, -1.0)
AXIS = ("x (cm)", "y (cm)", "z (cm)")


def _cube_faces(center: FloatArray, size: float) -> list[list[FloatArray]]:
    h = 0.5 * size
    corners = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)]) + center
    idx = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    return [[corners[i] for i in face] for face in idx]


def hidden(points_cm: FloatArray, scene: Scene, view: _View) -> np.ndarray[Any, np.dtype[np.bool_]]:
    """Which points a sphere hides in `view`: inside its outline and behind its centre (a
    point of a collision-free path inside the outline is above or below the whole sphere)."""
    if not len(scene.obstacles):
        return np.zeros(len(points_cm), dtype=bool)
    centers, radii = scene.obstacles.centers_cm, scene.obstacles.radii_cm
    a, b = view.axes
    d2 = (points_cm[:, None, a] - centers[None, :, a]) ** 2 + (
        points_cm[:, None, b] - centers[None, :, b]
    ) ** 2
    inside = d2 < radii[None, :] ** 2
    behind = (
        view.toward_viewer * (points_cm[:, None, view.depth] - centers[None, :, view.depth]) < 0
    )
    return np.asarray(np.any(inside & behind, axis=1))


def _curves(plan: Plan) -> list[_Curve]:
    t = np.linspace(0.0, 1.0, SAMPLES)
    out = []
    if plan.initial is not None:
        out.append(
            _Curve(
                f"without optimisation: {plan.initial.length_cm:.2f} cm",
                bezier.evaluate(plan.initial.control_points_cm, t),
                "tab:red",
                "--",
            )
        )
    out.append(
        _Curve(
            f"optimised ({plan.preset}): {plan.length_cm:.2f} cm",
            plan.points_at(t),
            "tab:blue",
            "-",
        )
    )
    return out


def save_figure(scene: Scene, plan: Plan, path: str | Path, name: str = "") -> None:
    """Write a PNG: 3D view, top view and side view, one legend, the lengths in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    curves = _curves(plan)
    fig = plt.figure(figsize=(15, 5.2), layout="constrained")
    grid = fig.add_gridspec(1, 3, width_ratios=(1.5, 1, 1))
    ax3 = fig.add_subplot(grid[0], projection="3d")
    views = [(fig.add_subplot(grid[1]), TOP), (fig.add_subplot(grid[2]), SIDE)]

    u, v = np.mgrid[0 : 2 * np.pi : 24j, 0 : np.pi : 12j]
    obstacles = scene.obstacles
    for i, (c, r) in enumerate(zip(obstacles.centers_cm, obstacles.radii_cm, strict=True)):
        ax3.plot_surface(
            c[0] + r * np.cos(u) * np.sin(v),
            c[1] + r * np.sin(u) * np.sin(v),
            c[2] + r * np.cos(v),
            color="tab:gray",
            alpha=0.35,
            linewidth=0,
        )
        for ax, view in views:
            a, b = view.axes
            ax.add_patch(Circle((c[a], c[b]), r, color="tab:gray", alpha=0.45, zorder=2))
            ax.annotate(str(i + 1), (c[a], c[b]), ha="center", va="center", fontsize=8, zorder=4)
    for p, colour, label in (
        (scene.start_cm, "gold", "start"),
        (scene.goal_cm, "tab:green", "goal"),
    ):
        ax3.add_collection3d(
            Poly3DCollection(_cube_faces(p, CUBE_CM), facecolor=colour, edgecolor="k")
        )
        for ax, view in views:
            a, b = view.axes
            ax.add_patch(
                Rectangle(
                    (p[a] - CUBE_CM / 2, p[b] - CUBE_CM / 2),
                    CUBE_CM,
                    CUBE_CM,
                    facecolor=colour,
                    edgecolor="k",
                    label=label if view is TOP else None,
                    zorder=5,
                )
            )
    for curve in curves:
        pts = curve.points_cm
        # in 3D, short pieces: each is sorted by depth against the spheres, so the curve is
        # drawn in front of a sphere only where it is in front
        cuts = np.linspace(0, len(pts) - 1, SEGMENTS_3D + 1).astype(int)
        for k, (i, j) in enumerate(itertools.pairwise(cuts)):
            seg = pts[i : j + 1]
            ax3.plot(*seg.T, curve.style, color=curve.colour, label=None if k else curve.label)
        for ax, view in views:
            a, b = view.axes
            ax.plot(pts[:, a], pts[:, b], curve.style, color=curve.colour, alpha=0.45, zorder=1)
            front = np.where(hidden(pts, scene, view), np.nan, 1.0)
            ax.plot(pts[:, a] * front, pts[:, b] * front, curve.style, color=curve.colour, zorder=3)
    side = views[1][0]
    side.axhline(scene.table_z_cm, color="saddlebrown", lw=1.5, label="table")

    # equal scale on all axes, so that spheres look like spheres ("to scale")
    allpts = np.vstack(
        [c.points_cm for c in curves]
        + [scene.start_cm, scene.goal_cm]
        + [scene.obstacles.centers_cm + s * scene.obstacles.radii_cm[:, None] for s in (-1, 1)]
    )
    lo, hi = allpts.min(axis=0) - 1.5, allpts.max(axis=0) + 1.5
    ax3.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), zlim=(lo[2], hi[2]))
    ax3.set_box_aspect(tuple(hi - lo), zoom=1.15)
    lo[2] = min(lo[2], scene.table_z_cm - 1.0)  # the side view shows the table
    ax3.set(xlabel=AXIS[0], ylabel=AXIS[1], zlabel=AXIS[2], title="3D")
    for ax, view in views:
        a, b = view.axes
        ax.set(xlim=(lo[a], hi[a]), ylim=(lo[b], hi[b]), title=view.title)
        ax.set(xlabel=AXIS[a], ylabel=AXIS[b])
        ax.set_aspect("equal")
    handles = [h for ax in (ax3, views[0][0], side) for h in ax.get_legend_handles_labels()[0]]
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=9)
    what = f"{name}: " if name else ""
    initial = (
        "" if plan.initial is None else f"{plan.initial.length_cm:.2f} cm without optimisation, "
    )
    fig.suptitle(f"{what}{initial}{plan.length_cm:.2f} cm optimised ({plan.preset})")
    fig.savefig(path, dpi=100)
    plt.close(fig)
