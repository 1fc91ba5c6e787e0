"""Place cleaned trips on the network: candidate edges at both ends (near a coordinate, or inside
a taxi zone: :mod:`~sumo_scaling.core.zone_placement`), then the route whose length is closest
to the recorded distance, then the path-speed rule. Both halves place their trips here: the
calibration its observations, the fleet simulation its requests."""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd
import scipy.sparse as sp

from .executor import Executor
from .heap import trim_heap
from .matching import Candidates, EdgeMatcher
from .network import Network
from .progress import status
from .routing import MixedRoutes, Router, Routes
from .settings import setting
from .trips import MPH_TO_MPS, TripFilter
from .zone_placement import ZONE_PLACEMENTS, ZonePoints, choose_points


@dataclass(frozen=True)
class PlacementOptions:
    """How trip ends are matched to edges.

    A coordinate: up to ``candidates`` edges within ``match_radius_m``, those farther than the
    nearest plus ``match_tolerance_m`` left out. A taxi zone: ``zone_points`` candidate points
    per zone, a pair of them chosen by ``zone_placement`` (``distance``: among the pairs whose
    route is within ``zone_window_m`` of the meter, else the closest within
    ``zone_max_gap_m``; ``soft``: ``zone_routes`` such pairs, the trip's row their mean
    weighted by a Gaussian of their gap to the meter of width ``zone_window_m``; ``uniform``;
    ``centroid``), see :mod:`.zone_placement`. Trips of one zone pair whose meters fall in one
    ``zone_draw_m`` bucket draw alike (0: each trip its own draw).
    """

    candidates: int = setting(4, "edges a coordinate is matched to at most", low=1)
    match_radius_m: float = setting(
        100.0, "radius within which a coordinate's edges are searched", unit="m", above=0
    )
    match_tolerance_m: float = setting(
        30.0, "edges farther than the nearest plus this are left out", unit="m", low=0
    )
    zone_points: int = setting(32, "candidate end points per zone", low=1)
    zone_placement: str = setting(
        "distance",
        "how a zone-level trip's ends are placed in its zones: by its metered distance, as the "
        "mean of several routes near it (soft), at random, or at the zones' centres",
        choices=ZONE_PLACEMENTS,
    )
    zone_window_m: float = setting(
        100.0, "routes within this of the meter count as matching it", unit="m", low=0
    )
    zone_max_gap_m: float = setting(
        500.0, "with no route in the window, the closest within this", unit="m", low=0
    )
    zone_routes: int = setting(
        4, "candidate routes per trip whose weighted mean is its row (soft placement)", low=1
    )
    zone_draw_m: float = setting(
        200.0,
        "trips of one zone pair whose meters fall in one bucket of this width share their "
        "draw (0: each trip its own)",
        unit="m",
        low=0,
    )


@dataclass(frozen=True)
class Placement:
    """Trips on the network.

    ``trips`` keeps the placed rows and adds ``network_distance_m``, ``origin_edge``,
    ``origin_pos_m``, ``destination_edge``, ``destination_pos_m`` and ``free_flow_s``;
    ``route_matrix`` (trips x edges) holds the share of every edge each route drives; ``od_key``
    numbers the origin-destination edge pairs; ``offset_m`` is |route − recorded distance| of
    every routed trip (those the path-speed rule dropped too); ``timings_s`` has ``match`` and
    ``route``.
    """

    trips: pd.DataFrame
    route_matrix: sp.csr_matrix
    od_key: np.ndarray
    offset_m: np.ndarray
    timings_s: dict

    @property
    def distance_offset(self) -> dict:
        """Shares of the routed trips within 250 m and 1 km of their recorded distance."""
        off, n = self.offset_m, len(self.offset_m)
        return {
            "within_250m": round(float(np.mean(off <= 250)), 4) if n else None,
            "within_1km": round(float(np.mean(off <= 1000)), 4) if n else None,
            "n": int(n),
        }

    @classmethod
    def joined(cls, parts: list[Placement]) -> Placement:
        """The placements of consecutive chunks of trips as one. ``parts`` is emptied on the
        way, column by column, and the freed heap handed back (:func:`~.heap.trim_heap`), so
        that memory holds the trips about once."""
        timings = {k: sum(p.timings_s[k] for p in parts) for k in ("match", "route")}
        od_key = np.concatenate([p.od_key for p in parts])
        offset = np.concatenate([p.offset_m for p in parts])
        routes = stacked_rows([p.route_matrix for p in parts])
        frames = [p.trips for p in parts]
        parts.clear()
        return cls(concat_consuming(frames), routes, od_key, offset, timings)


