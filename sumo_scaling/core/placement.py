"""Place cleaned trips on the network: candidate edges at both ends, then the route whose length
is closest to the recorded distance, then the path-speed rule. Both halves place their trips here:
the calibration its observations, the fleet simulation its requests."""

from __future__ import annotations

import time
from collections import Counter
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
        """The placements of consecutive chunks of trips as one."""
        timings = {k: sum(p.timings_s[k] for p in parts) for k in ("match", "route")}
        return cls(
            pd.concat([p.trips for p in parts], ignore_index=True),
            sp.vstack([p.route_matrix for p in parts], format="csr"),
            np.concatenate([p.od_key for p in parts]),
            np.concatenate([p.offset_m for p in parts]),
            timings,
        )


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


#: Trips per task when placing on a Dask cluster.
CHUNK_TRIPS = 50_000


def place_trips_on(
    client: Any,
    net: Network,
    trips: pd.DataFrame,
    dropped: Counter,
    options: PlacementOptions = PlacementOptions(),
    trip_filter: TripFilter = TripFilter(),
    progress: bool = False,
    chunk_trips: int | None = None,
) -> Placement:
    """:func:`place_trips` in chunks of ``chunk_trips`` trips (default :data:`CHUNK_TRIPS`), as
    tasks of a ``distributed.Client`` (the network sent to each worker once); the same result as
    in one piece."""
    from .cluster import map_tasks

    chunk_trips = chunk_trips or CHUNK_TRIPS
    chunks = [trips.iloc[i : i + chunk_trips] for i in range(0, len(trips), chunk_trips)]
    shared = {"net": net, "options": options, "trip_filter": trip_filter}
    status(progress, f"match and route: {len(trips)} trips in {len(chunks)} Dask tasks")
    parts = dict(map_tasks(client, _place_chunk, chunks, shared))
    for i in range(len(chunks)):
        dropped.update(parts[i][1])
    return Placement.joined([parts[i][0] for i in range(len(chunks))])


def _place_chunk(trips, net, options, trip_filter) -> tuple[Placement, Counter]:
    dropped: Counter = Counter()
    placed = place_trips(net, trips.reset_index(drop=True), dropped, options, trip_filter)
    return placed, dropped
