"""structlog set-up: JSON lines to a file (for machines), readable lines on a TTY (for people)."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import structlog


def configure(log_file: Path | None, level: str = "info") -> None:
    lvl = getattr(logging, level.upper())
    handlers: list[logging.Handler] = []
    if log_file is not None:
        log_file.parent.mkdir(parents=True, exist_ok=True)
        fh = logging.FileHandler(log_file, encoding="utf-8")
        fh.setFormatter(
            structlog.stdlib.ProcessorFormatter(processor=structlog.processors.JSONRenderer())
        )
        handlers.append(fh)
    if sys.stderr.isatty():
        ch = logging.StreamHandler(sys.stderr)
        ch.setFormatter(
            structlog.stdlib.ProcessorFormatter(processor=structlog.dev.ConsoleRenderer())
        )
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
