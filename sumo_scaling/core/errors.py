"""Errors raised for bad user input."""

from __future__ import annotations

import os
from pathlib import Path


class InputError(ValueError):
    """Bad input (file, column, row or parameter); the CLI prints it as one line and exits 2."""


def require_file(path: str | os.PathLike, what: str) -> Path:
    """Return ``path`` as a Path, or raise InputError if it is not an existing file."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} not found: {p}")
    return p


class SumoError(RuntimeError):
    """SUMO failed while running; the CLI prints SUMO's message as one line and exits 1."""
