"""`labvolt tui`: the operator's terminal UI (tui/), a Zenoh client of a running daemon."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "the operator's terminal UI: live state, scene and path views, plan, run, jog, e-stop"
REPO_SCENES = Path(__file__).resolve().parents[2] / "scenes"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cli.commands.common import add_endpoints, epilog

    p.epilog = epilog(
        "labvolt tui",
        "labvolt tui --scene scenes/paper_case2.toml",
        "labvolt tui --robot arm2 --connect tcp/10.0.0.5:7447",
        "labvolt tui --lab --zenoh-config operator.json5   # every arm behind the lab's router",
        "labvolt tui --replay session.jsonl   # a --record file, no daemon",
    )
    add_endpoints(p)
    p.add_argument("--scene", type=Path, help="scene file to load (docs/scenes.md)")
    p.add_argument("--record", type=Path, help="append every message received to FILE (JSON lines)")
    p.add_argument(
        "--replay", type=Path, help="play a --record file instead of connecting (no daemon)"
    )
    p.add_argument(
        "--lab",
        action="store_true",
        help="start in the lab view: every arm on the network, one row each (l toggles)",
    )


def scene_dirs(scene: Path | None) -> list[Path]:
    """Where the scene dialog lists files: the loaded one's folder, ./scenes, the repo's."""
    dirs = [scene.parent] if scene is not None else []
    return [*dirs, Path("scenes"), REPO_SCENES]


def run(args: argparse.Namespace) -> int:
    from planner.scene import SceneError
    from tui.app import LabvoltApp
    from tui.feed import Feed, RecordedFeed, ZenohFeed
    from tui.model import Task

    task = None
    if args.scene is not None:
        try:
            task = Task.load(args.scene)
        except SceneError as exc:
            print(f"labvolt tui: {exc}", file=sys.stderr)
            return 2
    feed: Feed
    if args.replay is not None:
        try:
            feed = RecordedFeed.from_file(args.replay, args.robot)
        except (OSError, ValueError) as exc:
            print(f"labvolt tui: cannot replay {args.replay}: {exc}", file=sys.stderr)
            return 2
    else:
        feed = ZenohFeed(args.robot, args.connect, args.listen, args.zenoh_config, args.record)
    LabvoltApp(
        feed,
        task,
        live=args.replay is None,
        scene_dirs=scene_dirs(args.scene),
        start_in_lab=args.lab,
    ).run()
    return 0
