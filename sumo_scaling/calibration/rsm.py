"""RSM, regularised scaling: SSM's loss and bounds plus a hierarchical pace prior, with its
strength λ chosen by inner cross-validation on the training trips."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .evaluation import assign_folds
from .methods import Fit, fill, observed_fit, used_columns
from .problem import EdgeTerms, FitProblem, average_by_key
from .solvers import (
    FIRST_ORDER_GAP,
    SCREEN_FROM,
    ClarabelQp,
    bounds_qp,
    clarabel_bounded_lsq,
    first_order_box_lsq,
    normal_equations,
    residual_qp,
    screened_box_qp,
    use_normal_equations,
)

#: Duality-gap tolerance of the inner fits that only rank λ: the same λ as at 1e-8 on the dense
#: periods of a Manhattan weekday, with about a fifth fewer solver iterations.
INNER_TOL = 1e-4


@dataclass(frozen=True)
class RsmOptions:
    """The λ grid searched by inner cross-validation, or one fixed λ.

    ``kappa`` weighs the cell level (cell paces toward one network pace) against the edge level
    (edge times toward their cell's pace); ``inner_folds`` splits the training trips for choosing
    λ, of which the first ``inner_rounds`` are held out in turn (1: one validation split, the
    cheapest). The grid is walked from weak to strong and the walk stops at a rising score
    ``stop_errors`` standard errors (relative ``1/sqrt(n)`` each) above the best: such a λ is
    clearly worse and, past the minimum of the score curve, so is every stronger one (``inf``
    walks the whole grid).
    """

    strengths: tuple[float, ...] = (0.0, 10.0, 100.0, 1000.0)
    strength: float | None = None
    kappa: float = 0.1
    inner_folds: int = 2
    inner_rounds: int = 1
    stop_errors: float = 3.0


class RsmProblem:
    """One set of averaged trips as RSM's QP, solved for any λ (the matrices are built once).

    min ||m x - t||² + λ ||d x - e h||² + λ κ ||w_cell (h - η)||² over lo <= x <= hi: ``d x`` are
    the edges' scaled times, ``e h`` the times their cells' paces ``h`` (s/m) give them, ``η`` one
    pace for the network. λ = 0 is SSM's QP. Each solve starts from the previous one's factors:
    by the certified first-order path, else exactly by Clarabel, with the trip residuals r as
    variables or on the normal equations (see :func:`~.solvers.use_normal_equations`), screened
    with many edges; exact solves at λ > 0 with the same tolerance share one Clarabel setup.
    """

    def __init__(self, a: sp.csr_matrix, t_s: np.ndarray, edges: EdgeTerms, kappa: float):
        self.edges, self.kappa = edges, kappa
        self.used, self.m = used_columns(a, edges.free_time_s)
        self.lo, self.hi = np.ones(len(self.used)), edges.upper[self.used]
        self.t = np.asarray(t_s, float)
        self.normal = use_normal_equations(self.m)
        self._quadratic: tuple[sp.csc_matrix, sp.csc_matrix, np.ndarray | None] | None = None
        self._penalty_upper: sp.csc_matrix | None = None
        self._penalty_whole: sp.csr_matrix | None = None
        self._n_cells = 0
        self._qps: dict[float | None, ClarabelQp] = {}
        self._last: np.ndarray | None = None  # the latest solve's factors: a screening's start

    def solve(self, strength: float, tol: float | None = None) -> np.ndarray:
        """Factors of the used edges at λ = ``strength``; ``tol`` as in :class:`ClarabelQp`.

        With at least half as many observations as edges (where Clarabel's factorisations are
        large and the problem well posed), solved first by the certified first-order path
        (:func:`first_order_box_lsq`, to ``tol`` or :data:`FIRST_ORDER_GAP`), except SSM's exact
        fit (λ = 0 without ``tol``); otherwise, or without a certificate, by Clarabel.
        """
        x = None
        if self.normal and (strength > 0 or tol is not None):
            penalty = 2.0 * strength * self._symmetric_penalty() if strength > 0 else None
            n_free = self._n_cells + 1 if strength > 0 else 0
            gap = FIRST_ORDER_GAP if tol is None else tol
            x = first_order_box_lsq(
                self.m, self.t, self.lo, self.hi, penalty, n_free, gap, self._last
            )
        if x is None:
            x = self._solve_exactly(strength, tol)
        self._last = x = np.clip(x[: len(self.used)], self.lo, self.hi)
        return x

    def _solve_exactly(self, strength: float, tol: float | None) -> np.ndarray:
        """The used edges' factors at λ = ``strength`` by Clarabel."""
        k = len(self.used)
        if strength <= 0:
            return clarabel_bounded_lsq(self.m, self.t, self.lo, self.hi, tol)
        penalty, data, q = self._quadratic or self._build()
        p = (2.0 * strength * penalty + data).tocsc()
        h_eta = self._n_cells + 1  # the cells' paces h and η
        if self.normal and len(self.used) >= SCREEN_FROM:
            return screened_box_qp(p, q, self.lo, self.hi, "rsm", h_eta, tol, self._last)[:k]
        if tol not in self._qps:
            self._qps[tol] = (
                bounds_qp(self.lo, self.hi, "rsm", h_eta, tol)
                if self.normal
                else residual_qp(self.m, self.t, self.lo, self.hi, "rsm", h_eta, tol)
            )
        return self._qps[tol].solve(p, q)[:k]

    def fit(self, strength: float, tol: float | None = None) -> Fit:
        """All edges' factors at λ = ``strength``, unobserved ones filled."""
        x = self.solve(strength, tol)
        return fill(observed_fit(self.edges.n_edges, self.used, x, strength), self.edges)

    def _penalty(self) -> sp.csc_matrix:
        """The prior's matrix in (x, h, η), upper triangle: the prior at λ is λ zᵀ(it)z."""
        if self._penalty_upper is not None:
            return self._penalty_upper
        free_time_s, edge_cells, kappa = self.edges.free_time_s, self.edges.cells, self.kappa
        length_m, used = self.edges.length_m, self.used
        length = (free_time_s if length_m is None else length_m)[used]
        cells = edge_cells[used]
        cells = cells[:, np.flatnonzero(cells.getnnz(axis=0) > 0)]
        b = sp.diags(1.0 / np.asarray(cells.sum(axis=1)).ravel()) @ cells
        e = (sp.diags(length) @ b).tocsc()
        w2 = b.T @ length**2
        dd = sp.diags(free_time_s[used])
        self._n_cells = e.shape[1]
        penalty = sp.bmat(
            [
                [dd @ dd, -(dd @ e), None],
                [None, e.T @ e + kappa * sp.diags(w2), -kappa * sp.csc_matrix(w2[:, None])],
                [None, None, sp.csc_matrix([[kappa * w2.sum()]])],
            ]
        )
        self._penalty_upper = sp.triu(penalty, format="csc")
        return self._penalty_upper

    def _symmetric_penalty(self) -> sp.csr_matrix:
        """:meth:`_penalty` whole, built once."""
        if self._penalty_whole is None:
            upper = self._penalty()
            self._penalty_whole = (upper + sp.triu(upper, k=1).T).tocsr()
        return self._penalty_whole

    def _build(self) -> tuple[sp.csc_matrix, sp.csc_matrix, np.ndarray | None]:
        """½ zᵀ p z + qᵀz of the exact solvers, upper triangles: the prior's Hessian, then the
        trips' squares, in (x, r) as ||r||² or in x by the normal equations with their q."""
        penalty = self._penalty()
        h_eta = self._n_cells + 1
        n, k = self.m.shape
        if self.normal:
            p_x, q_x = normal_equations(self.m, self.t)
            data = sp.block_diag([p_x, sp.csc_matrix((h_eta, h_eta))], format="csc")
            q = np.concatenate([q_x, np.zeros(h_eta)])
        else:
            penalty = sp.block_diag([penalty, sp.csc_matrix((n, n))], format="csc")
            z = k + h_eta
            data = sp.block_diag([sp.csc_matrix((z, z)), 2.0 * sp.identity(n)], format="csc")
            q = None
        self._quadratic = penalty, data, q
        return self._quadratic


def fit_rsm(
    a: sp.csr_matrix,
    t_s: np.ndarray,
    edges: EdgeTerms,
    strength: float,
    kappa: float = RsmOptions.kappa,
    tol: float | None = None,
) -> Fit:
    """RSM with a given λ: edge paces shrunk toward their cells' paces, cells toward one pace.

    The penalty is in seconds: λ Σ_e (x_e t_e − length_e h_cell(e))² + λ κ Σ_g w_g² (h_g − η)²,
    beside SSM's squared trip-time residuals and with its bounds; w_g² sums the squared lengths
    of the cell's edges (an edge in several cells shared equally). λ = 0 is SSM; a large λ makes
    all edges of a cell move at one speed (where the bounds allow), then the whole network.
    ``tol``: the solver's tolerance (see :class:`ClarabelQp`). Unobserved edges get NaN
    (see :func:`~sumo_scaling.calibration.methods.fill`).
    """
    problem = RsmProblem(a, t_s, edges, kappa)
    return observed_fit(edges.n_edges, problem.used, problem.solve(strength, tol), strength)


def inner_scores(
    problem: FitProblem, options: RsmOptions = RsmOptions(), seed: int = 1
) -> tuple[dict[float, float], int]:
    """Median absolute error on the inner validation trips of each λ walked, weak to strong.

    Returns the scores and the number of validation trips (see :class:`RsmOptions` for the
    walk and its stop).
    """
    a, t_s = problem.routes, problem.duration_s
    folds = assign_folds(np.zeros(len(t_s), np.int64), options.inner_folds, seed)
    rounds = range(max(1, min(options.inner_rounds, options.inner_folds)))
    validated = folds < len(rounds)
    clearly_worse = 1.0 + options.stop_errors / np.sqrt(validated.sum())
    splits = []
    for f in rounds:
        train = folds != f
        a_avg, t_avg = average_by_key(a[train], t_s[train], problem.od_key[train])
        splits.append((folds == f, RsmProblem(a_avg, t_avg, problem.edges, options.kappa)))
    free_time_s = problem.edges.free_time_s
    err = np.empty(len(t_s))
    scores: dict[float, float] = {}
    previous = np.inf
    for strength in sorted(options.strengths):
        for test, split in splits:
            fit = split.fit(strength, INNER_TOL)
            err[test] = np.abs(a[test] @ (fit.factor * free_time_s) - t_s[test])
        score = scores[float(strength)] = float(np.median(err[validated]))
        if score > previous and score > min(scores.values()) * clearly_worse:
            break
        previous = score
    return scores, int(validated.sum())


def choose_strength(
    problem: FitProblem, options: RsmOptions = RsmOptions(), seed: int = 1
) -> float:
    """λ of the grid chosen by inner cross-validation on these trips.

    The score is the median absolute error on the inner folds (:func:`inner_scores`); the strongest
    λ whose score is within a relative ``1/sqrt(n)`` of the best wins (a one-standard-error rule),
    so that scarce, noisy data lean toward the cells' paces. With too few trips to split, the
    strongest λ.
    """
    if len(problem) < 5 * options.inner_folds:
        return float(max(options.strengths))
    scores, n_validated = inner_scores(problem, options, seed)
    near_best = min(scores.values()) * (1.0 + 1.0 / np.sqrt(n_validated))
    return max(strength for strength, score in scores.items() if score <= near_best)
