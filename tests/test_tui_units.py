"""The TUI's pure parts: braille drawing to scale, the task and its legs, the model folded from
messages (bars, banners, refusals, progress), the recorded feed, and daemon.wire's liveliness
helpers. No terminal, no daemon: the Pilot and snapshot tests cover those."""

from __future__ import annotations

import numpy as np
import pytest
from rich.style import Style

from daemon.wire.events import EstopDetails, EstopEvent, Event, ResetEvent, parse_event
from daemon.wire.keys import robot_of_alive_key
from daemon.wire.schema import ErrorInfo, LinkStats, MotionInfo, Reply, State
from planner.scene import SceneError
from tests.conftest import REPO
from tui.braille import Canvas, Frame
from tui.feed import Item, RecordedFeed, deliver, read_items
from tui.model import Model, Task, TaskRun, bar

CASE2 = REPO / "scenes" / "paper_case2.toml"
LINK = LinkStats(rate_hz=10.0, period_jitter_p99_ms=0.1, tx_utilization=0.2, errors=0)


def state(mode: str = "idle", seq: int = 1, **kw: object) -> State:
    fields: dict[str, object] = {"joints_deg": None, "gripper_mm": None, "counts": None,
                                 "tcp_cm": None, "setpoint_deg": None, "motion": None,
                                 "fault": None} | kw  # fmt: skip
    return State.model_validate(
        {"seq": seq, "stamp": 1000.0 + seq, "mode": mode, "link": LINK, **fields}
    )


def event(kind: str, **details: object) -> Event:
    """An event as it arrives: its kind and details as the wire says them."""
    return parse_event({"seq": 1, "stamp": 1000.0, "kind": kind, "details": details})


# ---------------------------------------------------------------- braille


def test_a_circle_is_round_and_to_scale() -> None:
    """Same cm per dot on both axes: a 10 cm circle spans the same number of dots each way."""
    frame = Frame.fit(40, 10, [-6.0, -6.0], [6.0, 6.0])
    cv = Canvas(frame)
    lay = cv.layer(Style())
    cv.circle(lay, [0.0, 0.0], 5.0)
    rows, cols = np.nonzero(lay.bits)
    assert len(rows)
    dots = []
    for r, c in zip(rows, cols, strict=True):
        for dy in range(4):
            for dx in range(2):
                if (
                    lay.bits[r, c]
                    & [[0x01, 0x08], [0x02, 0x10], [0x04, 0x20], [0x40, 0x80]][dy][dx]
                ):
                    dots.append((2 * c + dx, 4 * r + dy))
    d = np.array(dots)
    width, height = np.ptp(d[:, 0]) * frame.cm_per_dot, np.ptp(d[:, 1]) * frame.cm_per_dot
    assert abs(width - 10.0) <= 2 * frame.cm_per_dot and abs(height - 10.0) <= 2 * frame.cm_per_dot


def test_a_polyline_has_no_gaps_and_labels_win() -> None:
    frame = Frame.fit(20, 5, [0.0, 0.0], [10.0, 10.0])
    cv = Canvas(frame)
    cv.polyline(cv.layer(Style()), [[0.0, 5.0], [10.0, 5.0]])
    cv.label(5.0, 5.0, "S", Style())
    row = next(line for line in cv.text().splitlines() if "S" in line).strip()
    assert "S" in row and " " not in row  # a continuous line through the label's cell


# ---------------------------------------------------------------- the task


def test_case2_task_and_its_legs() -> None:
    task = Task.load(CASE2)
    # the paper's unoptimised curve of case 2: its true length (README, Table 3)
    assert task.unoptimised_length_cm() == pytest.approx(53.2589, abs=1e-4)
    assert [name for name, _, _ in task.legs((28.55, 0.0, 72.68))] == ["to start", "start → goal"]
    at_start = task.start_cm
    assert at_start is not None
    assert [name for name, _, _ in task.legs(at_start)] == ["start → goal"]
    task.validate()


