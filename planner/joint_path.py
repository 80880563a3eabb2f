"""A collision-free joint-space path for the whole arm: RRT-Connect, then shortcuts.

Why: the whole arm's sampled stage (planner.presets.default, step 2) starts from tool paths,
which clear the spheres with the tool alone. Where every such path needs a link on another
side of a sphere, SLSQP starts far from feasible; its linearised capsule and reach constraints
then send it off (seen: iterates 10^9 cm out of reach), or into a long local optimum. From
a start that is already free for every link it only has to shorten. A sampling search in
the joint space finds such a start whatever the spheres' layout, in tens of milliseconds,
and says nothing about length: shortcuts straighten it, the sampled stage does the rest.

The state is the limited coordinates [base, shoulder, elbow - shoulder, wrist_pitch -
elbow] (degrees), so the limits are a box; whether a state is free (links, branch, limits'
buffer) is the caller's judgement. Deterministic for a given generator: the planner passes
a fixed seed, so the same scene gives the same start.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
Free = Callable[[FloatArray], NDArray[np.bool_]]  # states (N, 4) -> which are free (N,)


@dataclass(frozen=True)
class SearchSettings:
    step_deg: float = 15.0  # an extension moves the state at most this far (Euclidean)
    check_deg: float = 2.0  # a motion is checked at states at most this far apart per joint
    iterations: int = 3000  # samples drawn before the search gives up
    shortcuts: int = 60  # random shortcut attempts on the found path


class _Tree:
    """States and parents in growing arrays (nearest-neighbour queries are one numpy pass)."""

    def __init__(self, root: FloatArray) -> None:
        self.states = np.empty((64, root.size))
        self.parents = np.empty(64, dtype=np.int64)
        self.states[0], self.parents[0] = root, -1
        self.size = 1

    def nearest(self, q: FloatArray) -> int:
        d = self.states[: self.size] - q
        return int(np.argmin(np.einsum("ij,ij->i", d, d)))

    def add(self, q: FloatArray, parent: int) -> int:
        if self.size == self.states.shape[0]:
            self.states = np.vstack([self.states, np.empty_like(self.states)])
            self.parents = np.concatenate([self.parents, np.empty_like(self.parents)])
        self.states[self.size], self.parents[self.size] = q, parent
        self.size += 1
        return self.size - 1

    def branch(self, node: int) -> FloatArray:
        """The states from the root to `node`."""
        out = []
        while node >= 0:
            out.append(self.states[node])
            node = int(self.parents[node])
        return np.array(out[::-1])


def motion_free(free: Free, a: FloatArray, b: FloatArray, check_deg: float) -> bool:
    """The straight motion a -> b is free at states no more than check_deg apart per joint
    (b included, a assumed free)."""
    return bool(free(densify(np.array([a, b]), check_deg)[1:]).all())


def densify(path: FloatArray, step_deg: float) -> FloatArray:
    """The polyline's states at most step_deg apart per joint, its vertices included."""
    out = [path[:1]]
    for a, b in itertools.pairwise(path):
        steps = max(1, int(np.ceil(float(np.abs(b - a).max()) / step_deg)))
        out.append(a + np.arange(1, steps + 1)[:, None] / steps * (b - a))
    return np.vstack(out)


def _extend(
    tree: _Tree, target: FloatArray, free: Free, settings: SearchSettings
) -> tuple[int | None, bool]:
    """One step of the tree toward target: the new node (None if blocked), and whether it
    is the target itself."""
    near = tree.nearest(target)
    q0 = tree.states[near]
    gap = target - q0
    dist = float(np.linalg.norm(gap))
    reached = dist <= settings.step_deg
    q = target if reached else q0 + gap * (settings.step_deg / dist)
    if not motion_free(free, q0, q, settings.check_deg):
        return None, False
    return tree.add(q, near), reached


def connect(
    start: FloatArray,
    goal: FloatArray,
    low: FloatArray,
    high: FloatArray,
    free: Free,
    rng: np.random.Generator,
    settings: SearchSettings,
    check_time: Callable[[], None],
) -> FloatArray | None:
    """A free polyline (P, 4) from start to goal (both free), shortcut; None if the search
    found none within settings.iterations samples in the box [low, high]."""
    if motion_free(free, start, goal, settings.check_deg):
        return np.array([start, goal])
    trees = (_Tree(start), _Tree(goal))
    path: FloatArray | None = None
    for i in range(settings.iterations):
        check_time()
        grow, other = trees[i % 2], trees[1 - i % 2]
        node, _ = _extend(grow, rng.uniform(low, high), free, settings)
        if node is None:
            continue
        # the other tree goes straight for the new state as far as it can (Connect)
        target = grow.states[node]
        while True:
            joined, reached = _extend(other, target, free, settings)
            if joined is None or reached:
                break
        if joined is not None and reached:
            a, b = grow.branch(node), other.branch(joined)[::-1][1:]
            path = np.vstack([a, b]) if i % 2 == 0 else np.vstack([b[::-1], a[::-1]])
            break
    if path is None:
        return None
    return shortcut(path, free, rng, settings, check_time)


def shortcut(
    path: FloatArray,
    free: Free,
    rng: np.random.Generator,
    settings: SearchSettings,
    check_time: Callable[[], None],
) -> FloatArray:
    """Random shortcuts: two points of the polyline joined straight where that is free."""
    for _ in range(settings.shortcuts):
        check_time()
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        if path.shape[0] < 3 or cum[-1] <= 0:
            break
        u, v = np.sort(rng.uniform(0.0, cum[-1], 2))
        i, j = int(np.searchsorted(cum, u, "right")) - 1, int(np.searchsorted(cum, v, "right")) - 1
        if i == j:
            continue
        pu = path[i] + (u - cum[i]) / max(seg[i], 1e-12) * (path[i + 1] - path[i])
        pv = path[j] + (v - cum[j]) / max(seg[j], 1e-12) * (path[j + 1] - path[j])
        if motion_free(free, pu, pv, settings.check_deg):
            path = np.vstack([path[: i + 1], pu, pv, path[j + 1 :]])
    return path
