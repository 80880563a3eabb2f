"""The default preset beyond the paper's two scenes: composite curves, the pitch as a
decision variable, the other side of crowded spheres, determinism, large scenes."""

from __future__ import annotations

import time

import numpy as np
import pytest

from bench.unseen import dense_arm_clearance, scenes
from drivers.labvolt5250.model import ArmModel
from planner import clearance, spline, tool_path
from planner.plan import plan_motion, plan_path
from planner.presets import default as default_preset
from planner.results import PlanError
from planner.scene import Obstacles, PlannerSettings, Scene, load_scene

ARM = ArmModel()
UNSEEN = scenes()
CASE2 = load_scene("scenes/paper_case2.toml")


def _tool(scene: Scene) -> Scene:
    return Scene(
        scene.start_cm,
        scene.goal_cm,
        scene.obstacles,
        planner=PlannerSettings(margin_cm=0.0, whole_arm=False),
    )


def test_the_pitch_dips_where_the_linear_pitch_breaks_a_limit() -> None:
    # no obstacle: the shortest path is the straight line, but pointing down all the way the
    # elbow would fold past its relative limit half-way
    a, b = np.array([25.24, -17.95, 13.83]), np.array([26.8, 32.36, 18.77])
    t = np.linspace(0.0, 1.0, 101)
    q, ok = ARM.ik_array(a + t[:, None] * (b - a), np.full(t.size, -90.0))
    assert ok.all() and ARM.limit_excess_deg(q).max() > 5.0
    plan = plan_path(_tool(Scene(a, b)), ARM, "default")
    assert plan.pitch_deg == (-90.0, -90.0)
    assert plan.length_cm == pytest.approx(float(np.linalg.norm(b - a)), rel=1e-9)
    assert ARM.limit_excess_deg(plan.trajectory.joints).max() == 0.0
    pitch = plan.pitch_control_deg
    assert pitch[0] == pitch[-1] == -90.0 and np.abs(pitch[1:-1] + 90.0).max() > 1.0
    assert np.allclose(plan.trajectory.joints[:, 3], plan.pitch_at(np.linspace(0, 1, 401)))


