"""Bézier basics against independent references (closed forms, quadrature, finite differences)."""

from __future__ import annotations

import math
from itertools import pairwise

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.integrate import quad

from planner import bezier
from planner.scene import load_scene
from tests.profiles import fitted

CASE1 = load_scene("scenes/paper_case1.toml").initial_curve()
CASE2 = load_scene("scenes/paper_case2.toml").initial_curve()

coords = st.floats(-50, 50, allow_nan=False, allow_infinity=False)


def ctrl_points(n_min: int = 1, n_max: int = 8) -> st.SearchStrategy[np.ndarray]:
    return st.integers(n_min, n_max).flatmap(
        lambda n: arrays(np.float64, (n + 1, 3), elements=coords)
    )


@fitted(100)
@given(st.integers(0, 12), arrays(np.float64, 7, elements=st.floats(0, 1)))
def test_bernstein_is_a_partition_of_unity(n: int, t: np.ndarray) -> None:
    b = bezier.bernstein(n, t)
    assert np.all(b >= 0)
    assert np.allclose(b.sum(axis=1), 1.0)


@fitted(100)
@given(arrays(np.float64, (4, 3), elements=coords), arrays(np.float64, 9, elements=st.floats(0, 1)))
def test_cubic_matrix_form_equals_bernstein_form(p: np.ndarray, t: np.ndarray) -> None:
    assert np.allclose(bezier.evaluate_cubic_matrix(p, t), bezier.evaluate(p, t), atol=1e-9)


def test_matrix_form_refuses_other_degrees() -> None:
    with pytest.raises(ValueError, match="4 control points"):
        bezier.evaluate_cubic_matrix(CASE1, [0.5])


@fitted(100)
@given(ctrl_points())
def test_curve_interpolates_first_and_last_control_point(p: np.ndarray) -> None:
    ends = bezier.evaluate(p, [0.0, 1.0])
    assert np.allclose(ends, p[[0, -1]], atol=1e-9)


@fitted(100)
@given(ctrl_points(), st.floats(0.05, 0.95))
def test_derivative_matches_central_differences(p: np.ndarray, t: float) -> None:
    h = 1e-6
    fd = (bezier.evaluate(p, [t + h]) - bezier.evaluate(p, [t - h])) / (2 * h)
    assert np.allclose(bezier.evaluate(bezier.derivative(p), [t]), fd, atol=1e-4)


@fitted(100)
@given(ctrl_points(), st.floats(0.01, 0.99))
def test_de_casteljau_halves_reproduce_the_curve(p: np.ndarray, s: float) -> None:
    left, right = bezier.split(p, s)
    u = np.linspace(0, 1, 11)
    assert np.allclose(bezier.evaluate(left, u), bezier.evaluate(p, s * u), atol=1e-8)
    assert np.allclose(bezier.evaluate(right, u), bezier.evaluate(p, s + (1 - s) * u), atol=1e-8)


@fitted(100)
@given(ctrl_points())
def test_power_basis_equals_bernstein_basis(p: np.ndarray) -> None:
    a = bezier.to_power(p)
    t = np.linspace(0, 1, 7)
    powers = t[:, None] ** np.arange(a.shape[0])
    assert np.allclose(powers @ a, bezier.evaluate(p, t), atol=1e-6)


