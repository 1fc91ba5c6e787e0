"""One logger for the tool's warnings (``sumo_scaling``), and Python warnings routed into it, so
that a log reads as whole lines ``sumo-scaling: warning: …``."""

from __future__ import annotations

import logging
import sys
import warnings

LOGGER = logging.getLogger("sumo_scaling")


def warn(message: str) -> None:
    """A warning for the user: a line on stderr under the command line, a log record in a
    notebook."""
    LOGGER.warning(message)


class _Stderr(logging.StreamHandler):
    """A handler that writes to whatever ``sys.stderr`` is when a record comes."""

    def __init__(self) -> None:
        super().__init__()
        self.setFormatter(_Line())

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


class _Line(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return f"sumo-scaling: {record.levelname.lower()}: {record.getMessage()}"


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    LOGGER.warning(f"{message} ({category.__name__} in {filename}:{lineno})")


def log_to_stderr() -> None:
    """The command line's logging: warnings as one line each on stderr, Python's warnings of
    the libraries included."""
    if not any(isinstance(h, _Stderr) for h in LOGGER.handlers):
        LOGGER.addHandler(_Stderr())
        LOGGER.propagate = False
    LOGGER.setLevel(logging.WARNING)
    warnings.showwarning = _show_warning
