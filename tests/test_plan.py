"""The pipeline on the paper's scenes and on the daemon's kind of request.

Shortest-path references are computed here independently of the planner: when the straight
line from start to goal clears every (margin-grown) sphere it is the shortest path; when it
pierces exactly one, the shortest path is the two tangents plus the great-circle arc in the
plane through start, goal and that centre (valid while that path clears the other spheres).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.unseen import dense_arm_clearance
from drivers.labvolt5250.model import ArmModel, JointPosition
from planner import bezier, clearance, spline
from planner.plan import curve_arm_clearance, plan_motion, plan_path
from planner.presets import default as default_preset
from planner.results import Plan, PlanError
from planner.scene import Obstacles, Scene, load_scene

ARM = ArmModel()
CASE1 = load_scene("scenes/paper_case1.toml")
CASE2 = load_scene("scenes/paper_case2.toml")
NO_OBSTACLES = Obstacles.none()
PAPER_WITH_PSO = {"case1": 63.499, "case2": 49.773}


def _shortest(scene: Scene, margin: float) -> float:
    a, b = scene.start_cm, scene.goal_cm
    radii = scene.obstacles.radii_cm + margin
    d, _ = clearance.curve_sphere_clearance(np.array([a, b]), scene.obstacles.centers_cm, radii)
    pierced = np.flatnonzero(d < 0)
    if pierced.size == 0:
        return float(np.linalg.norm(b - a))
    assert pierced.size == 1, "reference only covers one pierced sphere"
    c, r = scene.obstacles.centers_cm[pierced[0]], radii[pierced[0]]
    da, db = np.linalg.norm(a - c), np.linalg.norm(b - c)
    theta = math.acos(float(np.dot(a - c, b - c)) / (da * db))
    arc = theta - math.acos(r / da) - math.acos(r / db)
    return float(math.sqrt(da * da - r * r) + math.sqrt(db * db - r * r) + r * arc)


def _dense_arm_clearance(scene: Scene, plan: Plan) -> float:
    dense = dense_arm_clearance(ARM, scene, plan)  # brute force, no capsule code
    assert np.isfinite(dense)  # every pose reachable
    return dense


@pytest.fixture(scope="module")
def paper_plans() -> dict[str, object]:
    """The paper preset (150 x 200 evaluations) is run once per case for all its tests."""
    return {"case1": plan_path(CASE1, ARM, "paper"), "case2": plan_path(CASE2, ARM, "paper")}


@pytest.mark.slow
@pytest.mark.parametrize("case", ["case1", "case2"])
def test_paper_preset_reproduces_table3(paper_plans, case: str) -> None:  # type: ignore[no-untyped-def]
    plan = paper_plans[case]
    assert plan.length_cm <= PAPER_WITH_PSO[case]
    assert plan.min_clearance_cm is not None and plan.min_clearance_cm >= 0.0
    assert plan.joint_path_ok
    assert plan.arm_clearance_cm is None  # whole_arm = false in the paper's scenes
    assert plan.control_points_cm.shape[0] == (5 if case == "case1" else 7)  # paper's degrees
    assert plan.spans == 1 and plan.piece_degree == plan.control_points_cm.shape[0] - 1
    assert np.array_equal(plan.pitch_control_deg, plan.pitch_deg)  # the paper's linear pitch


@pytest.mark.parametrize(("case", "scene"), [("case1", CASE1), ("case2", CASE2)])
@pytest.mark.parametrize(("margin", "tolerance"), [(0.0, 1e-4), (1.0, 1e-3)])
def test_default_preset_is_nearly_the_true_shortest_path(
    case: str, scene: Scene, margin: float, tolerance: float
) -> None:
    plan = plan_path(scene, ARM, "default", margin_cm=margin)
    shortest = _shortest(scene, margin)
    assert plan.length_cm >= shortest - 1e-9  # nothing collision-free is shorter
    assert (plan.length_cm - shortest) / shortest <= tolerance
    if margin == 0.0:  # the paper's own setting
        assert plan.length_cm <= PAPER_WITH_PSO[case]
    assert plan.min_clearance_cm is not None and plan.min_clearance_cm >= margin
    assert plan.joint_path_ok
    # reported numbers are the curve's own
    pieces = spline.split(plan.control_points_cm, plan.piece_degree)
    assert plan.length_cm == pytest.approx(sum(bezier.arc_length(p) for p in pieces), abs=1e-9)
    assert plan.paper_time_s == pytest.approx(plan.length_cm / 7.5)
    assert np.allclose(plan.control_points_cm[[0, -1]], [scene.start_cm, scene.goal_cm])


@pytest.mark.slow
@pytest.mark.parametrize("scene", [CASE1, CASE2], ids=["case1", "case2"])
def test_whole_arm_plan_is_collision_free_for_every_link(scene: Scene) -> None:
    tool_only = plan_path(scene, ARM, "default", whole_arm=False)
    plan = plan_path(scene, ARM, "default", whole_arm=True)
    assert plan.arm_clearance_cm is not None and plan.arm_clearance_cm >= 0.0
    dense = _dense_arm_clearance(scene, plan)
    assert dense >= plan.arm_clearance_cm - 1e-9  # the reported value is conservative
    assert dense >= 0.0
    # the tool-point optimum is not safe for the real arm (the gripper sweeps an obstacle)
    tool_only_arm = _dense_arm_clearance(scene, tool_only)
    assert tool_only_arm < 0.0
    judged = curve_arm_clearance(
        scene,
        ARM,
        tool_only.control_points_cm,
        piece_degree=tool_only.piece_degree,
        pitch_control_deg=tool_only.pitch_control_deg,
    )
    assert judged <= tool_only_arm + 1e-9
    assert plan.length_cm > tool_only.length_cm  # what safety costs


def test_unoptimized_curve_is_reported() -> None:
    plan = plan_path(CASE1, ARM, "default")
    assert plan.initial is not None
    assert plan.initial.length_cm == pytest.approx(64.5327, abs=1e-4)
    assert plan.initial.min_clearance_cm == pytest.approx(0.554354, abs=1e-5)


def test_json_has_exactly_the_design_fields() -> None:
    doc = plan_path(CASE2, ARM, "default").to_json()
    assert set(doc) == {"preset", "seed", "unoptimized", "optimized", "plan_time_s"}
    assert set(doc["unoptimized"]) == {
        "control_points_cm",
        "piece_degree",
        "spans",
        "length_cm",
        "paper_time_s",
        "min_clearance_cm",
    }
    assert set(doc["optimized"]) == {
        "control_points_cm",
        "piece_degree",
        "spans",
        "pitch_control_deg",
        "length_cm",
        "paper_time_s",
        "duration_s",
        "min_clearance_cm",
        "arm_clearance_cm",
        "joint_path_ok",
    }
    assert doc["optimized"]["arm_clearance_cm"] is None
    assert doc["preset"] == "default" and doc["seed"] == 0


def test_small_swarm_is_reproducible_and_seed_dependent() -> None:
    from dataclasses import replace

    small = replace(CASE2, planner=CASE2.planner.model_copy(update={"swarm": 20, "iterations": 15}))
    a = plan_path(small, ARM, "paper", seed=5)
    b = plan_path(small, ARM, "paper", seed=5)
    c = plan_path(small, ARM, "paper", seed=6)
    assert np.array_equal(a.control_points_cm, b.control_points_cm)
    assert not np.array_equal(a.control_points_cm, c.control_points_cm)


def test_trajectory_follows_the_curve_within_limits() -> None:
    plan = plan_path(CASE2, ARM, "default")
    traj = plan.trajectory
    assert traj.duration_s == plan.duration_s >= plan.paper_time_s
    assert np.allclose(traj.tcp_at(0), CASE2.start_cm) and np.allclose(
        traj.tcp_at(traj.duration_s), CASE2.goal_cm
    )
    for t in np.linspace(0, traj.duration_s, 37):
        q = traj.joints_at(t)
        assert ARM.limit_excess_deg(q[None])[0] == 0.0
        assert np.allclose(ARM.fk_array(q[None])[0], traj.tcp_at(t), atol=2e-3)


def test_plan_motion_from_home_keeps_the_whole_arm_clear() -> None:
    home = ARM.home()
    plan = plan_motion(home, (CASE2.goal_cm, None), CASE2.obstacles, ARM, margin_cm=1.0)
    traj = plan.trajectory
    assert np.allclose(traj.joints_at(0), home.as_array(), atol=1e-9)  # no jump at the start
    assert np.allclose(traj.tcp_at(traj.duration_s), CASE2.goal_cm, atol=1e-9)
    assert plan.arm_clearance_cm is not None and plan.arm_clearance_cm >= 1.0
    assert plan.min_clearance_cm is not None and plan.min_clearance_cm >= 1.0
    slow = plan_motion(home, (CASE2.goal_cm, None), CASE2.obstacles, ARM, speed_scale=0.5)
    assert slow.duration_s > 1.9 * plan.duration_s


def test_a_held_object_is_kept_clear_with_the_gripper() -> None:
    """An object in the gripper grows the gripper's capsule: the tool point then keeps the
    object's radius from every sphere, and a goal that would put it into the table is named."""
    home, held = ARM.home(), 8.0  # far beyond the gripper's own 2 cm: the bare path would not do
    plan = plan_motion(
        home, (CASE2.goal_cm, None), CASE2.obstacles, ARM, margin_cm=1.0, held_radius_cm=held
    )
    assert plan.min_clearance_cm is not None and plan.min_clearance_cm >= held + 1.0 - 1e-6
    assert plan.arm_clearance_cm is not None and plan.arm_clearance_cm >= 1.0  # grown capsule
    bare = plan_motion(home, (CASE2.goal_cm, None), CASE2.obstacles, ARM, margin_cm=1.0)
    assert bare.min_clearance_cm is not None and bare.min_clearance_cm < held + 1.0
    low_goal = (
        np.array([35.0, 0.0, 4.0]),
        None,
    )  # 4 cm above the table: room for 2 + 1, not 3.5 + 1
    assert plan_motion(home, low_goal, NO_OBSTACLES, ARM, margin_cm=1.0).length_cm > 0
    with pytest.raises(PlanError, match=r"the gripper's radius 8 cm") as err:
        plan_motion(home, low_goal, NO_OBSTACLES, ARM, margin_cm=1.0, held_radius_cm=held)
    assert err.value.code == "collision"


