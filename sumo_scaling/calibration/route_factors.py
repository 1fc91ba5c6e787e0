"""Route matrices as the product of two sparser ones.

Dense periods' routes drive the same runs of edges again and again (an avenue between two cross
streets, a bridge's ramps). With ``inner``'s rows those runs (and each edge alone) and ``outer``
saying which runs and which partly driven edges each route covers, ``m = outer @ inner``, and
the products ``m x`` and ``mᵀ r`` that first-order fits spend their time on cost about the
nonzeros of both factors: a quarter of m's or fewer on a month-density period.

A period's routes are factored once (:func:`factor_once`); the matrices fits derive from them
(a fold's rows, averages by origin-destination pair, used columns in seconds, edge groups, a
window's blocks) carry factors derived at little cost (:func:`carry`, :func:`carry_blocks`),
kept for as long as the matrix lives.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

#: Smallest route matrix (nonzeros) worth factoring.
FACTOR_MIN_NNZ = 500_000
#: A route's entry for an edge counts as the whole edge when within this of the edge's
#: largest entry, relative.
WHOLE_EDGE_RTOL = 1e-12
#: Routes sampled to choose each round's pairs of runs to join.
PAIR_SAMPLE_ROWS = 4_000
#: Fewest routes (estimated from the sample) that must drive both runs of a pair.
PAIR_MIN_ROUTES = 8
#: Rounds stop when one removes fewer than this share of both factors' nonzeros.
MIN_ROUND_GAIN = 0.03
MAX_ROUNDS = 24
#: Factors are used when they hold at most this share of m's nonzeros.
MAX_FACTORED_SHARE = 0.5

_FACTORS: dict[int, FactoredRoutes | None] = {}


@dataclass(frozen=True, eq=False)
class FactoredRoutes:
    """``m = outer @ inner``: products with m and, through :attr:`T`, with mᵀ."""

    outer: sp.csr_matrix
    inner: sp.csr_matrix

    @property
    def shape(self) -> tuple[int, int]:
        return self.outer.shape[0], self.inner.shape[1]

    @property
    def nnz(self) -> int:
        return self.outer.nnz + self.inner.nnz

    @property
    def T(self) -> _Transposed:
        return _Transposed(self.outer.T, self.inner.T)

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        return self.outer @ (self.inner @ x)


@dataclass(frozen=True, eq=False)
class _Transposed:
    outer_t: sp.spmatrix
    inner_t: sp.spmatrix

    def __matmul__(self, r: np.ndarray) -> np.ndarray:
        return self.inner_t @ (self.outer_t @ r)


def route_products(m: sp.csr_matrix, factor: bool = False):
    """``(m, mᵀ)`` for products: m's factors where it has some (:func:`carry`; with ``factor``,
    those of :func:`factor_once`) and they hold at most :data:`MAX_FACTORED_SHARE` of its
    nonzeros, else m itself."""
    f = factor_once(m) if factor else _FACTORS.get(id(m))
    if f is None or f.nnz > MAX_FACTORED_SHARE * m.nnz:
        return m, m.T
    return f, f.T


def factor_once(m: sp.csr_matrix) -> FactoredRoutes | None:
    """m's factors (:func:`factor_routes`, made once for as long as m lives) where m has at
    least :data:`FACTOR_MIN_NNZ` nonzeros and they hold at most :data:`MAX_FACTORED_SHARE` of
    them, else None (then nothing derived from m carries factors or is factored anew)."""
    if id(m) not in _FACTORS and m.nnz >= FACTOR_MIN_NNZ:
        f = factor_routes(m)
        _attach(m, f if f.nnz <= MAX_FACTORED_SHARE * m.nnz else None)
    return _FACTORS.get(id(m))


def carry(
    new: sp.csr_matrix,
    old: sp.spmatrix,
    rows: np.ndarray | None = None,
    left: sp.spmatrix | None = None,
    cols: np.ndarray | None = None,
    scale: np.ndarray | None = None,
) -> sp.csr_matrix:
    """``new`` (``left @ old[rows][:, cols] @ diag(scale)``, each part optional), with the
    factors that follow from old's where old has some, and marked as not worth factoring where
    old's were not."""
    if id(old) not in _FACTORS:
        return new
    f = _FACTORS[id(old)]
    if f is None:
        _attach(new, None)
        return new
    outer = f.outer if rows is None else f.outer[rows]
    outer = outer if left is None else sp.csr_matrix(left @ outer)
    inner = f.inner if cols is None else f.inner[:, cols]
    inner = inner if scale is None else inner @ sp.diags(scale)
    _attach(new, FactoredRoutes(outer, sp.csr_matrix(inner)))
    return new


def carry_blocks(new: sp.csr_matrix, blocks) -> sp.csr_matrix:
    """``new`` (the block diagonal of ``blocks``), with factors where every block has some."""
    fs = [_FACTORS.get(id(block)) for block in blocks]
    if fs and all(f is not None for f in fs):
        outer = sp.block_diag([f.outer for f in fs], format="csr")
        _attach(new, FactoredRoutes(outer, sp.block_diag([f.inner for f in fs], format="csr")))
    return new


