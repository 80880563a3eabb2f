"""`labvolt daemon (--port DEVICE | --fake)`: run the controller daemon until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

HELP = "run the daemon that owns the arm's serial link and serves it over Zenoh"


def add_arguments(p: argparse.ArgumentParser) -> None:
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--port", help="serial device of the controller, e.g. /dev/ttyUSB0")
    where.add_argument("--fake", action="store_true", help="start the fake robot (child process)")
    p.add_argument("--config", type=Path, help="TOML settings file (see labvolt.toml)")
    p.add_argument("--robot", help="robot id: Zenoh prefix labvolt/<robot>/")
    p.add_argument("--listen", action="append", help="Zenoh endpoint to listen on (repeatable)")
    p.add_argument("--connect", action="append", help="Zenoh endpoint to connect to (repeatable)")
    p.add_argument("--zenoh-config", type=Path, help="a standard Zenoh JSON5 config file")
    p.add_argument("--journal", type=Path, help="journal file (JSON lines)")
    p.add_argument("--log-file", type=Path, help="log file (JSON lines)")
    p.add_argument("--rate", type=float, help="control rate in Hz")
    p.add_argument("--scene", type=Path, help="scene TOML whose obstacles the daemon starts with")
    p.add_argument("--fake-scene", type=Path, help="scene for the fake robot (default: --scene)")
    p.add_argument("--fake-record", type=Path, help="the fake robot's JSON-lines record")
    p.add_argument("--fake-baud", type=int, default=None, help="fake robot pacing (default: baud)")


def run(args: argparse.Namespace) -> int:
    # until the event loop takes over SIGINT/SIGTERM, both unwind through the `finally`
    # below (which stops a --fake child) instead of killing the process on the spot
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        return _run(args)
    except KeyboardInterrupt:
        return 130


def _run(args: argparse.Namespace) -> int:
    from daemon.config import ConfigError, default_data_dir, load_config
    from daemon.logging import configure
    from planner.scene import SceneError, load_scene

    try:
        cfg = load_config(
            args.config,
            robot=args.robot,
            journal=args.journal,
            log_file=args.log_file,
            **{
                "control.rate_hz": args.rate,
                "zenoh.listen": args.listen,
                "zenoh.connect": args.connect,
                "zenoh.config_file": args.zenoh_config,
                "planner.scene": args.scene,
            },
        )
        # a scene file is one format with one parser; the daemon takes its obstacles
        obstacles = load_scene(cfg.planner.scene).obstacles if cfg.planner.scene else ()
    except (ConfigError, SceneError) as exc:
        print(f"labvolt daemon: {exc}", file=sys.stderr)
        return 2
    configure(cfg.log_file or default_data_dir() / "daemon.log", cfg.log_level)
    from daemon.supervise_fake import FakeChild, FakeStartError, fake_settings

    fake: FakeChild | None = None
    port = args.port
    if args.fake:
        try:
            fake = FakeChild.start(
                scene=args.fake_scene or cfg.planner.scene,
                record=args.fake_record,
                baud=cfg.serial.baud if args.fake_baud is None else args.fake_baud,
                settings=fake_settings(cfg.controller),
            )
        except FakeStartError as exc:
            print(f"labvolt daemon: {exc}", file=sys.stderr)
            return 2
        port = str(fake.link)
    elif not Path(port).exists():
        print(f"labvolt daemon: serial port {port} does not exist", file=sys.stderr)
        return 2
    try:
        return _serve(cfg, port, obstacles)
    finally:
        if fake is not None:
            fake.stop()


def _serve(cfg: object, port: str, obstacles: tuple[object, ...]) -> int:
    import asyncio

    from daemon.service import Daemon

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await Daemon(cfg, port, obstacles).run(stop)  # type: ignore[arg-type]

    asyncio.run(main())
    return 0
