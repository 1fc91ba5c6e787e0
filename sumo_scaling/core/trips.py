"""Read recorded taxi trips (CSV, CSV.gz, Parquet) in chunks and clean them.

Every dropped row is counted under one reason, the first that applies, in this order:
``malformed_row`` (a CSV line with the wrong number of fields), ``missing_or_unparsable``,
``zero_coordinates``, ``invalid_local_time``, ``dropoff_not_after_pickup``, ``speed_out_of_range``
(recorded distance / duration outside the speed range), ``outside_network_area``,
``outside_boundary``. Matching and routing add ``unmatched``, ``unroutable`` and
``path_speed_above_max`` (see :mod:`sumo_scaling.core.placement`).
"""

from __future__ import annotations

import csv
import glob
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from .errors import InputError, require_file
from .geojson import inside_rings, load_boundary
from .network import Network
from .progress import progress_bar

MPH_TO_MPS = 0.44704
MILE_M = 1609.344

#: Standard field -> column name in the 2016 TLC yellow-taxi files.
TLC_2016_COLUMNS: dict[str, str] = {
    "pickup_time": "tpep_pickup_datetime",
    "dropoff_time": "tpep_dropoff_datetime",
    "distance_mi": "trip_distance",
    "pickup_lon": "pickup_longitude",
    "pickup_lat": "pickup_latitude",
    "dropoff_lon": "dropoff_longitude",
    "dropoff_lat": "dropoff_latitude",
}
REASONS_READ = (
    "malformed_row",
    "missing_or_unparsable",
    "zero_coordinates",
    "invalid_local_time",
    "dropoff_not_after_pickup",
    "speed_out_of_range",
    "outside_network_area",
    "outside_boundary",
)


@dataclass(frozen=True)
class TripFilter:
    """Cleaning rules (the paper's: recorded speed within 1-55 mph, path speed at most 55 mph)."""

    min_speed_mph: float = 1.0
    max_speed_mph: float = 55.0
    max_path_speed_mph: float = 55.0
    timezone: str = "America/New_York"
    area_margin_m: float = 500.0


def _csv_header(path: Path) -> list[str]:
    try:
        with pa.input_stream(str(path), compression="detect") as fh:
            first = fh.read(1 << 16).decode("utf-8-sig", errors="replace").splitlines()
    except OSError as exc:
        raise InputError(f"{path} is not a readable CSV file: {exc}") from None
    if not first or not first[0].strip():
        raise InputError(f"{path} is empty")
    return [c.strip() for c in next(csv.reader(first[:1]))]


def _batches(
    path: Path, needed: list[str], block_bytes: int, dropped: Counter
) -> Iterator[pa.RecordBatch]:
    name = path.name.lower()
    if name.endswith(".parquet") or name.endswith(".pq"):
        try:
            pf = pq.ParquetFile(path)
        except (pa.ArrowInvalid, OSError) as exc:
            raise InputError(f"{path} is not a readable Parquet file: {exc}") from None
        missing = [c for c in needed if c not in pf.schema_arrow.names]
        if missing:
            raise InputError(f"{path}: missing column(s) {missing}; it has {pf.schema_arrow.names}")
        yield from pf.iter_batches(batch_size=500_000, columns=needed)
        return

    def skip_malformed(row) -> str:
        dropped["malformed_row"] += 1
        return "skip"

    header = _csv_header(path)
    missing = [c for c in needed if c not in header]
    if missing:
        raise InputError(f"{path}: missing column(s) {missing}; it has {header}")
    try:
        reader = pacsv.open_csv(
            pa.input_stream(str(path), compression="detect"),
            read_options=pacsv.ReadOptions(block_size=block_bytes),
            parse_options=pacsv.ParseOptions(invalid_row_handler=skip_malformed),
            convert_options=pacsv.ConvertOptions(
                include_columns=needed, column_types={c: pa.string() for c in needed}
            ),
        )
    except (pa.ArrowInvalid, OSError) as exc:
        raise InputError(f"{path} is not a readable CSV file: {exc}") from None
    try:
        yield from reader
    except pa.ArrowInvalid as exc:
        raise InputError(f"{path}: unreadable CSV content: {exc}") from None


def _parse_times(values: pd.Series) -> pd.Series:
    if pd.api.types.is_datetime64_any_dtype(values):
        return values
    return pd.to_datetime(values.astype("string").str.strip(), format="ISO8601", errors="coerce")


