"""The benchmark's yardstick must itself be right: check it where the answer is known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.lower_bound import polyline_clearance, shortest_path


def _around_one_sphere(d: float, r: float) -> float:
    """Start and goal at (-d,0,0), (d,0,0), a sphere of radius r at the origin: two tangents
    and the great-circle arc between their touch points."""
    return 2.0 * math.sqrt(d * d - r * r) + r * (math.pi - 2.0 * math.acos(r / d))


@pytest.mark.slow
def test_one_sphere_matches_the_closed_form() -> None:
    d, r = 5.0, 2.0
    sp = shortest_path([-d, 0, 0], [d, 0, 0], [[0, 0, 0]], [r], segments=40, n_sides=4)
    expected = _around_one_sphere(d, r)
    assert sp.exact_cm is not None
    assert sp.length_cm == pytest.approx(expected, abs=1e-7)
    assert sp.touched == (0,)
    # the polylines are feasible paths, so never shorter; the finer one is closer
    coarse, fine = sp.polyline_cm[40], sp.polyline_cm[80]
    assert expected - 1e-9 <= fine < coarse
    assert polyline_clearance(sp.vertices_cm, np.zeros((1, 3)), np.array([r])) >= -1e-9
    assert sp.accuracy_cm < 1e-2
    assert sp.straight_cm == pytest.approx(2 * d)


@pytest.mark.slow
def test_margin_inflates_the_sphere() -> None:
    sp = shortest_path(
        [-5, 0, 0], [5, 0, 0], [[0, 0.5, 0]], [1.5], margin_cm=0.5, segments=40, n_sides=4
    )
    # the line passes 0.5 cm from the centre: the inflated sphere (r = 2) blocks it
    assert sp.length_cm > 10.0
    assert polyline_clearance(sp.vertices_cm, np.array([[0, 0.5, 0]]), np.array([2.0])) >= -1e-9


def test_clear_straight_line_is_the_answer() -> None:
    sp = shortest_path([0, 0, 0], [10, 0, 0], [[5, 3, 0]], [2.0], segments=40)
    assert sp.length_cm == sp.straight_cm == pytest.approx(10.0)
    assert sp.touched == ()


def test_start_inside_a_sphere_is_refused() -> None:
    with pytest.raises(ValueError, match="start lies inside sphere 0"):
        shortest_path([0, 0, 0], [10, 0, 0], [[0.5, 0, 0]], [1.0])