def _attach(m: sp.spmatrix, f: FactoredRoutes | None) -> None:
    _FACTORS[id(m)] = f
    weakref.finalize(m, _FACTORS.pop, id(m), None)


def factor_routes(m: sp.csr_matrix) -> FactoredRoutes:
    """Factors of m (routes x columns, nonnegative): each column's largest entry taken as its
    whole length, the pattern of whole-length entries is compressed by joining, round after
    round, pairs of runs that many routes drive both of (each run joined at most once a round,
    with the partner it shares most routes with, when that choice is mutual), the others are
    kept as they are."""
    m = sp.csr_matrix(m)
    n, k = m.shape
    whole, part, length = _split_whole(m)
    members = sp.identity(k, format="csr")
    step = max(1, n // PAIR_SAMPLE_ROWS)
    for _ in range(MAX_ROUNDS):
        first, second = _pairs(whole[::step], PAIR_MIN_ROUTES / step)
        if not len(first):
            break
        before = whole.nnz
        whole, join = _joined(whole, first, second)
        members = sp.vstack([members, join.T @ members], format="csr")
        if before - whole.nnz < MIN_ROUND_GAIN * (whole.nnz + part.nnz + members.nnz):
            break
    live = np.flatnonzero(whole.getnnz(axis=0) > 0)
    outer = sp.hstack([whole[:, live], part], format="csr")
    runs = members[live] @ sp.diags(length)
    inner = sp.vstack([runs, sp.identity(k, format="csr")], format="csr")
    return FactoredRoutes(outer, inner)


def _split_whole(m: sp.csr_matrix) -> tuple[sp.csr_matrix, sp.csr_matrix, np.ndarray]:
    """(pattern of m's whole-length entries, m's other entries, each column's largest entry)."""
    n, k = m.shape
    length = _major_max(m.tocsc())
    ref = length[m.indices]
    is_whole = np.abs(m.data - ref) <= WHOLE_EDGE_RTOL * ref
    whole_ptr = np.concatenate([[0], np.cumsum(is_whole)])[m.indptr]
    whole = sp.csr_matrix((np.ones(whole_ptr[-1]), m.indices[is_whole], whole_ptr), shape=(n, k))
    part = sp.csr_matrix(
        (m.data[~is_whole], m.indices[~is_whole], m.indptr - whole_ptr), shape=(n, k)
    )
    return whole, part, length


def _major_max(c: sp.csr_matrix | sp.csc_matrix) -> np.ndarray:
    """The largest entry of each row of a CSR matrix (column of a CSC one); 0 where empty."""
    top = np.zeros(len(c.indptr) - 1)
    has = np.diff(c.indptr) > 0
    top[has] = np.maximum.reduceat(c.data, c.indptr[:-1][has])
    return top


def _pairs(sample: sp.csr_matrix, min_shared: float, passes: int = 4):
    """Disjoint pairs of columns that the sample's rows share most, each the other's first
    choice; up to ``passes`` times over the columns not yet paired."""
    shared = (sample.T @ sample).tocoo()
    k = shared.shape[0]
    keep = (shared.row != shared.col) & (shared.data >= min_shared)
    row, col, count = shared.row[keep], shared.col[keep], shared.data[keep]
    firsts, seconds = [], []
    paired = np.zeros(k, bool)
    for _ in range(passes):
        if not len(count):
            break
        best = _row_argmax(sp.csr_matrix((count, (row, col)), shape=(k, k)))
        a = np.flatnonzero(best >= 0)
        a = a[(best[best[a]] == a) & (a < best[a])]
        if not len(a):
            break
        firsts.append(a)
        seconds.append(best[a])
        paired[a] = paired[best[a]] = True
        keep = ~(paired[row] | paired[col])
        row, col, count = row[keep], col[keep], count[keep]
    if not firsts:
        return np.zeros(0, int), np.zeros(0, int)
    return np.concatenate(firsts), np.concatenate(seconds)


def _row_argmax(c: sp.csr_matrix) -> np.ndarray:
    """Each row's column of its largest entry (the first of ties; -1 for an empty row)."""
    best = np.full(c.shape[0], -1)
    if not c.nnz:
        return best
    rows = np.repeat(np.arange(c.shape[0]), np.diff(c.indptr))
    hits = np.flatnonzero(c.data == _major_max(c)[rows])
    r, first = np.unique(rows[hits], return_index=True)
    best[r] = c.indices[hits[first]]
    return best


def _joined(whole: sp.csr_matrix, first: np.ndarray, second: np.ndarray):
    """``whole`` with each route that drives both runs of a pair driving their join (a new
    column) instead, and the matrix (runs x pairs) of which runs each pair joins."""
    n_pairs = len(first)
    join = sp.csr_matrix(
        (np.ones(2 * n_pairs), (np.concatenate([first, second]), np.tile(np.arange(n_pairs), 2))),
        shape=(whole.shape[1], n_pairs),
    )
    both = whole @ join
    both.data = (both.data == 2).astype(float)
    both.eliminate_zeros()
    rest = whole - both @ join.T
    rest.eliminate_zeros()
    return sp.hstack([rest, both], format="csr"), join
