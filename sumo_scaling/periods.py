"""Split trips into periods of ΔT_scale by local pickup time, optionally folding days onto one."""

from __future__ import annotations

import numpy as np

from .errors import InputError

POOLS = ("none", "weekdays", "all")
DAY_S = 86400


def validate_period(period_min: float, pool: str) -> float:
    """Period length in seconds, after checking it divides a day and that ``pool`` is known."""
    if pool not in POOLS:
        raise InputError(f"unknown pool {pool!r}: use one of {', '.join(POOLS)}")
    period_s = float(period_min) * 60.0
    if not (period_s > 0) or (DAY_S / period_s) % 1 > 1e-9:
        raise InputError(f"period length {period_min} min must be positive and divide 1440 min")
    return period_s


def assign_periods(
    pickup_time: np.ndarray, period_min: float = 30.0, pool: str = "none"
) -> tuple[np.ndarray, np.ndarray, np.datetime64]:
    """Period of every trip by its local wall-clock pickup time.

    Parameters
    ----------
    pickup_time
        ``datetime64`` local pickup times (naive).
    period_min
        Period length ΔT_scale in minutes.
    pool
        ``none``: calendar periods counted from midnight of the first day; ``weekdays``: Monday to
        Friday folded onto one day by time of day (other trips get -1); ``all``: every day folded.

    Returns
    -------
    period, begin_s, day
        Period index (-1: not in the pool), its begin in seconds from midnight of the simulated
        day, and that day.
    """
    period_s = validate_period(period_min, pool)
    t = np.asarray(pickup_time, dtype="datetime64[s]")
    if len(t) == 0:
        return np.zeros(0, np.int64), np.zeros(0), np.datetime64("1970-01-01")
    days = t.astype("datetime64[D]")
    day0 = days.min()
    if pool == "none":
        sec = (t - day0.astype("datetime64[s]")).astype(np.int64)
    else:
        sec = (t - days.astype("datetime64[s]")).astype(np.int64)
    period = (sec // period_s).astype(np.int64)
    if pool == "weekdays":
        weekday = (days.astype(np.int64) + 3) % 7  # 1970-01-01 was a Thursday; Monday = 0
        period = np.where(weekday < 5, period, -1)
    return period, period * period_s, day0