def _quadratic_length(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> float:
    """Closed-form arc length of a quadratic Bézier: the integral of sqrt(a t^2 + b t + c)."""
    av, bv = p0 - 2 * p1 + p2, p1 - p0
    a, b, c = 4 * av @ av, 8 * av @ bv, 4 * bv @ bv

    def antiderivative(t: float) -> float:
        q = math.sqrt(a * t * t + b * t + c)
        value: float = (2 * a * t + b) * q / (4 * a) + (4 * a * c - b * b) / (
            8 * a**1.5
        ) * math.log(2 * a * t + b + 2 * math.sqrt(a) * q)
        return value

    return antiderivative(1.0) - antiderivative(0.0)


def test_arc_length_against_the_quadratic_closed_form() -> None:
    p = np.array([[0.0, 0.0, 0.0], [10.0, 20.0, 5.0], [30.0, -4.0, 12.0]])
    assert bezier.arc_length(p) == pytest.approx(_quadratic_length(*p), abs=1e-9)


def test_straight_line_length_is_the_distance() -> None:
    p = np.linspace([1.0, 2.0, 3.0], [11.0, -7.0, 8.0], 6)
    assert bezier.arc_length(p) == pytest.approx(float(np.linalg.norm(p[-1] - p[0])), abs=1e-10)


@pytest.mark.slow
@fitted(25)
@given(ctrl_points(2, 8))
def test_arc_length_against_high_precision_quadrature(p: np.ndarray) -> None:
    # QUADPACK on 100 slices, so that no narrow wiggle of |P'| escapes its sampling
    d = bezier.derivative(p)
    edges = np.linspace(0, 1, 101)
    ref = sum(
        quad(
            lambda t: float(np.linalg.norm(bezier.evaluate(d, [t])[0])), a, b,
            epsabs=1e-13, epsrel=1e-13, limit=200,
        )[0]
        for a, b in pairwise(edges)
    )  # fmt: skip
    assert bezier.arc_length(p) == pytest.approx(ref, abs=1e-6)


def test_coordinates_of_different_degrees() -> None:
    # x = 12 t^2 and z constant: their derivative products have fewer terms than y's
    p = np.array([[0.0, 0, 2], [0, 5, 2], [2, -3, 2], [6, 4, 2], [12, 0, 2]])
    d = bezier.derivative(p)
    ref, _ = quad(lambda t: float(np.linalg.norm(bezier.evaluate(d, [t])[0])), 0, 1, epsabs=1e-13)
    assert bezier.arc_length(p) == pytest.approx(ref, abs=1e-8)


def test_cusps_are_integrated_exactly() -> None:
    # a curve along y that stops and turns back twice: its length is the total variation of y
    p = np.array([[0, 14, 0], [0, 0, 0], [0, 14, 0], [0, 15.59375, 0], [0, 0, 0.0]])
    y = bezier.to_power(p)[:, 1]
    stops = np.roots(np.polyder(y[::-1]))
    stops = np.sort(stops[(abs(stops.imag) < 1e-12) & (stops.real > 0) & (stops.real < 1)].real)
    ys = bezier.evaluate(p, np.concatenate([[0], stops, [1]]))[:, 1]
    assert bezier.arc_length(p) == pytest.approx(np.abs(np.diff(ys)).sum(), abs=1e-9)


def test_fixed_rule_of_the_optimisers_matches_the_adaptive_length() -> None:
    for p in (CASE1, CASE2):
        rule = bezier.LengthRule(p.shape[0] - 1)
        assert rule.lengths(p) == pytest.approx(bezier.arc_length(p), abs=1e-9)
        swarm = np.stack([p, p[::-1], 2 * p])
        expected = [bezier.arc_length(q) for q in swarm]
        assert np.allclose(rule.lengths(swarm), expected, atol=1e-9)


def test_curve_that_stops_and_turns_back_is_integrated_accurately() -> None:
    # P' vanishes at t = 1/2 (a cusp): |P'| is not smooth there, the bisection isolates it.
    p = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    assert bezier.arc_length(p) == pytest.approx(10.0, abs=1e-5)


def test_length_rule_gradient_matches_finite_differences() -> None:
    rule = bezier.LengthRule(6)
    length, grad = rule.gradient(CASE2)
    h = 1e-6
    for i, d in [(1, 0), (3, 2), (5, 1)]:
        bumped = CASE2.copy()
        bumped[i, d] += h
        assert (rule.lengths(bumped) - length) / h == pytest.approx(grad[i, d], abs=1e-5)


def test_table3_without_pso_true_lengths_and_why_the_paper_prints_less() -> None:
    """The paper's Table 3 "without PSO" gives 64.511 cm (case 1) and 53.109 cm (case 2).

    The true arc lengths of its initial curves (the obstacle centres as inner control points)
    are 64.5327 and 53.2589 cm. The paper's numbers are what a polyline through a handful of
    points of the curve measures: chords are shorter than arcs, so a coarse polyline always
    falls short. With N equal steps in t, case 1's 64.5115 lies between N = 14 (64.5099) and
    N = 15 (64.5128), and case 2's 53.109 between N = 11 (53.0892) and N = 12 (53.1157): the
    paper sampled its curves at roughly a dozen to fifteen points (no single N reproduces both
    to the last digit, so the exact sampling it used is not recoverable). Its 8.601 s is
    64.5115 / 7.5 cm/s, the same rule as `paper_time_s`.
    """
    assert bezier.arc_length(CASE1) == pytest.approx(64.5327, abs=1e-4)
    assert bezier.arc_length(CASE2) == pytest.approx(53.2589, abs=1e-4)
    assert bezier.polyline_length(CASE1, 14) < 64.5115 < bezier.polyline_length(CASE1, 15)
    assert bezier.polyline_length(CASE2, 11) < 53.109 < bezier.polyline_length(CASE2, 12)
    # every polyline undershoots, and converges to the true length from below
    lengths = [bezier.polyline_length(CASE1, n) for n in (10, 100, 10_000)]
    assert lengths[0] < lengths[1] < lengths[2] < bezier.arc_length(CASE1)
    assert bezier.arc_length(CASE1) - lengths[2] < 1e-6


def test_bad_control_points_are_refused() -> None:
    with pytest.raises(ValueError, match="control points"):
        bezier.evaluate(np.zeros((0, 3)), [0.5])


def test_huge_and_non_finite_curves() -> None:
    # kilometre-sized control points (a diverged optimiser) must still terminate quickly
    p = np.array([[0.0, 0, 0], [2e7, -1.7e7, 1.9e7], [-4.9e7, 2.3e7, 2.4e6], [30.0, 10, 0]])
    d = bezier.derivative(p)
    ref = sum(
        quad(lambda t: float(np.linalg.norm(bezier.evaluate(d, [t])[0])), a, b, epsrel=1e-12)[0]
        for a, b in pairwise(np.linspace(0, 1, 21))
    )
    assert bezier.arc_length(p) == pytest.approx(ref, rel=1e-9)
    with pytest.raises(ValueError, match="finite"):
        bezier.arc_length(np.array([[0.0, 0, 0], [np.nan, 0, 0], [1.0, 1, 1]]))
