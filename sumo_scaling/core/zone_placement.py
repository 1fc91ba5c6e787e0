"""Zone-level trips onto the network: each end becomes an edge position inside its zone.

Every zone gets a fixed set of candidate end points, drawn by road length from the passenger
edges whose shape pieces lie inside it (and inside the boundary, if one is given). The route
distance between every two candidate points is computed once. A trip then takes a pair of its
zones' points:

- ``distance`` (the default): one drawn at random among the pairs whose route distance is within
  ``zone_window_m`` of the trip's metered distance, or, where none is, the closest pair if it is
  within ``zone_max_gap_m``; otherwise the trip is dropped as ``no_distance_match``;
- ``soft``: several such draws, the trip's route row their mean weighted by a Gaussian of each
  route's gap to the meter (:func:`~.placement.place_trips`);
- ``uniform``: any pair, at random (files without a distance are placed so);
- ``centroid``: the point nearest each zone's centre (the naive baseline).

Draws are a hash of the seed and, for ``distance`` and ``soft``, the trip's zone pair and its
meter's bucket of ``draw_m`` (trips alike draw alike: the same points where their meters
match, fewer distinct routes), else its ``source_row``; so a trip is placed the same way
whatever chunk, piece or process it is placed in.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from .network import Network
from .progress import status
from .routing import Router
from .zones import ZoneMap

ZONE_PLACEMENTS = ("distance", "soft", "uniform", "centroid")
REASONS_ZONES = ("unknown_zone", "zone_outside_network", "no_distance_match")


@dataclass(frozen=True)
class ZonePoints:
    """Candidate end points of the zones on the network and the route distances between them.

    Zone ``ids[z]`` has the points ``z * per_zone + j`` for ``j < count[z]`` (the rest of its
    slots are empty: ``edge`` -1). ``distance_m[a, b]`` is the route length from point ``a`` to
    point ``b`` (inf: unreachable or empty), ``centre[z]`` the point nearest zone ``z``'s centre.
    ``off_network`` are the map's other zones: no passenger edge (inside the boundary) in them.
    """

    ids: np.ndarray
    off_network: np.ndarray
    per_zone: int
    count: np.ndarray
    edge: np.ndarray
    pos_m: np.ndarray
    xy: np.ndarray
    centre: np.ndarray
    distance_m: np.ndarray
    seed: int
    source: str = ""

    @property
    def n_zones(self) -> int:
        return len(self.ids)

    def zone_index(self, zone_ids: np.ndarray) -> np.ndarray:
        """Row of each zone ID: -1 for a zone of the map off the network, -2 for an ID that is
        not of the map."""
        zone_ids = np.asarray(zone_ids, np.int64)
        row = _rows(self.ids, zone_ids)
        return np.where(row >= 0, row, np.where(_rows(self.off_network, zone_ids) >= 0, -1, -2))


def _rows(sorted_ids: np.ndarray, values: np.ndarray) -> np.ndarray:
    if len(sorted_ids) == 0:
        return np.full(len(values), -1, np.int64)
    pos = np.clip(np.searchsorted(sorted_ids, values), 0, len(sorted_ids) - 1)
    return np.where(sorted_ids[pos] == values, pos, -1)


def zone_points(
    net: Network,
    zones: ZoneMap,
    per_zone: int = 32,
    boundary: list[np.ndarray] | None = None,
    seed: int = 0,
    progress: bool = False,
    edge_weight: np.ndarray | None = None,
) -> ZonePoints:
    """Up to ``per_zone`` candidate points in each zone of ``zones``, drawn without replacement
    by length (times ``edge_weight`` per edge, such as where pickups happen, if given) from the
    20 m shape pieces of passenger edges whose middle lies in the zone (and in the ``boundary``
    rings), and the route distances between all of them."""
    from .geojson import inside_rings

    edge, p0, p1, off0 = net.shape_pieces(20.0)
    keep = net.passenger[edge]
    edge, p0, p1, off0 = edge[keep], p0[keep], p1[keep], off0[keep]
    mid = (p0 + p1) / 2
    lon, lat = net.xy_to_lonlat(mid[:, 0], mid[:, 1])
    zone_row = zones.index(zones.zone_of(lon, lat))
    if boundary is not None:
        zone_row[~inside_rings(boundary, lon, lat)] = -1
    piece_m = np.hypot(*(p1 - p0).T)
    scale = np.divide(
        net.length_m, net.shape_length_m, out=np.ones(net.n_edges), where=net.shape_length_m > 0
    )
    on = np.zeros(len(zones), bool)
    on[zone_row[(zone_row >= 0) & (piece_m > 0)]] = True
    zone_row = np.where(zone_row >= 0, (np.cumsum(on) - 1)[zone_row], -1)
    n = int(on.sum())
    slots = n * per_zone
    out_edge = np.full(slots, -1, np.int64)
    out_pos = np.zeros(slots)
    out_xy = np.full((slots, 2), np.nan)
    count = np.zeros(n, np.int64)
    centre = np.full(n, -1, np.int64)
    rng = np.random.default_rng(seed)
    order = np.argsort(zone_row, kind="stable")
    bounds = np.searchsorted(zone_row[order], np.arange(n + 1))
    for z in range(n):  # one draw per zone
        pieces = order[bounds[z] : bounds[z + 1]]
        if len(pieces) == 0:
            continue
        w = piece_m[pieces] * (1.0 if edge_weight is None else edge_weight[edge[pieces]])
        if not w.sum() > 0:
            w = piece_m[pieces]
        w = w / w.sum()
        k = min(per_zone, int(np.count_nonzero(w)))
        chosen = np.sort(rng.choice(pieces, size=k, replace=False, p=w))
        at = z * per_zone + np.arange(k)
        out_edge[at] = edge[chosen]
        length = net.length_m[edge[chosen]]
        out_pos[at] = np.minimum((off0[chosen] + piece_m[chosen] / 2) * scale[edge[chosen]], length)
        out_xy[at] = mid[chosen]
        count[z] = k
        middle = np.average(mid[pieces], axis=0, weights=piece_m[pieces])
        centre[z] = at[np.argmin(np.hypot(*(mid[chosen] - middle).T))]
    status(
        progress,
        f"zones: {n} of {len(zones)} zones on the network, {int(count.sum())} candidate end points",
    )
    distance = _point_distances(net, out_edge, out_pos)
    return ZonePoints(
        zones.ids[on],
        zones.ids[~on],
        per_zone,
        count,
        out_edge,
        out_pos,
        out_xy,
        centre,
        distance,
        seed,
    )


def _point_distances(net: Network, edge: np.ndarray, pos_m: np.ndarray) -> np.ndarray:
    """Route length between every two points (float32; inf where unreachable or empty)."""
    n = len(edge)
    real = np.flatnonzero(edge >= 0)
    a = np.repeat(real, len(real))
    b = np.tile(real, len(real))
    out = np.full((n, n), np.inf, np.float32)
    if len(real):
        dist = Router(net).pair_distances(edge[a], pos_m[a], edge[b], pos_m[b])
        out[a, b] = dist
        out[real, real] = np.inf  # a point to itself is no trip
    return out


def _draws(source_row: np.ndarray, seed: int, stream: int) -> np.ndarray:
    """Uniform numbers in [0, 1), one per trip, from its source row alone (splitmix64)."""
    with np.errstate(over="ignore"):
        z = source_row.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        z ^= np.uint64((seed * 0x632BE59BD9B4E019 + stream * 0x85EBCA77) & (2**64 - 1))
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z ^= z >> np.uint64(31)
    return (z >> np.uint64(11)).astype(np.float64) / float(2**53)


def choose_points(
    points: ZonePoints,
    trips: pd.DataFrame,
    dropped: Counter,
    method: str = "distance",
    window_m: float = 100.0,
    max_gap_m: float = 500.0,
    draws: int = 1,
    draw_m: float = 200.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``draws`` candidate point pairs of every trip (arrays of shape (trips, draws); -1 where
    the trip is dropped) and their route distances. Counts ``unknown_zone``,
    ``zone_outside_network``, ``no_distance_match`` and ``unroutable``."""
    zo = points.zone_index(trips.pickup_zone.to_numpy())
    zd = points.zone_index(trips.dropoff_zone.to_numpy())
    unknown = (zo == -2) | (zd == -2)
    dropped["unknown_zone"] += int(unknown.sum())
    off = ~unknown & ((zo < 0) | (zd < 0))
    dropped["zone_outside_network"] += int(off.sum())
    n, per = len(trips), points.per_zone
    a = np.full((n, draws), -1, np.int64)
    b = np.full((n, draws), -1, np.int64)
    rows = np.flatnonzero(~unknown & ~off)
    no_match = np.zeros(len(rows), bool)
    source = trips.source_row.to_numpy()[rows]
    zo, zd = zo[rows], zd[rows]
    metered = trips.distance_m.to_numpy()[rows]
    if method == "centroid":
        a[rows], b[rows] = points.centre[zo, None], points.centre[zd, None]
        same = np.flatnonzero(points.centre[zo] == points.centre[zd])  # intrazonal: one drawn
        u = _draws(source[same], points.seed, 1)
        b[rows[same]] = (zd[same] * per + np.floor(u * points.count[zd[same]]).astype(int))[:, None]
    else:
        pairs = zo * points.n_zones + zd
        uniq, inv = np.unique(pairs, return_inverse=True)
        block = _pair_blocks(points, uniq // points.n_zones, uniq % points.n_zones)
        order = np.argsort(block, axis=1, kind="stable")
        sorted_d = np.take_along_axis(block, order, axis=1)
        valid = np.isfinite(sorted_d).sum(axis=1)
        by_meter = method != "uniform" and np.isfinite(metered).any()
        key = _draw_keys(pairs, metered, draw_m) if by_meter and draw_m > 0 else source
        for k in range(draws):
            u = _draws(key, points.seed, k)
            if by_meter:
                pick = _within_window(sorted_d, inv, metered, valid, u, window_m, max_gap_m)
            else:
                pick = np.where(valid[inv] > 0, np.floor(u * valid[inv]).astype(np.int64), -1)
            found = pick >= 0
            j = order[inv[found], pick[found]]
            a[rows[found], k] = zo[found] * per + j // per
            b[rows[found], k] = zd[found] * per + j % per
        no_match = (a[rows, 0] < 0) & (valid[inv] > 0)
        dropped["no_distance_match"] += int(no_match.sum())
    dist = np.full(a.shape, np.nan)
    placed = (a >= 0) & (b >= 0)
    dist[placed] = points.distance_m[a[placed], b[placed]]
    reached = np.isfinite(dist)
    dropped["unroutable"] += int((~reached[rows].any(axis=1) & ~no_match).sum())
    a[~reached], b[~reached] = -1, -1
    return a, b, dist


def _draw_keys(pairs: np.ndarray, metered_m: np.ndarray, draw_m: float) -> np.ndarray:
    """One key per zone pair and ``draw_m`` bucket of the meter (non-negative int64)."""
    bucket = np.floor(np.nan_to_num(metered_m, nan=0.0) / draw_m).astype(np.int64)
    return pairs.astype(np.int64) * (1 << 24) + np.clip(bucket, 0, (1 << 24) - 1)


def _pair_blocks(points: ZonePoints, zo: np.ndarray, zd: np.ndarray) -> np.ndarray:
    """Route distances of every point pair of each zone pair, (pairs, per_zone ** 2)."""
    per = points.per_zone
    ia = zo[:, None] * per + np.arange(per)[None, :]
    ib = zd[:, None] * per + np.arange(per)[None, :]
    return points.distance_m[ia[:, :, None], ib[:, None, :]].reshape(len(zo), per * per)


#: Each zone pair's sorted distances are searched at once, shifted apart by _SHIFT_M (empty
#: pairs at _FAR_M): far beyond any route in a city, small enough for float64's precision.
_SHIFT_M, _FAR_M = 1e7, 5e6


def _within_window(sorted_d, inv, metered, valid, u, window_m, max_gap_m) -> np.ndarray:
    """Position in its zone pair's sorted distances of the pair each trip draws: uniformly
    among those within ``window_m`` of its meter, else the closest within ``max_gap_m``
    (-1: none)."""
    width = sorted_d.shape[1]
    flat = np.where(np.isfinite(sorted_d), sorted_d, _FAR_M).astype(np.float64)
    keys = (flat + np.arange(len(flat))[:, None] * _SHIFT_M).ravel()
    base = inv * _SHIFT_M
    lo = np.searchsorted(keys, base + metered - window_m) - inv * width
    hi = np.searchsorted(keys, base + metered + window_m, side="right") - inv * width
    hi = np.minimum(hi, valid[inv])
    lo = np.minimum(lo, hi)
    pick = lo + np.floor(u * (hi - lo)).astype(np.int64)
    none = hi <= lo
    below = np.clip(lo - 1, 0, width - 1)
    above = np.clip(lo, 0, width - 1)
    gap_below = np.abs(sorted_d[inv, below] - metered)
    gap_above = np.where(lo < valid[inv], np.abs(sorted_d[inv, above] - metered), np.inf)
    nearest = np.where(gap_below <= gap_above, below, above)
    gap = np.minimum(gap_below, gap_above)
    pick = np.where(none, np.where(gap <= max_gap_m, nearest, -1), pick)
    return np.where(valid[inv] > 0, pick, -1)


def points_for(
    net: Network,
    zones: ZoneMap | str | Path | None,
    per_zone: int,
    boundary: str | Path | None = None,
    seed: int = 0,
    progress: bool = False,
    edge_weight: np.ndarray | None = None,
) -> ZonePoints:
    """:func:`zone_points` of a zone map, a zone file, or (None) TLC's shipped taxi zones."""
    from .geojson import load_boundary
    from .zones import as_zone_map, describe

    zone_map = as_zone_map(zones)
    status(progress, describe(zone_map))
    rings = load_boundary(boundary) if boundary is not None else None
    points = zone_points(net, zone_map, per_zone, rings, seed, progress, edge_weight)
    return replace(points, source=zone_map.path)


def zone_summary(points: ZonePoints, options, layout) -> dict:
    """What ``summary.json`` says of how the trips of a zone ``layout`` were placed, by
    :class:`~.placement.PlacementOptions` ``options``."""
    placement = options.zone_placement
    return {
        "file": str(Path(points.source).resolve()) if points.source else "",
        "zones": int(points.n_zones + len(points.off_network)),
        "zones_on_network": int(points.n_zones),
        "points_per_zone": int(points.per_zone),
        "placement": placement if layout.has_distance else "uniform (the files have no distance)",
        "window_m": options.zone_window_m,
        "max_gap_m": options.zone_max_gap_m,
        "draw_m": options.zone_draw_m,
    }
