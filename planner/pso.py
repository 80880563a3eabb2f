"""Particle swarm optimisation, vectorised over the whole swarm and seeded.

One iteration is a handful of array operations on (swarm, dims) arrays and one call of the
cost function on the whole swarm: there is no Python loop over particles. Same seed, same
result (numpy's PCG64 Generator).

What the paper fixes for its preset: swarm 150, c1 = c2 = 1.5, w = 1, 200 iterations.
What it leaves out, and what is chosen here (`PAPER`):
- velocity bound: with w = 1 and no bound the swarm diverges. Each velocity component is
  clamped to vmax, which starts at 20 % of the search box's width and decays geometrically to
  0.05 % of it over the run (a shrinking bound is what lets w = 1 settle);
- search box: the inner control points stay in the bounding box of start, goal and obstacle
  centres grown by 10 cm on every side (positions are clipped to it, and the velocity
  component that hit the wall is zeroed);
- initialisation: uniform in the box, with particle 0 set to the paper's initial curve;
- topology: global best; constraint handling: a penalty (see planner.swarm).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
Cost = Callable[[FloatArray], FloatArray]


@dataclass(frozen=True)
class PSOSettings:
    swarm: int = 150
    iterations: int = 200
    c1: float = 1.5
    c2: float = 1.5
    w: float = 1.0
    vmax_start: float = 0.2  # fraction of the box width per iteration
    vmax_end: float = 5e-4

    def __post_init__(self) -> None:
        if self.swarm < 2 or self.iterations < 1:
            raise ValueError("PSO needs a swarm of at least 2 and at least 1 iteration")
        if not 0 < self.vmax_end <= self.vmax_start:
            raise ValueError("velocity bounds must satisfy 0 < vmax_end <= vmax_start")


PAPER = PSOSettings()


@dataclass(frozen=True)
class PSOResult:
    x: FloatArray
    cost: float
    history: FloatArray  # best cost after each iteration
    evaluations: int


def minimize(
    cost: Cost,
    lower: FloatArray,
    upper: FloatArray,
    settings: PSOSettings,
    rng: np.random.Generator,
    seeds: FloatArray | None = None,
    stop: Callable[[], bool] | None = None,
) -> PSOResult:
    """Minimise cost over the box [lower, upper]; `seeds` (k, D) replace the first particles.

    `stop`, asked before each iteration, ends the run early with the best so far (a budget)."""
    lo, hi = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    span = hi - lo
    s, d = settings.swarm, lo.size
    x = lo + rng.random((s, d)) * span
    if seeds is not None:
        k = min(len(seeds), s)
        x[:k] = np.clip(seeds[:k], lo, hi)
    v = np.zeros((s, d))
    f = cost(x)
    pbest, pcost = x.copy(), f.copy()
    g = int(np.argmin(pcost))
    gbest, gcost = pbest[g].copy(), float(pcost[g])
    history = np.full(settings.iterations, gcost)
    ratio = settings.vmax_end / settings.vmax_start
    done = 0
    for it in range(settings.iterations):
        if stop is not None and stop():
            break
        done += 1
        frac = it / max(settings.iterations - 1, 1)
        vmax = settings.vmax_start * ratio**frac * span
        r1, r2 = rng.random((s, d)), rng.random((s, d))
        v = settings.w * v + settings.c1 * r1 * (pbest - x) + settings.c2 * r2 * (gbest - x)
        v = np.clip(v, -vmax, vmax)
        x = x + v
        hit = (x < lo) | (x > hi)
        x = np.clip(x, lo, hi)
        v[hit] = 0.0
        f = cost(x)
        better = f < pcost
        pbest[better], pcost[better] = x[better], f[better]
        g = int(np.argmin(pcost))
        if pcost[g] < gcost:
            gbest, gcost = pbest[g].copy(), float(pcost[g])
        history[it] = gcost
    return PSOResult(gbest, gcost, history[:done], s * (done + 1))
