"""Every axis to each end of its limits, and away again: the daemon and the fake robot as
processes, a real pty at 9600 baud, real Zenoh.

A limit lies between two counts. A target rounded to the nearest count could land beyond
its limit (a full gripper open read 105.690257 mm against 105.69), and from there every
motion was refused, its measured start being outside the limits. Here each of the six axes
is driven to each end of its limits (one move to exactly the limit, or jogs, or the gripper
opened and closed) and then moved away, all of it accepted; at the limit the fake robot's
counts are the last count inside it, and no RUN on the wire is outside any limit.

One rig serves every case (the daemon homes once): each joint case starts from the pose
`NEUTRAL`, a move there first. The elbow's upper end is bent the other way (its relative
angle positive), which the tool-point planner cannot reach from NEUTRAL: it is reached by a
straight joint motion. The roll and the gripper move without the planner.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from daemon.wire.client import Client
from drivers.labvolt5250.model import AXES, ArmModel, JointPosition
from tests.conftest import STARTUP_S, Rig, Watch, home, make_rig, runs, wait_for

ARM = ArmModel()
LIM = ARM.limits
# faster than the defaults, so that twelve ends take about a minute and a half
ENV = {
    "LABVOLT_PLANNER__JOINT_SPEED_DEG_S": "50",
    "LABVOLT_PLANNER__JOINT_ACCEL_DEG_S2": "150",
    "LABVOLT_PLANNER__TOOL_SPEED_CM_S": "40",
    "LABVOLT_CONTROL__JOG_MAX_DEG": "360",
    # a fake robot starved of CPU by other work lags its setpoints; let it arrive
    "LABVOLT_CONTROL__SETTLE_TIMEOUT_S": "10",
}
# the gripper's speed too: in the one labvolt.toml the daemon and the fake robot both read
CONFIG = "[controller]\nmax_gripper_speed_mm_s = 40\n"

NEUTRAL = JointPosition(0.0, 90.0, 0.0, -45.0)  # upright, the forearm ahead, the tool down


@dataclass(frozen=True)
class Case:
    """One end of one axis: the pose at it (None: roll and gripper, reached otherwise), the
    poses on the way, and the step that moves away from it."""

    name: str
    axis: str  # as in ArmModel.measured_tolerances: the limit the case is at
    end: str  # low or high
    pose: JointPosition | None = None
    via: tuple[JointPosition, ...] = (NEUTRAL,)
    away_deg: float = 0.0


def _rel(b: float, s: float, er: float, wr: float) -> JointPosition:
    """A pose from base and shoulder and the elbow's and wrist's angles relative to their
    parents (how their limits are stated)."""
    return JointPosition(b, s, s + er, s + er + wr)


CASES = [
    Case("base-high", "base", "high", JointPosition(LIM.base_deg.high, 90, 0, -45), away_deg=-5),
    Case("base-low", "base", "low", JointPosition(LIM.base_deg.low, 90, 0, -45), away_deg=5),
    Case("shoulder-high", "shoulder", "high", _rel(0, LIM.shoulder_deg.high, -120, -45),
         away_deg=-5),
    Case("shoulder-low", "shoulder", "low", _rel(0, LIM.shoulder_deg.low, -1, 61), away_deg=5),
    Case("wrist_pitch-high", "wrist_pitch relative to elbow", "high",
         _rel(0, 90, -90, LIM.wrist_pitch_rel_deg.high), away_deg=-5),
    Case("wrist_pitch-low", "wrist_pitch relative to elbow", "low",
         _rel(0, 90, -90, LIM.wrist_pitch_rel_deg.low), away_deg=5),
    Case("elbow-low", "elbow relative to shoulder", "low",
         _rel(0, 80, LIM.elbow_rel_deg.low, -40), away_deg=5),
    Case("elbow-high", "elbow relative to shoulder", "high",
         _rel(0, -20, LIM.elbow_rel_deg.high, -45), away_deg=-5),
    Case("wrist_roll-high", "wrist_roll", "high", via=(), away_deg=-10),
    Case("wrist_roll-low", "wrist_roll", "low", via=(), away_deg=10),
    Case("gripper-high", "gripper_mm", "high", via=()),
    Case("gripper-low", "gripper_mm", "low", via=()),
]  # fmt: skip
JOINT_OF = {
    "base": "base",
    "shoulder": "shoulder",
    "elbow relative to shoulder": "elbow",
    "wrist_pitch relative to elbow": "wrist_pitch",
    "wrist_roll": "wrist_roll",
}


@dataclass
class Arm:
    """The shared rig, its client and what it publishes."""

    rig: Rig
    client: Client
    watch: Watch

    def measured(self) -> JointPosition:
        """The pose the fake robot's own counts stand for (the ground truth)."""
        return ARM.from_counts(self.rig.state()["counts"])

    def request(self, key: str, body: dict[str, Any]) -> dict[str, Any]:
        """A motion request that must be accepted, waited for to its end."""
        reply = self.client.request_json(key, body, timeout=30)
        assert reply["ok"], f"{key} {body} from {self.measured()}: {reply}"
        if reply.get("motion_id"):  # (a machine shared with other work: generous waits)
            self.watch.wait_event("motion_done", 60, motion_id=reply["motion_id"])
        self.watch.wait_mode("idle", 20)
        self.settled()
        return reply

    def settled(self) -> None:
        """Until the fake robot's counts stop changing (`motion_done` comes within the
        settle tolerance, the last counts a little later)."""
        last: list[int] = []

        def still() -> bool:
            now = list(self.rig.state()["counts"])
            same = now == last
            last[:] = now
            return same

        wait_for(still, 10, "the arm at rest", step=0.3)

    def move_to(self, pose: JointPosition) -> None:
        now = self.measured()
        if max(abs(a - b) for a, b in zip(now.as_array(), pose.as_array(), strict=True)) < 0.01:
            return
        joints = {**pose.as_dict(), "wrist_roll": now.wrist_roll}  # the roll stays
        self.request("cmd/move", {"target": {"joints_deg": joints}})

    def ready(self) -> None:
        """Idle and homed, whatever the case before this one left (a failure stays its own)."""
        if self.watch.mode() in ("fault", "estop"):
            assert self.client.request_json("cmd/reset")["ok"]
            wait_for(lambda: self.watch.mode() not in ("fault", "estop"), 10, "the reset")
        if self.watch.mode() == "unhomed":
            home(self.client, self.watch)
        self.watch.wait_mode("idle", 20)

    def jog(self, joint: str, delta: float) -> None:
        self.request("cmd/jog", {"joint": joint, "delta_deg": delta})


