"""SLSQP as the planner calls it: in Hessian-scaled variables, inside a box.

SLSQP's quasi-Newton model starts at the identity. In variables z with x = x0 + S z and
S^T H S ~ I (H the objective's Hessian at x0, eigenvalues floored) it starts near the true
curvature instead of learning it over dozens of iterations. For the energy of a spline
(a quadratic) the scaling is exact and SLSQP needs few steps whatever the number of spans.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
Objective = Callable[[FloatArray], tuple[float, FloatArray]]
Terms = Callable[[FloatArray], tuple[FloatArray, FloatArray]]  # x -> (values >= 0, Jacobian)

# Eigenvalues of the scaling Hessian are floored at this fraction of the largest (sliding
# control points along the curve is nearly free, which would make the scale unbounded).
CURVATURE_FLOOR = 0.05


def minimize(
    objective: Objective,
    x0: FloatArray,
    terms: Sequence[Terms],
    maxiter: int,
    box: tuple[FloatArray, FloatArray],
    hessian: FloatArray,
    ftol: float = 1e-9,
) -> FloatArray:
    """Minimise objective(x) subject to every term's values >= 0 and lo <= x <= hi.

    `terms` map x to (values, Jacobian); the box becomes linear constraints on z (an
    infeasible subproblem could otherwise send control points kilometres away)."""
    evals, evecs = np.linalg.eigh(hessian)
    evals = np.maximum(evals, CURVATURE_FLOOR * max(float(evals.max()), 1e-12))
    scale = evecs / np.sqrt(evals)[None, :]
    lo, hi = box
    ref = np.clip(x0, lo, hi)

    def at(z: FloatArray) -> FloatArray:
        out: FloatArray = ref + scale @ z
        return out

    def obj(z: FloatArray) -> tuple[float, FloatArray]:
        value, grad = objective(at(z))
        return value, grad @ scale

    box_jac = np.vstack([scale, -scale])
    constraints: list[dict[str, Any]] = [
        {
            "type": "ineq",
            "fun": lambda z: np.concatenate([at(z) - lo, hi - at(z)]),
            "jac": lambda z: box_jac,
        }
    ]
    for f in terms:
        constraints.append(
            {
                "type": "ineq",
                "fun": lambda z, f=f: f(at(z))[0],
                "jac": lambda z, f=f: f(at(z))[1] @ scale,
            }
        )
    # here, not at the top: the daemon's own process imports this module but never plans,
    # and scipy.optimize is the heaviest of its imports (its planner worker loads it)
    from scipy.optimize import minimize as sp_minimize

    res = sp_minimize(
        obj,
        np.zeros(ref.size),
        jac=True,
        method="SLSQP",
        constraints=constraints,
        options={"maxiter": maxiter, "ftol": ftol},
    )
    return at(res.x)


def softmin_weights(values: FloatArray, beta: float) -> tuple[FloatArray, FloatArray]:
    """Smooth lower bound of the column minima (min - log(N)/beta <= softmin <= min) and its
    derivative w.r.t. every entry (the softmax weights; each column sums to 1)."""
    m = values.min(axis=0)
    e = np.exp(-beta * (values - m))
    total = e.sum(axis=0)
    out: FloatArray = m - np.log(total) / beta
    weights: FloatArray = e / total
    return out, weights
