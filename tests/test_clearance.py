"""Exact clearance against brute force, and the thin obstacle that fixed samples step over."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from planner import bezier, clearance
from planner.scene import load_scene
from tests.profiles import fitted

SCENES = [load_scene(f"scenes/paper_case{i}.toml") for i in (1, 2)]


def _dense_clearance(ctrl: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    pts = bezier.evaluate(ctrl, np.linspace(0, 1, 1_000_001))
    out: np.ndarray = np.array([np.linalg.norm(pts - c, axis=1).min() for c in centers]) - radii
    return out


@pytest.mark.parametrize("scene", SCENES, ids=["case1", "case2"])
def test_paper_initial_curves_match_a_million_samples(scene) -> None:  # type: ignore[no-untyped-def]
    ctrl = scene.initial_curve()
    exact, t = clearance.curve_sphere_clearance(
        ctrl, scene.obstacles.centers_cm, scene.obstacles.radii_cm
    )
    dense = _dense_clearance(ctrl, scene.obstacles.centers_cm, scene.obstacles.radii_cm)
    # a million samples are within ~1e-9 cm of the minimum (the distance is flat there)
    assert np.all(exact <= dense + 1e-9)
    assert np.allclose(exact, dense, atol=1e-6)
    # the reported parameter is where that distance is attained
    at_t = (
        np.linalg.norm(bezier.evaluate(ctrl, t) - scene.obstacles.centers_cm, axis=1)
        - scene.obstacles.radii_cm
    )
    assert np.allclose(at_t, exact, atol=1e-12)


def test_thin_obstacle_between_fixed_samples_is_caught() -> None:
    ctrl = SCENES[1].initial_curve()
    samples = np.linspace(0, 1, 101)  # what a fixed-sample checker would look at
    t_hit = 0.505  # halfway between two of them
    p = bezier.evaluate(ctrl, [t_hit])[0]
    tangent = bezier.evaluate(bezier.derivative(ctrl), [t_hit])[0]
    normal = np.cross(tangent, [0.0, 0.0, 1.0])
    normal /= np.linalg.norm(normal)
    center, radius = p + 0.02 * normal, 0.05  # a 1 mm wire the curve passes through
    sampled = np.linalg.norm(bezier.evaluate(ctrl, samples) - center, axis=1).min() - radius
    exact, t = clearance.curve_sphere_clearance(ctrl, center[None], [radius])
    assert sampled > 0.1  # the samples say: comfortably clear
    assert exact[0] < 0  # it is a collision
    assert exact[0] == pytest.approx(0.02 - radius, abs=1e-4)
    assert t[0] == pytest.approx(t_hit, abs=1e-3)


def test_swarm_batch_equals_one_curve_at_a_time() -> None:
    scene = SCENES[1]
    rng = np.random.default_rng(3)
    swarm = scene.initial_curve() + rng.normal(0, 3, (20, 7, 3))
    swarm[:, 0], swarm[:, -1] = scene.start_cm, scene.goal_cm
    batch, _ = clearance.curve_sphere_clearance(
        swarm, scene.obstacles.centers_cm, scene.obstacles.radii_cm
    )
    one = np.array(
        [
            clearance.curve_sphere_clearance(
                c, scene.obstacles.centers_cm, scene.obstacles.radii_cm
            )[0]
            for c in swarm
        ]
    )
    assert batch.shape == (20, 5)
    assert np.allclose(batch, one, atol=1e-12)


coords = st.floats(-20, 20, allow_nan=False, allow_infinity=False)
curves = st.integers(1, 8).flatmap(lambda n: arrays(np.float64, (n + 1, 3), elements=coords))


# found by hypothesis: a curve passing within 1e-4 cm of the centres, a near-double root
NEAR_TANGENT = (
    np.array([[1.0, 0, 0], [0, 0, 0], [0, -5.0, 0]] + [[0.0, 0, 0]] * 6),
    np.full((3, 3), -6.103515625e-05),
)


@fitted(60)
@given(curves, arrays(np.float64, (3, 3), elements=coords))
@example(*NEAR_TANGENT)
def test_exact_never_above_samples_and_close_to_dense(
    ctrl: np.ndarray, centers: np.ndarray
) -> None:
    d, _ = clearance.curve_center_distances(ctrl, centers)
    pts = bezier.evaluate(ctrl, np.linspace(0, 1, 20_001))
    dense = np.array([np.linalg.norm(pts - c, axis=1).min() for c in centers])
    # every candidate is a point of the curve; a minimum where the curve all but touches a
    # centre is a near-double root of the distance's derivative, which the polynomial root
    # finder places to ~sqrt(eps) of the curve's scale: 4e-7 cm was seen, 1e-6 cm = 10 nm
    assert np.all(d <= dense + 1e-6)
    # 20001 samples: the true minimum is at most speed * half a step below them
    speed = np.linalg.norm(np.diff(pts, axis=0), axis=1).max()
    assert np.all(d >= dense - speed - 1e-7)


def test_degenerate_curves() -> None:
    point = np.array([[1.0, 2.0, 3.0]] * 5)  # a curve that never moves
    d, _ = clearance.curve_center_distances(point, [[1.0, 2.0, 7.0]])
    assert d[0] == pytest.approx(4.0)
    # repeated control points: the distance polynomial's leading term vanishes
    line = np.array([[0.0, 0, 0], [0.0, 0, 0], [10.0, 0, 0], [10.0, 0, 0]])
    d, t = clearance.curve_center_distances(line, [[5.0, 3.0, 0.0]])
    assert d[0] == pytest.approx(3.0, abs=1e-9)
    assert t[0] == pytest.approx(0.5, abs=1e-6)
    assert clearance.curve_center_distances(line, np.zeros((0, 3)))[0].shape == (0,)


@fitted(60)
@given(arrays(np.float64, (2, 3), elements=coords), arrays(np.float64, 3, elements=coords))
def test_segment_distance_against_dense_points(seg: np.ndarray, c: np.ndarray) -> None:
    pts = seg[0] + np.linspace(0, 1, 100_001)[:, None] * (seg[1] - seg[0])
    dense = np.linalg.norm(pts - c, axis=1).min()
    exact = clearance.point_segment_distance(c, seg[0], seg[1])
    assert exact <= dense + 1e-9
    assert exact >= dense - np.linalg.norm(seg[1] - seg[0]) / 1e5 - 1e-9


def test_capsules_against_spheres_and_table() -> None:
    a = np.array([[[0.0, 0.0, 10.0], [10.0, 0.0, 10.0]]])  # (N=1, L=2, 3)
    b = np.array([[[10.0, 0.0, 10.0], [10.0, 0.0, 0.5]]])
    radii = np.array([1.0, 0.5])
    centers, r = np.array([[5.0, 3.0, 10.0]]), np.array([1.5])
    c = clearance.capsule_sphere_clearance(a, b, radii, centers, r)
    assert c.shape == (1, 2, 1)
    assert c[0, 0, 0] == pytest.approx(3.0 - 1.0 - 1.5)
    assert c[0, 1, 0] == pytest.approx(np.hypot(5.0, 3.0) - 0.5 - 1.5)
    table = clearance.capsule_plane_clearance(a, b, radii, 0.0)
    assert table[0].tolist() == pytest.approx([9.0, 0.0])


@fitted(80)
@given(curves, arrays(np.float64, (4, 3), elements=coords))
def test_pruning_bound_never_exceeds_the_true_distance(
    ctrl: np.ndarray, centers: np.ndarray
) -> None:
    exact, _ = clearance.curve_center_distances(ctrl, centers)
    bound = clearance.distance_lower_bound(ctrl[None], centers)[0]
    assert np.all(bound <= exact + 1e-9)


def test_pair_distances_equal_the_full_table() -> None:
    scene = SCENES[1]
    rng = np.random.default_rng(9)
    swarm = scene.initial_curve() + rng.normal(0, 2, (6, 7, 3))
    full, t_full = clearance.curve_center_distances(swarm, scene.obstacles.centers_cm)
    rows, cols = np.array([0, 2, 5, 5]), np.array([4, 0, 1, 3])
    d, t = clearance.pair_distances(swarm[rows], scene.obstacles.centers_cm[cols])
    assert np.allclose(d, full[rows, cols], atol=1e-12)
    assert np.allclose(t, t_full[rows, cols], atol=1e-12)


cubics = arrays(np.float64, (4, 3), elements=coords)


@fitted(80)
@given(cubics, arrays(np.float64, 3, elements=coords), st.floats(0, 1))
def test_local_search_names_a_curve_point_never_below_the_exact_minimum(
    ctrl: np.ndarray, center: np.ndarray, t0: float
) -> None:
    exact, _ = clearance.pair_distances(ctrl[None], center[None])
    d, t = clearance.pair_distances_from(ctrl[None], center[None], [t0], newton_steps=3)
    # a point of the curve: the distance it reports is the distance there
    at_t = np.linalg.norm(bezier.evaluate(ctrl, t)[0] - center)
    assert d[0] == pytest.approx(at_t, abs=1e-9)
    # too high at worst (a missed minimum), never too low: the final checks stay exact
    assert d[0] >= exact[0] - 1e-9


def test_local_search_from_the_last_answer_agrees_with_the_exact_one() -> None:
    """SLSQP's next iterate moves the curve a little: searched from the nearest point of the
    curve before the move, the moved curve's distance is the exact one."""
    scene = SCENES[1]
    rng = np.random.default_rng(4)
    ctrl = rng.normal(0, 4, (200, 4, 3)) + scene.obstacles.centers_cm[0]
    centers = np.repeat(scene.obstacles.centers_cm[:1], 200, axis=0)
    _, t_before = clearance.pair_distances(ctrl, centers)
    moved = ctrl + rng.normal(0, 0.05, ctrl.shape)
    exact, _ = clearance.pair_distances(moved, centers)
    d, _ = clearance.pair_distances_from(moved, centers, t_before, newton_steps=3)
    assert np.allclose(d, exact, atol=1e-9)


def test_no_pairs_give_empty_answers() -> None:
    d, t = clearance.pair_distances(np.zeros((0, 4, 3)), np.zeros((0, 3)))
    assert d.shape == t.shape == (0,)
    d, t = clearance.pair_distances_from(np.zeros((0, 4, 3)), np.zeros((0, 3)), np.zeros(0))
    assert d.shape == t.shape == (0,)


@fitted(40)
@given(st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_composite_clearance_equals_the_full_table(pieces: int, seed: int) -> None:
    """Pruned by the certain bounds, the per-sphere minimum is the full table's, bit for bit."""
    rng = np.random.default_rng(seed)
    ctrl = np.cumsum(rng.normal(0, 3, (pieces, 4, 3)), axis=1)
    centers, radii = rng.normal(0, 6, (7, 3)), rng.uniform(0.5, 3, 7)
    full, _ = clearance.curve_sphere_clearance(ctrl, centers, radii)
    fast = clearance.composite_sphere_clearance(ctrl, centers, radii)
    assert np.array_equal(fast, full.min(axis=0))
