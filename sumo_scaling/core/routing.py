"""Shortest-distance routing of many trips at once on the network's edge graph.

Nodes of the graph are edges; an arc u -> v is a connection, weighted by the junction lanes it
crosses plus the length of v. One Dijkstra tree (``scipy.sparse.csgraph``) is grown per distinct
origin edge, in blocks of origins. Distances include the junction lanes, as libsumo's
``findRoute`` length does.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from .matching import Candidates
from .network import Network, sumo_binary
from .progress import progress_bar

#: Slack of the bounded search: routes longer than 2 x recorded distance + this are not examined
#: unless no shorter candidate pair exists.
DETOUR_SLACK_M = 2000.0
#: Least share of an edge in a route's matrix: a pickup at the very end of its edge (or a drop-off
#: at the very start) leaves a share of float noise, and an edge with only such shares would
#: count as observed while no trip time says anything about it.
MIN_SHARE = 1e-6


@dataclass(frozen=True)
class Routes:
    """The chosen route of every trip (``ok`` false: no candidate pair is connected).

    Route ``i`` traverses ``edges[ptr[i]:ptr[i+1]]`` in order, each for the fraction ``frac`` of its
    length (partial first and last edges). ``distance_m`` is the route length from the pickup
    position to the drop-off position, junctions included.
    """

    ok: np.ndarray
    origin: np.ndarray
    origin_pos_m: np.ndarray
    destination: np.ndarray
    destination_pos_m: np.ndarray
    distance_m: np.ndarray
    ptr: np.ndarray
    edges: np.ndarray
    frac: np.ndarray

    def matrix(self, n_edges: int, rows: np.ndarray | None = None) -> sp.csr_matrix:
        """Sparse (routes x edges) matrix of traversed edge fractions, those below
        :data:`MIN_SHARE` left out."""
        share = np.where(self.frac < MIN_SHARE, 0.0, self.frac)
        m = sp.csr_matrix((share, self.edges, self.ptr), shape=(len(self.ptr) - 1, n_edges))
        m.eliminate_zeros()
        return m if rows is None else m[rows]


@dataclass(frozen=True)
class MixedRoutes:
    """Each trip's row the weighted mean of several candidate routes: ``weights`` (trips x
    candidates, CSR) over the rows of ``candidates``; the ends and ``distance_m`` are those of
    each trip's heaviest candidate (``ok``: it has one)."""

    ok: np.ndarray
    origin: np.ndarray
    origin_pos_m: np.ndarray
    destination: np.ndarray
    destination_pos_m: np.ndarray
    distance_m: np.ndarray
    weights: sp.csr_matrix
    candidates: Routes

    def matrix(self, n_edges: int, rows: np.ndarray | None = None) -> sp.csr_matrix:
        w = self.weights if rows is None else self.weights[rows]
        return (w @ self.candidates.matrix(n_edges)).tocsr()