@pytest.fixture(scope="module")
def arm(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Arm]:
    tmp: Path = tmp_path_factory.mktemp("limits")
    with (
        make_rig(tmp, env=ENV, config=CONFIG) as rig,
        contextlib.closing(Client(connect=[rig.endpoint])) as client,
    ):
        assert client.wait_alive(STARTUP_S), "the daemon's liveliness token never appeared"
        watch = Watch(client)
        reply = client.request_json("cmd/scene", {"obstacles": []})  # the table only
        assert reply["ok"], reply
        home(client, watch)
        yield Arm(rig, client, watch)
    # nothing outside a limit ever reached the wire, at the counts' own precision
    lo_hi = ARM.count_ranges()
    for _, counts in runs(rig):
        assert all(lo <= c <= hi for c, (lo, hi) in zip(counts, lo_hi, strict=True)), counts
        ARM.check_limits(ARM.from_counts(counts))


def _value(pose: JointPosition, axis: str) -> float:
    match axis:
        case "elbow relative to shoulder":
            return pose.elbow - pose.shoulder
        case "wrist_pitch relative to elbow":
            return pose.wrist_pitch - pose.elbow
        case _:
            return float(getattr(pose, axis))


def _limit(axis: str, end: str) -> float:
    ranges = {
        "base": LIM.base_deg,
        "shoulder": LIM.shoulder_deg,
        "elbow relative to shoulder": LIM.elbow_rel_deg,
        "wrist_pitch relative to elbow": LIM.wrist_pitch_rel_deg,
        "wrist_roll": LIM.wrist_roll_deg,
        "gripper_mm": LIM.gripper_mm,
    }
    return float(getattr(ranges[axis], end))


def _roll_to(arm: Arm, target: float) -> None:
    """Jogs of the roll (at most a turn each) until it is at `target`."""
    while (left := target - arm.measured().wrist_roll) and abs(left) > 0.01:
        # from the pose measured: the last jog ends exactly on the limit
        arm.jog("wrist_roll", math.copysign(min(abs(left), 360.0), left))


@pytest.mark.process  # a fake robot and a daemon
@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_each_axis_goes_to_its_limit_and_away(arm: Arm, case: Case) -> None:
    limit = _limit(case.axis, case.end)
    arm.ready()
    faults = arm.watch.kinds().count("fault")
    # to the limit
    if case.axis == "wrist_roll":
        _roll_to(arm, limit)
    elif case.axis == "gripper_mm":
        arm.request("cmd/gripper", {"action": "open" if case.end == "high" else "close"})
    else:
        assert case.pose is not None
        for pose in case.via:
            arm.move_to(pose)
        arm.move_to(case.pose)
    at = arm.measured()
    ARM.check_limits(at)  # the counts the arm reached stand for a pose within its limits
    value = _value(at, case.axis)
    tol = ARM.measured_tolerances()[case.axis]  # within a count (two axes: relative limits)
    assert abs(value - limit) <= tol, f"{case.axis} at {value}, its limit {limit}"

    # a step beyond the limit is refused as a joint limit (below a closed gripper there is
    # no width to ask for: the request itself is invalid)
    inward = -1.0 if case.end == "high" else 1.0
    if case.axis == "gripper_mm":
        reply = arm.client.request_json("cmd/gripper", {"mm": limit - inward * 0.01})
        code = "joint_limit" if case.end == "high" else "invalid_request"
    else:
        jog = {"joint": JOINT_OF[case.axis], "delta_deg": -inward * 1.0}
        reply = arm.client.request_json("cmd/jog", jog)
        code = "joint_limit"
    assert not reply["ok"] and reply["error"]["code"] == code, reply

    # and away from it: what the limit left the arm at starts every kind of motion
    if case.axis in ("gripper_mm", "wrist_roll"):
        arm.jog("base", 5.0)  # a planned motion, from a start at the limit
    if case.axis == "gripper_mm":
        arm.request("cmd/gripper", {"mm": 50.0})
    else:
        arm.jog(JOINT_OF[case.axis], case.away_deg)
    moved = _value(arm.measured(), case.axis)
    if case.axis != "gripper_mm":
        assert moved == pytest.approx(value + case.away_deg, abs=0.01)
    assert arm.watch.kinds().count("fault") == faults and "estop" not in arm.watch.kinds()


def test_every_axis_is_covered() -> None:
    """Both ends of all six axes (AXES: the controller's order)."""
    covered = {(JOINT_OF.get(c.axis, "gripper"), c.end) for c in CASES}
    assert covered == {(a, end) for a in AXES for end in ("low", "high")}
