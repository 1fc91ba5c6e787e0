"""Read recorded taxi trips (CSV, CSV.gz, Parquet) in chunks and clean them.

A file's layout (:mod:`sumo_scaling.core.layouts`) is recognised from its header; each end of a
trip is a coordinate or, since TLC's 2016-07 files, a taxi zone. Every dropped row is counted
under one reason, the first that applies, in this order: ``malformed_row`` (a CSV line with the
wrong number of fields), ``missing_or_unparsable``, ``zero_coordinates``, ``invalid_local_time``,
``dropoff_not_after_pickup``, ``speed_out_of_range`` (recorded distance / duration outside the
speed range), ``outside_network_area``, ``outside_boundary`` (the last three for coordinates).
Placing adds ``unmatched`` or, for zones, ``unknown_zone``, ``zone_outside_network`` and
``no_distance_match``, then ``unroutable`` and ``path_speed_above_max`` (see
:mod:`sumo_scaling.core.placement`).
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
from .layouts import TIME_FIELDS, Layout, resolve_layout
from .network import Network
from .progress import progress_bar
from .settings import setting

MPH_TO_MPS = 0.44704
MILE_M = 1609.344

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
    """Cleaning rules (the paper's: recorded speed within 1-55 mph, path speed at most 55 mph).

    ``timezone``: of naive times; ``time_format``: a ``strftime`` format of text times (``""``:
    ISO 8601, the TLC's own).
    """

    min_speed_mph: float = setting(1.0, "trips recorded slower are dropped", unit="mph", low=0)
    max_speed_mph: float = setting(55.0, "trips recorded faster are dropped", unit="mph", above=0)
    max_path_speed_mph: float = setting(
        55.0, "trips faster than this on their route are dropped", unit="mph", above=0
    )
    timezone: str = setting("America/New_York", "time zone of naive times", key="trips.timezone")
    area_margin_m: float = setting(
        500.0, "trip ends this far outside the network's area are dropped", unit="m", low=0
    )
    time_format: str = setting(
        "",
        "strftime format of text times, such as '%m/%d/%Y %H:%M' (empty: ISO 8601)",
        key="trips.time_format",
    )


def _is_parquet(path: Path) -> bool:
    return path.name.lower().endswith((".parquet", ".pq"))


def _parquet(path: Path) -> pq.ParquetFile:
    try:
        return pq.ParquetFile(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise InputError(f"{path} is not a readable Parquet file: {exc}") from None


def _csv_header(path: Path) -> list[str]:
    """The header's names as written (spaces kept: the reader selects columns by them)."""
    try:
        with pa.input_stream(str(path), compression="detect") as fh:
            first = fh.read(1 << 16).decode("utf-8-sig", errors="replace").splitlines()
    except OSError as exc:
        raise InputError(f"{path} is not a readable CSV file: {exc}") from None
    if not first or not first[0].strip():
        raise InputError(f"{path} is empty")
    return next(csv.reader(first[:1]))


def file_header(path: Path) -> list[str]:
    """The column names of a trip file (CSV header or Parquet schema)."""
    return _parquet(path).schema_arrow.names if _is_parquet(path) else _csv_header(path)


def _check_parquet_types(path: Path, schema: pa.Schema, mapping: dict[str, str]) -> None:
    """Times must be timestamps, dates or text, the rest numbers or text."""
    for field_name, column in mapping.items():
        kind = schema.field(column).type
        text = pa.types.is_string(kind) or pa.types.is_large_string(kind)
        if field_name in TIME_FIELDS:
            ok = text or pa.types.is_timestamp(kind) or pa.types.is_date(kind)
            want = "a timestamp or ISO 8601 text"
        else:
            ok = text or pa.types.is_integer(kind) or pa.types.is_floating(kind)
            ok = ok or pa.types.is_decimal(kind) or pa.types.is_null(kind)
            want = "a number"
        if not ok:
            raise InputError(f"{path}: column {column!r} ({field_name}) is {kind}; expected {want}")


def _batches(
    path: Path, mapping: dict[str, str], block_bytes: int, dropped: Counter
) -> Iterator[pa.RecordBatch]:
    needed = list(dict.fromkeys(mapping.values()))
    if _is_parquet(path):
        pf = _parquet(path)
        _check_parquet_types(path, pf.schema_arrow, mapping)
        yield from pf.iter_batches(batch_size=500_000, columns=needed)
        return

    def skip_malformed(row) -> str:
        dropped["malformed_row"] += 1
        return "skip"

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


def _parse_times(values: pd.Series, time_format: str, where: str) -> pd.Series:
    """Timestamps of a column (NaT where a value does not parse); raises InputError naming
    ``where`` and an example where most of its values are not times of the expected format."""
    if pd.api.types.is_datetime64_any_dtype(values):
        return values
    text = values.astype("string").str.strip()
    fmt = time_format or "ISO8601"
    try:
        parsed = pd.to_datetime(text, format=fmt, errors="coerce")
    except ValueError as exc:
        raise InputError(f"{where}: bad --time-format {time_format!r}: {exc}") from None
    given = text.notna() & (text != "")
    failed = given & parsed.isna()
    if failed.sum() > given.sum() / 2:
        example = text[failed].iloc[0]
        expected = (
            f"of the format {time_format!r}"
            if time_format
            else "ISO 8601 (such as 2016-06-09 21:05:58); give their format with --time-format "
            "(such as '%m/%d/%Y %H:%M')"
        )
        raise InputError(
            f"{where}: {int(failed.sum())} of {int(given.sum())} times are not {expected}; "
            f"e.g. {example!r}"
        )
    return parsed


def _as_local(t: pd.Series, tz: str) -> pd.Series:
    """Naive times are taken as wall-clock time in ``tz`` (NaT where that time does not exist)."""
    if getattr(t.dt, "tz", None) is None:
        return t.dt.tz_localize(tz, ambiguous="NaT", nonexistent="NaT")
    return t.dt.tz_convert(tz)


def _numbers(values: pd.Series) -> np.ndarray:
    return pd.to_numeric(values, errors="coerce").to_numpy(float)


def _clean_chunk(
    df: pd.DataFrame,
    layout: Layout,
    network: Network,
    rings: Sequence[np.ndarray] | None,
    flt: TripFilter,
    dropped: Counter,
    where: str,
) -> pd.DataFrame:
    distance_mi = _numbers(df["distance_mi"]) if layout.has_distance else np.full(len(df), np.nan)
    ends = ("pickup_zone", "dropoff_zone") if layout.zones else COORDINATES
    ends_num = np.column_stack([_numbers(df[c]) for c in ends])
    pick, drop = (
        _parse_times(df[f], flt.time_format, f"{where}: column {layout.columns[f]!r}")
        for f in TIME_FIELDS
    )
    keep = np.ones(len(df), bool)

    def reject(mask: np.ndarray, reason: str) -> None:
        nonlocal keep
        hit = keep & mask
        dropped[reason] += int(hit.sum())
        keep &= ~mask

    bad_ends = ~np.isfinite(ends_num).all(axis=1)
    if layout.zones:
        bad_ends |= (ends_num != np.round(ends_num)).any(axis=1)
    bad_distance = ~np.isfinite(distance_mi) | (distance_mi < 0)
    if not layout.has_distance:
        bad_distance[:] = False
    reject(
        pick.isna().to_numpy() | drop.isna().to_numpy() | bad_ends | bad_distance,
        "missing_or_unparsable",
    )
    if not layout.zones:
        reject(
            (np.abs(ends_num) < 1e-6).any(axis=1)
            | (np.abs(ends_num[:, [1, 3]]) > 90).any(axis=1)
            | (np.abs(ends_num[:, [0, 2]]) > 180).any(axis=1),
            "zero_coordinates",
        )
    local_p = _as_local(pick, flt.timezone)
    local_d = _as_local(drop, flt.timezone)
    reject(local_p.isna().to_numpy() | local_d.isna().to_numpy(), "invalid_local_time")
    utc_p = local_p.dt.tz_convert("UTC").dt.tz_localize(None).to_numpy("datetime64[s]")
    utc_d = local_d.dt.tz_convert("UTC").dt.tz_localize(None).to_numpy("datetime64[s]")
    duration_s = (utc_d - utc_p).astype("timedelta64[s]").astype(float)
    reject(~(duration_s > 0), "dropoff_not_after_pickup")
    if layout.has_distance:
        with np.errstate(divide="ignore", invalid="ignore"):
            speed_mph = distance_mi / (duration_s / 3600.0)
        in_range = (speed_mph >= flt.min_speed_mph) & (speed_mph <= flt.max_speed_mph)
        reject(~in_range, "speed_out_of_range")
    columns = {
        "source_row": df["source_row"].to_numpy(),
        "pickup_time": local_p.dt.tz_localize(None).to_numpy("datetime64[s]"),
        "pickup_utc": utc_p,
        "duration_s": duration_s,
        "distance_m": distance_mi * MILE_M,
    }
    if layout.zones:
        for k, name in enumerate(ends):
            columns[name] = np.where(keep, ends_num[:, k], -1).astype(np.int64)
    else:
        xy = _coordinates_in_area(ends_num, network, rings, flt, keep, reject)
        columns.update({name: ends_num[:, k] for k, name in enumerate(COORDINATES)})
        columns.update(xy)
    return pd.DataFrame({name: values[keep] for name, values in columns.items()})


COORDINATES = ("pickup_lon", "pickup_lat", "dropoff_lon", "dropoff_lat")


def _coordinates_in_area(coords, network, rings, flt, keep, reject) -> dict[str, np.ndarray]:
    """The ends in network metres; rejects trips outside the network's area (plus the filter's
    margin) or the boundary."""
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
        mask = np.zeros(len(coords), bool)
        mask[idx[~ok]] = True
        reject(mask, "outside_boundary")
    return {"pickup_x": px, "pickup_y": py, "dropoff_x": dx, "dropoff_y": dy}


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
    """What reading trip files counted: rows read (malformed ones included), drops by reason,
    and the files' layout."""

    n_read: int = 0
    dropped: Counter = field(default_factory=lambda: Counter({r: 0 for r in REASONS_READ}))
    layout: Layout | None = None


def trip_layout(
    paths: str | Path | Sequence[str | Path], columns: Mapping[str, str] | None = None
) -> tuple[Layout, list[tuple[Path, dict[str, str]]]]:
    """The one layout of the trip files (from their headers) and each file with its field ->
    column mapping; raises InputError naming a missing file, a header that fits no layout, or
    a file whose layout differs from the first's."""
    files = []
    first: tuple[Path, Layout] | None = None
    for path in expand_trip_files(paths):
        path = require_file(path, "trip file")
        layout, mapping = resolve_layout(path, file_header(path), columns)
        if first is None:
            first = (path, layout)
        elif layout.name != first[1].name:
            raise InputError(
                f"{path} is of the layout {layout.name} ({layout.description}), but {first[0]} "
                f"is of {first[1].name}; calibrate from files of one layout at a time"
            )
        files.append((path, mapping))
    if first is None:
        raise InputError("no trip files given")
    return first[1], files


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
    layout, files = trip_layout(paths, columns)
    rings = load_boundary(boundary) if boundary is not None and not layout.zones else None
    counts = ReadCounts() if counts is None else counts
    counts.layout = layout
    for k, (path, mapping) in enumerate(files):
        malformed = counts.dropped["malformed_row"]
        row0 = 0
        for batch in _batches(path, mapping, block_bytes, counts.dropped):
            raw = batch.to_pandas()
            df = pd.DataFrame({f: raw[col] for f, col in mapping.items()})
            df["source_row"] = k * 10**10 + row0 + np.arange(len(df), dtype=np.int64)
            row0 += len(df)
            counts.n_read += len(df)
            if bar is not None:
                bar.update(len(df))
            yield _clean_chunk(df, layout, network, rings, trip_filter, counts.dropped, str(path))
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
        Optional GeoJSON polygon; coordinate trips must start and end inside it (zone trips are
        held to it where they are placed).
    columns
        Standard field -> column name, overriding the layout recognised from the header
        (:data:`sumo_scaling.core.layouts.LAYOUTS`), or naming the columns of another one.
    trip_filter
        Speed limits and time zone.

    Returns
    -------
    trips, dropped
        ``trips`` has one row per kept trip (local pickup time, duration_s, distance_m (NaN
        where the layout has none), coordinates in degrees and network metres or the zones
        ``pickup_zone``/``dropoff_zone``, ``source_row`` = file index * 1e10 + data row);
        ``dropped`` counts rows per reason; ``trips.attrs`` has ``n_read``, the rows read
        (malformed ones included), and ``layout``, the files' :class:`Layout`.
    """
    counts = ReadCounts()
    with progress_bar(progress, "read trips", " rows") as bar:
        parts = list(
            iter_trips(paths, network, boundary, columns, trip_filter, counts, block_bytes, bar)
        )
    trips = pd.concat(parts, ignore_index=True)
    trips.attrs["n_read"] = counts.n_read
    trips.attrs["layout"] = counts.layout
    return trips, counts.dropped
