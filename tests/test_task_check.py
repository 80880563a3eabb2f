"""A task judged against the arm and the scene before anything moves, and its legs."""

from __future__ import annotations

import re

import pytest

from daemon.config import load_config
from daemon.task_check import (
    CheckedTask,
    TaskProblem,
    TaskProblems,
    check_task,
    task_obstacles,
)
from daemon.task_file import load_task, parse_task
from daemon.task_legs import Gripper, Home, Leg, Move, Wait, task_legs
from daemon.wire.schema import GripperRequest, Target
from daemon.wire.task import Task
from drivers.labvolt5250.model import ArmModel, JointPosition
from planner.scene import Obstacles
from tests.conftest import REPO

CFG = load_config()
ARM: ArmModel = CFG.arm
MARGIN_CM = CFG.planner.margin_cm
CASE1 = task_obstacles(load_task(REPO / "scenes" / "pick_place_case1.toml"))


def check(
    text: str, obstacles: Obstacles = CASE1, taught: dict[str, JointPosition] | None = None
) -> CheckedTask | TaskProblems:
    task = parse_task('name = "t"\n' + text, REPO / "scenes", tuple(taught or {}))
    return check_task(task, ARM, obstacles, MARGIN_CM, taught or {})


def problems(text: str, obstacles: Obstacles = CASE1) -> list[TaskProblem]:
    result = check(text, obstacles)
    assert isinstance(result, TaskProblems), result
    return list(result.problems)


def only(text: str, obstacles: Obstacles = CASE1) -> str:
    (problem,) = problems(text, obstacles)
    return str(problem)


def test_the_example_validates_clean_against_the_default_config() -> None:
    task = load_task(REPO / "scenes" / "pick_place_case1.toml")
    result = check_task(task, ARM, task_obstacles(task), MARGIN_CM, {})
    assert isinstance(result, CheckedTask), result
    pick = result.moves[(2,)]
    assert pick.target == Target(xyz_cm=(22.26, -32.88, 25.56), pitch_deg=-90.0)
    assert pick.approach is not None and pick.approach.xyz_cm is not None
    assert pick.approach.xyz_cm == pytest.approx((22.26, -32.88, 31.56))  # 6 cm above


def test_unreachable_says_why() -> None:
    msg = only("[points.far]\nxyz_cm = [150, 0, 30]\npitch_deg = 0\n[[steps]]\nmove = 'far'\n")
    assert msg.startswith(
        "step 1 (line 5), point 'far': the target (150, 0, 30) cm is out of reach"
    )
    assert "cm beyond the" in msg
    (p,) = problems("[[steps]]\nmove = { xyz_cm = [150, 0, 30] }\n")
    assert (p.code, p.step, p.line, p.point) == ("unreachable", (1,), 2, None)
    assert "at every tool pitch" in p.message


def test_beyond_a_joint_limit_names_the_joint() -> None:
    joints = "{ base = 0, shoulder = 130, elbow = 0, wrist_pitch = 0 }"
    text = f"[[steps]]\nmove = {{ joints_deg = {joints} }}"
    msg = only(text)
    assert msg.startswith("step 1 (line 2): the target pose: shoulder would be 130.00 deg")
    # case 1's goal with the tool straight down: the wrist cannot bend so far
    (p,) = problems("[[steps]]\nmove = { xyz_cm = [54.521, 20.685, 15.028], pitch_deg = -90 }")
    assert p.code == "joint_limit" and "wrist_pitch relative to elbow" in p.message


def test_the_arm_in_collision_at_the_target() -> None:
    # 1.6 cm above sphere 1 of case 1, pointing down: the gripper's capsule is in it
    msg = only(
        "[points.on]\nxyz_cm = [38.17, -23.75, 32.0]\npitch_deg = -90\n[[steps]]\nmove = 'on'"
    )
    assert msg.startswith(
        "step 1 (line 5), point 'on': the gripper at the target is inside obstacle 1 "
        "(centre (38.17, -23.75, 27.15) cm, diameter 6.5 cm)"
    )


def test_within_the_margin_of_the_table() -> None:
    (p,) = problems("[[steps]]\nmove = { xyz_cm = [40, 0, 2.5], pitch_deg = -90 }\n")
    assert p.code == "collision"
    assert str(p) == (
        "step 1 (line 2): the gripper at the target is 0.50 cm above the table (z = 0 cm), less "
        "than the margin 1 cm"
    )


def test_the_approach_point_is_judged_too() -> None:
    # clear at the target; 8 cm back up the tool axis the forearm comes to the sphere
    sphere = Obstacles.of_diameters([[44.0, 0.0, 34.0]], [3.0])
    text = "[[steps]]\nmove = { xyz_cm = [40, 0, 10], pitch_deg = -90 }\n"
    assert isinstance(check(text, sphere), CheckedTask)
    (p,) = problems(text + "approach_cm = 8\n", sphere)
    assert (p.code, p.line) == ("collision", 2)
    assert p.message == (
        "the forearm on the straight approach from (40.00, 0.00, 18.00) cm is 0.18 cm from "
        "obstacle 1 (centre (44.00, 0.00, 34.00) cm, diameter 3 cm), less than the margin 1 cm"
    )
    (p,) = problems(text + "approach_cm = 80\n", sphere)
    assert p.code == "unreachable"
    assert p.message.startswith(
        "the approach point (40.00, 0.00, 90.00) cm (80 cm back along the tool axis) is out of "
        "reach with the tool pitched at -90 deg"
    )


def test_a_gripper_opening_beyond_its_limit() -> None:
    msg = only("[[steps]]\ngripper = 120\n")
    assert msg.startswith("step 1 (line 2): gripper_mm would be 120.00 mm, outside its limits")


