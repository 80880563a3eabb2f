"""The `paper` preset, the paper's method: a particle swarm (planner.pso.PAPER) on the inner
control points of ONE Bézier curve of the paper's degree (its initial curve's), the tool
pitch interpolated linearly from start to goal (planner.swarm)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from planner import pso, spline, swarm
from planner.problem import Curve, Problem

FloatArray = NDArray[np.float64]
DEFAULT_DEGREE = 4  # the paper preset's curve when the scene names neither degree nor curve
# The paper's initial curve has a control point per sphere: beyond this degree (a scene's
# [planner] degree has the same cap) there is no unoptimised curve to report or start from.
MAX_PAPER_DEGREE = 20


def optimise(
    prob: Problem,
    seed: int,
    initial: FloatArray | None,
    degree: int | None,
    swarm_size: int | None,
    iterations: int | None,
) -> Curve:
    """The swarm from `initial` (control points), else from the paper's rule for an initial
    curve of `degree`: start, a sphere's centre per inner point, goal (a line if too few)."""
    if initial is None:
        n = degree or DEFAULT_DEGREE
        initial = np.vstack([prob.start, prob.centers[: max(n - 1, 0)], prob.goal])
        if initial.shape[0] < n + 1:
            initial = np.linspace(prob.start, prob.goal, n + 1)
    settings = pso.PSOSettings(
        swarm=swarm_size or pso.PAPER.swarm, iterations=iterations or pso.PAPER.iterations
    )
    family = spline.family(initial.shape[0] - 1, 1)
    deboor = swarm.search(prob, family, initial, np.random.default_rng(seed), settings)
    return Curve(family.pieces(deboor), prob.linear_pitch())
