"""The fleet operator: batch assignment of requests to taxis and rebalancing of idle taxis.

The controller plans on its own graph (the network's edges as nodes, connections as arcs) with
the current period's edge travel times. For each request of a batch one reverse shortest-path
search, bounded by the time left until its pickup deadline, finds every vehicle that can reach
the origin in time; the batch's assignment maximises the operator's profit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import dijkstra

from ..core.geojson import inside_rings
from ..core.network import Network
from ..core.routing import closing_arcs
from ..core.settings import SettingError
from .config import OperatorParams

#: Shortest edge a taxi waits on: room for a pickup and a drop-off stop more than a vehicle apart.
MIN_WAIT_EDGE_M = 20.0
#: A busy taxi is not sent to a pickup this close to its last drop-off: SUMO takes the pickup stop
#: first, where the new customer cannot board the still full taxi.
MIN_STOP_GAP_M = 10.0


#: Length of lane a waiting taxi takes when the fleet is placed (a car and its gap).
TAXI_ROOM_M = 7.5

#: Vehicles considered per request: the nearest ones by estimated pickup time.
MAX_CANDIDATES = 30


@dataclass(frozen=True)
class Assignment:
    """Pairs chosen in a batch: request row, vehicle row, estimated pickup time and distance."""

    request: np.ndarray
    vehicle: np.ndarray
    pickup_s: np.ndarray
    pickup_m: np.ndarray
    profit: np.ndarray
    n_candidates: int


class FleetController:
    """Candidate search, assignment and rebalancing on a :class:`Network`.

    Parameters
    ----------
    network
        The road network; only its largest strongly connected part is served
        (:attr:`served_edge`), so that every planned trip has a route; taxis wait on the served
        edges of at least :data:`MIN_WAIT_EDGE_M` (:attr:`wait_edge`).
    params
        Operator parameters.
    cell_m
        Side of the rebalancing regions (the calibration's grid cells).
    zones
        Rebalancing regions given as polygons instead (rings in lon/lat per zone, see
        :func:`sumo_scaling.core.geojson.load_zones`); an edge belongs to the first zone
        containing its centre, and taxis outside every zone are not rebalanced.
    max_candidates
        Vehicles considered per request: those that can reach it first (0: all in time).
    """

    def __init__(
        self,
        network: Network,
        params: OperatorParams = OperatorParams(),
        cell_m: float = 1000.0,
        max_candidates: int = MAX_CANDIDATES,
        zones: Sequence[Sequence[np.ndarray]] | None = None,
    ):
        self.network = network
        self.params = params
        self.max_candidates = max_candidates
        n = network.n_edges
        self._arc_from, self._arc_to = network.arc_from, network.arc_to
        self._arc_len = network.arc_via_length_m + network.length_m[self._arc_to]
        order = np.lexsort((self._arc_to, self._arc_from))
        self._arc_key = (self._arc_from * n + self._arc_to)[order]
        self._arc_via = network.arc_via_length_m[order]
        self.served_edge = network.main_component & (network.length_m > 1.0)
        self.wait_edge = self.served_edge & (network.length_m >= MIN_WAIT_EDGE_M)
        self.wait_next = self._wait_successors()
        self.set_traveltimes(network.free_flow_time_s)
        if zones is None:
            ij = np.floor(network.centroid_xy / cell_m).astype(np.int64)
            cells, region = np.unique(ij, axis=0, return_inverse=True)
            self.region_of_edge = region.ravel()
            self.region_xy = (cells + 0.5) * cell_m
        else:
            self.region_of_edge, self.region_xy = _zone_regions(network, zones)
        self.region_target = self._region_targets()

    def start_edges(self, meso: bool) -> np.ndarray:
        """The edges the fleet is placed on (in meso, those followed by another waiting edge)."""
        ok = self.wait_edge & (self.wait_next >= 0) if meso else self.wait_edge
        return np.flatnonzero(ok)

    def start_room(self, edges: np.ndarray) -> np.ndarray:
        """How many taxis each of ``edges`` holds when the fleet is placed."""
        net = self.network
        return (np.floor(net.length_m[edges] / TAXI_ROOM_M) * net.n_lanes[edges]).astype(np.int64)

    def check_fleet_fits(self, fleet: int, meso: bool) -> None:
        """SettingError (of ``fleet``) if the network has no room to place ``fleet`` taxis."""
        edges = self.start_edges(meso)
        room = int(self.start_room(edges).sum())
        if fleet > room:
            raise SettingError(
                "fleet",
                f"must fit on the network: {self.network.path.name} has room for {room} waiting "
                f"taxis on its {len(edges)} edges of at least {MIN_WAIT_EDGE_M:g} m, got {fleet}",
            )

    def _wait_successors(self) -> np.ndarray:
        """Per edge, one following edge a taxi may wait on (-1: none)."""
        ok = self.wait_edge[self._arc_from] & self.wait_edge[self._arc_to]
        nxt = np.full(self.network.n_edges, -1, np.int64)
        nxt[self._arc_from[ok][::-1]] = self._arc_to[ok][::-1]  # the first arc of each edge
        return nxt

    def _region_targets(self) -> np.ndarray:
        """Per region, the edge nearest its centre that a rebalanced taxi is sent to (a waiting
        edge followed by another; -1 if the region has none)."""
        served = np.flatnonzero(self.wait_edge & (self.wait_next >= 0) & (self.region_of_edge >= 0))
        target = np.full(len(self.region_xy), -1, np.int64)
        d = np.hypot(
            *(self.network.centroid_xy[served] - self.region_xy[self.region_of_edge[served]]).T
        )
        order = np.lexsort((d, self.region_of_edge[served]))
        reg = self.region_of_edge[served][order]
        first = np.ones(len(order), bool)
        first[1:] = reg[1:] != reg[:-1]
        target[reg[first]] = served[order][first]
        return target

    def set_traveltimes(self, traveltime_s: np.ndarray) -> None:
        """Edge travel times of the current period (seconds, per edge)."""
        net = self.network
        self.traveltime_s = np.asarray(traveltime_s, float)
        pace = self.traveltime_s / net.length_m
        w = np.maximum(self._arc_len * pace[self._arc_to], 1e-3)
        self._reverse = net.edge_graph(w, reverse=True)
        self._forward = self._reverse.T.tocsr()

    def route_times_s(
        self, routes: Sequence[np.ndarray], pos_m: np.ndarray, end_pos_m: np.ndarray
    ) -> np.ndarray:
        """Seconds to drive each route (edge rows, in order, with the junctions between them)
        from ``pos_m`` on its first edge to ``end_pos_m`` on its last, at the current times."""
        length, tt = self.network.length_m, self.traveltime_s
        if len(routes) == 0:
            return np.zeros(0)
        n = np.array([len(r) for r in routes])
        first = np.r_[0, np.cumsum(n)[:-1]]
        last = first + n - 1
        edges = np.concatenate(routes)
        pace = tt[edges] / length[edges]
        cost = tt[edges].copy()
        cost[1:] += self._arc_via_m(edges[:-1], edges[1:]) * pace[1:]
        cost[first] = tt[edges[first]]  # no junction before a route's first edge
        start = np.clip(pos_m, 0.0, length[edges[first]])
        end = np.clip(end_pos_m, 0.0, length[edges[last]])
        total = np.add.reduceat(cost, first)
        total -= start * pace[first] + (length[edges[last]] - end) * pace[last]
        return np.maximum(total, 0.0)

    def _arc_via_m(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        key = a * self.network.n_edges + b
        i = np.clip(np.searchsorted(self._arc_key, key), 0, len(self._arc_key) - 1)
        return np.where(self._arc_key[i] == key, self._arc_via[i], 0.0)

    def candidates(
        self,
        origin: np.ndarray,
        origin_pos_m: np.ndarray,
        budget_s: np.ndarray,
        veh_edge: np.ndarray,
        veh_pos_m: np.ndarray,
        veh_delay_s: np.ndarray,
        veh_busy: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Vehicle-request pairs whose pickup fits the budget.

        ``budget_s[r]``: seconds from now until request ``r``'s pickup deadline; ``veh_delay_s[v]``:
        seconds until vehicle ``v`` is free at ``veh_edge[v]``, ``veh_pos_m[v]``; ``veh_busy[v]``:
        whether it gets there with a customer to drop off. Returns request rows, vehicle rows, the
        approach time (from when the vehicle is free) and its distance.
        """
        net = self.network
        length, tt = net.length_m, self.traveltime_s
        empty = (np.zeros(0, np.int64),) * 2 + (np.zeros(0),) * 2
        if len(origin) == 0 or len(veh_edge) == 0:
            return empty
        limit = float(np.max(budget_s + tt[origin]))
        if limit <= 0:
            return empty
        sources, row_of = np.unique(origin, return_inverse=True)
        dist, pred = dijkstra(self._reverse, indices=sources, limit=limit, return_predecessors=True)
        rows = row_of.ravel()
        # time from vehicle position to the origin position, per (request, vehicle)
        head_s = (1.0 - veh_pos_m / length[veh_edge]) * tt[veh_edge]
        tail_s = (1.0 - origin_pos_m / length[origin]) * tt[origin]
        d = dist[rows][:, veh_edge]
        approach = head_s[None, :] + d - tail_s[:, None]
        same = veh_edge[None, :] == origin[:, None]
        ahead = same & (veh_pos_m[None, :] <= origin_pos_m[:, None])
        approach = np.where(
            ahead,
            (origin_pos_m[:, None] - veh_pos_m[None, :])
            / length[origin][:, None]
            * tt[origin][:, None],
            approach,
        )
        # behind on the origin edge: around the block, via the best successor
        loop = self._loop_s(dist, sources)[rows]
        approach = np.where(
            same & ~ahead, head_s[None, :] + loop[:, None] - tail_s[:, None], approach
        )
        arrive = np.where(np.isfinite(approach), veh_delay_s[None, :] + approach, np.inf)
        ok = arrive <= budget_s[:, None]
        merged = same & (np.abs(origin_pos_m[:, None] - veh_pos_m[None, :]) <= MIN_STOP_GAP_M)
        if veh_busy is not None:
            ok &= ~(merged & veh_busy[None, :])
        if self.max_candidates and ok.shape[1] > self.max_candidates:
            # only the vehicles that can be there first compete for a request
            k = self.max_candidates
            nearest = np.argpartition(arrive, k - 1, axis=1)[:, :k]
            keep = np.zeros_like(ok)
            np.put_along_axis(keep, nearest, True, axis=1)
            ok &= keep
        r, v = np.nonzero(ok)
        pickup_m = self._approach_m(
            pred,
            rows[r],
            origin[r],
            origin_pos_m[r],
            veh_edge[v],
            veh_pos_m[v],
            (same & ahead)[r, v],
        )
        return r, v, approach[r, v], pickup_m

    def _loop_s(self, dist: np.ndarray, sources: np.ndarray) -> np.ndarray:
        """Shortest time from the end of each source edge back to its end (around the block)."""
        return closing_arcs(dist, self._forward[sources])[0]

    def _approach_m(self, pred, row, origin, origin_pos, edge, pos, ahead) -> np.ndarray:
        """Driven distance along the search tree from each vehicle to its request's origin."""
        length = self.network.length_m
        total = np.where(
            ahead, origin_pos - pos, length[edge] - pos - (length[origin] - origin_pos)
        )
        cur = edge.copy()
        active = ~ahead & (cur != origin)
        for _ in range(self.network.n_edges):
            if not active.any():
                break
            idx = np.flatnonzero(active)
            nxt = pred[row[idx], cur[idx]]
            bad = nxt < 0
            nxt = np.where(bad, origin[idx], nxt)
            total[idx] += self._arc_via_m(cur[idx], nxt) + length[nxt]
            cur[idx] = nxt
            active[idx] = ~bad & (nxt != origin[idx])
        return np.maximum(total, 0.0)

    def assign(
        self,
        origin: np.ndarray,
        origin_pos_m: np.ndarray,
        od_m: np.ndarray,
        budget_s: np.ndarray,
        veh_edge: np.ndarray,
        veh_pos_m: np.ndarray,
        veh_delay_s: np.ndarray,
        veh_busy: np.ndarray | None = None,
    ) -> Assignment:
        """Profit-maximising matching of a batch's requests to vehicles (at most one each).

        Only feasible pairs with positive profit are assigned; see :meth:`candidates`.
        """
        r, v, approach_s, pickup_m = self.candidates(
            origin, origin_pos_m, budget_s, veh_edge, veh_pos_m, veh_delay_s, veh_busy
        )
        profit = self.params.pair_profit(od_m[r], pickup_m)
        keep = profit > 0
        r, v, approach_s, pickup_m, profit = (a[keep] for a in (r, v, approach_s, pickup_m, profit))
        if len(r) == 0:
            z = np.zeros(0)
            return Assignment(z.astype(np.int64), z.astype(np.int64), z, z, z, 0)
        veh_used, vcol = np.unique(v, return_inverse=True)
        cost = np.zeros((len(origin), len(veh_used)))
        cost[r, vcol] = -profit
        rows, cols = linear_sum_assignment(cost)
        chosen = cost[rows, cols] < 0
        rows, cols = rows[chosen], cols[chosen]
        pair = np.full(cost.shape, -1, np.int64)
        pair[r, vcol] = np.arange(len(r))
        pick = pair[rows, cols]
        return Assignment(r[pick], v[pick], approach_s[pick], pickup_m[pick], profit[pick], len(r))

    def rebalance(self, idle_edge: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Moves of idle vehicles beyond their region's even share to regions below it.

        Returns the moved vehicles' rows and their target edges; each surplus vehicle goes to the
        nearest free slot of a region short of vehicles (an assignment on straight-line distance).
        """
        targets = self.region_target
        regions = np.flatnonzero(targets >= 0)
        if len(idle_edge) == 0 or len(regions) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        reg = self.region_of_edge[idle_edge]
        share = int((reg >= 0).sum()) // len(regions)
        count = np.bincount(reg[reg >= 0], minlength=len(targets))
        surplus = []
        for g in np.flatnonzero(count > share):
            members = np.flatnonzero(reg == g)
            surplus.append(members[share:])
        movers = np.concatenate(surplus) if surplus else np.zeros(0, np.int64)
        need = np.maximum(share - count[regions], 0)
        slots = np.repeat(regions, need)
        if len(movers) == 0 or len(slots) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        xy = self.network.centroid_xy[idle_edge[movers]]
        d = np.hypot(*(xy[:, None, :] - self.region_xy[slots][None, :, :]).transpose(2, 0, 1))
        rows, cols = linear_sum_assignment(d)
        return movers[rows], targets[slots[cols]]


def _zone_regions(
    network: Network, zones: Sequence[Sequence[np.ndarray]]
) -> tuple[np.ndarray, np.ndarray]:
    """Zone of each edge by its centre (-1: in none) and each zone's centre (mean of its edges')."""
    lon, lat = network.xy_to_lonlat(*network.centroid_xy.T)
    region = np.full(network.n_edges, -1, np.int64)
    for z, rings in enumerate(zones):
        region[(region < 0) & inside_rings(rings, lon, lat)] = z
    xy = np.full((len(zones), 2), np.nan)
    for z in np.unique(region[region >= 0]):
        xy[z] = network.centroid_xy[region == z].mean(axis=0)
    return region, xy
