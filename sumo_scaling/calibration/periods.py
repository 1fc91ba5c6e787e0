"""Split trips into periods of ΔT_scale by local pickup time, optionally folding days onto one."""

from __future__ import annotations

import numpy as np

from ..core.clock import DAY_S, seconds_of_day, validate_pool
from ..core.errors import InputError


def validate_period(period_min: float, pool: str) -> float:
    """Period length in seconds, after checking it divides a day and that ``pool`` is known."""
    validate_pool(pool)
    period_s = float(period_min) * 60.0
    if not (period_s > 0) or (DAY_S / period_s) % 1 > 1e-9:
        raise InputError(f"period length {period_min} min must be positive and divide 1440 min")
    return period_s


def assign_periods(
    pickup_time: np.ndarray,
    period_min: float = 30.0,
    pool: str = "none",
    first_day: np.datetime64 | None = None,
) -> tuple[np.ndarray, np.ndarray, np.datetime64]:
    """Period of every trip by its local wall-clock pickup time (``pool`` and ``first_day`` as
    in :func:`sumo_scaling.core.clock.seconds_of_day`).

    Returns
    -------
    period, begin_s, day
        Period index (-1: not in the pool), its begin in seconds from midnight of the simulated
        day, and the first day.
    """
    period_s = validate_period(period_min, pool)
    sec, day0 = seconds_of_day(pickup_time, pool, first_day)
    period = np.where(sec >= 0, sec // period_s, -1).astype(np.int64)
    return period, period * period_s, day0
