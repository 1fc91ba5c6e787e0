"""Edges that a period's routes only ever drive together, with proportional shares: the trips
observe their summed time alone. SSM's and ASM's solvers take each such group as one variable
(the same optimum on fewer variables), and the group's edges then share one factor."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .route_factors import carry

#: Largest difference, relative to a column's largest entry, between columns taken as
#: proportional.
PROPORTIONAL_RTOL = 1e-9


@dataclass(frozen=True)
class EdgeGroups:
    """Columns of a matrix ``m`` (observations x edges) in groups of proportional ones:
    ``m[:, j] = scale[j] * m[:, first[group[j]]] / scale[first[group[j]]]``."""

    group: np.ndarray
    scale: np.ndarray
    first: np.ndarray

    @classmethod
    def of(cls, m: sp.spmatrix) -> EdgeGroups:
        """Groups found by two random projections of the columns scaled to a largest entry of
        1, each then checked entry by entry (a column that fails stays alone)."""
        c = sp.csc_matrix(m)
        n, k = c.shape
        counts = np.diff(c.indptr)
        scale = np.zeros(k)
        has = counts > 0
        scale[has] = np.maximum.reduceat(np.abs(c.data), c.indptr[:-1][has])
        unit = c @ sp.diags(np.divide(1.0, scale, out=np.zeros(k), where=has))
        probes = np.random.default_rng(0).random((2, n))
        keys = np.column_stack([counts, np.round(unit.T @ probes.T, 6)])
        _, group = np.unique(keys, axis=0, return_inverse=True)
        group = group.ravel()
        first = _first_members(group)
        off = unit - unit[:, first[group]]
        bad = np.zeros(k, bool)
        if off.nnz:
            off = sp.csc_matrix(off)
            err = np.zeros(k)
            nz = np.diff(off.indptr) > 0
            err[nz] = np.maximum.reduceat(np.abs(off.data), off.indptr[:-1][nz])
            bad = err > PROPORTIONAL_RTOL
        if bad.any():
            group = np.where(bad, group.max() + 1 + np.cumsum(bad) - 1, group)
            _, group = np.unique(group, return_inverse=True)
            first = _first_members(group)
        return cls(group, scale, first)

    @property
    def n_groups(self) -> int:
        return len(self.first)

    def matrix(self, m: sp.spmatrix) -> sp.csr_matrix:
        """One column per group, for a factor-like variable w: the group's times
        Σ_j m[:, j] x_j are w times the sum of its columns."""
        first = sp.csc_matrix(m)[:, self.first]
        ratio = np.divide(
            self._total(),
            self.scale[self.first],
            out=np.ones(self.n_groups),
            where=self.scale[self.first] > 0,
        )
        return carry((first @ sp.diags(ratio)).tocsr(), m, cols=self.first, scale=ratio)

    def bounds(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The bounds of w: the scale-weighted means of its edges' bounds."""
        return self._mean(lo), self._mean(hi)

    def split(self, w: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Each edge's factor from its group's w: one factor for the whole group, where a
        bound holds some of them the others' raised or lowered alike, so that the group's time
        stays w times the sum of its columns."""
        target = w * self._total()
        x = np.clip(w[self.group], lo, hi)
        for _ in range(int(np.bincount(self.group).max()) + 1):
            short = target - np.bincount(self.group, self.scale * x, self.n_groups)
            if np.all(np.abs(short) <= 1e-12 * np.maximum(np.abs(target), 1.0)):
                break
            up = short[self.group] > 0
            movable = np.where(up, x < hi, x > lo)
            room = np.bincount(self.group, self.scale * movable, self.n_groups)
            step = np.divide(short, room, out=np.zeros(self.n_groups), where=room > 0)
            x = np.clip(x + np.where(movable, step[self.group], 0.0), lo, hi)
        return x

    def _total(self) -> np.ndarray:
        return np.bincount(self.group, self.scale, self.n_groups)

    def _mean(self, v: np.ndarray) -> np.ndarray:
        total = self._total()
        weighted = np.bincount(self.group, self.scale * v, self.n_groups)
        return np.divide(weighted, total, out=v[self.first].astype(float), where=total > 0)


def solve_grouped(
    solve: Callable[..., np.ndarray], m: sp.csr_matrix, t: np.ndarray, lo, hi, *args
) -> np.ndarray:
    """The factors x of ``solve(m, t, lo, hi, *args)``, a bounded fit of the routes' times
    ``m x`` to ``t``, found over the :class:`EdgeGroups` of ``m``: the same optimum, with the
    edges of a group at one factor."""
    groups = EdgeGroups.of(m)
    lo_w, hi_w = groups.bounds(lo, hi)
    w = solve(groups.matrix(m), t, lo_w, hi_w, *args)
    return groups.split(np.clip(w, lo_w, hi_w), lo, hi)


def _first_members(group: np.ndarray) -> np.ndarray:
    """The first column of each group (groups numbered 0..G-1)."""
    first = np.full(int(group.max()) + 1 if len(group) else 0, len(group))
    np.minimum.at(first, group, np.arange(len(group)))
    return first