def stacked_rows(matrices: list[sp.csr_matrix]) -> sp.csr_matrix:
    """``sp.vstack`` of CSR matrices with the same columns, each released once copied (the
    list is emptied) and the freed heap then handed back."""
    n_cols = matrices[0].shape[1] if matrices else 0
    n_rows = sum(m.shape[0] for m in matrices)
    nnz = sum(m.nnz for m in matrices)
    index_type = np.int32 if nnz < 2**31 else np.int64
    indptr = np.zeros(n_rows + 1, index_type)
    indices = np.empty(nnz, index_type)
    data = np.empty(nnz)
    row = pos = 0
    matrices.reverse()
    while matrices:
        m = matrices.pop()
        indptr[row + 1 : row + m.shape[0] + 1] = m.indptr[1:] + pos
        indices[pos : pos + m.nnz] = m.indices
        data[pos : pos + m.nnz] = m.data
        row, pos = row + m.shape[0], pos + m.nnz
    trim_heap()
    return sp.csr_matrix((data, indices, indptr), shape=(n_rows, n_cols))


def concat_consuming(frames: list[pd.DataFrame]) -> pd.DataFrame:
    """``pd.concat`` of frames with the same columns, one column at a time, each released from
    the frames once joined and the freed heap handed back (the list is emptied)."""
    if not frames:
        return pd.DataFrame()
    columns = {}
    for name in list(frames[0].columns):
        columns[name] = pd.concat([f[name] for f in frames], ignore_index=True)
        for f in frames:
            del f[name]
        trim_heap()
    frames.clear()
    joined = pd.DataFrame(columns)
    del columns
    trim_heap()
    return joined


def place_trips(
    net: Network,
    trips: pd.DataFrame,
    dropped: Counter,
    options: PlacementOptions = PlacementOptions(),
    trip_filter: TripFilter = TripFilter(),
    progress: bool = False,
    zones: ZonePoints | None = None,
) -> Placement:
    """Match and route ``trips`` (from :func:`sumo_scaling.core.trips.read_trips`); trips with
    ``pickup_zone``/``dropoff_zone`` take their ends from ``zones``.

    Drops are counted into ``dropped``: ``unmatched`` (or the zone reasons of
    :func:`.zone_placement.choose_points`), ``unroutable`` and ``path_speed_above_max`` (route
    distance / recorded duration above the filter's maximum).
    """
    if "pickup_zone" in trips.columns:
        if zones is None:
            raise ValueError("zone-level trips need the zones' candidate points")
        trips, routes, timings = _route_zone_trips(net, trips, dropped, options, zones, progress)
    else:
        trips, routes, timings = _route_coordinate_trips(net, trips, dropped, options, progress)
    offset = np.abs(routes.distance_m - trips.distance_m.to_numpy())[routes.ok]
    offset = offset[np.isfinite(offset)]  # a file without distances has none
    with np.errstate(invalid="ignore", divide="ignore"):
        path_speed = routes.distance_m / trips.duration_s.to_numpy()
    too_fast = routes.ok & (path_speed > trip_filter.max_path_speed_mph * MPH_TO_MPS)
    dropped["path_speed_above_max"] += int(too_fast.sum())
    use = np.flatnonzero(routes.ok & ~too_fast)
    trips = trips.iloc[use].reset_index(drop=True)
    trips["network_distance_m"] = routes.distance_m[use]
    trips["origin_edge"] = net.edge_id[routes.origin[use]]
    trips["origin_pos_m"] = routes.origin_pos_m[use]
    trips["destination_edge"] = net.edge_id[routes.destination[use]]
    trips["destination_pos_m"] = routes.destination_pos_m[use]
    a = routes.matrix(net.n_edges, use)
    trips["free_flow_s"] = a @ net.free_flow_time_s
    od_key = routes.origin[use] * net.n_edges + routes.destination[use]
    return Placement(trips, a, od_key, offset, timings)


