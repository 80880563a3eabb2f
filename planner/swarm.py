"""The particle swarm over a spline's inner de Boor points, for the paper preset and as the
default preset's last resort: cost = true length + a penalty for clearance below the
margin, unreachable samples and joint-limit excess along the curve (and, with the whole
arm, link clearance at the samples), the pitch linear from start to goal."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from planner import clearance, pso, spline
from planner.problem import ARM_BUFFER_CM, OPT_SAMPLES, Problem, pitch_at

FloatArray = NDArray[np.float64]
PENALTY = 1e3  # cost per cm (or degree) of constraint violation in the swarm's cost


def _swarm_cost(prob: Problem, family: spline.Spline) -> pso.Cost:
    rule = family.length_rule
    t = np.linspace(0.0, 1.0, OPT_SAMPLES)
    basis = family.basis(t)
    pitch = pitch_at(prob.linear_pitch(), t)
    lr_tool = prob.gripper_cm if prob.whole_arm else 0.0
    buffer_deg = prob.limit_buffer()
    ends = np.array([prob.start, prob.goal])

    def cost(x: FloatArray) -> FloatArray:
        prob.check_time()
        deboor = _with_ends(ends, x, family.size)
        total = rule.lengths(deboor)
        if prob.centers.shape[0]:
            # Exact clearance only where a certain lower bound cannot rule a violation out:
            # the penalty is the same, at about a quarter of the root finding.
            pieces = (family.to_pieces @ deboor).reshape(-1, family.degree + 1, 3)
            need = prob.radii + prob.margin + lr_tool
            rows, cols = np.nonzero(clearance.distance_lower_bound(pieces, prob.centers) < need)
            if rows.size:
                d, _ = clearance.pair_distances(pieces[rows], prob.centers[cols])
                short = np.zeros(deboor.shape[0])
                np.add.at(short, rows // family.spans, np.maximum(need[cols] - d, 0.0))
                total = total + PENALTY * short
        reach, slack, arm_clr = prob.sampled(basis @ deboor, pitch)
        total = total + PENALTY * np.maximum(-reach, 0.0).sum(axis=1)
        total = total + PENALTY * 0.1 * np.maximum(buffer_deg - slack, 0.0).sum(axis=1)
        if prob.whole_arm:
            total = total + PENALTY * np.maximum(prob.margin + ARM_BUFFER_CM - arm_clr, 0.0).sum(
                axis=1
            )
        out: FloatArray = total
        return out

    return cost


def _with_ends(ends: FloatArray, x: FloatArray, size: int) -> FloatArray:
    """De Boor points (S, size, 3) of particles x (S, 3 (size - 2)) between fixed ends."""
    xs = np.asarray(x, dtype=float).reshape(-1, size - 2, 3)
    out = np.empty((xs.shape[0], size, 3))
    out[:, 0], out[:, -1], out[:, 1:-1] = ends[0], ends[1], xs
    return out


def search(
    prob: Problem,
    family: spline.Spline,
    initial: FloatArray,
    rng: np.random.Generator,
    settings: pso.PSOSettings,
    stop: Callable[[], bool] | None = None,
) -> FloatArray:
    """De Boor points of the swarm's best, seeded with `initial` (de Boor points)."""
    pts = np.vstack([prob.start, prob.goal, prob.centers, initial])
    lo = np.tile(pts.min(axis=0) - 10.0, family.size - 2)
    hi = np.tile(pts.max(axis=0) + 10.0, family.size - 2)
    seeds = initial[1:-1].reshape(1, -1)
    result = pso.minimize(_swarm_cost(prob, family), lo, hi, settings, rng, seeds, stop)
    out: FloatArray = _with_ends(np.array([prob.start, prob.goal]), result.x, family.size)[0]
    return out