def test_a_task_is_judged_by_the_scene_rules() -> None:
    task = Task.load(CASE2)
    inside = Task(**{**task.__dict__, "start_cm": task.obstacles[0].center_cm, "initial_cm": None})
    with pytest.raises(SceneError, match=r"start .* is inside obstacle 1"):
        inside.validate()


# ---------------------------------------------------------------- the model


def test_bar_marks_where_a_value_sits_and_warns_near_a_limit() -> None:
    assert bar(0.0, -10.0, 10.0, 11).plain == "━━━━━●━━━━━"
    assert bar(-9.8, -10.0, 10.0, 11).plain.startswith("●")
    near = bar(9.9, -10.0, 10.0, 11)
    assert any("red" in str(span.style) for span in near.spans)


def test_banner_says_what_must_not_be_missed() -> None:
    m = Model(robot="arm1", where="tcp/127.0.0.1:7447")
    banner = m.banner()
    assert banner is not None and "waiting for labvolt/arm1/alive" in banner[0]
    m.set_alive("arm1", True, 1000.0)
    m.apply_state(state("idle"))
    assert m.banner() is None
    m.apply_state(state("estop", 2))
    banner = m.banner()
    assert banner is not None and "E-STOP" in banner[0]
    m.apply_state(state("fault", 3, fault={"code": "following_error", "message": "axis 3"}))
    banner = m.banner()
    assert banner is not None and "following_error: axis 3" in banner[0] and "h homes" in banner[0]
    m.set_alive("arm1", False, 1001.0)
    assert m.mode == "no daemon" and m.state is None


def test_a_planner_fault_stops_no_run_and_other_faults_do() -> None:
    """The planner down is a `fault` event that stops nothing (docs/api.md): a task running
    goes on; a fault of the arm ends it."""
    m = Model(robot="arm1", where="x", alive=True)
    m.run = TaskRun([("to A", (30.0, 0.0, 40.0), None)], motion_id="m1")
    line = m.apply_event(event("fault", code="planner", message="the planner is down: ..."))
    assert m.run is not None and "FAULT planner" in line.plain
    m.apply_event(event("fault", code="following_error", message="axis 3"))
    assert m.run is None


def test_refusal_keeps_its_message_and_progress_follows_homing_then_motion() -> None:
    m = Model(robot="arm1", where="x", alive=True)
    line = m.apply_reply(
        "move to start",
        Reply(ok=False, error=ErrorInfo(code="busy", message="homing in progress (2 of 6 steps)")),
        1000.0,
    )
    assert m.refusal == "move to start refused (busy): homing in progress (2 of 6 steps)"
    assert line.plain.endswith(m.refusal)
    m.apply_state(state("homing"))
    m.apply_event(event("homing_progress", step="3", index=3, total=6))
    assert m.progress() == ("homing step 3/6", 0.5)
    m.apply_state(state("moving", 2, motion=MotionInfo(id="m1", progress=0.25), tcp_cm=(1, 2, 3)))
    assert m.progress() == ("motion m1", 0.25) and m.homing is None
    assert m.executed == [(1.0, 2.0, 3.0)]
    m.apply_reply("move", Reply(ok=True), 1001.0)
    assert m.refusal is None


def test_other_robots_are_listed_but_only_ours_is_followed() -> None:
    m = Model(robot="arm1", where="x")
    assert m.set_alive("arm2", True, 1.0) is None
    assert m.robots == {"arm2"} and not m.alive
    m.set_alive("arm1", True, 2.0)
    assert m.alive and m.robots == {"arm1", "arm2"}


# ---------------------------------------------------------------- feed and wire


