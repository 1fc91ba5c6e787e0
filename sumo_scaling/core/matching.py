"""Match points to nearby network edges, several candidates per point, with a KD-tree."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .network import Network


@dataclass(frozen=True)
class Candidates:
    """Up to ``k`` candidate edges per point, nearest first; ``edge == -1`` marks an empty slot.

    ``pos_m`` is the position of the point's projection along the edge, in edge-length metres.
    """

    edge: np.ndarray  # (n, k) int64
    pos_m: np.ndarray  # (n, k)
    dist_m: np.ndarray  # (n, k)

    @property
    def matched(self) -> np.ndarray:
        return self.edge[:, 0] >= 0


class EdgeMatcher:
    """Nearest-edge search over a network's passenger edges.

    Parameters
    ----------
    network
        The network.
    piece_m
        Shapes are cut into pieces of at most this length; the KD-tree holds their midpoints.
    """

    def __init__(self, network: Network, piece_m: float = 20.0):
        self.network = network
        edge, p0, p1, off0 = network.shape_pieces(piece_m)
        shape_len = network.shape_length_m
        self._scale = np.divide(
            network.length_m, shape_len, out=np.ones(network.n_edges), where=shape_len > 0
        )
        keep = network.passenger[edge]
        self._p0, self._p1, self._off0, self._edge = p0[keep], p1[keep], off0[keep], edge[keep]
        self._half_piece = float(np.max(np.hypot(*(self._p1 - self._p0).T), initial=0)) / 2
        self._tree = cKDTree((self._p0 + self._p1) / 2)

    def candidates(
        self,
        x: np.ndarray,
        y: np.ndarray,
        k: int = 4,
        radius_m: float = 100.0,
        tolerance_m: float = 30.0,
        search: int = 32,
    ) -> Candidates:
        """Candidate edges of each point.

        Parameters
        ----------
        x, y
            Points in network metres.
        k
            Most candidates kept per point.
        radius_m
            A point with no edge this close is unmatched.
        tolerance_m
            Edges farther than the nearest edge plus this are not candidates.
        search
            Shape pieces examined per point.
        """
        pts = np.column_stack([x, y])
        n = len(pts)
        search = min(search, len(self._edge))
        _, idx = self._tree.query(pts, k=search, distance_upper_bound=radius_m + self._half_piece)
        idx = idx.reshape(n, search)
        valid = idx < len(self._edge)
        idx = np.where(valid, idx, 0)
        p0, p1 = self._p0[idx], self._p1[idx]
        d = p1 - p0
        dd = np.einsum("nkj,nkj->nk", d, d)
        t = np.clip(
            np.einsum("nkj,nkj->nk", pts[:, None, :] - p0, d) / np.where(dd > 0, dd, 1), 0.0, 1.0
        )
        proj = p0 + d * t[..., None]
        dist = np.hypot(*(pts[:, None, :] - proj).transpose(2, 0, 1))
        dist = np.where(valid & (dist <= radius_m), dist, np.inf)
        edge = self._edge[idx]
        pos = (self._off0[idx] + np.sqrt(dd) * t) * self._scale[edge]
        pos = np.minimum(pos, self.network.length_m[edge])
        # per row: nearest first, then only the first (nearest) piece of each edge
        order = np.argsort(dist, axis=1, kind="stable")
        dist, edge, pos = (np.take_along_axis(v, order, axis=1) for v in (dist, edge, pos))
        by_edge = np.argsort(edge, axis=1, kind="stable")
        e_sorted = np.take_along_axis(edge, by_edge, axis=1)
        dup_sorted = np.zeros_like(e_sorted, dtype=bool)
        dup_sorted[:, 1:] = e_sorted[:, 1:] == e_sorted[:, :-1]
        dup = np.empty_like(dup_sorted)
        np.put_along_axis(dup, by_edge, dup_sorted, axis=1)
        ok = ~dup & np.isfinite(dist) & (dist <= dist[:, :1] + tolerance_m)
        rank = np.cumsum(ok, axis=1) - 1
        ok &= rank < k
        rows, cols = np.nonzero(ok)
        out_e = np.full((n, k), -1, np.int64)
        out_p = np.zeros((n, k))
        out_d = np.full((n, k), np.inf)
        slot = rank[rows, cols]
        out_e[rows, slot] = edge[rows, cols]
        out_p[rows, slot] = pos[rows, cols]
        out_d[rows, slot] = dist[rows, cols]
        return Candidates(out_e, out_p, out_d)
