"""Scene files: the paper's two cases, and every kind of bad input refused in one line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planner.scene import Obstacles, Scene, SceneError, SceneObject, load_scene, parse_scene

GOOD = """
[start]
xyz_cm = [22.26, -32.88, 25.56]
[goal]
xyz_cm = [54.521, 20.685, 15.028]
pitch_deg = -60
[[obstacles]]
center_cm = [38.17, -23.75, 27.15]
diameter_cm = 6.5
"""


def test_paper_case1_is_table1_with_section7_diameters() -> None:
    s = load_scene("scenes/paper_case1.toml")
    assert s.start_cm.tolist() == [22.26, -32.88, 25.56]
    assert s.goal_cm.tolist() == [54.521, 20.685, 15.028]
    assert (2 * s.obstacles.radii_cm).tolist() == [6.5, 5.5, 4.0]
    assert s.obstacles.centers_cm[1].tolist() == [35.039, -8.045, 23.017]
    # the paper's initial 4th-order curve: start, the three centres, goal
    assert np.array_equal(
        s.initial_curve(), np.vstack([s.start_cm, s.obstacles.centers_cm, s.goal_cm])
    )
    assert s.planner.whole_arm is False
    assert s.planner.margin_cm == 0.0


def test_paper_case2_is_table2_with_section8_diameters() -> None:
    s = load_scene("scenes/paper_case2.toml")
    assert (2 * s.obstacles.radii_cm).tolist() == [3.5, 5.5, 3.0, 6.0, 4.7]
    assert s.initial_curve().shape == (7, 3)  # 6th order
    assert np.array_equal(
        s.initial_curve(), np.vstack([s.start_cm, s.obstacles.centers_cm, s.goal_cm])
    )
    assert s.planner.whole_arm is False


def test_defaults_and_optional_keys(tmp_path: Path) -> None:
    f = tmp_path / "s.toml"
    f.write_text(GOOD + "[planner]\nmargin_cm = 1\npreset = 'paper'\nseed = 7\n")
    s = load_scene(f)
    assert s.goal_pitch_deg == -60.0 and s.start_pitch_deg is None
    assert s.planner.margin_cm == 1.0 and s.planner.preset == "paper" and s.planner.seed == 7
    assert s.planner.whole_arm is True  # the safe default
    assert s.table_z_cm == 0.0
    # without [initial], the paper's rule: obstacle centres as inner control points
    assert s.initial_curve().shape == (3, 3)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (GOOD.replace("[start]\nxyz_cm = [22.26, -32.88, 25.56]\n", ""), "missing key 'start'"),
        (GOOD.replace("diameter_cm = 6.5", ""), "obstacle 1: missing key 'diameter_cm'"),
        (GOOD.replace("diameter_cm = 6.5", "diameter_cm = 'big'"), "obstacle 1: 'diameter_cm'"),
        (
            GOOD.replace("center_cm", "centre_cm", 1),
            "obstacle 1: unknown key 'centre_cm' (did you mean 'center_cm'?)",
        ),
        (GOOD.replace("diameter_cm = 6.5", "diameter_cm = -1.0"), "diameter_cm"),
        (GOOD.replace("[38.17, -23.75, 27.15]", "[38.17, nan, 27.15]"), "finite number"),
        (GOOD.replace("[38.17, -23.75, 27.15]", "[38.17, inf, 27.15]"), "center_cm"),
        (GOOD.replace("[38.17, -23.75, 27.15]", "[38.17, 27.15]"), "center_cm"),
        (GOOD.replace("pitch_deg = -60", "pitch_deg = true"), "[goal] 'pitch_deg'"),
        (
            GOOD.replace("pitch_deg = -60", "pich_deg = -60"),
            "[goal] unknown key 'pich_deg' (did you mean 'pitch_deg'?)",
        ),
        (GOOD + "[planner]\nmargn_cm = 1.0\n", "[planner] unknown key 'margn_cm' (did you mean"),
        (GOOD + "[planner]\nmargin_cm = nan\n", "[planner] 'margin_cm'"),
        (GOOD + "[planner]\npreset = 'fast'\n", "[planner] 'preset'"),
        (GOOD + "[planner]\nswarm = 1.5\n", "[planner] 'swarm'"),
        (GOOD + "[planner]\nwhole_arm = 1\n", "[planner] 'whole_arm'"),
        ("colour = 'red'\n" + GOOD, "unknown key 'colour' (known: start, goal,"),
        (GOOD.replace("[54.521, 20.685, 15.028]", "[38.0, -23.0, 27.0]"), "goal"),
        (GOOD.replace("[22.26, -32.88, 25.56]", "[38.0, -23.0, 27.0]"), "start"),
        (GOOD.replace("[54.521, 20.685, 15.028]", "[22.26, -32.88, 25.56]"), "same point"),
        (GOOD.replace("[54.521, 20.685, 15.028]", "[54.0, 20.0, -3.0]"), "below the table"),
        (GOOD + "[initial]\ncontrol_points_cm = [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]\n", "start"),
        ("this is = = not toml", "not valid TOML"),
    ],
)
def test_bad_scenes_give_one_line_naming_the_problem(
    tmp_path: Path, text: str, needle: str
) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(SceneError) as info:
        load_scene(f)
    message = str(info.value)
    assert needle in message
    assert "\n" not in message
    assert str(f) in message


def test_inside_obstacle_message_names_the_obstacle(tmp_path: Path) -> None:
    f = tmp_path / "s.toml"
    f.write_text(GOOD.replace("[22.26, -32.88, 25.56]", "[38.0, -23.0, 27.0]"))
    with pytest.raises(SceneError, match=r"inside obstacle 1 .*diameter 6.5 cm"):
        load_scene(f)


def test_missing_file_is_a_scene_error(tmp_path: Path) -> None:
    with pytest.raises(SceneError, match="cannot read scene file"):
        load_scene(tmp_path / "nope.toml")


def test_parse_scene_refuses_non_tables() -> None:
    with pytest.raises(SceneError):
        parse_scene([1, 2])  # type: ignore[arg-type]


def test_obstacles_and_scene_built_in_code() -> None:
    one = Obstacles(np.ones(3) * 5, np.array([2.0]))
    s = Scene(start_cm=np.zeros(3), goal_cm=np.ones(3), obstacles=one)
    assert s.obstacles.radii_cm.tolist() == [2.0] and s.obstacles.centers_cm.shape == (1, 3)
    assert len(Scene(start_cm=np.zeros(3), goal_cm=np.ones(3)).obstacles) == 0
    with pytest.raises(SceneError, match=r"obstacle 2 .*finite positive"):
        Obstacles.of_diameters([[1.0, 2.0, 3.0], [0.0, np.nan, 0.0]], [1.0, 1.0])
    with pytest.raises(SceneError, match=r"obstacle 1 .*finite positive"):
        Obstacles.of_diameters(np.zeros(3), [0.0])
    with pytest.raises(SceneError, match="2 obstacle centres but 1 radii"):
        Obstacles.of_diameters(np.zeros((2, 3)), [1.0])
    # one value, shared by the daemon's scene versions and the planner: nobody can edit it
    with pytest.raises(ValueError):
        s.obstacles.radii_cm[0] = 5.0
    both = s.obstacles + Obstacles.of_diameters([[0.0, 0.0, 9.0]], [4.0])
    assert both.radii_cm.tolist() == [2.0, 2.0] and both.containing([0.0, 0.0, 10.0]) == 1
    assert both == Obstacles.of_diameters(both.centers_cm.copy(), [4.0, 4.0])
    assert both != s.obstacles


CUBE = "[[objects]]\nname = 'cube'\ncenter_cm = [40, 0, 1]\n"


def test_objects_are_cubes_the_planner_does_not_avoid(tmp_path: Path) -> None:
    f = tmp_path / "s.toml"
    f.write_text(GOOD + CUBE + "[[objects]]\nname = 'big'\ncenter_cm = [30, 5, 4]\nsize_cm = 8\n")
    s = load_scene(f)
    assert s.objects == (
        SceneObject("cube", (40.0, 0.0, 1.0), 2.0),
        SceneObject("big", (30.0, 5.0, 4.0), 8.0),
    )
    assert len(s.obstacles) == 1  # not obstacles
    assert load_scene_text(tmp_path, GOOD).objects == ()


def load_scene_text(tmp_path: Path, text: str) -> Scene:
    f = tmp_path / "t.toml"
    f.write_text(text)
    return load_scene(f)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (GOOD + CUBE.replace("name = 'cube'\n", ""), "object 1: missing key 'name'"),
        (GOOD + CUBE.replace("center_cm", "centre_cm"), "object 1: unknown key 'centre_cm' (did"),
        (GOOD + CUBE + "size_cm = 0\n", "object 1: 'size_cm'"),
        (GOOD + CUBE + "size_cm = nan\n", "object 1: 'size_cm' must be a finite number"),
        (GOOD + CUBE.replace("[40, 0, 1]", "[40, 0, 1e6]"), "object 1: 'center_cm'"),
        (GOOD + CUBE.replace("[40, 0, 1]", "[40, 0]"), "object 1: 'center_cm'"),
        (GOOD + CUBE.replace("'cube'", "''"), "object 1: 'name'"),
        (GOOD + CUBE.replace("'cube'", "3"), "object 1: 'name'"),
        (GOOD + CUBE + CUBE, "object 2 ('cube'): 'name' is already object 1's"),
        (GOOD + CUBE.replace("[40, 0, 1]", "[40, 0, 0.5]"), "object 1 ('cube'): reaches below"),
        (GOOD + CUBE.replace("[40, 0, 1]", "[38.17, -23.75, 27.15]"), "inside obstacle 1"),
    ],
)
def test_bad_objects_give_one_line_naming_the_key(tmp_path: Path, text: str, needle: str) -> None:
    with pytest.raises(SceneError) as info:
        load_scene_text(tmp_path, text)
    assert needle in str(info.value) and "\n" not in str(info.value)