def test_a_crowded_scene_is_planned_on_its_shorter_side(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    scene = _tool(UNSEEN[7])  # from the straight line the spheres push the path the long way
    plan = plan_path(scene, ARM, "default")
    monkeypatch.setattr(tool_path, "flip", lambda *args: None)
    one_side = plan_path(scene, ARM, "default")
    assert plan.length_cm < one_side.length_cm * (1.0 - 2e-3)
    assert plan.min_clearance_cm is not None and plan.min_clearance_cm >= 0.0


@pytest.mark.parametrize("whole_arm", [False, True])
def test_the_same_scene_gives_the_same_plan_whatever_the_seed(whole_arm: bool) -> None:
    scene = UNSEEN[3]
    plans = [plan_path(scene, ARM, "default", whole_arm=whole_arm, seed=s) for s in (0, 1, 99)]
    for p in plans[1:]:
        assert np.array_equal(p.control_points_cm, plans[0].control_points_cm)
        assert np.array_equal(p.pitch_control_deg, plans[0].pitch_control_deg)


def test_the_json_of_a_composite_plan_rebuilds_its_curve_and_pitch() -> None:
    plan = plan_path(_tool(UNSEEN[1]), ARM, "default")
    doc = plan.to_json()["optimized"]
    points = np.array(doc["control_points_cm"])
    degree, spans = doc["piece_degree"], doc["spans"]
    assert spans > 1 and points.shape == (spans * degree + 1, 3)
    assert np.allclose(points[0], UNSEEN[1].start_cm) and np.allclose(points[-1], UNSEEN[1].goal_cm)
    s = np.linspace(0.0, 1.0, 401)  # the trajectory's own samples
    tcp = spline.evaluate(spline.split(points, degree), s)
    assert np.allclose(tcp, plan.trajectory.tcp, atol=1e-9)
    pitch = np.array(doc["pitch_control_deg"])
    n = pitch.size - 1
    from planner.bezier import bernstein

    assert np.allclose(bernstein(n, s) @ pitch, plan.trajectory.joints[:, 3], atol=1e-9)


def test_spheres_out_of_reach_change_nothing() -> None:
    rng = np.random.default_rng(0)
    far = rng.normal(size=(10_000, 3))
    far = 200.0 * far / np.linalg.norm(far, axis=1, keepdims=True) + np.array([0, 0, 38.4])
    obstacles = CASE2.obstacles + Obstacles(far, np.full(len(far), 3.0))
    goal = (CASE2.goal_cm, None)
    plan = plan_motion(ARM.home(), goal, obstacles, ARM, time_budget_s=10.0)
    alone = plan_motion(ARM.home(), goal, CASE2.obstacles, ARM)
    assert np.array_equal(plan.control_points_cm, alone.control_points_cm)
    # the reported tool clearance is still the exact minimum over every sphere
    exact = clearance.curve_sphere_clearance(
        plan.pieces_cm, obstacles.centers_cm, obstacles.radii_cm
    )[0].min()
    assert plan.min_clearance_cm == pytest.approx(float(exact), abs=1e-12)


def test_the_budget_holds_among_thousands_of_spheres_within_reach() -> None:
    rng = np.random.default_rng(1)
    centers = rng.uniform([-40, -40, 5], [40, 40, 60], (3000, 3))
    keep = np.linalg.norm(centers[:, None] - np.array([CASE2.start_cm, CASE2.goal_cm]), axis=2)
    kept = centers[(keep > 4.0).all(axis=1)]
    obstacles = Obstacles(kept, np.full(len(kept), 0.4))
    t0 = time.perf_counter()
    try:
        plan_path(Scene(CASE2.start_cm, CASE2.goal_cm, obstacles), ARM, time_budget_s=0.3)
    except PlanError as err:
        assert err.code == "no_path" and "planning budget of 0.3 s" in err.message
    assert time.perf_counter() - t0 < 1.3  # the budget, plus one optimiser step at most


def _task(scene: Scene) -> tool_path.ToolPathProblem:
    """The scene's tool-point task in a box 100 cm each way, with no deadline."""
    box = (np.full(3, -100.0), np.full(3, 100.0))
    o = scene.obstacles
    return tool_path.ToolPathProblem(
        scene.start_cm, scene.goal_cm, o.centers_cm, o.radii_cm, box, lambda: None
    )


def test_skipped_sphere_pairs_are_never_nearer_than_they_say() -> None:
    scene = UNSEEN[30]
    task = _task(scene)
    solver = tool_path.Solver(task, spline.family(3, 8))
    rng = np.random.default_rng(2)
    deboor = solver.family.line(scene.start_cm, scene.goal_cm) + rng.normal(0, 2, (11, 3))
    deboor[[0, -1]] = scene.start_cm, scene.goal_cm
    values, jac = solver.sphere_terms(deboor[1:-1].ravel())
    d, _ = clearance.curve_center_distances(
        solver.family.pieces(deboor), scene.obstacles.centers_cm
    )
    exact = (d - scene.obstacles.radii_cm[None] - tool_path.SAFETY_CM).ravel()
    assert np.all(values <= exact + 1e-9)
    near = np.abs(jac).sum(axis=1) > 0
    assert near.any() and np.allclose(values[near], exact[near], atol=1e-9)


def test_candidates_are_judged_from_every_root_not_from_the_local_search() -> None:
    """SLSQP's iterations search each pair's nearest point from the last iterate's; the
    slack a candidate reports (which decides free or not) is the all-roots one."""
    scene = UNSEEN[30]
    task = _task(scene)
    found = tool_path.candidates(task)
    assert found
    for path in found:
        d, _ = clearance.curve_center_distances(path.pieces, scene.obstacles.centers_cm)
        assert path.slack_cm == float((d.min(axis=0) - scene.obstacles.radii_cm).min())
    # the restoring step's terms are the exact ones too, whatever was searched before
    solver = tool_path.Solver(task, found[0].family)
    x = found[0].deboor[1:-1].ravel()
    warm, _ = solver.sphere_terms(x + 0.3)
    warm, _ = solver.sphere_terms(x)
    exact, _ = solver.exact_terms(x)
    d, _ = clearance.curve_center_distances(found[0].pieces, scene.obstacles.centers_cm)
    near = exact < tool_path.BAND_CM
    assert np.allclose(
        exact[near], (d - scene.obstacles.radii_cm - tool_path.SAFETY_CM).ravel()[near]
    )
    assert np.all(warm >= exact - 1e-9)
    # the spheres it touches, from the pairs that can touch, are those of the full table
    hit, _, _ = solver.touches(found[0].deboor)
    k = np.argmin(d, axis=0)
    slack = d[k, np.arange(d.shape[1])] - scene.obstacles.radii_cm
    assert hit.size and hit.tolist() == np.flatnonzero(slack < tool_path.TOUCH_CM).tolist()


def test_the_flip_bound_is_below_every_path_through_the_far_side() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        a, b, c = rng.normal(0, 10, 3), rng.normal(0, 10, 3), rng.normal(0, 3, 3)
        task = tool_path.ToolPathProblem(a, b, c[None], np.array([2.0]), (a, b), lambda: None)
        solver = tool_path.Solver(task, spline.family(3, 4))
        tangent = rng.normal(size=3)
        tangent /= np.linalg.norm(tangent)
        normal = np.cross(tangent, rng.normal(size=3))
        normal /= np.linalg.norm(normal)
        bound = solver.flip_bound(0, tangent, normal)
        e = np.cross(tangent, normal)
        for lam, beyond in rng.uniform([-20, 0], [20, 10], (200, 2)):
            q = c - (2.0 + beyond) * normal + lam * e  # a crossing on the far side
            assert np.linalg.norm(q - a) + np.linalg.norm(b - q) >= bound - 1e-9


@pytest.mark.slow
def test_where_every_tool_path_needs_a_link_on_another_side_the_joint_space_start_wins(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # scene 38: all three tool-path candidates put the arm through a sphere; from them the
    # sampled stage diverges (out of reach) or ends 20 % longer than the arm's short way
    scene = UNSEEN[38]
    plan = plan_path(scene, ARM, "default", whole_arm=True)
    assert plan.arm_clearance_cm is not None and plan.arm_clearance_cm >= 0.0
    assert dense_arm_clearance(ARM, scene, plan) >= 0.0  # brute force, no capsule code
    assert ARM.limit_excess_deg(plan.trajectory.joints).max() == 0.0
    monkeypatch.setattr(default_preset, "_joint_start", lambda *args: None)
    without = plan_path(scene, ARM, "default", whole_arm=True)
    assert plan.length_cm < without.length_cm * 0.9
