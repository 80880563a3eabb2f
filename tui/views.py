"""The scene and the path in the terminal: a top view (x-y) and a side view (r-z).

Obstacles are circles to scale (the same cm per dot on both axes), with the unoptimised curve
(dim red, as in the paper's figures), the planned curve (cyan), the tool path executed so far
(yellow) and the arm's links (white) from the measured joint angles. The side view is the
cylindrical one an operator reads an arm in: r = distance from the base axis, z = height.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from rich.segment import Segment
from rich.style import Style
from textual.strip import Strip
from textual.widget import Widget

from drivers.labvolt5250.model import ArmModel
from tui.braille import Canvas, Frame
from tui.model import Task, Vec3, curve_points

FloatArray = NDArray[np.float64]
Kind = Literal["top", "side"]

OBSTACLE = Style(color="grey66")
TABLE = Style(color="grey42")
INITIAL = Style(color="red", dim=True)
PLANNED = Style(color="cyan")
EXECUTED = Style(color="yellow", bold=True)
ARM = Style(color="white", bold=True)
TOOL = Style(color="magenta", bold=True)
START = Style(color="gold1", bold=True)
GOAL = Style(color="green", bold=True)
TITLE = Style(color="grey62")
MARGIN_CM = 3.0
ZOOM_IN = 1.5  # a view zooms in when its box is this much larger than what it must show


@dataclass(frozen=True)
class Picture:
    """Everything a view draws, in cm, base frame. The box it shows is the task, the base and
    the arm as it is now (not where it has been)."""

    task: Task | None
    planned: FloatArray | None  # (N, 3) points of the planned curve
    executed: FloatArray  # (M, 3)
    links: FloatArray | None  # (4, 3): shoulder, elbow, wrist, tool point
    table_z_cm: float


def project(kind: Kind, xyz: FloatArray) -> FloatArray:
    """(N, 3) -> (N, 2): x-y for the top view, (r, z) for the side view."""
    p = np.asarray(xyz, dtype=float).reshape(-1, 3)
    if kind == "top":
        return p[:, :2]
    return np.stack([np.hypot(p[:, 0], p[:, 1]), p[:, 2]], axis=1)


def arm_points(arm: ArmModel, joints: Sequence[float]) -> FloatArray:
    """The arm's polyline from the base on the table: base, shoulder, elbow, wrist, tool."""
    pts = arm.link_points(np.asarray(joints, dtype=float)[None, :])[0]
    return np.vstack([[0.0, 0.0, arm.table_z_cm], pts])


def side_arm(pts: FloatArray, base_deg: float) -> FloatArray:
    """The arm in its own plane: r signed along the base direction (leaning back shows)."""
    b = np.radians(base_deg)
    r = pts[:, 0] * np.cos(b) + pts[:, 1] * np.sin(b)
    return np.stack([r, pts[:, 2]], axis=1)


def draw(kind: Kind, pic: Picture, frame: Frame, base_deg: float | None) -> Canvas:
    cv = Canvas(frame)
    task = pic.task
    if kind == "side":
        lay = cv.layer(TABLE)
        lo = frame.u_min
        hi = frame.u_min + (2 * frame.cols - 1) * frame.cm_per_dot
        cv.polyline(lay, [[lo, pic.table_z_cm], [hi, pic.table_z_cm]])
    if task is not None:
        obs = cv.layer(OBSTACLE)
        for o in task.obstacles:
            (c,) = project(kind, np.array(o.center_cm))
            cv.circle(obs, c, 0.5 * o.diameter_cm)
        if task.initial_cm is not None:
            cv.polyline(cv.layer(INITIAL), project(kind, curve_points(task.initial_cm)))
    if pic.planned is not None:
        cv.polyline(cv.layer(PLANNED), project(kind, pic.planned))
    if len(pic.executed):
        cv.polyline(cv.layer(EXECUTED), project(kind, pic.executed))
    if pic.links is not None:
        uv = project(kind, pic.links) if kind == "top" or base_deg is None else None
        if uv is None:
            uv = side_arm(pic.links, base_deg or 0.0)
        cv.polyline(cv.layer(ARM), uv)
        if kind == "top":
            cv.label(0.0, 0.0, "◆", ARM)  # the base axis
        cv.label(float(uv[-1, 0]), float(uv[-1, 1]), "●", TOOL)
    if task is not None:
        for p, mark, st in ((task.start_cm, "S", START), (task.goal_cm, "G", GOAL)):
            if p is not None:
                (uv1,) = project(kind, np.array(p))
                cv.label(float(uv1[0]), float(uv1[1]), mark, st)
    return cv


