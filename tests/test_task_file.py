"""Task files: the TOML shape, the lines steps are named by, and every refusal in one line
naming the step and its line."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from pydantic import ValidationError

from daemon.task_file import TaskFileError, load_task, parse_task, step_lines
from daemon.wire.schema import Target
from daemon.wire.task import GripperStep, MoveStep, RepeatStep, Task, WaitStep
from tests.conftest import REPO

POINTS = """
name = "t"
[points.pick]
xyz_cm = [22.26, -32.88, 25.56]
pitch_deg = -90
"""

SCENE_START_GOAL = "[start]\nxyz_cm = [1, 2, 3]\n[goal]\nxyz_cm = [4, 5, 6]\n"


def parse(text: str, taught: tuple[str, ...] = ()) -> Task:
    return parse_task(text, REPO / "scenes", taught)


def refusal(text: str, taught: tuple[str, ...] = ()) -> str:
    with pytest.raises(TaskFileError) as err:
        parse(text, taught)
    message = str(err.value)
    assert "\n" not in message
    return message


NESTED = """name = "nested"   # line 1
[points.pick]
xyz_cm = [22.26, -32.88, 25.56]

[[steps]]          # line 5: step 1
home = true

  [[ steps ]]      # line 8: step 2
repeat = 2
    [[steps.steps]]   # line 10: step 2.1
    move = "pick"
    approach_cm = 5
    [[steps.steps]]   # line 13: step 2.2
    repeat = 3
        [[steps.steps.steps]]   # line 15: step 2.2.1
        gripper = "open"
    [[steps.steps]]   # line 17: step 2.3
    wait_s = 1

