"""Time of the simulated day: trips placed on one day by their local pickup time, and HH:MM."""

from __future__ import annotations

import numpy as np

from .errors import InputError

POOLS = ("none", "weekdays", "all")
DAY_S = 86400


def validate_pool(pool: str) -> str:
    if pool not in POOLS:
        raise InputError(f"unknown pool {pool!r}: use one of {', '.join(POOLS)}")
    return pool


def seconds_of_day(
    pickup_time: np.ndarray, pool: str = "none", first_day: np.datetime64 | None = None
) -> tuple[np.ndarray, np.datetime64]:
    """Second of the simulated day of every local wall-clock pickup time.

    Parameters
    ----------
    pickup_time
        ``datetime64`` local pickup times (naive).
    pool
        ``none``: seconds from midnight of the first day (later days go past 86,400);
        ``weekdays``: Monday to Friday folded onto one day by time of day (other trips get -1);
        ``all``: every day folded.
    first_day
        The first day, if not that of the earliest of these pickups.

    Returns
    -------
    second, day
        Whole seconds (-1: not in the pool) and the first day.
    """
    validate_pool(pool)
    t = np.asarray(pickup_time, dtype="datetime64[s]")
    if len(t) == 0:
        return np.zeros(0, np.int64), np.datetime64("1970-01-01")
    days = t.astype("datetime64[D]")
    day0 = days.min() if first_day is None else np.datetime64(first_day, "D")
    midnight = day0 if pool == "none" else days
    sec = (t - midnight.astype("datetime64[s]")).astype(np.int64)
    if pool == "weekdays":
        weekday = (days.astype(np.int64) + 3) % 7  # 1970-01-01 was a Thursday; Monday = 0
        sec = np.where(weekday < 5, sec, -1)
    return sec, day0


def parse_clock(text: str | float, what: str = "time") -> float:
    """``HH:MM`` (or seconds) to seconds from midnight; ``24:00`` is the end of the day."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        return float(text)
    hh, sep, mm = str(text).partition(":")
    try:
        h, m = int(hh), int(mm)
    except ValueError:
        h = m = -1
    if not sep or not (0 <= h <= 48 and 0 <= m < 60):
        raise InputError(f"{what} must be HH:MM, got {text!r}")
    return float(h * 3600 + m * 60)


def format_clock(seconds: float) -> str:
    """Seconds from midnight as ``HH:MM``."""
    h, m = divmod(int(seconds) // 60, 60)
    return f"{h:02d}:{m:02d}"
