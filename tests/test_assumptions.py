"""One model of what labvolt assumes about the controller: the daemon's `[controller]`, the
driver's session and the fake robot see the same values from one labvolt.toml, and each
acts on them."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from cli.commands import fake_robot as fake_robot_command
from daemon.config import load_config
from drivers.labvolt5250.assumptions import ControllerAssumptions
from drivers.labvolt5250.model import JointPosition
from drivers.labvolt5250.protocol import Run
from drivers.labvolt5250.session import Session
from fake_robot.controller import FakeRobotSettings
from tests.fixtures_session import SimLine

# every value unlike its default
TOML = """\
[controller]
max_joint_speed_deg_s = 45.0
max_gripper_speed_mm_s = 25.0
run_during_move = "queue"
run_fixed_fields = [1, 2, 3]
err_before_remote = false
estop_refusal = "err"
hardhome_steps = 3
position_extra = [7, 8]
"""
POSE = JointPosition(base=20.0, shoulder=100.0, elbow=-10.0, wrist_pitch=-60.0)


def fake_robot_settings(*argv: str) -> FakeRobotSettings:
    """What `labvolt fake-robot --link lv5250 ARGV...` would emulate."""
    parser = argparse.ArgumentParser()
    fake_robot_command.add_arguments(parser)
    return fake_robot_command.settings(parser.parse_args(["--link", "lv5250", *argv]))


@pytest.fixture
def config(tmp_path: Path) -> Path:
    path = tmp_path / "labvolt.toml"
    path.write_text(TOML, encoding="utf-8")
    return path


def test_one_toml_section_reaches_the_daemon_the_session_and_the_fake_robot(
    config: Path,
) -> None:
    cfg = load_config(config)
    assumed = cfg.controller
    for name, field in ControllerAssumptions.model_fields.items():
        if name in TOML:
            assert getattr(assumed, name) != field.default, name
    session = Session(cfg.arm, cfg.driver_settings())
    by_hand = fake_robot_settings("--config", str(config))  # labvolt fake-robot --config
    # what `labvolt daemon --fake` hands its own fake robot
    handed = fake_robot_settings("--controller", assumed.model_dump_json())
    assert session.settings.controller == by_hand.controller == handed.controller == assumed


def test_both_ends_of_the_line_act_on_the_same_assumptions(config: Path) -> None:
    cfg = load_config(config)
    fake = fake_robot_settings("--config", str(config), "--set", "hardhome_duration_s=0.3")
    assert fake.hardhome_duration_s == 0.3  # the arm's own settings stay the fake robot's
    sim = SimLine(controller=fake, settings=cfg.driver_settings(), arm=cfg.arm)
    reading = sim.read_position()  # before REMOTE: err_before_remote = false answers it
    assert reading.extra == (7, 8)
    sim.home()
    assert sim.progress == ["1", "2", "3"]  # hardhome_steps = 3 >STEP lines
    sim.run(POSE, 99)
    runs = [cmd for _, cmd in sim.received if isinstance(cmd, Run)]
    assert runs and all(run.fixed_fields == (1, 2, 3) for run in runs)
    # the session timed the RUN at the speed the emulator moves it
    assert sim.session.speed_law.max_joint_speed_deg_s == 45.0
    assert sim.controller.assumed.max_joint_speed_deg_s == 45.0


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (("--set", "run_during_move=queue"), "give it in the [controller] section of --config"),
        (("--set", "require_remote=false"), "an assumption about the controller"),
        (("--set", "hardhome_duraton_s=1"), "did you mean hardhome_duration_s?"),
        (("--set", "hardhome_duration_s=-1"), "hardhome_duration_s=-1"),
        (("--controller", '{"run_replaces_target": true}'), 'run_during_move = "replace"'),
        (("--controller", '{"hardhome_step": 4}'), "did you mean hardhome_steps?"),
    ],
)
def test_the_fake_robot_refuses_a_setting_it_does_not_take_saying_why(
    argv: tuple[str, ...], words: str
) -> None:
    with pytest.raises(ValueError) as err:
        fake_robot_settings(*argv)
    assert words in str(err.value) and "\n" not in str(err.value)