def test_every_problem_is_returned_in_order() -> None:
    text = (
        "[[steps]]\nmove = { xyz_cm = [150, 0, 30] }\n"
        "[[steps]]\nrepeat = 2\n[[steps.steps]]\ngripper = 200\n"
        "[[steps.steps]]\nmove = { xyz_cm = [40, 0, 1] }\n"
        "[[steps]]\nmove = { xyz_cm = [30, 0, 40], pitch_deg = -90 }\n"
    )
    got = [(p.step, p.line, p.code) for p in problems(text)]
    assert got == [((1,), 2, "unreachable"), ((2, 1), 6, "joint_limit"), ((2, 2), 8, "collision")]


def test_a_task_sent_as_json_is_judged_by_step_number_alone() -> None:
    task = Task.model_validate_json('{"name": "j", "steps": [{"home": true}, {"move": "nowhere"}]}')
    result = check_task(task, ARM, CASE1, MARGIN_CM, {"bin": ARM.home()})
    assert isinstance(result, TaskProblems)
    (p,) = result.problems
    assert (p.code, p.line, p.point) == ("invalid_request", None, "nowhere")
    assert str(p).startswith("step 2, point 'nowhere': no point 'nowhere' (known: bin)")


def test_a_taught_point_resolves_to_its_joints() -> None:
    pose = JointPosition(base=10.0, shoulder=80.0, elbow=-10.0, wrist_pitch=-60.0, wrist_roll=5.0)
    result = check("[[steps]]\nmove = 'bin'\napproach_cm = 3\n", taught={"bin": pose})
    assert isinstance(result, CheckedTask)
    move = result.moves[(1,)]
    assert move.target.joints_deg is not None
    assert move.target.joints_deg.model_dump() == pose.as_dict()
    # the approach keeps the kind of its target: joints, 3 cm back along the tool axis
    assert move.approach is not None and move.approach.joints_deg is not None
    back = JointPosition(**move.approach.joints_deg.model_dump())
    assert float(((ARM.fk(back) - ARM.fk(pose)) ** 2).sum() ** 0.5) == pytest.approx(3.0)
    assert back.wrist_roll == 5.0


def test_the_legs_come_out_in_order_with_approach_retreat_and_repeats() -> None:
    text = (
        "[points.pick]\nxyz_cm = [22.26, -32.88, 25.56]\npitch_deg = -90\n"
        "[points.rest]\nxyz_cm = [30, 0, 40]\npitch_deg = -90\n"
        "[[steps]]\nhome = true\n"  # 1
        "[[steps]]\nrepeat = 2\n"  # 2
        "[[steps.steps]]\nmove = 'pick'\napproach_cm = 5\n"  # 2.1
        "[[steps.steps]]\ngripper = 'close'\n"  # 2.2
        "[[steps.steps]]\nwait_s = 0.5\n"  # 2.3
        "[[steps.steps]]\nmove = 'rest'\n"  # 2.4
        "[[steps.steps]]\ngripper = 30\n"  # 2.5
        "[[steps]]\nmove = 'pick'\napproach_cm = 5\n"  # 3: retreats at the end
    )
    result = check(text)
    assert isinstance(result, CheckedTask), result
    above = Target(xyz_cm=(22.26, -32.88, 30.56), pitch_deg=-90.0)
    pick = Target(xyz_cm=(22.26, -32.88, 25.56), pitch_deg=-90.0)
    rest = Target(xyz_cm=(30, 0, 40), pitch_deg=-90.0)

    def seen(leg: Leg) -> tuple[object, ...]:
        match leg:
            case Move():
                assert leg.target.xyz_cm is not None
                x, y, z = (round(v, 6) for v in leg.target.xyz_cm)
                target = Target(xyz_cm=(x, y, z), pitch_deg=leg.target.pitch_deg)
                return ("move", leg.step, leg.rounds, target, leg.straight)
            case Gripper():
                return ("gripper", leg.step, leg.rounds, leg.command)
            case Wait():
                return ("wait", leg.step, leg.rounds, leg.wait_s)
            case Home():
                return ("home", leg.step, leg.rounds)

    legs = task_legs(result)

    def one_round(r: tuple[int, ...]) -> list[tuple[object, ...]]:
        return [
            ("move", (2, 1), r, above, False),
            ("move", (2, 1), r, pick, True),
            ("gripper", (2, 2), r, GripperRequest(action="close")),
            ("wait", (2, 3), r, 0.5),
            ("move", (2, 1), r, above, True),  # the retreat, before the next move
            ("move", (2, 4), r, rest, False),
            ("gripper", (2, 5), r, GripperRequest(mm=30.0)),
        ]

    assert [seen(leg) for leg in legs] == [
        ("home", (1,), ()),
        *one_round((1,)),
        *one_round((2,)),
        ("move", (3,), (), above, False),
        ("move", (3,), (), pick, True),
        ("move", (3,), (), above, True),
    ]
    assert legs[1].where == "step 2.1 (line 12), round 1"
    assert legs[0].line == 8 and legs[-1].line == 23


def test_the_docs_tasks_check_clean_and_show_the_example_file() -> None:
    text = (REPO / "docs" / "tasks.md").read_text()
    blocks = re.findall(r"```toml\n(.*?)```", text, re.DOTALL)
    tasks = [parse_task(block, REPO / "scenes") for block in blocks]
    for task in tasks:
        assert isinstance(check_task(task, ARM, task_obstacles(task), MARGIN_CM, {}), CheckedTask)

    def unlined(task: Task) -> str:
        return re.sub(r',?"line":\d+', "", task.model_dump_json())

    example = load_task(REPO / "scenes" / "pick_place_case1.toml")
    assert unlined(tasks[-1]) == unlined(example)