class _Sink:
    def __init__(self) -> None:
        self.got: list[str] = []

    def feed_state(self, state: State) -> None:
        self.got.append(f"state {state.mode}")

    def feed_event(self, event: Event) -> None:
        self.got.append(f"event {event.kind}")

    def feed_alive(self, robot: str, alive: bool, stamp: float) -> None:
        self.got.append(f"alive {robot} {alive}")

    def feed_reply(self, what: str, reply: Reply, stamp: float) -> None:
        self.got.append(f"reply {what} {reply.ok}")


def test_the_recording_replays_in_order() -> None:
    items = read_items(REPO / "tests" / "data" / "tui_case2.jsonl")
    sink = _Sink()
    for item in items:
        deliver(sink, item)
    assert "alive arm1 True" in sink.got[:3]
    assert "reply plan start → goal True" in sink.got and sink.got[-1] == "state estop"
    with pytest.raises(ValueError, match="unknown recorded item"):
        deliver(sink, Item(0.0, "nonsense", {}))


async def test_a_recorded_feed_refuses_requests_with_a_reason() -> None:
    feed = RecordedFeed([])
    reply = await feed.estop()
    assert not reply.ok and reply.error is not None and "recording" in reply.error.message


def test_robot_of_alive_key() -> None:
    assert robot_of_alive_key("labvolt/arm2/alive") == "arm2"
    assert robot_of_alive_key("labvolt/arm2/state") is None
    assert robot_of_alive_key("labvolt//alive") is None
    assert robot_of_alive_key("other/arm2/alive") is None


def test_estop_shows_at_once_and_only_until_the_reset() -> None:
    """The daemon's `estop` event (or its ok) shows ESTOP before the next tick's state; a state
    published before the latch does not hide it; the reset (or a later state) does."""
    m = Model(robot="arm1", where="x", alive=True)
    m.apply_state(state("moving", 1))  # stamp 1001
    m.apply_event(EstopEvent(seq=2, stamp=1001.05, details=EstopDetails(source="cmd/estop")))
    assert m.mode == "estop" and m.banner() is not None
    m.apply_state(state("moving", 1))  # sent just before the latch, arriving after it
    assert m.mode == "estop"
    m.apply_event(ResetEvent(seq=3, stamp=1003.0))
    m.apply_state(state("idle", 3))
    assert m.mode == "idle" and m.banner() is None
    m.apply_reply("e-stop", Reply(ok=True), 1004.0)
    assert m.mode == "estop"
    m.apply_state(state("idle", 5))  # 1005: a reset we never heard of
    assert m.mode == "idle"


def test_tui_and_demo_are_subcommands(capsys: pytest.CaptureFixture[str]) -> None:
    import socket

    from cli.commands.demo import port_in_use
    from cli.main import build_parser, main

    args = build_parser().parse_args(["tui", "--robot", "arm2", "--replay", "x.jsonl"])
    assert args.robot == "arm2" and str(args.replay) == "x.jsonl"
    assert build_parser().parse_args(["demo"]).endpoint == "tcp/127.0.0.1:7447"
    with socket.socket() as s:  # a port something listens on: the demo refuses to start
        s.bind(("127.0.0.1", 0))
        s.listen()
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        assert port_in_use(endpoint)
        assert main(["demo", "--endpoint", endpoint]) == 2
    assert "is in use" in capsys.readouterr().err


def test_a_plans_spline_is_drawn_as_its_pieces() -> None:
    """Two cubic pieces joined at (3, 3, 0): the drawn curve passes through the joint point
    and ends at the goal; read as one Bezier curve of all seven points it would not."""
    from tui.model import curve_points

    ctrl = (
        (0.0, 0, 0),
        (0.0, 2, 0),
        (1.0, 3, 0),
        (3.0, 3, 0),
        (6.0, 3, 0),
        (6.0, 0, 0),
        (6.0, -3, 0),
    )
    drawn = curve_points(ctrl, 3, 401)
    assert np.allclose(drawn[200], ctrl[3]) and np.allclose(drawn[-1], ctrl[-1])
    one_curve = curve_points(ctrl, None, 401)
    assert not np.allclose(one_curve[200], ctrl[3])


