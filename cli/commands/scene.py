"""`labvolt scene show | set FILE | clear`: the obstacles the daemon plans in."""

from __future__ import annotations

import argparse
from pathlib import Path

from cli.commands import common

HELP = "show, set (from a scene file) or clear the daemon's obstacles"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = common.epilog(
        "labvolt scene show",
        "labvolt scene set scenes/paper_case2.toml   # its obstacles (start and goal unused)",
        "labvolt scene clear",
    )
    p.add_argument("action", choices=("show", "set", "clear"), help="what to do")
    p.add_argument("file", nargs="?", type=Path, help="with set: a scene file (docs/scenes.md)")
    common.add_connection(p)


def run(args: argparse.Namespace) -> int:
    from daemon.wire.schema import SceneMessage

    if (args.action == "set") != (args.file is not None):
        return common.fail(
            "scene", "give a scene FILE with set, and only with set", common.EXIT_USAGE
        )
    request = SceneMessage(obstacles=())
    if args.action == "set":
        from planner.scene import SceneError, load_scene

        try:
            scene = load_scene(args.file)
        except SceneError as exc:
            return common.fail("scene", str(exc), common.EXIT_USAGE)
        request = SceneMessage.of_arrays(scene.obstacles.centers_cm, scene.obstacles.diameters_cm)
    with common.connect(args, "scene") as client:
        if args.action == "show":
            reply = client.scene(timeout=args.timeout)
        else:
            reply = client.set_scene(request, timeout=args.timeout)
    if args.json:
        print(reply.model_dump_json(exclude_none=True))
    if not reply.ok:
        return common.refused("scene", reply.error)
    if not args.json:
        print(show_scene(reply.scene, reply.scene_version))
    return common.EXIT_OK


def show_scene(scene: object, version: int | None) -> str:
    obstacles = getattr(scene, "obstacles", ())
    lines = [f"scene version {version}: {len(obstacles)} obstacles"]
    for i, o in enumerate(obstacles, start=1):
        x, y, z = o.center_cm
        lines.append(f"  {i}: centre ({x:g}, {y:g}, {z:g}) cm, diameter {o.diameter_cm:g} cm")
    return "\n".join(lines)