def bounds(
    kind: Kind, pic: Picture, side_links: FloatArray | None
) -> tuple[FloatArray, FloatArray]:
    """The box a view must show: the task, the curves, the arm, the base and the table."""
    pts: list[FloatArray] = [np.zeros((1, 2))]
    task = pic.task
    if task is not None:
        for o in task.obstacles:
            (c,) = project(kind, np.array(o.center_cm))
            r = 0.5 * o.diameter_cm
            pts.append(np.array([c - r, c + r]))
        for p in (task.start_cm, task.goal_cm):
            if p is not None:
                pts.append(project(kind, np.array(p)))
        if task.initial_cm is not None:
            pts.append(project(kind, curve_points(task.initial_cm)))
    if pic.planned is not None:
        pts.append(project(kind, pic.planned))
    if len(pic.executed):
        pts.append(project(kind, pic.executed))
    if pic.links is not None:
        pts.append(
            side_links if kind == "side" and side_links is not None else project(kind, pic.links)
        )
    if kind == "side":
        pts.append(np.array([[0.0, pic.table_z_cm]]))
    allp = np.vstack(pts)
    return allp.min(axis=0) - MARGIN_CM, allp.max(axis=0) + MARGIN_CM


def _keep(old_lo: FloatArray, old_hi: FloatArray, lo: FloatArray, hi: FloatArray) -> bool:
    """Keep the old box while it holds the new one and is not much too large: the view keeps
    its scale while the arm moves about the scene, and zooms in once after homing."""
    holds = bool(np.all(old_lo <= lo) and np.all(old_hi >= hi))
    return holds and float(np.max(old_hi - old_lo)) <= ZOOM_IN * float(np.max(hi - lo))


class SceneView(Widget):
    """One view, drawn in braille; the first line is its title and scale."""

    DEFAULT_CSS = """
    SceneView { height: 1fr; width: 1fr; }
    """

    def __init__(self, kind: Kind, *, id: str | None = None) -> None:
        super().__init__(id=id)
        self.kind: Kind = kind
        self._pic: Picture | None = None
        self._base_deg: float | None = None
        self._lo: FloatArray | None = None  # sticky bounds: the view does not jump about
        self._hi: FloatArray | None = None
        self._strips: list[Strip] = []
        self._key: object = None

    def show(self, pic: Picture, base_deg: float | None, reset_bounds: bool = False) -> None:
        if reset_bounds:
            self._lo = self._hi = None
        self._pic, self._base_deg = pic, base_deg
        self._redraw()

    def on_resize(self) -> None:
        self._redraw()

    def _redraw(self) -> None:
        pic = self._pic
        cols, rows = self.size.width, self.size.height - 1
        if pic is None or cols < 4 or rows < 2:
            self._strips = []
            self.refresh()
            return
        side = (
            side_arm(pic.links, self._base_deg or 0.0)
            if pic.links is not None and self.kind == "side"
            else None
        )
        lo, hi = bounds(self.kind, pic, side)
        if self._lo is not None and self._hi is not None and _keep(self._lo, self._hi, lo, hi):
            lo, hi = self._lo, self._hi
        self._lo, self._hi = lo, hi
        frame = Frame.fit(cols, rows, lo, hi)
        cv = draw(self.kind, pic, frame, self._base_deg)
        name = "top  x–y" if self.kind == "top" else "side r–z"
        title = f" {name}  {frame.cm_per_dot:.2f} cm/dot"
        legend = [
            Segment(title, TITLE),
            Segment("  "),
            Segment("▬", PLANNED),
            Segment(" plan ", TITLE),
            Segment("▬", EXECUTED),
            Segment(" done ", TITLE),
            Segment("▬", INITIAL),
            Segment(" unopt.", TITLE),
        ]
        strips = [Strip(legend).crop_extend(0, cols, None)]
        strips += [Strip(segs).crop_extend(0, cols, None) for segs in cv.lines()]
        self._strips = strips
        self.refresh()

    def render_line(self, y: int) -> Strip:
        if y < len(self._strips):
            return self._strips[y]
        return Strip.blank(self.size.width)

    def text(self) -> str:
        """What the view shows, as plain text (tests read it)."""
        return "\n".join(s.text for s in self._strips)


def executed_array(points: Sequence[Vec3]) -> FloatArray:
    return np.array(points, dtype=float).reshape(-1, 3)