def _route_coordinate_trips(
    net: Network, trips: pd.DataFrame, dropped: Counter, options: PlacementOptions, progress
) -> tuple[pd.DataFrame, Routes, dict]:
    """Trips matched at both ends (the unmatched dropped), and their routes."""
    clock = time.perf_counter()
    status(progress, f"match: {len(trips)} trips, {2 * len(trips)} points")
    matcher = EdgeMatcher(net)
    kw = dict(
        k=options.candidates, radius_m=options.match_radius_m, tolerance_m=options.match_tolerance_m
    )
    co = matcher.candidates(trips.pickup_x.to_numpy(), trips.pickup_y.to_numpy(), **kw)
    cd = matcher.candidates(trips.dropoff_x.to_numpy(), trips.dropoff_y.to_numpy(), **kw)
    matched = co.matched & cd.matched
    dropped["unmatched"] += int((~matched).sum())
    trips = trips[matched].reset_index(drop=True)
    co, cd = (Candidates(c.edge[matched], c.pos_m[matched], c.dist_m[matched]) for c in (co, cd))
    timings = {"match": time.perf_counter() - clock}
    clock = time.perf_counter()
    routes = Router(net).route(co, cd, trips.distance_m.to_numpy(), progress=progress)
    dropped["unroutable"] += int((~routes.ok).sum())
    timings["route"] = time.perf_counter() - clock
    return trips, routes, timings


def _route_zone_trips(
    net: Network,
    trips: pd.DataFrame,
    dropped: Counter,
    options: PlacementOptions,
    zones: ZonePoints,
    progress: bool,
) -> tuple[pd.DataFrame, Routes, dict]:
    """Zone-level trips with the points chosen for their ends, and their routes."""
    clock = time.perf_counter()
    status(progress, f"place: {len(trips)} zone-level trips")
    soft = options.zone_placement == "soft"
    origin, dest, distance = choose_points(
        zones,
        trips,
        dropped,
        "distance" if soft else options.zone_placement,
        options.zone_window_m,
        options.zone_max_gap_m,
        draws=options.zone_routes if soft else 1,
        draw_m=options.zone_draw_m,
    )
    timings = {"match": time.perf_counter() - clock}
    clock = time.perf_counter()
    o, d = np.maximum(origin, 0), np.maximum(dest, 0)
    candidates = Router(net).paths(
        np.where(origin >= 0, zones.edge[o], -1).ravel(),
        zones.pos_m[o].ravel(),
        np.where(dest >= 0, zones.edge[d], -1).ravel(),
        zones.pos_m[d].ravel(),
        distance.ravel(),
        progress=progress,
    )
    if soft:
        weights = _kernel_weights(distance, trips.distance_m.to_numpy(), options.zone_window_m)
        routes = _mixed(candidates, weights)
        best = np.argmax(weights, axis=1)
    else:
        routes, best = candidates, np.zeros(len(trips), np.int64)
    timings["route"] = time.perf_counter() - clock
    rows = np.arange(len(trips))
    chosen = _with_zone_points(net, trips, zones, origin[rows, best], dest[rows, best])
    return chosen, routes, timings


