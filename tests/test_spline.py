"""Composite Bézier curves against independent references (scipy's B-spline, bezier.py)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.interpolate import BSpline

from planner import bezier, spline


@pytest.mark.parametrize(("degree", "spans"), [(3, 1), (3, 4), (3, 7), (4, 3), (5, 2)])
def test_pieces_are_the_b_spline_and_join_with_its_continuity(degree: int, spans: int) -> None:
    family = spline.family(degree, spans)
    deboor = np.random.default_rng(degree * 10 + spans).normal(0.0, 10.0, (family.size, 3))
    pieces = family.pieces(deboor)
    assert pieces.shape == (spans, degree + 1, 3)
    s = np.linspace(0.0, 1.0, 97)
    reference = BSpline(family.knots, deboor, degree)(s)
    assert np.allclose(spline.evaluate(pieces, s), reference, atol=1e-9)
    assert np.allclose(family.basis(s) @ deboor, reference, atol=1e-9)
    # C^(d-1) at every joint: derivatives of each order agree from both sides
    for left, right in itertools.pairwise(pieces):
        a, b = left, right
        for _ in range(degree):
            assert np.allclose(a[-1], b[0], atol=1e-9)
            a, b = bezier.derivative(a), bezier.derivative(b)
    assert np.allclose(pieces[0, 0], deboor[0]) and np.allclose(pieces[-1, -1], deboor[-1])


def test_one_span_is_one_bezier_curve_to_the_last_bit() -> None:
    family = spline.family(4, 1)
    ctrl = np.random.default_rng(1).normal(0.0, 5.0, (5, 3))
    assert np.array_equal(family.pieces(ctrl)[0], ctrl)
    t = np.linspace(0.0, 1.0, 33)
    assert np.array_equal(family.basis(t), bezier.bernstein(4, t))
    rule, single = family.length_rule, bezier.LengthRule(4)
    assert np.array_equal(rule.dbasis, single.dbasis) and np.array_equal(rule.t, single.t)


def test_join_and_split_are_inverse_and_share_joint_points_once() -> None:
    family = spline.family(3, 5)
    pieces = family.pieces(np.random.default_rng(2).normal(0.0, 3.0, (family.size, 3)))
    points = spline.join(pieces)
    assert points.shape == (5 * 3 + 1, 3)
    assert np.array_equal(spline.split(points, 3), pieces)
    with pytest.raises(ValueError, match="whole number"):
        spline.split(points[:-1], 3)


def test_refining_the_spans_keeps_the_curve_and_the_line_runs_at_constant_speed() -> None:
    coarse, fine = spline.family(3, 4), spline.family(3, 8)
    deboor = np.random.default_rng(3).normal(0.0, 10.0, (coarse.size, 3))
    s = np.linspace(0.0, 1.0, 81)
    refined = fine.fit(coarse.basis(s) @ deboor, s)
    check = np.linspace(0.0, 1.0, 1001)
    assert np.allclose(fine.basis(check) @ refined, coarse.basis(check) @ deboor, atol=1e-9)
    a, b = np.array([1.0, 2.0, 3.0]), np.array([-4.0, 8.0, 0.5])
    speed = np.linalg.norm(fine.derivative_basis(check) @ fine.line(a, b), axis=1)
    assert np.allclose(speed, np.linalg.norm(b - a))


def test_arc_length_equals_the_pieces_adaptive_lengths_even_with_a_cusp() -> None:
    family = spline.family(3, 6)
    pieces = family.pieces(np.random.default_rng(4).normal(0.0, 8.0, (family.size, 3)))
    cusp = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 0.0]]])
    for p in (pieces, cusp, np.concatenate([pieces, cusp + pieces[-1, -1]])):
        expected = sum(bezier.arc_length(q) for q in p)
        assert spline.arc_length(p) == pytest.approx(expected, abs=1e-8)
    with pytest.raises(ValueError, match="finite"):
        spline.arc_length(np.full((1, 4, 3), np.nan))


def test_arc_length_of_a_piece_slowing_down_inside_is_the_adaptive_one() -> None:
    """A hodograph whose middle control point points back (a piece that slows down, as the
    length polish leaves some) fails the one-plane test on the whole piece, not on its halves:
    it is integrated by the panels, and agrees with the adaptive rule."""
    piece = np.array([[0.0, 0.0, 0.0], [0.2, 1.14, 0.25], [0.2, 1.13, 0.25], [0.12, 2.05, 0.40]])
    hodograph = bezier.derivative(piece)
    mean = hodograph.mean(axis=0)
    assert (hodograph @ mean).min() < 0  # the whole piece's polygon cannot certify it
    assert spline.arc_length(piece[None]) == pytest.approx(bezier.arc_length(piece), abs=1e-12)
