"""The swarm: vectorised (one cost call per iteration), seeded, bounded, and it optimises."""

from __future__ import annotations

import numpy as np
import pytest

from planner import pso


def _sphere(x: np.ndarray) -> np.ndarray:
    out: np.ndarray = np.sum((x - 1.5) ** 2, axis=1)
    return out


def test_finds_the_minimum_of_a_bowl() -> None:
    lo, hi = -np.full(6, 10.0), np.full(6, 10.0)
    r = pso.minimize(
        _sphere, lo, hi, pso.PSOSettings(swarm=40, iterations=150), np.random.default_rng(0)
    )
    assert np.allclose(r.x, 1.5, atol=1e-2)
    assert r.cost < 1e-3
    assert np.all(np.diff(r.history) <= 0)  # the global best never gets worse


def test_whole_swarm_per_call_and_same_seed_same_result() -> None:
    calls: list[np.ndarray] = []

    def cost(x: np.ndarray) -> np.ndarray:
        calls.append(x.copy())
        return _sphere(x)

    s = pso.PSOSettings(swarm=25, iterations=30)
    lo, hi = -np.ones(4) * 5, np.ones(4) * 5
    a = pso.minimize(cost, lo, hi, s, np.random.default_rng(42))
    assert len(calls) == 31 and all(c.shape == (25, 4) for c in calls)
    b = pso.minimize(_sphere, lo, hi, s, np.random.default_rng(42))
    c = pso.minimize(_sphere, lo, hi, s, np.random.default_rng(43))
    assert np.array_equal(a.x, b.x) and a.cost == b.cost
    assert not np.array_equal(a.x, c.x)
    assert a.evaluations == 25 * 31


def test_stays_in_the_box_and_obeys_the_velocity_bound() -> None:
    calls: list[np.ndarray] = []

    def cost(x: np.ndarray) -> np.ndarray:
        calls.append(x.copy())
        out: np.ndarray = -np.sum(x, axis=1)  # pulls everything into the upper corner
        return out

    s = pso.PSOSettings(swarm=30, iterations=40, vmax_start=0.1, vmax_end=0.01)
    lo, hi = np.zeros(3), np.array([1.0, 2.0, 4.0])
    pso.minimize(cost, lo, hi, s, np.random.default_rng(1))
    xs = np.array(calls)
    assert np.all(xs >= lo) and np.all(xs <= hi)
    ratio = s.vmax_end / s.vmax_start
    for k in range(1, len(xs)):
        vmax = s.vmax_start * ratio ** ((k - 1) / (s.iterations - 1)) * (hi - lo)
        assert np.all(np.abs(xs[k] - xs[k - 1]) <= vmax + 1e-12)


def test_seed_particles_are_used() -> None:
    seeds = np.full((1, 3), 1.5)
    r = pso.minimize(
        _sphere,
        -np.ones(3) * 9,
        np.ones(3) * 9,
        pso.PSOSettings(swarm=5, iterations=1),
        np.random.default_rng(0),
        seeds=seeds,
    )
    assert r.cost == pytest.approx(0.0)


def test_paper_preset_is_the_papers_parameters() -> None:
    p = pso.PAPER
    assert (p.swarm, p.iterations, p.c1, p.c2, p.w) == (150, 200, 1.5, 1.5, 1.0)


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError):
        pso.PSOSettings(swarm=1)
    with pytest.raises(ValueError):
        pso.PSOSettings(vmax_start=0.1, vmax_end=0.2)