def _as_local(t: pd.Series, tz: str) -> pd.Series:
    """Naive times are taken as wall-clock time in ``tz`` (NaT where that time does not exist)."""
    if getattr(t.dt, "tz", None) is None:
        return t.dt.tz_localize(tz, ambiguous="NaT", nonexistent="NaT")
    return t.dt.tz_convert(tz)


def _clean_chunk(
    df: pd.DataFrame,
    network: Network,
    rings: Sequence[np.ndarray] | None,
    flt: TripFilter,
    dropped: Counter,
) -> pd.DataFrame:
    num = {
        k: pd.to_numeric(df[k], errors="coerce").to_numpy(float)
        for k in ("distance_mi", "pickup_lon", "pickup_lat", "dropoff_lon", "dropoff_lat")
    }
    pick = _parse_times(df["pickup_time"])
    drop = _parse_times(df["dropoff_time"])
    keep = np.ones(len(df), bool)

    def reject(mask: np.ndarray, reason: str) -> None:
        nonlocal keep
        hit = keep & mask
        dropped[reason] += int(hit.sum())
        keep &= ~mask

    coords = np.column_stack(
        [num["pickup_lon"], num["pickup_lat"], num["dropoff_lon"], num["dropoff_lat"]]
    )
    reject(
        pick.isna().to_numpy()
        | drop.isna().to_numpy()
        | ~np.isfinite(coords).all(axis=1)
        | ~np.isfinite(num["distance_mi"])
        | (num["distance_mi"] < 0),
        "missing_or_unparsable",
    )
    reject(
        (np.abs(coords) < 1e-6).any(axis=1)
        | (np.abs(coords[:, [1, 3]]) > 90).any(axis=1)
        | (np.abs(coords[:, [0, 2]]) > 180).any(axis=1),
        "zero_coordinates",
    )
    local_p = _as_local(pick, flt.timezone)
    local_d = _as_local(drop, flt.timezone)
    reject(local_p.isna().to_numpy() | local_d.isna().to_numpy(), "invalid_local_time")
    utc_p = local_p.dt.tz_convert("UTC").dt.tz_localize(None).to_numpy("datetime64[s]")
    utc_d = local_d.dt.tz_convert("UTC").dt.tz_localize(None).to_numpy("datetime64[s]")
    duration_s = (utc_d - utc_p).astype("timedelta64[s]").astype(float)
    reject(~(duration_s > 0), "dropoff_not_after_pickup")
    with np.errstate(divide="ignore", invalid="ignore"):
        speed_mph = num["distance_mi"] / (duration_s / 3600.0)
    reject(
        ~((speed_mph >= flt.min_speed_mph) & (speed_mph <= flt.max_speed_mph)), "speed_out_of_range"
    )
    px, py = network.lonlat_to_xy(np.where(keep, coords[:, 0], 0), np.where(keep, coords[:, 1], 0))
    dx, dy = network.lonlat_to_xy(np.where(keep, coords[:, 2], 0), np.where(keep, coords[:, 3], 0))
    x0, y0, x1, y1 = network.conv_boundary
    m = flt.area_margin_m
    inside_box = (
        (px >= x0 - m)
        & (px <= x1 + m)
        & (py >= y0 - m)
        & (py <= y1 + m)
        & (dx >= x0 - m)
        & (dx <= x1 + m)
        & (dy >= y0 - m)
        & (dy <= y1 + m)
    )
    reject(~inside_box, "outside_network_area")
    if rings is not None:
        idx = np.flatnonzero(keep)
        ok = inside_rings(rings, coords[idx, 0], coords[idx, 1]) & inside_rings(
            rings, coords[idx, 2], coords[idx, 3]
        )
        mask = np.zeros(len(df), bool)
        mask[idx[~ok]] = True
        reject(mask, "outside_boundary")
    out = pd.DataFrame(
        {
            "source_row": df["source_row"].to_numpy()[keep],
            "pickup_time": local_p[keep].dt.tz_localize(None).to_numpy("datetime64[s]"),
            "pickup_utc": utc_p[keep],
            "duration_s": duration_s[keep],
            "distance_m": num["distance_mi"][keep] * MILE_M,
            "pickup_lon": coords[keep, 0],
            "pickup_lat": coords[keep, 1],
            "dropoff_lon": coords[keep, 2],
            "dropoff_lat": coords[keep, 3],
            "pickup_x": px[keep],
            "pickup_y": py[keep],
            "dropoff_x": dx[keep],
            "dropoff_y": dy[keep],
        }
    )
    return out


