"""`labvolt task FILE`: run a task file (docs/tasks.md) in the daemon and follow it, a line a
leg; the exit status is its outcome. The file is read and judged here first (its types, its
points, the steps' lines), then whole by the daemon against the arm and the scene before
anything moves. Ctrl-C stops the arm (cmd/stop), which ends the task where it is."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

from cli.commands import common

if TYPE_CHECKING:
    from cli.commands.waiting import Outcome
    from daemon.wire.events import Event, TaskStepDetails

HELP = "run a task file (pick and place, taught points) in the daemon and follow it"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = common.epilog(
        "labvolt task scenes/pick_place_case1.toml",
        "labvolt task scenes/pick_place_case1.toml --json   # a JSON line a leg, then its end",
    )
    p.add_argument("file", type=Path, help="a task file (docs/tasks.md)")
    p.add_argument(
        "--wait-timeout", type=float, default=3600.0, help="seconds to follow the task at most"
    )
    common.add_connection(p)


def run(args: argparse.Namespace) -> int:
    from cli.commands.waiting import Outcome, Watcher, outcome_line
    from daemon.task_file import TaskFileError, load_task
    from daemon.wire.events import TaskEndedEvent, TaskStepEvent
    from daemon.wire.points import PointsReply

    with common.connect(args, "task", controller=True) as client:
        listed = client.request("cmd/points", None, timeout=args.timeout)
        taught = [p.name for p in listed.points or []] if isinstance(listed, PointsReply) else []
        try:
            task = load_task(args.file, taught)
        except TaskFileError as exc:
            return common.fail("task", str(exc), common.EXIT_USAGE)
        watcher = Watcher(client)  # before the request: no leg can slip past
        reply = client.request("cmd/task", task, timeout=args.timeout)
        if not reply.ok or reply.run_id is None:
            if args.json:
                print(reply.model_dump_json(exclude_none=True), flush=True)
            return common.refused("task", reply.error)
        run_id = reply.run_id

        def judge(e: Event) -> Outcome | None:
            match e:
                case TaskStepEvent(details=d) if d.run_id == run_id:
                    _show_step(d, args.json)
                case TaskEndedEvent(details=d) if d.run_id == run_id:
                    if args.json:
                        print(e.model_dump_json(), flush=True)
                    if d.outcome == "done":
                        return Outcome(common.EXIT_OK, f"task {d.name}: done ({d.of} legs)")
                    why = (
                        f"aborted at step {d.step} ({d.legs_done} of {d.of} legs done): {d.reason}"
                    )
                    return Outcome(common.EXIT_FAILED, f"task {d.name}: {why}")
                case _:
                    pass
            return None

        if not args.json:
            print(f"task {task.name}: run {run_id}", flush=True)
        outcome = watcher.wait(judge, lambda _e, _s: None, args.wait_timeout, "task")
    if args.json:
        return outcome.status
    return outcome_line("task", outcome)


def _show_step(d: TaskStepDetails, as_json: bool) -> None:
    """A leg as it ended (its start is not said: one line a leg)."""
    if d.outcome == "started":
        return
    if as_json:
        print(json.dumps(d.model_dump(mode="json")), flush=True)
        return
    why = f": {d.reason}" if d.reason else ""
    print(f"  leg {d.index}/{d.of} {d.action:7} {d.where}: {d.outcome}{why}", flush=True)
