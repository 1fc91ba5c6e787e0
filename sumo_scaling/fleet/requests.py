"""Taxi requests for the fleet simulation from recorded trips: cleaned, timed, matched, routed."""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.sparse as sp

from ..core.clock import seconds_of_day
from ..core.errors import InputError
from ..core.network import Network
from ..core.placement import PlacementOptions, place_trips
from ..core.trips import TripFilter, read_trips
from ..core.zone_placement import points_for
from ..core.zones import ZoneMap
from .demand import scale_demand


def build_requests(
    network: Network,
    trip_files: str | Path | Sequence[str | Path],
    begin_s: float = 0.0,
    end_s: float = np.inf,
    pool: str = "none",
    demand_scale: float = 1.0,
    seed: int = 0,
    boundary: str | Path | None = None,
    columns: Mapping[str, str] | None = None,
    trip_filter: TripFilter = TripFilter(),
    placement: PlacementOptions = PlacementOptions(),
    progress: bool = False,
    zones: ZoneMap | str | Path | None = None,
) -> tuple[pd.DataFrame, sp.csr_matrix, Counter]:
    """Requests of the simulated day, sorted by request time.

    Trips are cleaned by ``trip_filter``, placed on the day by pickup time (``pool`` as in
    calibration: ``weekdays``/``all`` fold days onto one by time of day), kept if requested in
    ``[begin_s, end_s)``, scaled by ``demand_scale`` (:func:`.demand.scale_demand`), then matched
    by ``placement`` and routed on the shortest-distance path, as the calibration places trips
    (zone-level trips by the ``zones`` map, default TLC's taxi zones).

    Returns
    -------
    requests, route_matrix, dropped
        ``requests`` has ``request_id``, ``request_time_s``, ``origin``/``destination`` (edge
        rows), their ``_pos_m``, ``distance_m`` (network distance); ``route_matrix`` (requests x
        edges) the route's edge fractions; ``dropped`` counts rows dropped by reason.
    """
    if not end_s > begin_s:
        raise InputError(f"simulation end ({end_s} s) must be after its begin ({begin_s} s)")
    trips, dropped = read_trips(
        trip_files, network, boundary, columns, trip_filter, progress=progress
    )
    layout = trips.attrs["layout"]
    second, _ = seconds_of_day(trips.pickup_time.to_numpy(), pool)
    trips["request_time_s"] = second.astype(float)
    window = (second >= max(begin_s, 0.0)) & (second < end_s)  # -1: not a pooled day
    dropped["outside_simulated_time"] = int((~window).sum())
    trips = trips[window].reset_index(drop=True)
    trips = scale_demand(trips, demand_scale, begin_s, end_s, seed=seed)
    if trips.empty:
        raise InputError(f"no trips of {trip_files} fall between {begin_s} s and {end_s} s")
    points = None
    if layout.zones:
        if demand_scale != 1.0:  # each drawn copy gets its own draw of end points
            trips["source_row"] = np.arange(len(trips), dtype=np.int64)
        points = points_for(network, zones, placement.zone_points, boundary, seed, progress)
    placed = place_trips(network, trips, dropped, placement, trip_filter, progress, points)
    trips, a = placed.trips, placed.route_matrix
    order = np.argsort(trips.request_time_s.to_numpy(), kind="stable")
    trips, a = trips.iloc[order].reset_index(drop=True), a[order]
    requests = pd.DataFrame(
        {
            "request_id": [f"r{i}" for i in range(len(trips))],
            "request_time_s": trips.request_time_s.to_numpy(),
            "origin": network.index(trips.origin_edge),
            "origin_pos_m": trips.origin_pos_m.to_numpy(),
            "destination": network.index(trips.destination_edge),
            "destination_pos_m": trips.destination_pos_m.to_numpy(),
            "distance_m": trips.network_distance_m.to_numpy(),
            "recorded_duration_s": trips.duration_s.to_numpy(),
        }
    )
    return requests, a.tocsr(), dropped


def request_span(requests: pd.DataFrame, drain_s: float) -> tuple[float, float]:
    """The whole minutes from the first request to ``drain_s`` after the last."""
    t = requests.request_time_s.to_numpy()
    return float(np.floor(t.min() / 60) * 60), float(np.ceil((t.max() + drain_s) / 60) * 60)


def requests_from_calibration(
    trips: pd.DataFrame, network: Network, period_s: float
) -> pd.DataFrame:
    """The requests of a calibration's ``trips.parquet`` (placed, with their period), timed on
    the clock of its weight files: the period's begin plus the pickup's time into the period."""
    pickup = trips.pickup_time.to_numpy().astype("datetime64[s]")
    second = (pickup - pickup.astype("datetime64[D]")).astype(np.int64)
    begin = trips.period_begin_s.to_numpy(float)
    time_s = begin + np.mod(second - begin, period_s)
    order = np.argsort(time_s, kind="stable")
    trips = trips.iloc[order]
    return pd.DataFrame(
        {
            "request_id": [f"r{i}" for i in range(len(trips))],
            "request_time_s": time_s[order],
            "origin": network.index(trips.origin_edge),
            "origin_pos_m": trips.origin_pos_m.to_numpy(float),
            "destination": network.index(trips.destination_edge),
            "destination_pos_m": trips.destination_pos_m.to_numpy(float),
            "distance_m": trips.network_distance_m.to_numpy(float),
            "recorded_duration_s": trips.duration_s.to_numpy(float),
        }
    ).reset_index(drop=True)