def test_a_straight_motion_follows_its_segment_or_is_refused() -> None:
    """A task's approach: the tool point along the straight segment, with the same checks."""
    above = ARM.ik(np.array([30.0, 0.0, 40.0]), -90.0)[0]
    down = (np.array([30.0, 0.0, 34.0]), -90.0)
    plan = plan_motion(above, down, NO_OBSTACLES, ARM, straight=True)
    traj = plan.trajectory
    tcp = np.array([traj.tcp_at(t) for t in np.linspace(0, traj.duration_s, 50)])
    assert np.allclose(tcp[:, :2], [30.0, 0.0], atol=1e-6) and np.all(np.diff(tcp[:, 2]) <= 1e-9)
    assert abs(plan.length_cm - 6.0) < 1e-6 and plan.pitch_deg == (-90.0, -90.0)
    in_the_way = Obstacles.of_diameters([[30.0, 0.0, 37.0]], [2.0])
    with pytest.raises(PlanError) as err:  # a search would go round it: a straight one cannot
        plan_motion(above, down, in_the_way, ARM, straight=True)
    assert err.value.code in ("no_path", "collision")


def test_the_unoptimised_curve_is_judged_like_any_plan() -> None:
    """The paper's initial curve (start, the spheres' centres, goal): run as it is where it
    is safe, refused where the whole arm would pass through a sphere (the paper's cases)."""
    start = ARM.ik(CASE1.start_cm, -90.0)[0]
    with pytest.raises(PlanError, match=r"the unoptimised curve .*arm clearance -1\.") as err:
        plan_motion(
            start, (CASE1.goal_cm, None), CASE1.obstacles, ARM, margin_cm=0.0, optimise=False
        )
    assert err.value.code == "no_path"
    a, b = CASE1.start_cm, CASE1.goal_cm
    side = np.cross(b - a, [0.0, 0.0, 1.0])
    c = (a + b) / 2 + 8.0 * side / np.linalg.norm(side)  # 8 cm off the line, beside it
    aside = Obstacles.of_diameters([c], [2.0])  # the curve bends half way to it: 3 cm clear
    plan = plan_motion(start, (b, None), aside, ARM, margin_cm=0.0, optimise=False)
    assert plan.piece_degree == 2 and np.allclose(plan.control_points_cm[1], c)
    assert plan.arm_clearance_cm is not None and plan.arm_clearance_cm > 0