class Router:
    """Batched shortest-distance router over a :class:`Network`'s passenger edges."""

    def __init__(self, network: Network):
        self.network = network
        w = np.maximum(network.arc_via_length_m + network.length_m[network.arc_to], 1e-6)
        self.graph = network.edge_graph(w)
        self._into = network.edge_graph(w, reverse=True)  # arcs grouped by their head

    def _cycle(self, dist: np.ndarray, sources: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Shortest way from each source edge back onto itself: length and last edge before it."""
        return closing_arcs(dist, self._into[sources])

    def _pair_distance(self, dist, cyc, row, o, po, d, pd_):
        """Route length between positions ``po`` on ``o`` and ``pd_`` on ``d``."""
        length = self.network.length_m
        net = length[o] - po + dist[row, d] - (length[d] - pd_)
        same = o == d
        fwd = same & (pd_ >= po)
        net = np.where(fwd, pd_ - po, net)
        loop = same & ~fwd
        return np.where(loop, length[o] - po + cyc[row] - (length[o] - pd_), net)

    def _blocks(self, o: np.ndarray, need_m: np.ndarray, block: int):
        """Group items by origin edge into Dijkstra blocks of similar search radius.

        Yields ``(sources, limit_m, items, rows)``: ``items[j]`` starts at ``sources[rows[j]]``.
        """
        sources, inv = np.unique(o, return_inverse=True)
        need_src = np.zeros(len(sources))
        np.maximum.at(need_src, inv, need_m)
        order = np.argsort(need_src, kind="stable")
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        item_rank = rank[inv]
        items_sorted = np.argsort(item_rank, kind="stable")
        ranks_sorted = item_rank[items_sorted]
        for lo in range(0, len(sources), block):
            a, b = np.searchsorted(ranks_sorted, [lo, lo + block])
            items = items_sorted[a:b]
            src_idx = order[lo : lo + block]
            yield sources[src_idx], float(need_src[src_idx].max()), items, item_rank[items] - lo

    def _pair_distances(self, o, po, d, pd_, need_m, block, bar) -> np.ndarray:
        net = np.full(len(o), np.inf)
        for src, limit, items, rows in self._blocks(o, need_m, block):
            dist = dijkstra(self.graph, indices=src, limit=limit)
            cyc, _ = self._cycle(dist, src)
            net[items] = self._pair_distance(
                dist, cyc, rows, o[items], po[items], d[items], pd_[items]
            )
            _tick(bar, len(src))
        return net

    def pair_distances(
        self, o: np.ndarray, po: np.ndarray, d: np.ndarray, pd_: np.ndarray, block: int = 256
    ) -> np.ndarray:
        """Shortest route length from position ``po`` on edge ``o`` to ``pd_`` on ``d``, for
        every item (inf: unreachable)."""
        return self._pair_distances(o, po, d, pd_, np.full(len(o), np.inf), block, None)

    def paths(
        self,
        o: np.ndarray,
        po: np.ndarray,
        d: np.ndarray,
        pd_: np.ndarray,
        distance_m: np.ndarray,
        block: int = 256,
        progress: bool = False,
    ) -> Routes:
        """The shortest routes of given end positions whose lengths ``distance_m`` are known
        (from :meth:`pair_distances`; NaN or inf: no route, ``ok`` false)."""
        ok = np.isfinite(distance_m) & (o >= 0) & (d >= 0)
        o, d = np.where(ok, o, -1), np.where(ok, d, -1)
        dist = np.where(ok, distance_m, np.nan)
        with progress_bar(progress, "route", " origins", len(np.unique(o[ok]))) as bar:
            ptr, edges, frac = self._paths(o, po, d, pd_, dist, ok, block, bar)
        return Routes(ok, o, po, d, pd_, dist, ptr, edges, frac)

    def route(
        self,
        origins: Candidates,
        destinations: Candidates,
        target_m: np.ndarray | None = None,
        block: int = 256,
        progress: bool = False,
    ) -> Routes:
        """Choose a candidate pair per trip and its shortest-distance route.

        Parameters
        ----------
        origins, destinations
            Candidate edges of pickups and drop-offs (same number of rows).
        target_m
            Recorded trip distances: the pair whose route is closest to it is chosen; without it
            (or where it is not finite) the shortest route.
        block
            Dijkstra sources per block (memory: ``block * n_edges * 12`` bytes).
        """
        n, k = origins.edge.shape
        kd = destinations.edge.shape[1]
        target = np.full(n, np.nan) if target_m is None else np.asarray(target_m, float)
        # all candidate pairs, flattened
        ti = np.repeat(np.arange(n), k * kd)
        oi = np.tile(np.repeat(np.arange(k), kd), n)
        di = np.tile(np.arange(kd), n * k)
        o = origins.edge[ti, oi]
        d = destinations.edge[ti, di]
        valid = (o >= 0) & (d >= 0)
        ti, oi, di, o, d = ti[valid], oi[valid], di[valid], o[valid], d[valid]
        po = origins.pos_m[ti, oi]
        pd_ = destinations.pos_m[ti, di]
        # a pair whose route is longer than 2 * target + slack can never be the closest one, so
        # each Dijkstra block stops there; trips left without a good pair are searched unbounded
        t = target[ti]
        need = np.where(np.isfinite(t), 2 * t + DETOUR_SLACK_M + self.network.length_m[d], np.inf)
        with progress_bar(progress, "route", " origins", 2 * len(np.unique(o))) as bar:
            net = self._pair_distances(o, po, d, pd_, need, block, bar)
            best, score = _choose(ti, net, t)
            redo_trip = np.ones(n, bool)
            good = score[best] <= np.where(np.isfinite(t[best]), t[best] + DETOUR_SLACK_M, np.inf)
            redo_trip[ti[best[good]]] = False
            redo = np.flatnonzero(redo_trip[ti] & np.isfinite(need))
            if len(redo):
                unbounded = np.full(len(redo), np.inf)
                net[redo] = self._pair_distances(
                    o[redo], po[redo], d[redo], pd_[redo], unbounded, block, None
                )
                best, score = _choose(ti, net, t)
            best = best[np.isfinite(score[best])]
            ok = np.zeros(n, bool)
            ok[ti[best]] = True
            chosen_o = np.full(n, -1, np.int64)
            chosen_d = np.full(n, -1, np.int64)
            chosen_po = np.zeros(n)
            chosen_pd = np.zeros(n)
            dist_m = np.full(n, np.nan)
            chosen_o[ti[best]], chosen_d[ti[best]] = o[best], d[best]
            chosen_po[ti[best]], chosen_pd[ti[best]] = po[best], pd_[best]
            dist_m[ti[best]] = net[best]
            ptr, edges, frac = self._paths(
                chosen_o, chosen_po, chosen_d, chosen_pd, dist_m, ok, block, bar
            )
        return Routes(ok, chosen_o, chosen_po, chosen_d, chosen_pd, dist_m, ptr, edges, frac)

    def _paths(self, o, po, d, pd_, dist_m, ok, block, bar):
        """Edge sequences of the chosen pairs, from the Dijkstra predecessor trees."""
        length = self.network.length_m
        n = len(o)
        trip_parts, edge_parts, step_parts = [], [], []
        ok_idx = np.flatnonzero(ok)
        # the Dijkstra distance to the destination is at most the route plus one edge
        need = dist_m[ok_idx] + np.maximum(length[o[ok_idx]], length[d[ok_idx]]) + 1.0
        for src, limit, items, row in self._blocks(o[ok_idx], need, block):
            dist, pred = dijkstra(self.graph, indices=src, limit=limit, return_predecessors=True)
            _, cyc_pred = self._cycle(dist, src)
            trips = ok_idx[items]
            same = o[trips] == d[trips]
            loop = same & (pd_[trips] < po[trips])
            single = same & ~loop
            # walk back from the destination (for a loop: from the edge before re-entering o)
            cur = np.where(loop, cyc_pred[row], d[trips])
            cur = np.where(single, -1, cur)
            step = np.zeros(len(trips), np.int64)
            # the last edge of a loop is o itself, the first edge is o in all cases
            trip_parts.append(trips[loop])
            edge_parts.append(o[trips[loop]])
            step_parts.append(np.full(loop.sum(), 1 << 40))
            active = cur >= 0
            active &= ~((cur == o[trips]) & ~loop)
            while active.any():
                idx = np.flatnonzero(active)
                trip_parts.append(trips[idx])
                edge_parts.append(cur[idx])
                step_parts.append(-step[idx])
                step[idx] += 1
                cur[idx] = pred[row[idx], cur[idx]]
                active[idx] = (cur[idx] >= 0) & (cur[idx] != o[trips[idx]])
            trip_parts.append(trips)
            edge_parts.append(o[trips])
            step_parts.append(np.full(len(trips), -(1 << 40)))
            _tick(bar, len(src))
        tr = np.concatenate(trip_parts) if trip_parts else np.zeros(0, np.int64)
        ed = np.concatenate(edge_parts) if edge_parts else np.zeros(0, np.int64)
        st = np.concatenate(step_parts) if step_parts else np.zeros(0, np.int64)
        order = np.lexsort((st, tr))
        tr, ed = tr[order], ed[order]
        ptr = np.concatenate([[0], np.cumsum(np.bincount(tr, minlength=n))]).astype(np.int64)
        frac = np.ones(len(ed))
        has = ptr[1:] > ptr[:-1]
        first_i = ptr[:-1][has]
        last_i = ptr[1:][has] - 1
        tid = np.flatnonzero(has)
        frac[first_i], frac[last_i] = end_fractions(
            length[o[tid]], length[d[tid]], po[tid], pd_[tid], first_i == last_i
        )
        return ptr, ed, np.clip(frac, 0.0, 1.0)


def end_fractions(
    first_m: np.ndarray, last_m: np.ndarray, pos_m: np.ndarray, arrival_m: np.ndarray, single
) -> tuple[np.ndarray, np.ndarray]:
    """Shares of a route's first and last edge (lengths ``first_m``, ``last_m``) driven from
    ``pos_m`` on the first to ``arrival_m`` on the last; ``single``: both are one edge."""
    first = (first_m - pos_m) / first_m
    return first, np.where(single, (arrival_m - pos_m) / first_m, arrival_m / last_m)


def closing_arcs(dist: np.ndarray, arcs: sp.csr_matrix) -> tuple[np.ndarray, np.ndarray]:
    """Best way to close a loop at each search's source.

    Row ``i`` of ``arcs`` holds the arcs that close search ``i``'s loop (weight in ``data``, the
    other end in ``indices``) and ``dist[i]`` the search's distances; returns the shortest
    ``dist + arc`` per row and the arc end that gives it (-1: none).
    """
    rows = np.repeat(np.arange(arcs.shape[0]), np.diff(arcs.indptr))
    total = dist[rows, arcs.indices] + arcs.data
    best = np.full(arcs.shape[0], np.inf)
    np.minimum.at(best, rows, total)
    end = np.full(arcs.shape[0], -1, np.int64)
    hit = total <= best[rows]
    end[rows[hit]] = arcs.indices[hit]
    return best, end


def fastest_time_s(network: Network, traveltime_s: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """Fastest time from the start of each source edge to the end of every edge (sources x
    edges; inf: unreachable) on ``traveltime_s`` per edge plus the junctions' fixed times."""
    return (
        dijkstra(network.time_graph(traveltime_s), indices=np.asarray(sources))
        + traveltime_s[np.asarray(sources)][:, None]
    )


