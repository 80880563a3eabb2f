"""The paper's Figures 2-3 for a plan: spheres to scale, start and goal cubes, both curves, in
3D and in the two views a reader needs to see where the path passes an obstacle (a top view
alone shows it crossing a sphere that it passes above).

In the two views a curve inside a sphere's disc is in front of the sphere (drawn solid over
it, with a white edge) or behind it (dotted and faint, under it); where the optimised curve
touches a sphere (its clearance is the plan's margin: 0 at margin 0) it is marked, so a
curve that rides on a sphere's near side does not read as a collision. The title says what
was planned (the tool point alone or the whole arm, and the margin) and from where (the
scene's start), since those decide the length.

The same views draw a motion as executed beside its plan (`save_execution_figure`, for
`labvolt report --plot`), above its joint angles over time.

The PNG is the same bytes for the same plan: matplotlib's own defaults (not the user's
matplotlibrc), no version or date in its metadata, coordinates rounded to 1 µm so that a
last-digit difference in the plan moves no pixel. `make plan` rewrites docs/paper_case2.png
unchanged unless the plan or the drawing changed.

matplotlib is an optional extra, imported here only, with the Agg backend (no display).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, NamedTuple

import numpy as np
from numpy.typing import NDArray

from planner import bezier
from planner.bezier import FloatArray
from planner.results import Plan
from planner.scene import Scene

if TYPE_CHECKING:
    from matplotlib.artist import Artist
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from matplotlib.gridspec import SubplotSpec
    from mpl_toolkits.mplot3d.axes3d import Axes3D

CUBE_CM = 2.0  # the paper's start and goal markers: 2 cm cubes
SAMPLES = 2000
SEGMENTS_3D = 80  # the 3D curve in pieces, each depth-sorted against the spheres on its own
CONTACT_CM = 0.01  # a curve this close to its margin around a sphere touches it
ROUND_DECIMALS = 4  # cm: 1 µm, far below a pixel (about 0.05 cm here)
BEHIND_STYLE: Final = ":"  # a curve behind a sphere: dotted, faint, under the disc
BEHIND_ALPHA = 0.55
FRONT_EDGE = 3.2  # the white edge of a curve drawn over a disc (points)
CONTACT_COLOUR = "orange"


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


def contacts(
    points_cm: FloatArray, scene: Scene, margin_cm: float
) -> list[tuple[int, NDArray[np.int64]]]:
    """Where the curve touches a sphere: for each sphere it touches (0-based), the indices of
    the points whose clearance is within CONTACT_CM of `margin_cm` (a stretch: a shortest
    path wraps a sphere along an arc)."""
    if not len(scene.obstacles):
        return []
    c, r = scene.obstacles.centers_cm, scene.obstacles.radii_cm
    gap = np.linalg.norm(points_cm[:, None, :] - c[None], axis=2) - r[None] - margin_cm
    return [
        (i, np.flatnonzero(gap[:, i] < CONTACT_CM))
        for i in range(len(r))
        if np.any(gap[:, i] < CONTACT_CM)
    ]


def what_was_planned(plan: Plan) -> str:
    """The words every length of a scene file's plan needs: "tool point" or "whole arm", the
    margin, and that it starts at the scene's start (not at an arm's measured pose)."""
    return f"{plan.planned_for}, from the scene's start"


def _curves(plan: Plan) -> list[_Curve]:
    t = np.linspace(0.0, 1.0, SAMPLES)
    out = []
    if plan.initial is not None:
        out.append(
            _Curve(
                f"the paper's initial curve (unoptimised): {plan.initial.length_cm:.2f} cm",
                np.round(bezier.evaluate(plan.initial.control_points_cm, t), ROUND_DECIMALS),
                "tab:red",
                "--",
            )
        )
    out.append(
        _Curve(
            f"optimised ({plan.preset}): {plan.length_cm:.2f} cm",
            np.round(plan.points_at(t), ROUND_DECIMALS),
            "tab:blue",
            "-",
        )
    )
    return out


def save_figure(scene: Scene, plan: Plan, path: str | Path, name: str = "") -> None:
    """Write a PNG: 3D view, top view and side view, one legend, the lengths in the title;
    the same bytes for the same plan."""
    _save(lambda: _draw(scene, plan, name), path)


def save_execution_figure(
    scene: Scene,
    planned_cm: FloatArray,
    executed_cm: FloatArray,
    joints: Joints,
    path: str | Path,
    title: str,
) -> None:
    """Write a PNG of a motion as planned and as executed: both tool paths among the
    spheres in the three views of `save_figure`, and the joint angles over time."""
    _save(lambda: _draw_execution(scene, planned_cm, executed_cm, joints, title), path)


class Joints(NamedTuple):
    """Joint angles over a motion, as planned (the setpoints sent) and as measured."""

    t_s: FloatArray  # (N,)
    names: tuple[str, ...]
    planned_deg: FloatArray  # (N, len(names))
    measured_deg: FloatArray


def _save(draw: Callable[[], Figure], path: str | Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with matplotlib.rc_context(matplotlib.rcParamsDefault):
        matplotlib.use("Agg")  # rcParamsDefault names the default backend
        fig = draw()
        title = fig.get_suptitle()
        fig.savefig(path, dpi=100, metadata={"Software": None, "Title": title})
        plt.close(fig)


_Views = tuple["Axes3D", list[tuple["Axes", _View]]]


def _views(fig: Figure, cells: Sequence[SubplotSpec]) -> _Views:
    ax3 = fig.add_subplot(cells[0], projection="3d")
    return ax3, [(fig.add_subplot(cells[1]), TOP), (fig.add_subplot(cells[2]), SIDE)]


def _draw_scene(views: _Views, scene: Scene) -> None:
    """The spheres, numbered, and the start and goal cubes."""
    from matplotlib.patches import Circle, Rectangle
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    ax3, flat = views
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
        for ax, view in flat:
            a, b = view.axes
            ax.add_patch(Circle((c[a], c[b]), r, color="tab:gray", alpha=0.5, zorder=2))
            ax.annotate(str(i + 1), (c[a], c[b]), ha="center", va="center", fontsize=8, zorder=4)
    for p, colour, label in (
        (scene.start_cm, "gold", "start"),
        (scene.goal_cm, "tab:green", "goal"),
    ):
        ax3.add_collection3d(
            Poly3DCollection(_cube_faces(p, CUBE_CM), facecolor=colour, edgecolor="k")
        )
        for ax, view in flat:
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


def _draw_curves(views: _Views, scene: Scene, curves: Sequence[_Curve]) -> None:
    """Each curve in 3D, and in the two views solid in front of a sphere, dotted behind."""
    from matplotlib.patheffects import Normal, Stroke

    ax3, flat = views
    edge = [Stroke(linewidth=FRONT_EDGE, foreground="white"), Normal()]
    for curve in curves:
        pts = curve.points_cm
        # in 3D, short pieces: each is sorted by depth against the spheres, so the curve is
        # drawn in front of a sphere only where it is in front
        cuts = np.linspace(0, len(pts) - 1, min(SEGMENTS_3D, len(pts) - 1) + 1).astype(int)
        for k, (i, j) in enumerate(itertools.pairwise(cuts)):
            seg = pts[i : j + 1]
            ax3.plot(*seg.T, curve.style, color=curve.colour, label=None if k else curve.label)
        for ax, view in flat:
            a, b = view.axes
            hid = hidden(pts, scene, view)
            back = np.where(hid, 1.0, np.nan)
            front = np.where(hid, np.nan, 1.0)
            ax.plot(
                pts[:, a] * back,
                pts[:, b] * back,
                BEHIND_STYLE,
                color=curve.colour,
                alpha=BEHIND_ALPHA,
                zorder=1,
            )
            ax.plot(
                pts[:, a] * front,
                pts[:, b] * front,
                curve.style,
                color=curve.colour,
                zorder=3,
                path_effects=edge,
            )


def _finish_views(views: _Views, scene: Scene, curves: Sequence[_Curve]) -> None:
    """The table in the side view, one scale on every axis, titles and labels."""
    ax3, flat = views
    side = flat[1][0]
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
    for ax, view in flat:
        a, b = view.axes
        ax.set(xlim=(lo[a], hi[a]), ylim=(lo[b], hi[b]), title=view.title)
        ax.set(xlabel=AXIS[a], ylabel=AXIS[b])
        ax.set_aspect("equal")


def _legend_handles(views: _Views) -> list[Artist]:
    """Every labelled artist of the views, and the key to the dotted "behind" style."""
    from matplotlib.lines import Line2D

    ax3, flat = views
    handles = [h for ax in (ax3, flat[0][0], flat[1][0]) for h in ax.get_legend_handles_labels()[0]]
    behind = Line2D([], [], linestyle=BEHIND_STYLE, color="0.3", alpha=BEHIND_ALPHA)
    behind.set_label("2-D views: dotted, faint = behind a sphere; solid over one = in front")
    return [*handles, behind]


def _draw(scene: Scene, plan: Plan, name: str) -> Figure:
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    curves = _curves(plan)
    fig = plt.figure(figsize=(15, 5.6), layout="constrained")
    grid = fig.add_gridspec(1, 3, width_ratios=(1.5, 1, 1))
    views = _views(fig, [grid[0], grid[1], grid[2]])
    ax3, flat = views
    _draw_scene(views, scene)
    _draw_curves(views, scene, curves)
    touching = contacts(curves[-1].points_cm, scene, plan.margin_cm)
    for i, idx in touching:
        pts = curves[-1].points_cm[idx]
        closest = curves[-1].points_cm[idx[len(idx) // 2]]
        ax3.plot(*pts.T, color=CONTACT_COLOUR, linewidth=4, alpha=0.8, zorder=6)
        ax3.plot(*closest[:, None], "o", color=CONTACT_COLOUR, mec="k", ms=7, zorder=7)
        for ax, view in flat:
            a, b = view.axes
            ax.plot(pts[:, a], pts[:, b], color=CONTACT_COLOUR, linewidth=4, alpha=0.7, zorder=6)
            ax.plot(closest[a], closest[b], "o", color=CONTACT_COLOUR, mec="k", ms=7, zorder=7)
            ax.annotate(
                f"touches {i + 1}",
                (closest[a], closest[b]),
                xytext=(8, -12),
                textcoords="offset points",
                fontsize=8,
                zorder=7,
            )
    _finish_views(views, scene, curves)
    handles = _legend_handles(views)
    touch = Line2D([], [], color=CONTACT_COLOUR, linewidth=4, alpha=0.7, marker="o", mec="k")
    touched = ", ".join(f"sphere {i + 1}" for i, _ in touching) or "none"
    touch.set_label(f"touches a sphere: clearance {plan.margin_cm:g} cm, the margin ({touched})")
    handles += [touch]
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=9)
    what = f"{name}, " if name else ""
    initial = "" if plan.initial is None else f"{plan.initial.length_cm:.2f} cm unoptimised, "
    fig.suptitle(
        f"{what}{what_was_planned(plan)}: {initial}{plan.length_cm:.2f} cm optimised "
        f"({plan.preset}); lengths of the tool point's path"
    )
    return fig


def _draw_execution(
    scene: Scene, planned_cm: FloatArray, executed_cm: FloatArray, joints: Joints, title: str
) -> Figure:
    import matplotlib.pyplot as plt

    curves = [  # the planned one dashed over the executed, which it mostly covers
        _Curve("executed (measured)", np.round(executed_cm, ROUND_DECIMALS), "tab:red", "-"),
        _Curve(
            "planned (the plan's curve)", np.round(planned_cm, ROUND_DECIMALS), "tab:blue", "--"
        ),
    ]
    fig = plt.figure(figsize=(15, 10), layout="constrained")
    grid = fig.add_gridspec(2, 3, width_ratios=(1.5, 1, 1), height_ratios=(1.4, 1))
    views = _views(fig, [grid[0, 0], grid[0, 1], grid[0, 2]])
    _draw_scene(views, scene)
    _draw_curves(views, scene, curves)
    _finish_views(views, scene, curves)
    fig.legend(handles=_legend_handles(views), loc="outside lower center", ncol=4, fontsize=9)
    ax = fig.add_subplot(grid[1, :])
    for k, name in enumerate(joints.names):
        colour = f"C{k}"
        ax.plot(joints.t_s, joints.planned_deg[:, k], "--", color=colour, label=f"{name} planned")
        ax.plot(joints.t_s, joints.measured_deg[:, k], "-", color=colour, label=f"{name} measured")
    ax.set(xlabel="time from the motion's start (s)", ylabel="joint angle (deg)")
    ax.set_title("joint angles: planned (the setpoints sent, dashed) and measured (solid)")
    ax.grid(alpha=0.3)
    ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8)
    fig.suptitle(title)
    return fig