def test_plan_motion_to_joint_goal_ends_at_that_pose() -> None:
    goal = JointPosition(base=20.0, shoulder=40.0, elbow=-40.0, wrist_pitch=-90.0)
    plan = plan_motion(ARM.home(), goal, NO_OBSTACLES, ARM)
    assert np.allclose(plan.trajectory.joints_at(plan.duration_s), goal.as_array(), atol=1e-6)


@pytest.mark.parametrize(
    "goal",
    [
        JointPosition(0.0, -20.0, 105.0, 60.0),  # the elbow exactly at its upper limit
        JointPosition(0.0, 90.0, 0.0, 85.0),  # the wrist exactly at its upper limit
        JointPosition(155.0, 90.0, 0.0, -45.0),  # the base exactly at its limit
    ],
)
def test_a_joint_goal_exactly_at_a_limit_is_planned_to_that_pose(goal: JointPosition) -> None:
    """IK of a pose at its limit comes back 1e-14 deg beyond it; that rounding must not make
    the limit itself unplannable (the planner refused an elbow at 125 deg and took 124.9)."""
    plan = plan_motion(ARM.home(), goal, NO_OBSTACLES, ARM)
    end = plan.trajectory.joints_at(plan.duration_s)
    assert np.allclose(end, goal.as_array(), atol=1e-6)
    assert ARM.limit_excess_deg(plan.trajectory.joints).max() == 0.0


