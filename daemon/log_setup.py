"""structlog set-up: JSON lines to a file (for machines), readable lines on a terminal (for
people), but only while the daemon is the terminal's foreground job.

A daemon started in the background (`labvolt daemon --fake &`) shares its terminal with the
clients drawing their progress bars there: its log lines would land among them. So each
record is shown on the terminal only if, at that moment, the process is in the terminal's
foreground process group (`fg` brings the lines back, Ctrl-Z + `bg` sends them away again);
`terminal=True` (the daemon's `-v`) shows every record on stderr whatever it is.
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import TextIO

import structlog


def in_foreground(stream: TextIO) -> bool:
    """True if `stream` is a terminal whose foreground process group is this process's."""
    try:
        fd = stream.fileno()
        return os.isatty(fd) and os.tcgetpgrp(fd) == os.getpgrp()
    except (OSError, ValueError):  # not a terminal, not our controlling terminal, closed
        return False


class ForegroundOnly(logging.Filter):
    """Lets a record through to the terminal only while this process is its foreground job
    (one ioctl a record: decided again at every line, so `fg` and `bg` take effect at once)."""

    def __init__(self, stream: TextIO) -> None:
        super().__init__()
        self.stream = stream

    def filter(self, record: logging.LogRecord) -> bool:
        return in_foreground(self.stream)


def configure(log_file: Path | None, level: str = "info", terminal: bool = False) -> None:
    """Log to `log_file` (JSON lines) and to stderr: always if `terminal`, else only while
    stderr is a terminal and this process is its foreground job."""
    lvl = getattr(logging, level.upper())
    handlers: list[logging.Handler] = []
    if log_file is not None:
        log_file.parent.mkdir(parents=True, exist_ok=True)
        fh = logging.FileHandler(log_file, encoding="utf-8")
        fh.setFormatter(
            structlog.stdlib.ProcessorFormatter(processor=structlog.processors.JSONRenderer())
        )
        handlers.append(fh)
    if terminal or sys.stderr.isatty():
        ch = logging.StreamHandler(sys.stderr)
        colours = sys.stderr.isatty()
        ch.setFormatter(
            structlog.stdlib.ProcessorFormatter(
                processor=structlog.dev.ConsoleRenderer(colors=colours)
            )
        )
        if not terminal:
            ch.addFilter(ForegroundOnly(sys.stderr))
        handlers.append(ch)
    root = logging.getLogger()
    root.handlers[:] = handlers
    root.setLevel(lvl)
    structlog.configure(
        processors=[
            structlog.stdlib.add_log_level,
            structlog.processors.TimeStamper(fmt="iso"),
            structlog.processors.format_exc_info,
            structlog.stdlib.ProcessorFormatter.wrap_for_formatter,
        ],
        logger_factory=structlog.stdlib.LoggerFactory(),
        wrapper_class=structlog.stdlib.BoundLogger,
        cache_logger_on_first_use=True,
    )