[[steps]]          # line 20: step 3
gripper = 12.5
"""


def test_step_lines_are_the_headers_lines_nested_as_toml_nests_them() -> None:
    assert step_lines(NESTED) == {
        (1,): 5, (2,): 8, (2, 1): 10, (2, 2): 13, (2, 2, 1): 15, (2, 3): 17, (3,): 20,
    }  # fmt: skip


def test_a_file_reads_as_its_steps_each_with_its_number_and_line() -> None:
    task = parse(NESTED)
    got = [(s.where, type(s).__name__) for s in task.walk()]
    assert got == [
        ("step 1 (line 5)", "HomeStep"),
        ("step 2 (line 8)", "RepeatStep"),
        ("step 2.1 (line 10)", "MoveStep"),
        ("step 2.2 (line 13)", "RepeatStep"),
        ("step 2.2.1 (line 15)", "GripperStep"),
        ("step 2.3 (line 17)", "WaitStep"),
        ("step 3 (line 20)", "GripperStep"),
    ]
    lines = NESTED.splitlines()
    assert all("[[" in lines[s.line - 1] for s in task.walk() if s.line is not None)
    repeat = task.steps[1]
    assert isinstance(repeat, RepeatStep) and repeat.repeat == 2
    move = repeat.steps[0]
    assert isinstance(move, MoveStep) and move.move == "pick" and move.approach_cm == 5.0
    assert isinstance(task.steps[2], GripperStep) and task.steps[2].gripper == 12.5
    assert isinstance(repeat.steps[2], WaitStep) and repeat.steps[2].wait_s == 1.0


def test_the_wire_carries_a_file_task_as_it_reads_lines_included() -> None:
    task = parse(NESTED)
    again = Task.model_validate_json(task.model_dump_json())
    assert again == task
    assert [s.where for s in again.walk()] == [s.where for s in task.walk()]


def test_a_move_takes_a_target_as_cmd_move_does() -> None:
    task = parse(
        'name = "t"\n[[steps]]\nmove = { xyz_cm = [30, 0, 40], pitch_deg = -90 }\n'
        "[[steps]]\nmove = { joints_deg = { base = 0, shoulder = 90, elbow = 0, "
        "wrist_pitch = -45 } }"
    )
    first, second = task.steps
    assert isinstance(first, MoveStep) and first.move == Target(xyz_cm=(30, 0, 40), pitch_deg=-90)
    assert isinstance(second, MoveStep) and isinstance(second.move, Target)
    assert second.move.joints_deg is not None and second.move.joints_deg.shoulder == 90.0


def test_the_example_reads_with_its_scene_files_spheres() -> None:
    task = load_task(REPO / "scenes" / "pick_place_case1.toml")
    assert [o.diameter_cm for o in task.obstacles] == [6.5, 5.5, 4.0]
    assert task.table is not None and task.table.z_cm == 0.0
    assert set(task.points) == {"pick", "place", "rest"}


# ---------------------------------------------------------------- refusals


def test_unknown_key_with_did_you_mean() -> None:
    msg = refusal(POINTS + '[[steps]]\nhome = true\n[[steps]]\nmvoe = "pick"\n')
    assert msg == "step 2 (line 8): unknown key 'mvoe' (did you mean 'move'?)"


def test_unknown_key_in_a_nested_step() -> None:
    text = POINTS + '[[steps]]\nrepeat = 2\n[[steps.steps]]\nmove = "pick"\naproach_cm = 4\n'
    assert (
        refusal(text) == "step 1.1 (line 8): unknown key 'aproach_cm' (did you mean 'approach_cm'?)"
    )


def test_unknown_top_level_key() -> None:
    assert refusal(POINTS + "[[stpes]]\nhome = true\n") == (
        "unknown key 'stpes' (did you mean 'steps'?)"
    )


def test_two_actions_in_one_step() -> None:
    msg = refusal(POINTS + '[[steps]]\nmove = "pick"\ngripper = "open"\n')
    assert msg.startswith("step 1 (line 6): 2 actions (move, gripper): a step does one thing")


def test_a_step_without_an_action() -> None:
    msg = refusal(POINTS + "[[steps]]\napproach_cm = 5\n")
    assert msg == "step 1 (line 6): no action: give one of home, move, gripper, wait_s, repeat"


def test_a_key_of_another_action() -> None:
    msg = refusal(POINTS + '[[steps]]\ngripper = "open"\napproach_cm = 5\n')
    assert msg == "step 1 (line 6): 'approach_cm' goes with move, not with gripper"


@pytest.mark.parametrize(
    ("step", "says"),
    [
        ('wait_s = "half a second"', "wait_s: Input should be a valid number"),
        ("wait_s = -1", "wait_s: Input should be greater than or equal to 0"),
        ("repeat = 2.5\n[[steps.steps]]\nhome = true", "repeat: Input should be a valid integer"),
        ('gripper = "half"', "gripper.action: Input should be 'open' or 'close'"),
        ("gripper = true", "gripper: gripper is 'open', 'close' or an opening in mm"),
        ("home = false", "home: Input should be True"),
        ("move = 5", "move: move takes a point's name, {xyz_cm, pitch_deg} or {joints_deg}"),
        ('move = "pick"\napproach_cm = 0', "approach_cm: Input should be greater than 0"),
        ("move = { xyz_cm = [1, 2] }", "move.target.xyz_cm.2: Field required"),
    ],
)
def test_wrong_types_name_the_step_line_and_key(step: str, says: str) -> None:
    assert refusal(POINTS + "[[steps]]\n" + step + "\n") == f"step 1 (line 6): {says}"


def test_an_empty_task() -> None:
    assert refusal(POINTS) == "the task has no steps: add a [[steps]] table"
    assert refusal(POINTS + "steps = []\n") == "the task has no steps: add a [[steps]] table"


def test_an_empty_repeat() -> None:
    msg = refusal(POINTS + "[[steps]]\nrepeat = 3\n")
    assert msg == "step 1 (line 6): steps: Field required"


def test_a_repeat_of_a_billion_is_refused_at_once() -> None:
    text = (
        POINTS
        + "[[steps]]\nhome = true\n[[steps]]\nrepeat = 1000000000\n[[steps.steps]]\nwait_s = 1\n"
    )
    t0 = time.perf_counter()
    msg = refusal(text)
    assert time.perf_counter() - t0 < 0.5
    assert msg == (
        "step 2 (line 8): repeat = 1000000000 takes the task to 1000000001 steps; a task runs "
        "at most 10000"
    )


def test_nested_repeats_are_bounded_by_their_product() -> None:
    text = (
        POINTS + "[[steps]]\nrepeat = 1000\n[[steps.steps]]\nrepeat = 1000\n"
        "[[steps.steps.steps]]\nwait_s = 1\n"
    )
    assert refusal(text).startswith(
        "step 1 (line 6): repeat = 1000 takes the task to 1000000 steps"
    )


def test_a_point_neither_the_tasks_nor_taught() -> None:
    msg = refusal(POINTS + '[[steps]]\nhome = true\n[[steps]]\nmove = "pik"\n')
    assert msg == (
        "step 2 (line 8): no point 'pik' (did you mean 'pick'?): neither one of the task's "
        "points nor a taught one"
    )


def test_a_taught_point_is_a_point() -> None:
    text = POINTS + '[[steps]]\nmove = "bin"\n'
    assert "no point 'bin'" in refusal(text)
    step = parse(text, taught=("bin",)).steps[0]
    assert isinstance(step, MoveStep) and step.move == "bin"


def test_a_missing_scene_file_names_its_path() -> None:
    msg = refusal('scene = "nowhere.toml"\n' + POINTS + "[[steps]]\nhome = true\n")
    assert msg.startswith(f"scene = 'nowhere.toml': cannot read scene file {REPO / 'scenes'}")


def test_an_invalid_scene_file_says_its_own_error_with_its_path(tmp_path: Path) -> None:
    (tmp_path / "bad.toml").write_text(
        SCENE_START_GOAL + "[[obstacles]]\ncentre_cm = [1, 1, 1]\ndiameter_cm = 2\n"
    )
    (tmp_path / "task.toml").write_text('name = "t"\nscene = "bad.toml"\n[[steps]]\nhome = true\n')
    with pytest.raises(TaskFileError) as err:
        load_task(tmp_path / "task.toml")
    assert str(err.value) == (
        f"{tmp_path / 'task.toml'}: scene = 'bad.toml': {tmp_path / 'bad.toml'}: obstacle 1: "
        "unknown key 'centre_cm' (did you mean 'center_cm'?)"
    )


def test_scene_obstacles_join_the_tasks_own(tmp_path: Path) -> None:
    (tmp_path / "s.toml").write_text(
        SCENE_START_GOAL + "[[obstacles]]\ncenter_cm = [30, 0, 10]\ndiameter_cm = 2\n"
        "[table]\nz_cm = -1\n"
    )
    (tmp_path / "task.toml").write_text(
        'name = "t"\nscene = "s.toml"\n[[obstacles]]\ncenter_cm = [0, 30, 10]\ndiameter_cm = 3\n'
        "[[steps]]\nhome = true\n"
    )
    task = load_task(tmp_path / "task.toml")
    assert [o.center_cm for o in task.obstacles] == [(0, 30, 10), (30, 0, 10)]
    assert task.table is not None and task.table.z_cm == -1.0


def test_inline_step_arrays_are_refused_for_having_no_line() -> None:
    msg = refusal(POINTS + "[[steps]]\nrepeat = 2\nsteps = [{ home = true }]\n")
    assert msg.startswith("step 1.1: write each step as a [[steps]] table")


def test_not_toml() -> None:
    assert refusal("name = \n").startswith("not valid TOML: ")


def test_the_file_is_named_in_every_refusal(tmp_path: Path) -> None:
    path = tmp_path / "t.toml"
    path.write_text(POINTS + "[[steps]]\nwait_s = true\n")
    with pytest.raises(TaskFileError, match=rf"^{path}: step 1 \(line 6\): wait_s: "):
        load_task(path)
    with pytest.raises(TaskFileError, match="cannot read task file"):
        load_task(tmp_path / "none.toml")


# ---------------------------------------------------------------- the wire


def test_a_program_sends_a_task_as_strictly_as_any_request() -> None:
    for bad, says in [
        ('[{"wait_s": 1, "foo": 2}]', "extra_forbidden"),
        ('[{"wait_s": "1"}]', "float_type"),
        ('[{"move": "a", "home": true}]', "step_action"),
        ("[]", "too_short"),
    ]:
        with pytest.raises(ValidationError) as err:
            Task.model_validate_json('{"name": "x", "steps": ' + bad + "}")
        assert err.value.errors()[0]["type"] == says


def test_a_step_placed_twice_is_numbered_at_each_place() -> None:
    wait = WaitStep(wait_s=1.0)
    task = Task(name="x", steps=(wait, RepeatStep(repeat=2, steps=(wait,)), wait))
    assert [s.where for s in task.walk()] == ["step 1", "step 2", "step 2.1", "step 3"]