def test_a_joint_goal_with_the_elbow_bent_the_other_way_is_reached_in_joint_space() -> None:
    """The tool-point planner keeps the start's elbow branch: a goal bent the other way was
    planned to its tool point and pitch on the start's branch (home to elbow 80 deg ended at
    shoulder 65.26, elbow 5.26), an ok for a pose nobody asked for. It is reached by a
    straight joint motion, within the limits and clear of the table, and back again."""
    bent_up = JointPosition(0.0, 20.0, 80.0, 20.0)
    there = plan_motion(ARM.home(), bent_up, NO_OBSTACLES, ARM)
    assert np.allclose(there.trajectory.joints_at(there.duration_s), bent_up.as_array())
    assert there.arm_clearance_cm is not None and there.arm_clearance_cm >= 1.0
    assert there.piece_degree == 1 and np.allclose(there.control_points_cm[-1], ARM.fk(bent_up))
    assert ARM.limit_excess_deg(there.trajectory.joints).max() == 0.0
    back = plan_motion(bent_up, ARM.home(), NO_OBSTACLES, ARM)
    assert np.allclose(back.trajectory.joints_at(back.duration_s), ARM.home().as_array())
    # a sphere in the way of that straight motion: refused, nothing planned
    low = Obstacles(np.array([[30.0, 0.0, 60.0]]), np.array([10.0]))
    with pytest.raises(PlanError) as info:
        plan_motion(ARM.home(), bent_up, low, ARM)
    assert info.value.code == "no_path" and "straight joint motion" in info.value.message


def test_unreachable_goal_is_named() -> None:
    with pytest.raises(PlanError) as info:
        plan_motion(ARM.home(), ([200.0, 0.0, 20.0], None), NO_OBSTACLES, ARM)
    assert info.value.code == "unreachable"
    assert "goal" in info.value.message and "reach" in info.value.message


def test_goal_needing_a_broken_joint_limit_is_named() -> None:
    # reachable pointing down only with the wrist bent past its relative limit
    with pytest.raises(PlanError) as info:
        plan_motion(ARM.home(), (CASE1.goal_cm, -90.0), NO_OBSTACLES, ARM)
    assert info.value.code == "joint_limit"
    assert "wrist_pitch" in info.value.message


def test_goal_inside_an_obstacle_is_a_collision() -> None:
    sphere = Obstacles(CASE2.goal_cm + np.array([0.0, 0.0, 0.5]), np.array([2.0]))
    with pytest.raises(PlanError) as info:
        plan_motion(ARM.home(), (CASE2.goal_cm, None), sphere, ARM)
    assert info.value.code == "collision"
    assert "obstacle 1" in info.value.message


def test_start_pose_outside_the_limits_is_refused() -> None:
    bad = JointPosition(base=0.0, shoulder=130.0, elbow=0.0, wrist_pitch=0.0)
    with pytest.raises(PlanError) as info:
        plan_motion(bad, (CASE2.goal_cm, None), NO_OBSTACLES, ARM)
    assert info.value.code == "joint_limit" and "shoulder" in info.value.message


