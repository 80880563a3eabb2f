"""Settings: TOML + environment, one-line refusals, the link budget."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from cli.launch import daemon_argv
from daemon.config import (
    ConfigError,
    DaemonConfig,
    link_utilization,
    load_config,
    run_line_max_bytes,
    tick_tx_bytes,
    with_scene_table,
)

REPO = Path(__file__).resolve().parents[1]


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "labvolt.toml"
    p.write_text(text)
    return p


def test_example_file_is_valid_and_equals_the_defaults() -> None:
    assert load_config(REPO / "labvolt.toml") == load_config()


def test_toml_values_are_read(tmp_path: Path) -> None:
    cfg = load_config(
        write(tmp_path, 'robot = "arm7"\n[control]\nrate_hz = 5\n[arm.geometry]\nforearm_cm = 23\n')
    )
    assert cfg.robot == "arm7"
    assert cfg.control.rate_hz == 5
    assert cfg.arm.geometry.forearm_cm == 23
    assert cfg.arm.geometry.upper_arm_cm == DaemonConfig().arm.geometry.upper_arm_cm


def test_env_beats_toml_and_overrides_beat_env(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = write(tmp_path, "[control]\nrate_hz = 5\n[serial]\nbaud = 19200\n")
    monkeypatch.setenv("LABVOLT_CONTROL__RATE_HZ", "8")
    monkeypatch.setenv("LABVOLT_ARM__TABLE_Z_CM", "-1.5")
    cfg = load_config(path)
    assert cfg.control.rate_hz == 8
    assert cfg.serial.baud == 19200  # TOML kept where env says nothing
    assert cfg.arm.table_z_cm == -1.5
    assert load_config(path, **{"control.rate_hz": 2}).control.rate_hz == 2


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("[control]\nrate_hz = -1\n", "control.rate_hz"),
        ("[serial]\nbuad = 9600\n", "serial.buad"),
        ("[arm.limits]\nbase_deg = { low = 10, high = -10 }\n", "arm.limits.base_deg"),
        ("[serial]\nline_ending = 'LF'\n", "serial.line_ending"),
        ("[planner]\nmargin_cm = nan\n", "planner.margin_cm"),
        ("[arm.calibration]\nbase = { counts_per_unit = 0 }\n", "arm.calibration.base"),
        ("[planner]\ntime_budget_s = 0\n", "planner.time_budget_s"),
        ("[planner]\njoint_speed_deg_s = 90\n", "controller.max_joint_speed_deg_s"),
    ],
)
def test_bad_setting_is_one_line_naming_the_field(tmp_path: Path, text: str, field: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(write(tmp_path, text))
    msg = str(err.value)
    assert "\n" not in msg
    assert field in msg


def test_bad_toml_and_missing_file_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(write(tmp_path, "[control\n"))
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml")


def test_bad_env_value_names_the_field(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LABVOLT_SERIAL__BAUD", "fast")
    with pytest.raises(ConfigError, match=r"serial\.baud"):
        load_config()


def test_run_line_bound_covers_the_longest_allowed_setpoint() -> None:
    cfg = load_config()
    ranges = cfg.arm.count_ranges()
    longest = [lo if len(str(lo)) >= len(str(hi)) else hi for lo, hi in ranges]
    line = "RUN 99 0 " + " ".join(str(c) for c in longest) + " 0 1\r"
    assert run_line_max_bytes(cfg) == len(line)
    assert tick_tx_bytes(cfg) == len(line) + len("GET POS\r")


def test_default_rate_fits_and_a_fast_rate_is_refused_with_numbers() -> None:
    out, _ = link_utilization(load_config())
    assert 0.5 < out < 0.9  # ~60 bytes at 10 Hz on 9600 baud
    with pytest.raises(ConfigError) as err:
        load_config(**{"control.rate_hz": 20})
    msg = str(err.value)
    assert "control.rate_hz=20" in msg and "9600 baud" in msg and "90%" in msg
    assert "bytes" in msg and "Hz" in msg
    # the same rate fits a faster link
    assert load_config(**{"control.rate_hz": 20, "serial.baud": 38400}).control.rate_hz == 20


def test_refusal_rate_matches_the_arithmetic() -> None:
    cfg = load_config()
    worst = max(link_utilization(cfg, 1.0))
    limit_hz = 0.9 / worst
    load_config(**{"control.rate_hz": limit_hz * 0.99})
    with pytest.raises(ConfigError):
        load_config(**{"control.rate_hz": limit_hz * 1.01})


def test_driver_gets_the_daemons_assumed_controller_values(tmp_path: Path) -> None:
    text = (
        '[controller]\nmax_joint_speed_deg_s = 45\nrun_during_move = "queue"\n'
        'homing_after_link_loss = "lost"\nrun_fixed_fields = [1, 2, 3]\n'
    )
    cfg = load_config(write(tmp_path, text))
    d = cfg.driver_settings()
    assert d.controller is cfg.controller  # the same object, not a copy field by field
    assert d.controller.max_joint_speed_deg_s == 45 and d.controller.run_during_move == "queue"
    assert d.controller.homing_after_link_loss == "lost"
    assert d.controller.run_fixed_fields == (1, 2, 3)
    assert d.following_error_deg == cfg.control.following_error_deg


@pytest.mark.parametrize(
    ("text", "words"),
    [
        # renamed: the old key is refused with the new one, its value translated
        ("run_replaces_target = false", 'did you mean run_during_move = "queue"?'),
        ("run_replaces_target = true", 'did you mean run_during_move = "replace"?'),
        ("require_remote = false", "did you mean err_before_remote?"),
        # misspelt: the setting it is closest to
        ("max_joint_sped_deg_s = 45", "did you mean max_joint_speed_deg_s?"),
        ("hardhome_step = 4", "did you mean hardhome_steps?"),
        ("colour = 1", "controller.colour=1: not a setting"),
    ],
)
def test_an_old_or_misspelt_controller_key_is_refused_saying_which(
    tmp_path: Path, text: str, words: str
) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(write(tmp_path, f"[controller]\n{text}\n"))
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("invalid setting controller")
    assert words in msg


def test_a_renamed_controller_variable_names_the_one_that_replaced_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("LABVOLT_CONTROLLER__RUN_REPLACES_TARGET", "false")
    with pytest.raises(ConfigError, match=r"did you mean LABVOLT_CONTROLLER__RUN_DURING_MOVE\?"):
        load_config()


def test_a_misspelt_key_of_any_section_names_the_one_meant(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"serial\.buad=9600: not a setting \(did you mean baud"):
        load_config(write(tmp_path, "[serial]\nbuad = 9600\n"))
    with pytest.raises(ConfigError, match=r"did you mean controller\?"):
        load_config(write(tmp_path, "[controler]\nhardhome_steps = 6\n"))


def test_a_controller_that_refuses_runs_while_moving_cannot_be_streamed_to() -> None:
    with pytest.raises(ConfigError, match=r'run_during_move="refuse".*streams a RUN every tick'):
        load_config(None, **{"controller.run_during_move": "refuse"})


def test_a_configured_watchdog_must_be_fed_by_the_tick_rate() -> None:
    assert load_config(None, **{"controller.watchdog_s": 0.5}).controller.watchdog_s == 0.5
    with pytest.raises(ConfigError, match=r"does not feed controller.watchdog_s=0.15"):
        load_config(None, **{"controller.watchdog_s": 0.15})


def test_the_rest_rate_is_slower_and_still_feeds_a_watchdog() -> None:
    assert load_config().rest_period_s == 0.5  # 2 Hz at rest by default
    assert load_config(None, **{"controller.watchdog_s": 0.5}).rest_period_s == 0.25
    assert load_config(None, **{"control.rest_rate_hz": 10}).rest_period_s == 0.1  # never slower
    with pytest.raises(ConfigError, match=r"rest_rate_hz=20 is faster than control.rate_hz=10"):
        load_config(None, **{"control.rest_rate_hz": 20})


def test_the_scene_files_table_is_the_one_table(tmp_path: Path) -> None:
    scene = tmp_path / "scene.toml"
    cfg = with_scene_table(load_config(), 4.0, scene)
    assert cfg.arm.table_z_cm == 4.0  # what the planner plans above
    said = load_config(write(tmp_path, "[arm]\ntable_z_cm = 4.0\n"))
    assert with_scene_table(said, 4.0, scene).arm.table_z_cm == 4.0
    other = load_config(write(tmp_path, "[arm]\ntable_z_cm = 2.5\n"))
    with pytest.raises(ConfigError, match=r"z = 4 cm in .*scene.toml but at 2.5 cm"):
        with_scene_table(other, 4.0, scene)


@pytest.mark.process  # starts a process
def test_a_daemon_told_two_tables_refuses_to_start(tmp_path: Path) -> None:
    scene = tmp_path / "scene.toml"
    scene.write_text((REPO / "scenes/paper_case1.toml").read_text() + "\n[table]\nz_cm = 3.0\n")
    config = write(tmp_path, "[arm]\ntable_z_cm = 1.0\n")
    r = subprocess.run(
        daemon_argv(fake=True, scene=scene, config=config),
        capture_output=True, text=True, timeout=60, cwd=REPO,
        env={**os.environ, "XDG_STATE_HOME": str(tmp_path)},
    )  # fmt: skip
    assert r.returncode == 2 and "give it once" in r.stderr, r.stderr
