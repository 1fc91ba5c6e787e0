"""Progress bars and status lines on stderr, closed whatever happens inside them."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager

#: Seconds a step runs before its bar shows.
DELAY_S = 0.5


class _Silent:
    def update(self, n: int = 1) -> None:
        pass


@contextmanager
def progress_bar(enabled: bool, desc: str, unit: str, total: int | None = None) -> Iterator:
    """A tqdm bar (or a silent stand-in) that is cleared when the block ends or raises, so that
    an error message printed after it stands on a line of its own; shown from :data:`DELAY_S`
    on, so that a step done sooner leaves no line in a log."""
    if not enabled:
        yield _Silent()
        return
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit=unit, leave=False, delay=DELAY_S)
    try:
        yield bar
    finally:
        bar.close()


def status(enabled: bool, message: str) -> None:
    """One line on stderr for a step that shows no bar."""
    if enabled:
        print(message, file=sys.stderr, flush=True)
