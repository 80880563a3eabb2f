"""`labvolt daemon (--port DEVICE | --fake)`: run the controller daemon until SIGINT/SIGTERM.

Before it touches the arm it makes sure it is the only daemon for its robot: its Zenoh
endpoint must be free and nothing may answer on `labvolt/<robot>/alive` (a second daemon on
the same arm would fight the first over the serial line). Then it says, on stderr, in one
short block, where everything is.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path
from typing import IO, TYPE_CHECKING

from cli.commands.common import (
    EXIT_ALREADY_RUNNING,
    EXIT_USAGE,
    epilog,
    robot_id,
)

if TYPE_CHECKING:
    import zenoh

    from daemon.config import DaemonConfig
    from daemon.zenoh_security import Exposure
    from planner.scene import Obstacles

HELP = "run the daemon that owns the arm's serial link and serves it over Zenoh"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = epilog(
        "labvolt daemon --fake --scene scenes/paper_case1.toml   # an emulated arm",
        "labvolt daemon --port /dev/ttyUSB0 --config labvolt.toml",
    )
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--port", help="serial device of the controller, e.g. /dev/ttyUSB0")
    where.add_argument("--fake", action="store_true", help="start the fake robot (child process)")
    p.add_argument("--config", type=Path, help="TOML settings file (see labvolt.toml)")
    p.add_argument(
        "--robot",
        type=robot_id,
        help="robot id: Zenoh prefix labvolt/<robot>/ (default: $LABVOLT_ROBOT, else the "
        "--config file's robot, else arm1)",
    )
    p.add_argument("--listen", action="append", help="Zenoh endpoint to listen on (repeatable)")
    p.add_argument("--connect", action="append", help="Zenoh endpoint to connect to (repeatable)")
    p.add_argument(
        "--zenoh-config",
        type=Path,
        help="a standard Zenoh JSON5 config file (mode, endpoints, credentials, TLS: "
        "deploy/, docs/security.md); it wins over --listen/--connect",
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="listen beyond loopback even where nobody must log in (anyone who reaches the "
        "endpoint could move the arm): refused without this flag",
    )
    p.add_argument(
        "--journal", type=Path, help="journal file (default: ~/.local/state/labvolt/<robot>/)"
    )
    p.add_argument("--log-file", type=Path, help="log file (default: next to the journal)")
    p.add_argument(
        "--log-level", choices=("debug", "info", "warning", "error"), help="(default info)"
    )
    p.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="log to stderr too, at debug level, even in the background or piped (without "
        "it the log goes to the terminal only while the daemon is the foreground job)",
    )
    p.add_argument(
        "--rate",
        type=float,
        help="control rate in Hz (default 10): at least one tick per control.start_timeout_s, "
        "at most what 90 %% of the link carries",
    )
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
    from daemon.config import ConfigError, load_config, with_scene_table
    from daemon.log_setup import configure
    from daemon.points import PointsFile, PointsFileError
    from daemon.realtime import renice_this_thread
    from planner.scene import Obstacles, SceneError, TooManyObstacles, load_scene

    try:
        cfg = load_config(
            args.config,
            robot=args.robot,
            journal=args.journal,
            log_file=args.log_file,
            log_level="debug" if args.verbose else args.log_level,
            **{
                "control.rate_hz": args.rate,
                "zenoh.listen": args.listen,
                "zenoh.connect": args.connect,
                "zenoh.config_file": args.zenoh_config,
                "planner.scene": args.scene,
            },
        )
        # a scene file is one format with one parser; the daemon takes its obstacles and
        # its table (which the fake robot it starts is given too), as many as `cmd/scene`
        # may set
        obstacles = Obstacles.none()
        most = cfg.api.max_obstacles
        if cfg.planner.scene:
            scene = load_scene(cfg.planner.scene, most)
            obstacles = scene.obstacles
            cfg = with_scene_table(cfg, scene.table_z_cm, cfg.planner.scene)
        if args.fake and args.fake_scene:  # the fake robot's own: refused here, not by it
            load_scene(args.fake_scene, most)
        check_start(args, cfg)
        PointsFile(cfg.points_path)  # a points file it cannot read: refused, never overwritten
    except TooManyObstacles as exc:
        print(f"labvolt daemon: {exc} (api.max_obstacles)", file=sys.stderr)
        return EXIT_USAGE
    except (ConfigError, SceneError, PointsFileError) as exc:
        print(f"labvolt daemon: {exc}", file=sys.stderr)
        return EXIT_USAGE
    lock = _robot_lock(cfg)
    if isinstance(lock, int):
        return lock
    # the process's own set-up, before any other thread exists (they inherit the niceness)
    nice = renice_this_thread(cfg.control.process_nice)
    sys.setswitchinterval(cfg.control.gil_switch_interval_s)
    opened = _open_alone(cfg, args.insecure)
    if isinstance(opened, int):
        return opened
    session, seen = opened
    try:
        configure(cfg.log_path, cfg.log_level, terminal=args.verbose)
        if open_to_all := seen.unauthenticated_beyond_loopback():
            import structlog

            structlog.get_logger("daemon").warning("insecure_listener", endpoints=open_to_all)
        return _with_controller(args, cfg, obstacles, (session, seen), nice)
    finally:
        session.close()  # type: ignore[no-untyped-call]


def check_start(args: argparse.Namespace, cfg: DaemonConfig) -> None:
    """The start-up checks of what the daemon was told, before it starts anything (no lock,
    no Zenoh session, no fake robot): its serial port, and every file it would write.
    Raises ConfigError with one line naming the problem."""
    from daemon.config import ConfigError, check_writable

    if not args.fake:
        problem = serial_port_problem(args.port)
        if problem is not None:
            raise ConfigError(problem)
    if args.fake and args.fake_record is not None:
        check_writable(args.fake_record, "--fake-record", make_parents=False)
    check_writable(cfg.journal_path, "journal")
    check_writable(cfg.log_path, "log_file")


def serial_port_problem(port: str) -> str | None:
    """Why `port` cannot be the controller's serial line, or None: it must exist, be a
    terminal character device (not a directory, a regular file or /dev/null) that this user
    may open, and no other process may hold it. The driver opens its port `exclusive`
    (pyserial's flock), so a second daemon on it would sit disconnected for ever; the lock
    is tried here and let go at once, for the driver to take."""
    import fcntl
    import stat

    try:
        mode = os.stat(port).st_mode
    except FileNotFoundError:
        return f"serial port {port} does not exist"
    except OSError as exc:
        return f"serial port {port}: {exc.strerror}"
    if not stat.S_ISCHR(mode):
        kinds = {stat.S_IFDIR: "a directory", stat.S_IFREG: "a regular file"}
        kind = kinds.get(stat.S_IFMT(mode), "a block device, a FIFO or a socket")
        return f"serial port {port} is {kind}, not a character device"
    try:
        fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError as exc:
        return f"cannot open serial port {port}: {exc.strerror}"
    try:
        if not os.isatty(fd):
            return f"{port} is a character device but not a serial port (not a terminal)"
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return (
                f"serial port {port} is held by another process ({_lock_holder(port)}): "
                "stop it first (another daemon on the same controller would fight it)"
            )
    finally:
        os.close(fd)  # lets the lock go
    return None


def _lock_holder(port: str) -> str:
    """Who holds the flock on `port`, from /proc/locks: 'pid N: its command line', else
    'unknown pid'."""
    st = os.stat(port)
    inode = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    try:
        lines = Path("/proc/locks").read_text().splitlines()
    except OSError:
        return "unknown pid"
    for line in lines:
        fields = line.split()  # "1: FLOCK  ADVISORY  WRITE 6342 00:1b:3 0 EOF"
        if "FLOCK" in fields and "->" not in fields and inode in fields:
            pid = fields[fields.index(inode) - 1]
            try:
                raw = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                return f"pid {pid}"
            command = " ".join(raw.decode(errors="replace").split("\0")).strip()
            return f"pid {pid}: {command[:80]}" if command else f"pid {pid}"
    return "unknown pid"


def _robot_lock(cfg: DaemonConfig) -> IO[bytes] | int:
    """This robot's lock file, held (flock) until the process ends; or the exit status.

    Two daemons for one robot on one machine would share its journal and fight over its
    serial line, whether or not their Zenoh sessions can see each other."""
    import fcntl

    from daemon.config import state_dir

    path = state_dir(cfg.robot) / "daemon.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    f = path.open("ab")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        print(
            f"labvolt daemon: a daemon for robot {cfg.robot!r} is already running on this "
            f"machine ({path} is locked): stop it first, or give this one another --robot",
            file=sys.stderr,
        )
        return EXIT_ALREADY_RUNNING
    return f


def _open_alone(cfg: DaemonConfig, insecure: bool) -> tuple[zenoh.Session, Exposure] | int:
    """The daemon's Zenoh session and what it exposes, or the exit status and a line saying
    why not: among the reasons, a listener beyond loopback where nobody must log in, unless
    `insecure` (docs/security.md)."""
    import zenoh

    from daemon.wire.api_table import ALIVE
    from daemon.wire.keys import make_zenoh_config, prefix
    from daemon.zenoh_security import exposure

    z = cfg.zenoh
    try:
        conf = make_zenoh_config(z.mode, z.listen, z.connect, z.config_file, z.multicast_scouting)
    except zenoh.ZError as exc:
        print(f"labvolt daemon: {z.config_file}: {str(exc).splitlines()[0]}", file=sys.stderr)
        return EXIT_USAGE
    seen = exposure(conf)
    open_to_all = seen.unauthenticated_beyond_loopback()
    if open_to_all and not insecure:
        print(
            f"labvolt daemon: refusing to listen on {', '.join(open_to_all)} without "
            "authentication: anyone who reaches it could move the arm. Listen on loopback "
            "only, connect to a router with access control (--zenoh-config, deploy/), give "
            "the daemon's own Zenoh config usrpwd or mutual TLS (docs/security.md), or pass "
            "--insecure",
            file=sys.stderr,
        )
        return EXIT_USAGE
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        text = str(exc)
        if "in use" in text or "AddrInUse" in text:
            print(
                f"labvolt daemon: cannot listen on {', '.join(z.listen)}: the address is in use "
                "(another daemon? give it another --listen endpoint)",
                file=sys.stderr,
            )
        else:
            print(f"labvolt daemon: Zenoh would not start: {text.splitlines()[0]}", file=sys.stderr)
        return EXIT_USAGE
    key = prefix(cfg.robot) + ALIVE.key
    if any(r.ok is not None for r in session.liveliness().get(key, timeout=1.0)):
        session.close()  # type: ignore[no-untyped-call]
        print(
            f"labvolt daemon: a daemon for robot {cfg.robot!r} is already running ({key} "
            "answers): stop it first, or give this one another --robot",
            file=sys.stderr,
        )
        return EXIT_ALREADY_RUNNING
    return session, seen


def _with_controller(
    args: argparse.Namespace,
    cfg: DaemonConfig,
    obstacles: Obstacles,
    opened: tuple[zenoh.Session, Exposure],
    nice: str | None,
) -> int:
    from cli.fake_child import FakeChild, FakeStartError

    fake: FakeChild | None = None
    port = args.port
    if args.fake:
        try:
            fake = FakeChild.start(
                scene=args.fake_scene or cfg.planner.scene,
                record=args.fake_record,
                baud=cfg.serial.baud if args.fake_baud is None else args.fake_baud,
                controller=cfg.controller,
            )
        except FakeStartError as exc:
            print(f"labvolt daemon: {exc}", file=sys.stderr)
            return EXIT_USAGE
        port = str(fake.link)
    try:
        session, seen = opened
        block = startup_block(
            cfg, port, fake is not None, len(obstacles), nice, seen, verbose=args.verbose
        )
        print(block, file=sys.stderr, flush=True)
        return _serve(cfg, port, obstacles, session)
    finally:
        if fake is not None:
            fake.stop()


def startup_block(
    cfg: DaemonConfig,
    port: str,
    fake: bool,
    n_obstacles: int,
    nice: str | None,
    seen: Exposure | None = None,
    verbose: bool = False,
) -> str:
    """Where everything is, in a few lines a person reads once (`seen`: what the Zenoh
    session really exposes, from its config; else the settings; `verbose`: -v, every log
    line on stderr too)."""
    from daemon.config import link_utilization, tick_rx_bytes, tick_tx_bytes
    from daemon.realtime import realtime_problem

    z = cfg.zenoh
    mode: str = z.mode
    listens, connects = list(z.listen), list(z.connect)
    if seen is not None:
        mode, listens, connects = seen.mode, list(seen.listen), list(seen.connect)
    listen = f"listening on {', '.join(listens)}" if listens else "not listening"
    connect = f", connecting to {', '.join(connects)}" if connects else ""
    zconf = f" (config {z.config_file})" if z.config_file else ""
    out, inn = link_utilization(cfg)
    rt = realtime_problem(cfg.control.realtime_priority)
    controller = f"the fake robot on a pty at {port}" if fake else port
    scene = f", {n_obstacles} obstacles" if n_obstacles else ""
    shown = (
        "on stderr too (-v)" if verbose else "on the terminal in the foreground only (-v: always)"
    )
    lines = [
        f"labvolt daemon: robot {cfg.robot!r} (keys labvolt/{cfg.robot}/...)",
        f"  zenoh      {mode}, {listen}{connect}{zconf}",
        f"  controller {controller}, {cfg.serial.baud} baud{scene}",
        f"  control    {cfg.control.rate_hz:g} Hz: up to {tick_tx_bytes(cfg)} bytes out and "
        f"{tick_rx_bytes(cfg)} in a tick, {max(out, inn):.0%} of the link",
        f"  realtime   {'SCHED_FIFO' if rt is None else rt}; other threads: "
        f"{f'niceness {cfg.control.process_nice}' if nice is None else nice}",
        f"  journal    {cfg.journal_path}",
        f"  log        {cfg.log_path} ({cfg.log_level}); {shown}",
    ]
    if seen is not None:
        lines.insert(2, f"  auth       {seen.auth_words()}")
        if open_to_all := seen.unauthenticated_beyond_loopback():
            lines.append(
                f"  WARNING    listening on {', '.join(open_to_all)} where nobody must log in "
                "(--insecure): anyone who reaches it can move the arm"
            )
    return "\n".join(lines)


def _serve(cfg: DaemonConfig, port: str, obstacles: Obstacles, session: zenoh.Session) -> int:
    import asyncio

    from daemon.service import Daemon

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await Daemon(cfg, port, obstacles, session=session).run(stop)

    asyncio.run(main())
    return 0
