"""Logging set-up shared by every service and command."""

from __future__ import annotations

import logging
import os
import sys
import types
from typing import TextIO


class StderrHandler(logging.StreamHandler[TextIO]):
    """Writes to `sys.stderr` as it is when a record comes, not when the handler was made:
    a command run in-process after another (a test's captured stderr, closed since) would
    otherwise log into a closed file."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, _: TextIO) -> None:
        pass


def setup_logging(name: str, level: str | None = None) -> logging.Logger:
    level = level or os.environ.get("SURFPATH_LOG", "INFO")
    logging.basicConfig(
        level=level.upper(),
        format=f"%(asctime)s.%(msecs)03d {name} %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        handlers=[StderrHandler()],
        force=True,
    )
    logger = logging.getLogger(name)

    # so that a crash is in the prefixed log, not bare stderr
    def _log_uncaught(kind: type[BaseException], value: BaseException,
                      tb: types.TracebackType | None) -> None:
        logger.critical("uncaught %s: %s", kind.__name__, value, exc_info=(kind, value, tb))

    sys.excepthook = _log_uncaught
    return logger
