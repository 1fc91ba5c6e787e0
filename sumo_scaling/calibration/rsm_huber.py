"""RSM with Huber's loss of the trips: quadratic within ±δ, linear beyond, so that a few trips
far off (a meter left running, a detour) pull the edges less; and RSM's pace prior, which
both losses share."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .problem import EdgeTerms
from .solvers import (
    FIRST_ORDER_GAP,
    ClarabelQp,
    SquaresBoxQp,
    first_order_box_lsq,
    use_first_order,
)


def pace_prior(edges: EdgeTerms, used: np.ndarray, kappa: float) -> tuple[sp.csc_matrix, int]:
    """RSM's prior on the ``used`` edges in (x, h, η), upper triangle, and the number of cells.

    The prior at λ is λ zᵀ(it)z = λ Σ_e (x_e t_e − length_e h_cell(e))² + λ κ Σ_g w_g² (h_g − η)².
    """
    free_time_s, length_m = edges.free_time_s, edges.length_m
    length = (free_time_s if length_m is None else length_m)[used]
    cells = edges.cells[used]
    cells = cells[:, np.flatnonzero(cells.getnnz(axis=0) > 0)]
    b = sp.diags(1.0 / np.asarray(cells.sum(axis=1)).ravel()) @ cells
    e = (sp.diags(length) @ b).tocsc()
    w2 = b.T @ length**2
    dd = sp.diags(free_time_s[used])
    penalty = sp.bmat(
        [
            [dd @ dd, -(dd @ e), None],
            [None, e.T @ e + kappa * sp.diags(w2), -kappa * sp.csc_matrix(w2[:, None])],
            [None, None, sp.csc_matrix([[kappa * w2.sum()]])],
        ]
    )
    return sp.triu(penalty, format="csc"), e.shape[1]


class HuberQp:
    """RSM with Huber's loss on one set of averaged trips, at one λ, for any δ (∞: squares):
    min Σ_c huber_δ((m x − t)_c) + ½ zᵀ ``penalty`` z over lo <= x <= hi, in z = (x, the cells'
    paces h and η: ``n_free`` unbounded variables). ``penalty`` (whole) is 2λ times the prior
    (and any other quadratic penalty), or None for λ = 0. Exact Huber solves of one tolerance
    share one Clarabel setup."""

    def __init__(self, m, t, lo, hi, penalty: sp.csr_matrix | None, n_free: int):
        self.m, self.t, self.lo, self.hi = m, t, lo, hi
        self.k = m.shape[1]
        self.penalty = sp.csr_matrix((self.k, self.k)) if penalty is None else penalty
        self.n_free = n_free
        self._qps: dict[float | None, ClarabelQp] = {}
        self._p: sp.csc_matrix | None = None  # Clarabel's Hessian, the same for every δ

    def solve(
        self,
        huber_s: float,
        tol: float | None = None,
        x0: np.ndarray | None = None,
        first_order: bool | None = None,
    ) -> np.ndarray:
        """The factors x at δ = ``huber_s``: with a prior and (unless ``first_order`` says)
        :func:`~.solvers.use_first_order`, by the certified first-order path to ``tol``
        (else :data:`FIRST_ORDER_GAP`) from ``x0`` (Newton steps first: ``x0`` is taken to be
        close); otherwise, or without a certificate, exactly by Clarabel."""
        z = None
        if first_order is None:
            first_order = use_first_order(self.m, prior=True)
        if self.n_free and first_order:
            huber = None if np.isinf(huber_s) else np.full(len(self.t), float(huber_s))
            gap = FIRST_ORDER_GAP if tol is None else tol
            z = first_order_box_lsq(
                self.m,
                self.t,
                self.lo,
                self.hi,
                self.penalty,
                self.n_free,
                gap,
                x0,
                huber,
                close=x0 is not None,
            )
        if z is None:
            z = self._clarabel(huber_s, tol) if np.isfinite(huber_s) else self._squares(tol, x0)
        return np.clip(z[: self.k], self.lo, self.hi)

    def _squares(self, tol: float | None, x0: np.ndarray | None) -> np.ndarray:
        """z by Clarabel with squares (:class:`~.solvers.SquaresBoxQp`)."""
        exact = SquaresBoxQp(self.m, self.t, self.lo, self.hi, "rsm", self.n_free)
        return exact.solve(sp.triu(self.penalty, format="csc"), tol, x0)[: self.k + self.n_free]

    def _clarabel(self, huber_s: float, tol: float | None) -> np.ndarray:
        """z by Clarabel, with residuals u + v⁺ − v⁻ = m x − t costing u² + 2δ(v⁺ + v⁻)."""
        n, k, n_z = len(self.t), self.k, self.k + self.n_free
        if tol not in self._qps:
            eye_n, eye_k = sp.identity(n, format="csc"), sp.identity(k, format="csc")
            pad = sp.csc_matrix((k, self.n_free + 3 * n))
            a = sp.vstack(
                [
                    sp.hstack([self.m, sp.csc_matrix((n, self.n_free)), -eye_n, -eye_n, eye_n]),
                    sp.hstack([-eye_k, pad]),
                    sp.hstack([eye_k, pad]),
                    sp.hstack([sp.csc_matrix((2 * n, n_z + n)), -sp.identity(2 * n)]),
                ],
                format="csc",
            )
            b = np.concatenate([self.t, -self.lo, self.hi, np.zeros(2 * n)])
            self._qps[tol] = ClarabelQp(a, b, n, 2 * k + 2 * n, "rsm", tol)
        if self._p is None:
            self._p = sp.block_diag(
                [sp.triu(self.penalty), 2.0 * sp.identity(n), sp.csc_matrix((2 * n, 2 * n))],
                format="csc",
            )
        q = np.concatenate([np.zeros(n_z + n), np.full(2 * n, 2.0 * huber_s)])
        return self._qps[tol].solve(self._p, q)[:n_z]
