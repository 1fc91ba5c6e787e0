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
from .problem import average_by_key

#: Candidate end points per zone whose pairs a zone pair's time is averaged over.
POINTS_PER_ZONE = 8
#: Origin zones whose routes are built at once (bounds the memory of the routes in flight).
ZONES_PER_BLOCK = 8


@dataclass(frozen=True)
class ZonePairRoutes:
    """The mean route of every zone pair ``origin_zone[k] -> destination_zone[k]``: row ``k`` of
    ``routes`` (zone pairs x edges) is the share of every edge driven, averaged over the
    shortest-distance routes between the pair's sampled end points. A zone pair's time at edge
    times ``t`` is ``routes[k] @ t``, the mean of its routes' times."""

    origin_zone: np.ndarray
    destination_zone: np.ndarray
    routes: sp.csr_matrix

    @classmethod
    def of(cls, net: Network, points: ZonePoints, per_zone: int = POINTS_PER_ZONE):
        per, n = points.per_zone, points.n_zones
        slot = np.arange(min(per_zone, per))
        point = (np.arange(n)[:, None] * per + slot[None, :]).ravel()
        point = point[points.edge[point] >= 0]
        router = Router(net)
        blocks, pairs = [], []
        for first in range(0, n, ZONES_PER_BLOCK):
            origin = point[(point // per >= first) & (point // per < first + ZONES_PER_BLOCK)]
            a, b = np.repeat(origin, len(point)), np.tile(point, len(origin))
            dist = points.distance_m[a, b].astype(float)
            keep = np.isfinite(dist)
            a, b, dist = a[keep], b[keep], dist[keep]
            if len(a) == 0:
                continue
            routes = router.paths(
                points.edge[a], points.pos_m[a], points.edge[b], points.pos_m[b], dist
            ).matrix(net.n_edges)
            pair = (a // per) * n + b // per
            blocks.append(average_by_key(routes, np.zeros(len(a)), pair)[0])
            pairs.append(np.unique(pair))
        pair = np.concatenate(pairs) if pairs else np.zeros(0, np.int64)
        routes = sp.vstack(blocks, format="csr") if blocks else sp.csr_matrix((0, net.n_edges))
        return cls(points.ids[pair // n], points.ids[pair % n], routes)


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
    mean = np.asarray(r.routes @ traveltime_s.T).T  # periods x zone pairs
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