def findroute_distance_routes(
    net_file: str | Path, pairs: list[tuple[str, str]], timing: dict | None = None
) -> list[tuple[list[str], float]]:
    """Shortest-distance routes by libsumo ``simulation.findRoute``, the reference for the Router.

    SUMO's minor-link and turnaround penalties are off, so findRoute minimises distance (see
    :func:`findroute_on_weights`). Starts and closes a libsumo simulation; ``timing`` receives
    ``route_s``, the seconds spent in findRoute alone.
    """
    import libsumo

    libsumo.start(
        [
            sumo_binary("sumo"),
            "-n",
            str(net_file),
            "--weights.minor-penalty",
            "0",
            "--weights.turnaround-penalty",
            "0",
            "--no-step-log",
            "--no-warnings",
        ]
    )
    try:
        edges = libsumo.edge.getIDList()
        return findroute_on_weights(
            pairs, edges, [libsumo.lane.getLength(f"{e}_0") for e in edges], timing
        )
    finally:
        libsumo.close()


def findroute_on_weights(
    pairs, edges, weight, timing: dict | None = None
) -> list[tuple[list[str], float]]:
    """Routes by the running libsumo's ``findRoute`` with each of ``edges`` timed at its
    ``weight`` (its length: shortest-distance routes; its travel time: fastest routes).

    Returns ``(edges, length_m)`` per pair of edge ids (no edges where it finds no route).
    """
    import libsumo

    for e, w in zip(edges, weight):
        libsumo.edge.adaptTraveltime(e, float(w))
    out = []
    clock = time.perf_counter()
    for a, b in pairs:
        r = libsumo.simulation.findRoute(a, b)
        out.append((list(r.edges), float(r.length)))
    if timing is not None:
        timing["route_s"] = time.perf_counter() - clock
    return out


def _choose(ti: np.ndarray, net: np.ndarray, target: np.ndarray):
    """Best pair of each trip: finite, closest to the target (shortest where it has none)."""
    score = np.where(np.isfinite(target), np.abs(net - target), net)
    score = np.where(np.isfinite(net), score, np.inf)
    order = np.lexsort((net, score, ti))
    first = np.ones(len(order), bool)
    first[1:] = ti[order][1:] != ti[order][:-1]
    return order[first], score


def _tick(bar, n: int) -> None:
    if bar is not None:
        bar.update(n)
