"""RSM of a window of consecutive periods fitted jointly: beside each period's loss and pace
prior, μ Σ_e (τ_e,p − τ_e,q)² pulls together the times τ = x t^free (seconds) of each edge that
two neighbouring periods p, q both observe."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp

from .methods import Fit
from .route_factors import carry_blocks
from .rsm import RsmProblem
from .rsm_huber import HuberQp
from .solvers import FitError


def among(pairs: Sequence[tuple[int, int]], present: Sequence[bool]) -> list[tuple[int, int]]:
    """The ``pairs`` of positions both ``present``, numbered among the present ones."""
    at = np.cumsum(present) - 1
    return [(int(at[p]), int(at[q])) for p, q in pairs if present[p] and present[q]]


def smoothing_penalty(
    used: Sequence[np.ndarray], free_time_s: np.ndarray, pairs: Sequence[tuple[int, int]]
) -> sp.csr_matrix:
    """Σ over ``pairs`` (p, q) and the edges both use of (τ_e,p − τ_e,q)² as ½ xᵀ(it)x, whole,
    in the periods' factors stacked (``used[p]``: period p's edges, sorted)."""
    offset = np.cumsum([0] + [len(u) for u in used])
    rows, cols, vals = [], [], []
    n_rows = 0
    for p, q in pairs:
        common, at_p, at_q = np.intersect1d(
            used[p], used[q], assume_unique=True, return_indices=True
        )
        r = n_rows + np.arange(len(common))
        rows += [r, r]
        cols += [offset[p] + at_p, offset[q] + at_q]
        vals += [free_time_s[common], -free_time_s[common]]
        n_rows += len(common)
    if not n_rows:
        return sp.csr_matrix((offset[-1], offset[-1]))
    d = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(n_rows, offset[-1]),
    )
    return (2.0 * (d.T @ d)).tocsr()


class WindowRsm:
    """RSM of a window's periods (one :class:`~.rsm.RsmProblem` each) with neighbours ``pairs``
    (positions in ``parts``), for any λ, δ and smoothing μ.

    μ = 0, λ = 0 or no pairs: each period alone, as :meth:`RsmProblem.solve`. Otherwise jointly
    over z = (every period's factors, then every period's cell paces and η) by
    :class:`~.rsm_huber.HuberQp`, from the periods' own fits at the same λ (and δ where already
    solved, else with squares), by the certified first-order path whatever the number of trips
    (on sparse windows too, 2-3x faster than Clarabel on the coupled QP), else by Clarabel; where
    Clarabel fails too, the periods alone.
    """

    def __init__(self, parts: Sequence[RsmProblem], pairs: Sequence[tuple[int, int]] = ()):
        self.parts, self.pairs = list(parts), [tuple(pair) for pair in pairs]
        self._alone: dict[tuple, list[np.ndarray]] = {}
        self._stacked: tuple | None = None

    def smoothing_applies(self, strength: float, smoothing: float) -> bool:
        return strength > 0 and smoothing > 0 and bool(self.pairs)

    def solve(
        self,
        strength: float,
        huber_s: float = np.inf,
        smoothing: float = 0.0,
        tol: float | None = None,
    ) -> list[np.ndarray]:
        """Each period's factors of its used edges (alone where the joint fit failed)."""
        return self._solve(strength, huber_s, smoothing, tol)[0]

    def _solve(
        self, strength: float, huber_s: float, smoothing: float, tol: float | None
    ) -> tuple[list[np.ndarray], float]:
        """:meth:`solve`, and the μ applied: 0 for periods alone, also where the joint fit
        failed."""
        if not self.smoothing_applies(strength, smoothing):
            return self._periods_alone(strength, huber_s, tol), 0.0
        start = self._alone.get((float(strength), float(huber_s), tol))
        if start is None:  # with squares: about half the cost of Huber's loss by Clarabel
            start = self._periods_alone(strength, np.inf, tol)
        m, t, lo, hi, prior, coupling, n_free = self._stacked or self._stack()
        penalty = 2.0 * strength * prior + smoothing * coupling
        qp = HuberQp(m, t, lo, hi, penalty, n_free)
        try:
            z = qp.solve(huber_s, tol, np.concatenate(start), first_order=True)
        except FitError:
            return self._periods_alone(strength, huber_s, tol), 0.0
        ends = np.cumsum([len(part.used) for part in self.parts])
        return np.split(z, ends[:-1]), float(smoothing)

    def _periods_alone(
        self, strength: float, huber_s: float, tol: float | None
    ) -> list[np.ndarray]:
        """Each period's factors fitted alone, solved once per λ, δ and tolerance; with Huber's
        loss, from the squares fit at the same λ and tolerance where it is solved (as in the
        inner validation, whose δ follow the λ walk with squares; see
        :meth:`RsmProblem.solve_huber`: 1.6-3x faster than Clarabel on sparse periods)."""
        key = (float(strength), float(huber_s), tol)
        if key not in self._alone:
            squares = self._alone.get((float(strength), np.inf, tol))
            if np.isinf(huber_s) or strength <= 0 or squares is None:
                self._alone[key] = [part.solve(strength, tol, huber_s) for part in self.parts]
            else:
                self._alone[key] = [
                    part.solve_huber(strength, huber_s, tol, start)
                    for part, start in zip(self.parts, squares)
                ]
        return self._alone[key]

    def fits(
        self,
        strength: float,
        huber_s: float = np.inf,
        smoothing: float = 0.0,
        tol: float | None = None,
    ) -> list[Fit]:
        """Each period's factors of all edges, unobserved ones filled; μ as applied (0 alone)."""
        xs, applied = self._solve(strength, huber_s, smoothing, tol)
        return [part.filled(x, strength, huber_s, applied) for part, x in zip(self.parts, xs)]

    def _stack(self) -> tuple:
        """The window as one problem: block-diagonal trips, the priors (2x their matrices, whole)
        and the smoothing's matrix (whole) in z, and the number of unbounded variables."""
        parts = self.parts
        priors = [part.prior() for part in parts]
        n_x = np.array([len(part.used) for part in parts])
        n_f = np.array([n_free for _, n_free in priors])
        x_at = np.cumsum(np.r_[0, n_x])
        f_at = x_at[-1] + np.cumsum(np.r_[0, n_f])
        index = np.concatenate(
            [
                np.r_[x_at[i] + np.arange(n_x[i]), f_at[i] + np.arange(n_f[i])]
                for i in range(len(parts))
            ]
        )
        n_z = int(f_at[-1])
        block = sp.block_diag([matrix for matrix, _ in priors], format="coo")
        prior = sp.csr_matrix((block.data, (index[block.row], index[block.col])), (n_z, n_z))
        smooth = smoothing_penalty(
            [part.used for part in parts], parts[0].edges.free_time_s, self.pairs
        )
        coupling = sp.block_diag([smooth, sp.csr_matrix((n_z - x_at[-1],) * 2)], format="csr")
        blocks = [part.m for part in parts]
        m = carry_blocks(sp.block_diag(blocks, format="csr"), blocks)
        t = np.concatenate([part.t for part in parts])
        lo = np.concatenate([part.lo for part in parts])
        hi = np.concatenate([part.hi for part in parts])
        self._stacked = m, t, lo, hi, prior, coupling, int(n_f.sum())
        return self._stacked