def _kernel_weights(distance_m: np.ndarray, metered_m: np.ndarray, width_m: float) -> np.ndarray:
    """Each trip's weights over its candidate routes (rows summing to 1; 0 for none): a
    Gaussian of the gap between route and meter, of standard deviation ``width_m``."""
    gap = (distance_m - metered_m[:, None]) / max(width_m, 1e-9)
    w = np.where(np.isfinite(gap), np.exp(-0.5 * np.nan_to_num(gap, nan=0.0) ** 2), 0.0)
    w = np.where(np.isfinite(distance_m) & ~np.isfinite(metered_m)[:, None], 1.0, w)
    total = w.sum(axis=1, keepdims=True)
    return np.divide(w, total, out=np.zeros_like(w), where=total > 0)


def _mixed(candidates: Routes, weights: np.ndarray) -> MixedRoutes:
    """The trips' rows as the weighted mean of their candidates' (rows of ``candidates`` in
    trip-major order, ``weights`` trips x candidates per trip)."""
    n, k = weights.shape
    best = np.argmax(weights, axis=1)
    pick = np.arange(n) * k + best
    ok = weights.sum(axis=1) > 0
    w = sp.csr_matrix(
        (weights.ravel(), (np.repeat(np.arange(n), k), np.arange(n * k))), shape=(n, n * k)
    )
    w.eliminate_zeros()
    c = candidates
    return MixedRoutes(
        ok,
        np.where(ok, c.origin[pick], -1),
        c.origin_pos_m[pick],
        np.where(ok, c.destination[pick], -1),
        c.destination_pos_m[pick],
        np.where(ok, (weights * np.nan_to_num(c.distance_m.reshape(n, k))).sum(axis=1), np.nan),
        w,
        c,
    )


def _with_zone_points(
    net: Network, trips: pd.DataFrame, zones: ZonePoints, origin: np.ndarray, dest: np.ndarray
) -> pd.DataFrame:
    """``trips`` with the coordinates of the points chosen for their ends (NaN: none)."""
    out = trips.copy()
    for end, point in (("pickup", origin), ("dropoff", dest)):
        xy = np.where(point[:, None] >= 0, zones.xy[np.maximum(point, 0)], np.nan)
        lon, lat = net.xy_to_lonlat(xy[:, 0], xy[:, 1])
        out[f"{end}_lon"], out[f"{end}_lat"] = lon, lat
        out[f"{end}_x"], out[f"{end}_y"] = xy[:, 0], xy[:, 1]
    return out


#: Trips per chunk when trips are placed as they are read, locally or as Dask tasks: enough that
#: the router's one Dijkstra search per origin edge and chunk serves many trips, few enough to
#: bound the memory of a chunk. Four weekdays of 300,000 trips were placed in 0.78x the time of
#: chunks of 200,000, and chunks of 800,000 were no faster, with 0.5 GiB more held (benchmark).
CHUNK_TRIPS = 400_000


def rebatched(chunks: Iterable[pd.DataFrame], size: int) -> Iterator[pd.DataFrame]:
    """The rows of ``chunks`` in order, as DataFrames of ``size`` rows (the last one shorter)."""
    held: list[pd.DataFrame] = []
    n = 0
    for chunk in chunks:
        held.append(chunk)
        n += len(chunk)
        while n >= size:
            whole = pd.concat(held, ignore_index=True)
            yield whole.iloc[:size].reset_index(drop=True)
            held, n = [whole.iloc[size:]], n - size
    if n:
        yield pd.concat(held, ignore_index=True)


