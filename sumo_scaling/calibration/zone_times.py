"""Zone-to-zone travel times from calibrated edge times.

A zone pair's time in a period is the mean, over pairs of its zones' candidate end points (up to
:data:`POINTS_PER_ZONE` a zone), of the time of the shortest-distance route between them (the
routes the calibration assumes) at that period's calibrated edge times.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import scipy.sparse as sp

from ..core.network import Network
from ..core.routing import Router
from ..core.zone_placement import ZonePoints

#: Candidate end points per zone whose pairs a zone pair's time is averaged over.
POINTS_PER_ZONE = 8


@dataclass(frozen=True)
class ZonePairRoutes:
    """Routes between the sampled end points of every zone pair: ``pair`` (routes) numbers the
    zone pair ``origin_zone[pair] -> destination_zone[pair]`` of each row of ``routes``
    (routes x edges, the share of every edge driven)."""

    origin_zone: np.ndarray
    destination_zone: np.ndarray
    pair: np.ndarray
    routes: sp.csr_matrix

    @classmethod
    def of(cls, net: Network, points: ZonePoints, per_zone: int = POINTS_PER_ZONE):
        per = points.per_zone
        slot = np.arange(min(per_zone, per))
        point = (np.arange(points.n_zones)[:, None] * per + slot[None, :]).ravel()
        point = point[points.edge[point] >= 0]
        a, b = np.repeat(point, len(point)), np.tile(point, len(point))
        dist = points.distance_m[a, b].astype(float)
        keep = np.isfinite(dist)
        a, b, dist = a[keep], b[keep], dist[keep]
        routes = Router(net).paths(
            points.edge[a], points.pos_m[a], points.edge[b], points.pos_m[b], dist
        )
        n = points.n_zones
        pair = (a // per) * n + b // per
        pairs = np.unique(pair)
        return cls(
            points.ids[pairs // n],
            points.ids[pairs % n],
            np.searchsorted(pairs, pair),
            routes.matrix(net.n_edges),
        )


def zone_times_table(
    pair_routes: ZonePairRoutes,
    traveltime_s: np.ndarray,
    begin_s: np.ndarray,
    trips: pd.DataFrame,
) -> pd.DataFrame:
    """``period_begin_s, origin_zone, destination_zone, travel_time_s, n_trips``: every zone
    pair in every period, at the periods' edge times ``traveltime_s`` (periods x edges);
    ``n_trips``: the trips of ``trips`` (``period``, ``pickup_zone``, ``dropoff_zone``) of that
    pair and period."""
    r = pair_routes
    n_pairs = len(r.origin_zone)
    per_pair = np.bincount(r.pair, minlength=n_pairs)
    times = (r.routes @ traveltime_s.T).T  # periods x routes
    mean = np.vstack([np.bincount(r.pair, row, n_pairs) / per_pair for row in times])
    counts = np.zeros((len(begin_s), n_pairs), np.int64)
    index = pd.MultiIndex.from_arrays([r.origin_zone, r.destination_zone])
    at = index.get_indexer(pd.MultiIndex.from_arrays([trips.pickup_zone, trips.dropoff_zone]))
    seen = at >= 0
    np.add.at(counts, (trips.period.to_numpy()[seen], at[seen]), 1)
    return pd.DataFrame(
        {
            "period_begin_s": np.repeat(begin_s.astype(float), n_pairs),
            "origin_zone": np.tile(r.origin_zone, len(begin_s)),
            "destination_zone": np.tile(r.destination_zone, len(begin_s)),
            "travel_time_s": mean.ravel(),
            "n_trips": counts.ravel(),
        }
    )