def expand_trip_files(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    """The files of ``paths``, each glob pattern (``*``, ``?``, ``[``) replaced by the files it
    matches in name order; raises InputError naming a pattern that matches none."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    out: list[Path] = []
    for path in map(str, paths):
        if not any(c in path for c in "*?["):
            out.append(Path(path))
            continue
        found = sorted(Path(p) for p in glob.glob(path))
        if not found:
            raise InputError(f"no trip file matches {path}")
        out.extend(found)
    return out


@dataclass
class ReadCounts:
    """What reading trip files counted: rows read (malformed ones included) and drops by
    reason."""

    n_read: int = 0
    dropped: Counter = field(default_factory=lambda: Counter({r: 0 for r in REASONS_READ}))


def iter_trips(
    paths: str | Path | Sequence[str | Path],
    network: Network,
    boundary: str | Path | None = None,
    columns: Mapping[str, str] | None = None,
    trip_filter: TripFilter = TripFilter(),
    counts: ReadCounts | None = None,
    block_bytes: int = 1 << 24,
    bar=None,
) -> Iterator[pd.DataFrame]:
    """The cleaned trips of ``paths``, one chunk of a file at a time, counting into ``counts``
    (see :func:`read_trips` for the arguments and columns); ``bar``: a progress bar of rows."""
    paths = expand_trip_files(paths)
    mapping = dict(TLC_2016_COLUMNS)
    unknown = set(columns or {}) - set(mapping)
    if unknown:
        raise InputError(f"unknown trip field(s) {sorted(unknown)}; fields are {sorted(mapping)}")
    mapping.update(columns or {})
    rings = load_boundary(boundary) if boundary is not None else None
    counts = ReadCounts() if counts is None else counts
    needed = list(dict.fromkeys(mapping.values()))
    for k, path in enumerate(paths):
        path = require_file(path, "trip file")
        malformed = counts.dropped["malformed_row"]
        row0 = 0
        for batch in _batches(path, needed, block_bytes, counts.dropped):
            raw = batch.to_pandas()
            df = pd.DataFrame({f: raw[col] for f, col in mapping.items()})
            df["source_row"] = k * 10**10 + row0 + np.arange(len(df), dtype=np.int64)
            row0 += len(df)
            counts.n_read += len(df)
            if bar is not None:
                bar.update(len(df))
            yield _clean_chunk(df, network, rings, trip_filter, counts.dropped)
        if row0 == 0:
            raise InputError(f"{path} holds no trip rows")
        counts.n_read += counts.dropped["malformed_row"] - malformed


def read_trips(
    paths: str | Path | Sequence[str | Path],
    network: Network,
    boundary: str | Path | None = None,
    columns: Mapping[str, str] | None = None,
    trip_filter: TripFilter = TripFilter(),
    block_bytes: int = 1 << 24,
    progress: bool = False,
) -> tuple[pd.DataFrame, Counter]:
    """Stream trip files chunk by chunk and return the cleaned trips and the drop counts.

    Parameters
    ----------
    paths
        One or several CSV (plain or .gz) or Parquet files, or glob patterns of them (a month
        of daily files as ``trips/2016-03-*.csv.gz``).
    network
        The network the trips are placed on (its projection and extent).
    boundary
        Optional GeoJSON polygon; trips must start and end inside it.
    columns
        Standard field -> column name, overriding :data:`TLC_2016_COLUMNS` for other layouts.
    trip_filter
        Speed limits and time zone.

    Returns
    -------
    trips, dropped
        ``trips`` has one row per kept trip (local pickup time, duration_s, distance_m, coordinates
        in degrees and network metres, ``source_row`` = file index * 1e10 + data row); ``dropped``
        counts rows per reason; ``trips.attrs["n_read"]`` counts rows read, malformed ones included.
    """
    counts = ReadCounts()
    with progress_bar(progress, "read trips", " rows") as bar:
        parts = list(
            iter_trips(paths, network, boundary, columns, trip_filter, counts, block_bytes, bar)
        )
    trips = pd.concat(parts, ignore_index=True)
    trips.attrs["n_read"] = counts.n_read
    return trips, counts.dropped
