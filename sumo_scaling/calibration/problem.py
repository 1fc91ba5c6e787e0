"""What a fit works on: a network's per-edge terms and one period's (or fold's) trips."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..core.network import Network
from .route_factors import carry


def upper_bounds(speed_mps: np.ndarray, min_speed_mps: float) -> np.ndarray:
    """Largest factor per edge: the one that brings it down to the minimum speed (at least 1)."""
    return np.maximum(speed_mps / min_speed_mps, 1.0)


@dataclass(frozen=True, eq=False)
class EdgeTerms:
    """Per-edge terms shared by every fit on one network.

    ``free_time_s``: free-flow travel time; ``upper``: largest factor (the paper's
    ``x_e t_e <= length_e / S_min``); ``cells`` (edges x cells): the grid cells of the fill and
    of RSM's prior; ``length_m``: the lengths of RSM's pace prior (``None``: unit speed, which
    makes RSM's cell level a factor instead of a pace); ``cell_ij``: the cells' (column, row)
    on the grid.
    """

    free_time_s: np.ndarray
    upper: np.ndarray
    cells: sp.csr_matrix
    length_m: np.ndarray | None = None
    cell_ij: np.ndarray | None = None

    @classmethod
    def of(cls, network: Network, min_speed_kmh: float, cell_m: float) -> EdgeTerms:
        cells, ij = network.edge_cells(cell_m)
        upper = upper_bounds(network.speed_mps, min_speed_kmh / 3.6)
        return cls(network.free_flow_time_s, upper, cells, network.length_m, ij)

    @property
    def n_edges(self) -> int:
        return len(self.free_time_s)


@dataclass(frozen=True, eq=False)
class FitProblem:
    """Trips to fit: ``routes`` (trips x edges) of driven edge shares, recorded ``duration_s``,
    and ``od_key`` numbering their origin-destination edge pairs; ``edges`` of the network."""

    routes: sp.csr_matrix
    duration_s: np.ndarray
    od_key: np.ndarray
    edges: EdgeTerms

    def __len__(self) -> int:
        return len(self.duration_s)

    def subset(self, rows: np.ndarray) -> FitProblem:
        routes = carry(self.routes[rows], self.routes, rows=rows)
        return FitProblem(routes, self.duration_s[rows], self.od_key[rows], self.edges)

    def averaged(self) -> tuple[sp.csr_matrix, np.ndarray]:
        """Routes and durations averaged over the trips of each origin-destination pair."""
        return average_by_key(self.routes, self.duration_s, self.od_key)


def average_by_key(a: sp.csr_matrix, t_s: np.ndarray, key: np.ndarray):
    """Average the rows (and durations) that share a key, e.g. one origin-destination pair."""
    uniq, inv = np.unique(key, return_inverse=True)
    if len(uniq) == len(key):
        return a, t_s
    counts = np.bincount(inv)
    g = sp.csr_matrix((1.0 / counts[inv], (inv, np.arange(len(key)))), shape=(len(uniq), len(key)))
    return carry((g @ a).tocsr(), a, left=g), g @ t_s
