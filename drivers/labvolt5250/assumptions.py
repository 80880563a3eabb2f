"""What labvolt assumes about the Lab-Volt 5250 controller, in one model.

The daemon's `[controller]` section is this model, and the driver's session and the fake robot
take the same object: the emulator behaves as the daemon assumes the controller does, from one
labvolt.toml (`labvolt fake-robot --config`) or from the daemon's own hand-off (`labvolt daemon
--fake`). docs/protocol.md says what is known; a field marked ASSUMED is a guess nobody has
confirmed on a real controller, a setting so that an owner of one can correct it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from drivers.labvolt5250.protocol import RUN_FIXED_FIELDS, SPEED_MAX, SPEED_MIN


class ControllerAssumptions(BaseModel):
    """The controller's behaviour as labvolt assumes it (protocol, not physics: the fake
    robot's model of the arm itself is fake_robot.controller.FakeRobotSettings)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    # ASSUMED: speed % maps linearly to joint speed, this fast at 99 %.
    max_joint_speed_deg_s: float = Field(60.0, gt=0)
    # ASSUMED: the gripper's speed at 99 %.
    max_gripper_speed_mm_s: float = Field(20.0, gt=0)
    # ASSUMED: a RUN received while another RUN moves. "replace": the newest target wins at
    # once and only the last RUN ends with >END (what labvolt's streaming relies on); "queue":
    # each RUN is finished in turn, one >END each; "refuse": answered >ERR (the daemon refuses
    # to drive such a controller: it streams a RUN every tick).
    run_during_move: Literal["replace", "queue", "refuse"] = "replace"
    # ASSUMED: RUN's fields 2, 9 and 10 have unknown meaning; sent as the public programs do.
    run_fixed_fields: tuple[int, int, int] = RUN_FIXED_FIELDS
    # ASSUMED: commands before REMOTE are answered >ERR (false: carried out). After an outage
    # the daemon sends GET POS before REMOTE and takes a >ERR as a power cycle: home again.
    err_before_remote: bool = True
    # ASSUMED: a RUN before HARDHOME moves relative to the power-on pose ("allow": only the
    # limits mean nothing yet) or is answered >ERR ("refuse"). labvolt never sends one.
    run_before_home: Literal["allow", "refuse"] = "allow"
    # ASSUMED: a latched e-stop refuses a motion command with >ESTOP or with >ERR (the driver
    # takes either).
    estop_refusal: Literal["estop", "err"] = "estop"
    # ASSUMED: nobody knows whether the controller keeps its homing over a USB unplug or a
    # power dip. "if_counts_match": kept only if the controller kept its REMOTE session (see
    # err_before_remote) and its counts after the outage lie within homing_counts_tolerance of
    # where the arm was and was last sent; "lost": always home again after an outage.
    homing_after_link_loss: Literal["if_counts_match", "lost"] = "if_counts_match"
    homing_counts_tolerance: int = Field(50, ge=0)
    # ASSUMED: HARDHOME sends this many >STEP lines before its >END, one per axis (the fake
    # robot sends `>STEP 1` .. `>STEP n`); only the progress display uses it.
    hardhome_steps: int = Field(6, ge=1)
    # ASSUMED: no command watchdog; an arm given an absolute target just finishes that move.
    # Set it if your controller has one: the daemon then refuses a control period that would
    # not feed it (a command at least twice per watchdog interval; every tick sends one). The
    # fake robot has no watchdog either way.
    watchdog_s: float | None = Field(None, gt=0)
    # ASSUMED: the two integers of unknown meaning that end a P line; labvolt reads and
    # ignores them, the fake robot sends these.
    position_extra: tuple[int, int] = (0, 0)
    # not assumed: the RUN speeds labvolt uses, within the protocol's 1..99 %.
    min_speed_pct: int = Field(1, ge=SPEED_MIN, le=SPEED_MAX)
    max_speed_pct: int = Field(99, ge=SPEED_MIN, le=SPEED_MAX)

    @model_validator(mode="before")
    @classmethod
    def _renamed(cls, data: Any) -> Any:
        """An old name (labvolt.toml's, or the fake robot's own before the two were one) is
        refused with the one that replaced it, not as an unknown key."""
        if isinstance(data, dict):
            for old, value in data.items():
                new = renamed_key(old, value)
                if new is not None:
                    raise ValueError(f"{old} is no longer a setting: did you mean {new.instead}?")
        return data

    @model_validator(mode="after")
    def _speed_order(self) -> ControllerAssumptions:
        if self.min_speed_pct > self.max_speed_pct:
            raise ValueError("min_speed_pct must not exceed max_speed_pct")
        return self


@dataclass(frozen=True)
class Renamed:
    """A key this model renamed: the one that replaced it, and the line to write instead."""

    key: str
    instead: str  # as TOML, e.g. `run_during_move = "queue"`


def renamed_key(old: object, value: object) -> Renamed | None:
    """What replaced `old = value`, if `old` is a key this model renamed."""
    match old:
        case "run_replaces_target":
            flag = str(value).lower()
            new = {"true": '"replace"', "false": '"queue"'}.get(flag, '"replace" or "queue"')
            return Renamed("run_during_move", f"run_during_move = {new}")
        case "require_remote":  # the fake robot's name
            return Renamed("err_before_remote", "err_before_remote")
        case _:
            return None
