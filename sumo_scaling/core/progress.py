"""Progress bars and status lines on stderr, closed whatever happens inside them."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

#: Seconds a step runs before its bar shows.
DELAY_S = 0.5
#: Seconds between progress lines where stderr is not a terminal (a log file).
LOG_EVERY_S = 10.0


class _Silent:
    def update(self, n: int = 1) -> None:
        pass


class _LogLines:
    """Progress as a plain line every :data:`LOG_EVERY_S` seconds, for a log."""

    def __init__(self, desc: str, unit: str, total: int | None) -> None:
        self.desc, self.unit, self.total, self.n = desc, unit, total, 0
        self.last = time.monotonic()

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self.last >= LOG_EVERY_S:
            self.last = now
            of = f"/{self.total}" if self.total else ""
            print(f"{self.desc}: {self.n}{of}{self.unit}", file=sys.stderr, flush=True)


@contextmanager
def progress_bar(enabled: bool, desc: str, unit: str, total: int | None = None) -> Iterator:
    """A tqdm bar (or a silent stand-in) that is cleared when the block ends or raises, so that
    an error message printed after it stands on a line of its own; shown from :data:`DELAY_S`
    on. Where stderr is not a terminal, a plain line every :data:`LOG_EVERY_S` seconds instead."""
    if not enabled:
        yield _Silent()
        return
    if not sys.stderr.isatty():
        yield _LogLines(desc, unit, total)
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
