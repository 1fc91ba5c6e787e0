"""Place cleaned trips on the network: candidate edges at both ends, then the route whose length
is closest to the recorded distance, then the path-speed rule. Both halves place their trips here:
the calibration its observations, the fleet simulation its requests."""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import scipy.sparse as sp

from .matching import Candidates, EdgeMatcher
from .network import Network
from .progress import status
from .routing import Router
from .trips import MPH_TO_MPS, TripFilter


@dataclass(frozen=True)
class PlacementOptions:
    """How trip ends are matched to edges: up to ``candidates`` edges per end within
    ``match_radius_m``, those farther than the nearest plus ``match_tolerance_m`` left out."""

    candidates: int = 4
    match_radius_m: float = 100.0
    match_tolerance_m: float = 30.0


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
        way, column by column, so that memory holds the trips about once."""
        timings = {k: sum(p.timings_s[k] for p in parts) for k in ("match", "route")}
        od_key = np.concatenate([p.od_key for p in parts])
        offset = np.concatenate([p.offset_m for p in parts])
        routes = stacked_rows([p.route_matrix for p in parts])
        frames = [p.trips for p in parts]
        parts.clear()
        return cls(concat_consuming(frames), routes, od_key, offset, timings)


def stacked_rows(matrices: list[sp.csr_matrix]) -> sp.csr_matrix:
    """``sp.vstack`` of CSR matrices with the same columns, each released once copied (the
    list is emptied)."""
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
    return sp.csr_matrix((data, indices, indptr), shape=(n_rows, n_cols))


def concat_consuming(frames: list[pd.DataFrame]) -> pd.DataFrame:
    """``pd.concat`` of frames with the same columns, one column at a time, each released from
    the frames once joined (the list is emptied)."""
    if not frames:
        return pd.DataFrame()
    columns = {}
    for name in list(frames[0].columns):
        columns[name] = pd.concat([f[name] for f in frames], ignore_index=True)
        for f in frames:
            del f[name]
    frames.clear()
    return pd.DataFrame(columns)


def place_trips(
    net: Network,
    trips: pd.DataFrame,
    dropped: Counter,
    options: PlacementOptions = PlacementOptions(),
    trip_filter: TripFilter = TripFilter(),
    progress: bool = False,
) -> Placement:
    """Match and route ``trips`` (from :func:`sumo_scaling.core.trips.read_trips`).

    Drops are counted into ``dropped``: ``unmatched``, ``unroutable`` and
    ``path_speed_above_max`` (route distance / recorded duration above the filter's maximum).
    """
    clock = time.perf_counter()
    status(progress, f"match: {len(trips)} trips, {2 * len(trips)} points")
    matcher = EdgeMatcher(net)
    kw = dict(
        k=options.candidates, radius_m=options.match_radius_m, tolerance_m=options.match_tolerance_m
    )
    co = matcher.candidates(trips.pickup_x.to_numpy(), trips.pickup_y.to_numpy(), **kw)
    cd = matcher.candidates(trips.dropoff_x.to_numpy(), trips.dropoff_y.to_numpy(), **kw)
    matched = co.matched & cd.matched
    dropped["unmatched"] = int((~matched).sum())
    trips = trips[matched].reset_index(drop=True)
    co, cd = (Candidates(c.edge[matched], c.pos_m[matched], c.dist_m[matched]) for c in (co, cd))
    timings = {"match": time.perf_counter() - clock}

    clock = time.perf_counter()
    routes = Router(net).route(co, cd, trips.distance_m.to_numpy(), progress=progress)
    timings["route"] = time.perf_counter() - clock
    dropped["unroutable"] = int((~routes.ok).sum())
    offset = np.abs(routes.distance_m - trips.distance_m.to_numpy())[routes.ok]
    with np.errstate(invalid="ignore", divide="ignore"):
        path_speed = routes.distance_m / trips.duration_s.to_numpy()
    too_fast = routes.ok & (path_speed > trip_filter.max_path_speed_mph * MPH_TO_MPS)
    dropped["path_speed_above_max"] = int(too_fast.sum())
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


#: Trips per chunk when trips are placed as they are read, locally or as Dask tasks: enough that
#: the router's one Dijkstra search per origin edge and chunk serves many trips (a dense day's
#: routing took twice as long in chunks of 50,000), few enough to bound the memory of a chunk.
CHUNK_TRIPS = 200_000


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
    client: Any,
    net: Network,
    chunks: Iterable[pd.DataFrame],
    dropped: Counter,
    options: PlacementOptions = PlacementOptions(),
    trip_filter: TripFilter = TripFilter(),
) -> Placement | None:
    """:func:`place_trips` on each chunk of trips as it comes, in this process (``client``
    None) or as tasks of a ``distributed.Client`` (the network sent to each worker once, a few
    chunks out at a time), joined in order: the same result as in one piece, with only the
    placed trips held. None when there are no chunks."""
    if client is None:
        parts = [_place_chunk(c, net, options, trip_filter) for c in chunks]
    else:
        from .cluster import map_tasks

        shared = {"net": net, "options": options, "trip_filter": trip_filter}
        window = 2 * max(1, len(client.scheduler_info().get("workers", {})))
        done = dict(map_tasks(client, _place_chunk, chunks, shared, window=window))
        parts = [done.pop(i) for i in range(len(done))]  # in the chunks' order
    for _, counts in parts:
        dropped.update(counts)
    return Placement.joined([placed for placed, _ in parts]) if parts else None


def _place_chunk(trips, net, options, trip_filter) -> tuple[Placement, Counter]:
    dropped: Counter = Counter()
    placed = place_trips(net, trips.reset_index(drop=True), dropped, options, trip_filter)
    return placed, dropped
