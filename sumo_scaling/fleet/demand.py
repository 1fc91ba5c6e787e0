"""Resample recorded trips into a denser synthetic demand: time of day and OD kept, jittered.

:func:`resample_trips` works on raw records (TLC layout) and writes files the calibration reads;
:func:`scale_demand` works on cleaned trips in network metres, for the fleet simulation.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.errors import InputError
from ..core.files import write_atomic
from ..core.layouts import TLC_2016_COLUMNS

EARTH_M_PER_DEG = 111_320.0


def resample_trips(
    records: pd.DataFrame,
    n_trips: int,
    day: str = "2016-03-09",
    weekdays_only: bool = True,
    jitter_m: float = 30.0,
    time_jitter_s: float = 60.0,
    seed: int = 0,
    columns: Mapping[str, str] | None = None,
) -> pd.DataFrame:
    """Draw ``n_trips`` rows with replacement and move them onto one day.

    Each drawn trip keeps its pickup time of day (shifted by up to ``time_jitter_s``), its duration
    and recorded distance; pickup and drop-off move by a normal offset of ``jitter_m`` metres.

    Parameters
    ----------
    records
        Trip rows in the TLC layout (or the layout named by ``columns``).
    n_trips
        Rows to draw.
    day
        Date (YYYY-MM-DD) of the synthetic day.
    weekdays_only
        Draw only from trips picked up Monday to Friday.
    """
    cols = {**TLC_2016_COLUMNS, **(columns or {})}
    missing = [c for c in cols.values() if c not in records.columns]
    if missing:
        raise InputError(f"trip records lack column(s) {missing}")
    pick = pd.to_datetime(records[cols["pickup_time"]], format="ISO8601", errors="coerce")
    drop = pd.to_datetime(records[cols["dropoff_time"]], format="ISO8601", errors="coerce")
    ok = pick.notna() & drop.notna()
    if weekdays_only:
        ok &= pick.dt.day_of_week < 5
    pool = np.flatnonzero(ok.to_numpy())
    if len(pool) == 0 or n_trips <= 0:
        raise InputError("no trips to resample from")
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(pool, size=n_trips, replace=True))
    out = records.iloc[idx].reset_index(drop=True).copy()
    p, d = pick.iloc[idx].reset_index(drop=True), drop.iloc[idx].reset_index(drop=True)
    tod = (p - p.dt.normalize()).dt.total_seconds().to_numpy()
    tod = np.clip(tod + rng.uniform(-time_jitter_s, time_jitter_s, n_trips), 0, 86399)
    new_pick = pd.Timestamp(day) + pd.to_timedelta(np.round(tod), unit="s")
    out[cols["pickup_time"]] = new_pick.strftime("%Y-%m-%d %H:%M:%S")
    out[cols["dropoff_time"]] = (new_pick + (d - p).to_numpy()).strftime("%Y-%m-%d %H:%M:%S")
    for lon_c, lat_c in (("pickup_lon", "pickup_lat"), ("dropoff_lon", "dropoff_lat")):
        lat = pd.to_numeric(out[cols[lat_c]], errors="coerce").to_numpy(float)
        lon = pd.to_numeric(out[cols[lon_c]], errors="coerce").to_numpy(float)
        valid = np.abs(lat) > 1e-6  # keep zero (missing) coordinates as they are
        dlat = rng.normal(0, jitter_m, n_trips) / EARTH_M_PER_DEG
        dlon = rng.normal(0, jitter_m, n_trips) / (EARTH_M_PER_DEG * np.cos(np.radians(lat)))
        out[cols[lat_c]] = np.where(valid, lat + dlat, lat)
        out[cols[lon_c]] = np.where(valid, lon + dlon, lon)
    return out.sort_values(cols["pickup_time"], kind="stable").reset_index(drop=True)


def write_trips_csv(path: str | Path, trips: pd.DataFrame) -> Path:
    """Write trip rows as CSV (gzip if the name ends in .gz), atomically."""
    compression = "gzip" if str(path).endswith(".gz") else None

    def write(tmp: Path) -> None:
        if compression:
            trips.to_csv(tmp, index=False, compression={"method": "gzip", "mtime": 0})
        else:
            trips.to_csv(tmp, index=False)

    return write_atomic(path, write)


def scale_demand(
    trips: pd.DataFrame,
    scale: float,
    begin_s: float,
    end_s: float,
    jitter_m: float = 30.0,
    time_jitter_s: float = 60.0,
    seed: int = 0,
) -> pd.DataFrame:
    """``scale`` times as many trips as given, drawn from them with time of day and OD kept.

    ``trips`` are cleaned trips (``request_time_s``, ``pickup_x``/``_y``, ``dropoff_x``/``_y`` in
    network metres). Scale 1 returns them unchanged; below 1 draws without replacement, above 1
    with replacement. Drawn copies move by a normal offset of ``jitter_m`` at both ends and by
    up to ``time_jitter_s`` in time, kept inside ``[begin_s, end_s)``.
    """
    if not scale > 0:
        raise InputError(f"demand scale must be positive, got {scale}")
    if scale == 1.0 or trips.empty:
        return trips
    rng = np.random.default_rng(seed)
    n = max(1, int(round(scale * len(trips))))
    idx = np.sort(rng.choice(len(trips), size=n, replace=scale > 1.0))
    out = trips.iloc[idx].reset_index(drop=True).copy()
    for col in ("pickup_x", "pickup_y", "dropoff_x", "dropoff_y"):
        if col in out.columns:  # zone-level trips are placed in their zones later
            out[col] = out[col].to_numpy() + rng.normal(0.0, jitter_m, n)
    t = out.request_time_s.to_numpy() + rng.uniform(-time_jitter_s, time_jitter_s, n)
    out["request_time_s"] = np.clip(np.round(t), begin_s, np.nextafter(end_s, begin_s))
    return out.sort_values("request_time_s", kind="stable").reset_index(drop=True)