def test_a_refusal_says_which_key_to_press_and_names_the_start() -> None:
    """The daemon tells any client what to send; the operator is told what to press, and the
    leg to the task's start calls its target the start (the daemon calls it the goal)."""
    m = Model(robot="arm1", where="x", alive=True)
    unhomed = ErrorInfo(code="not_homed", message="not homed yet; send home first")
    m.apply_reply("move to start", Reply(ok=False, error=unhomed), 1000.0)
    assert m.refusal == "move to start refused (not_homed): not homed yet; press h to home first"
    far = ErrorInfo(
        code="unreachable",
        message="the goal (900, 0, 30) cm is out of reach at every tool pitch (...)",
    )
    m.apply_reply("plan to start", Reply(ok=False, error=far), 1001.0)
    assert m.refusal is not None and "the start (900, 0, 30) cm is out of reach" in m.refusal
    m.apply_reply("move start → goal", Reply(ok=False, error=far), 1002.0)
    assert m.refusal is not None and "the goal (900, 0, 30)" in m.refusal
    fault = ErrorInfo(code="fault", message="fault (limit): base switch; reset")
    m.apply_reply("jog base +2°", Reply(ok=False, error=fault), 1003.0)
    assert m.refusal is not None and m.refusal.endswith("base switch; press r to reset")
    m.apply_event(event("reset"))  # what it was refused for is cleared with the latch
    assert m.refusal is None
    line = m.apply_reply("reset", Reply(ok=True, cleared=False), 1004.0)
    assert line.plain.endswith("reset: nothing was latched")


def test_a_start_or_goal_out_of_reach_is_said_with_why() -> None:
    from drivers.labvolt5250.model import ArmModel
    from tui.model import reach_problem

    arm = ArmModel()
    assert reach_problem(arm, (45.087, 16.498, 25.399), None) is None  # case 2's start
    assert reach_problem(arm, (21.62, -27.067, 20.614), -90.0) is None  # case 2's goal, down
    far = reach_problem(arm, (900.0, 0.0, 30.0), None)
    assert far is not None and "out of the arm's reach at every tool pitch" in far
    assert "900.0 cm from the base axis" in far
    pitched = reach_problem(arm, (90.0, 0.0, 30.0), -90.0)
    assert pitched is not None and "pitched at -90 deg" in pitched


def test_after_a_motion_the_tui_says_what_it_executed_against_its_plan() -> None:
    """As `labvolt report` does, from what `state` told: the tool points' path, its time, the
    plan of this TUI's own move, and the clearance to the scene's spheres."""
    m = Model("arm1", "tcp/x", task=Task.load(REPO / "scenes" / "paper_case1.toml"))
    plan = {
        "control_points_cm": [[30.0, 0.0, 40.0], [40.0, 0.0, 40.0]], "length_cm": 10.0,
        "duration_s": 2.0, "min_clearance_cm": 5.0, "arm_clearance_cm": 4.0, "plan_time_s": 0.01,
    }  # fmt: skip
    m.apply_reply("move", Reply.model_validate({"ok": True, "motion_id": "m1", "plan": plan}), 999)
    for k in range(11):  # 1 cm a tick along x
        motion = MotionInfo(id="m1", progress=k / 10)
        m.apply_state(state("moving", seq=k + 1, tcp_cm=(30.0 + k, 0.0, 40.0), motion=motion))
    details = {"motion_id": "m1", "counts": [0] * 6}
    done = parse_event({"seq": 2, "stamp": 1012.0, "kind": "motion_done", "details": details})
    line = m.apply_event(done).plain  # the first state's stamp is 1001: 11 s later
    assert "motion m1 done: executed 10.00 cm in 11.00 s (planned 10.00 cm, 2.00 s)" in line, line
    assert "clearance" in line
    assert m.traced is None and "m1" not in m.plans