def place_chunks(
    executor: Executor,
    net: Network,
    chunks: Iterable[pd.DataFrame],
    dropped: Counter,
    options: PlacementOptions = PlacementOptions(),
    trip_filter: TripFilter = TripFilter(),
    zones: ZonePoints | None = None,
) -> Placement | None:
    """:func:`place_trips` on each chunk of trips as it comes, one :func:`pickup_pieces` piece
    at a time, on ``executor`` (on a cluster the network is sent to each worker once), a few
    chunks ahead; the pieces joined in the trips' order. The same result however it runs, with
    only the placed trips held. None when there are no chunks.

    ``timings_s``: ``match`` and ``route`` share the wall time of placing (reading excluded) in
    proportion to the time the pieces spent in each."""
    clock, reading, per_chunk = time.perf_counter(), [0.0], []
    pieces = _pieces(timed_chunks(chunks, reading), per_chunk)
    shared = {"net": net, "options": options, "trip_filter": trip_filter, "zones": zones}
    placed = list(executor.map(_place_piece, pieces, shared, ahead=2 * PIECES))
    for _, counts in placed:
        dropped.update(counts)
    if not placed:
        return None
    pieces = [piece for piece, _ in placed]
    placed.clear()
    chunks_placed = []
    for n in per_chunk:  # each chunk's pieces released once joined
        chunks_placed.append(_in_row_order(pieces[:n]))
        del pieces[:n]
    joined = Placement.joined(chunks_placed)
    spent = {k: joined.timings_s[k] for k in ("match", "route")}
    wall_s = time.perf_counter() - clock - reading[0]
    total = sum(spent.values()) or 1.0
    return replace(joined, timings_s={k: wall_s * v / total for k, v in spent.items()})


#: Pieces per chunk of trips, cut by :func:`pickup_pieces`: work for 2-4 processes from every
#: chunk, and about the same Dijkstra searches in all as for the chunk whole.
PIECES = 4

#: Least trips in a piece: smaller chunks are cut into fewer pieces.
PIECE_TRIPS_MIN = 1000


def pickup_pieces(trips: pd.DataFrame, n: int = PIECES) -> list[np.ndarray]:
    """Row positions of ``trips`` in ``n`` pieces of about equal size (fewer for small chunks),
    cut across the longer extent of their pickups (or by pickup zone), so that the pieces'
    routes start from mostly different edges."""
    n = max(1, min(n, len(trips) // PIECE_TRIPS_MIN))
    if "pickup_zone" in trips.columns:
        across = trips.pickup_zone.to_numpy()
    else:
        x, y = trips.pickup_x.to_numpy(), trips.pickup_y.to_numpy()
        across = x if len(x) and np.ptp(x) >= np.ptp(y) else y
    order = np.argsort(across, kind="stable")
    return [np.sort(rows) for rows in np.array_split(order, n)]


def timed_chunks(chunks: Iterable[pd.DataFrame], spent_s: list[float]) -> Iterator[pd.DataFrame]:
    """``chunks``, the time spent taking each added to ``spent_s[0]``."""
    chunks = iter(chunks)
    while True:
        clock = time.perf_counter()
        chunk = next(chunks, None)
        spent_s[0] += time.perf_counter() - clock
        if chunk is None:
            return
        yield chunk


def _pieces(chunks: Iterable[pd.DataFrame], per_chunk: list[int]) -> Iterator[pd.DataFrame]:
    """Every chunk's :func:`pickup_pieces`, each with its rows' place in the chunk (``_row``);
    the number of pieces of each chunk appended to ``per_chunk``."""
    for chunk in chunks:
        pieces = pickup_pieces(chunk)
        per_chunk.append(len(pieces))
        for rows in pieces:
            yield chunk.iloc[rows].reset_index(drop=True).assign(_row=rows)


def _in_row_order(parts: list[Placement]) -> Placement:
    """The placements of one chunk's pieces as one, its trips in the order of their ``_row``
    (dropped)."""
    joined = Placement.joined(parts)
    order = np.argsort(joined.trips.pop("_row").to_numpy(), kind="stable")
    trips = joined.trips.take(order).reset_index(drop=True)
    return replace(
        joined, trips=trips, route_matrix=joined.route_matrix[order], od_key=joined.od_key[order]
    )


def _place_piece(trips, net, options, trip_filter, zones) -> tuple[Placement, Counter]:
    dropped: Counter = Counter()
    placed = place_trips(
        net, trips.reset_index(drop=True), dropped, options, trip_filter, zones=zones
    )
    return placed, dropped