def test_unknown_preset_is_refused() -> None:
    with pytest.raises(PlanError, match="unknown preset"):
        plan_path(CASE1, ARM, "fastest")  # type: ignore[arg-type]


@pytest.mark.slow
def test_default_falls_back_to_a_swarm_when_no_candidate_can_be_executed(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from planner import tool_path

    calls: list[int] = []

    def stuck(task, polish=True):  # type: ignore[no-untyped-def]
        # pretend SLSQP got stuck on the straight line through the spheres
        calls.append(1)
        solver = tool_path.Solver(task, spline.family(3, 4))
        return [solver.judge(solver.family.line(task.start, task.goal))]

    monkeypatch.setattr(tool_path, "candidates", stuck)
    # the swarm's wall-clock budget would cut it at an iteration that depends on the
    # machine's load; given time for all its iterations, what is left is the seeding
    monkeypatch.setattr(default_preset, "FALLBACK_BUDGET_S", 600.0)
    plan = plan_path(CASE2, ARM, "default", seed=3)
    assert calls == [1]
    assert plan.min_clearance_cm is not None and plan.min_clearance_cm >= 0.0
    assert plan.length_cm <= PAPER_WITH_PSO["case2"]  # the swarm + polish finds a way round
    # the last resort is seeded by the planner, not the caller: same plan whatever the seed
    again = plan_path(CASE2, ARM, "default", seed=11)
    assert np.array_equal(plan.control_points_cm, again.control_points_cm)


def test_joint_limit_refusal_names_the_limit() -> None:
    from dataclasses import replace

    from planner import problem

    prob = problem.build(
        ARM,
        CASE1.start_cm,
        CASE1.goal_cm,
        CASE1.obstacles,
        0.0,
        0.0,
        None,
        None,
        elbow_up=True,
        whole_arm=False,
    )
    line = problem.Curve(np.linspace(CASE1.start_cm, CASE1.goal_cm, 5)[None], prob.linear_pitch())
    ev = problem.evaluate(prob, line)
    assert problem.defect(prob, ev) is None
    joints = ev.joints.copy()
    joints[200, 0] = 170.0  # one sample with the base past its 155 deg limit
    err = problem.defect(prob, replace(ev, joints=joints, max_excess=11.0))
    assert err is not None and err.code == "joint_limit"
    assert "base would be 170.00" in err.message and "155" in err.message


def test_awkward_start_gets_an_answer_quickly() -> None:
    # This request once sent SLSQP's control points 10^7 cm away (now boxed in) and the
    # length integration of that curve then never finished.
    start = JointPosition(-131.18462323, 91.44085481, -8.81827321, -13.17342869)
    goal = (np.array([27.66952666, 13.39359247, 13.7143001]), None)
    try:
        plan = plan_motion(start, goal, CASE2.obstacles, ARM)
    except PlanError as err:
        assert err.code in {"unreachable", "joint_limit", "collision", "no_path"}
    else:
        assert plan.arm_clearance_cm is not None and plan.arm_clearance_cm >= 1.0
        assert np.abs(plan.control_points_cm).max() < 200.0


def test_time_budget_ends_planning_with_no_path() -> None:
    import time

    t0 = time.perf_counter()
    with pytest.raises(PlanError) as info:
        plan_path(CASE2, ARM, "default", whole_arm=True, time_budget_s=1e-3)
    elapsed = time.perf_counter() - t0
    assert info.value.code == "no_path"
    assert "planning budget of 0.001 s" in info.value.message
    assert elapsed < 0.5  # one optimiser iteration past the budget, not a whole plan
    with pytest.raises(PlanError) as info:
        plan_motion(ARM.home(), (CASE2.goal_cm, None), CASE2.obstacles, ARM, time_budget_s=1e-3)
    assert info.value.code == "no_path" and "planning budget of 0.001 s" in info.value.message


def test_ample_time_budget_changes_nothing() -> None:
    free = plan_path(CASE1, ARM, "default", whole_arm=True)
    timed = plan_path(CASE1, ARM, "default", whole_arm=True, time_budget_s=60.0)
    assert np.array_equal(free.control_points_cm, timed.control_points_cm)


@pytest.mark.parametrize("budget", [0.0, -1.0, math.nan, math.inf])
def test_bad_time_budget_is_named(budget: float) -> None:
    with pytest.raises(PlanError, match="time_budget_s"):
        plan_motion(ARM.home(), (CASE2.goal_cm, None), NO_OBSTACLES, ARM, time_budget_s=budget)


@pytest.mark.parametrize("elbow_up", [True, False])
def test_whole_arm_gradients_match_central_differences(elbow_up: bool) -> None:
    from planner import arm_path

    rng = np.random.default_rng(3)
    pts = np.array([30.0, 10.0, 20.0]) + rng.normal(0.0, 8.0, (60, 3))
    pitch = rng.uniform(-120.0, -30.0, 60)
    keep = arm_path.arm_samples(ARM, pts, pitch, elbow_up).reach > 0.5  # away from singular
    pts, pitch = pts[keep], pitch[keep]
    assert pts.shape[0] > 30
    radii = np.array([ARM.radii.upper_arm_cm, ARM.radii.forearm_cm, ARM.radii.gripper_cm])

    def values(p: np.ndarray, w: np.ndarray) -> list[np.ndarray]:
        s = arm_path.arm_samples(ARM, p, w, elbow_up)
        clr, _ = arm_path.capsule_clearances(
            s, radii, CASE2.obstacles.centers_cm, CASE2.obstacles.radii_cm, 0.0
        )
        return [s.points, s.q, s.reach, clr, arm_path.limit_slacks(ARM, s)[0]]

    s = arm_path.arm_samples(ARM, pts, pitch, elbow_up)
    _, dclr = arm_path.capsule_clearances(
        s, radii, CASE2.obstacles.centers_cm, CASE2.obstacles.radii_cm, 0.0
    )
    grads = [s.dpoints, s.dq, s.dreach, dclr, arm_path.limit_slacks(ARM, s)[1]]
    h = 1e-6
    for j in range(4):  # the tool point's coordinates, then the pitch
        step, turn = np.zeros(3), 0.0
        if j < 3:
            step[j] = h
        else:
            turn = h
        plus, minus = values(pts + step, pitch + turn), values(pts - step, pitch - turn)
        names = ("points", "q", "reach", "clr", "limit")
        for name, g, a, b in zip(names, grads, plus, minus, strict=True):
            assert np.allclose((a - b) / (2 * h), g[..., j], atol=1e-5), (name, j)
    # the values themselves are the planner's own whole-arm check's
    prob_q, _ = ARM.ik_array(pts, pitch, elbow_up)
    assert np.allclose(s.q, prob_q) and np.allclose(s.points, ARM.link_points(prob_q))


def test_length_hessian_matches_differences_of_the_gradient() -> None:
    for rule, size in ((bezier.LengthRule(4), 5), (spline.family(3, 4).length_rule, 7)):
        ctrl = np.random.default_rng(5).normal(0.0, 10.0, (size, 3))
        hess = rule.hessian(ctrl)
        h = 1e-6
        inner = 3 * (size - 2)
        for i in range(inner):
            step = np.zeros(inner)
            step[i] = h
            plus, minus = ctrl.copy(), ctrl.copy()
            plus[1:-1] += step.reshape(-1, 3)
            minus[1:-1] -= step.reshape(-1, 3)
            diff = (rule.gradient(plus)[1][1:-1] - rule.gradient(minus)[1][1:-1]).ravel() / (2 * h)
            assert np.allclose(diff, hess[:, i], atol=1e-5)
        assert np.allclose(hess, hess.T)


_PROBE = """
import sys
import planner.plan as pp
from threadpoolctl import threadpool_info
assert "scipy" not in sys.modules  # the planner imports scipy at its first plan, not before
seen = []

@pp._one_blas_thread
def probe():
    import scipy.optimize  # as a plan's first SLSQP step loads it
    seen.extend(lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas")

probe()
print(sorted(set(seen)))
"""


@pytest.mark.process
def test_every_blas_a_plan_uses_runs_one_thread_scipys_too() -> None:
    """scipy loads at the first plan, with a BLAS of its own: a plan is limited to one BLAS
    thread in all of them (a threaded one on two busy cores made plans twice as slow, and
    sums in another order: not bit for bit the same plan)."""
    import subprocess
    import sys

    from tests.conftest import REPO

    out = subprocess.run(
        [sys.executable, "-c", _PROBE], capture_output=True, text=True, cwd=REPO, check=True
    )
    assert out.stdout.strip() == "[1]", out.stdout + out.stderr
