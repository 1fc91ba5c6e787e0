"""RSM, regularised scaling: SSM's bounds, a hierarchical pace prior of strength λ and Huber's
loss of the trips (δ; ∞: SSM's squares), both chosen by inner cross-validation on the training
trips of a window of periods."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp

from .evaluation import assign_folds
from .methods import Fit, fill, observed_fit, used_columns
from .problem import EdgeTerms, FitProblem, average_by_key
from .rsm_huber import HuberQp, pace_prior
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
    """RSM's choices: the λ grid searched by inner cross-validation, or one fixed λ; likewise
    the Huber loss's δ in seconds (``huber_grid_s``, ``huber_s``; ∞: squares).

    λ and δ are chosen per window of ``window_periods`` consecutive periods, on the validation
    trips of all of them (see :func:`choose_rsm`). ``kappa`` weighs the cell level (cell paces
    toward one network pace) against the edge level (edge times toward their cell's pace);
    ``inner_folds`` splits each period's training trips, of which the first ``inner_rounds``
    are held out in turn (1: one validation split, the cheapest). λ is walked from weak to
    strong and the walk stops at a rising score ``stop_errors`` standard errors (relative
    ``1/sqrt(n)`` each) above the best: such a λ is clearly worse and, past the minimum of the
    score curve, so is every stronger one (``inf`` walks the whole grid).
    """

    strengths: tuple[float, ...] = (0.0, 10.0, 100.0, 1000.0)
    strength: float | None = None
    huber_grid_s: tuple[float, ...] = (60.0, 120.0, 240.0, np.inf)
    huber_s: float | None = None
    window_periods: int = 6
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
    With Huber's loss (:meth:`solve_huber`), the same prior by :class:`~.rsm_huber.HuberQp`.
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
        self._huber: dict[float, HuberQp] = {}
        self._last: np.ndarray | None = None  # the latest solve's factors: a screening's start

    def solve(
        self, strength: float, tol: float | None = None, huber_s: float = np.inf
    ) -> np.ndarray:
        """Factors of the used edges at λ = ``strength``; ``tol`` as in :class:`ClarabelQp`;
        with Huber's loss at a finite δ = ``huber_s``, by :meth:`solve_huber`.

        With at least half as many observations as edges (where Clarabel's factorisations are
        large and the problem well posed), solved first by the certified first-order path
        (:func:`first_order_box_lsq`, to ``tol`` or :data:`FIRST_ORDER_GAP`), except SSM's exact
        fit (λ = 0 without ``tol``); otherwise, or without a certificate, by Clarabel.
        """
        if np.isfinite(huber_s):
            return self.solve_huber(strength, huber_s, tol)
        x = None
        if self.normal and (strength > 0 or tol is not None):
            penalty, n_free = self._prior_terms(strength)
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

    def solve_huber(self, strength: float, huber_s: float, tol: float | None = None):
        """Factors of the used edges at λ = ``strength`` with Huber's loss at δ = ``huber_s``
        (:class:`~.rsm_huber.HuberQp`, one per λ)."""
        if strength not in self._huber:
            penalty, n_free = self._prior_terms(strength)
            self._huber[strength] = HuberQp(self.m, self.t, self.lo, self.hi, penalty, n_free)
        return self._huber[strength].solve(huber_s, tol)

    def fit(self, strength: float, tol: float | None = None, huber_s: float = np.inf) -> Fit:
        """All edges' factors at λ = ``strength`` and δ = ``huber_s`` (∞: squares), unobserved
        ones filled."""
        x = self.solve(strength, tol, huber_s)
        return fill(observed_fit(self.edges.n_edges, self.used, x, strength, huber_s), self.edges)

    def _prior_terms(self, strength: float) -> tuple[sp.csr_matrix | None, int]:
        """The prior at λ = ``strength`` as the first-order path takes it: 2λ times its matrix,
        whole, and the number of cell paces (None and 0 at λ = 0)."""
        if strength <= 0:
            return None, 0
        penalty = 2.0 * strength * self._symmetric_penalty()
        return penalty, self._n_cells + 1

    def _penalty(self) -> sp.csc_matrix:
        """The prior's matrix in (x, h, η), upper triangle: the prior at λ is λ zᵀ(it)z."""
        if self._penalty_upper is None:
            self._penalty_upper, self._n_cells = pace_prior(self.edges, self.used, self.kappa)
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
    huber_s: float = np.inf,
) -> Fit:
    """RSM with a given λ (and Huber's loss at δ = ``huber_s``; ∞: squares): edge paces shrunk
    toward their cells' paces, cells toward one pace.

    The penalty is in seconds: λ Σ_e (x_e t_e − length_e h_cell(e))² + λ κ Σ_g w_g² (h_g − η)²,
    beside SSM's squared trip-time residuals and with its bounds; w_g² sums the squared lengths
    of the cell's edges (an edge in several cells shared equally). λ = 0 is SSM; a large λ makes
    all edges of a cell move at one speed (where the bounds allow), then the whole network.
    ``tol``: the solver's tolerance (see :class:`ClarabelQp`). Unobserved edges get NaN
    (see :func:`~sumo_scaling.calibration.methods.fill`).
    """
    problem = RsmProblem(a, t_s, edges, kappa)
    x = problem.solve(strength, tol, huber_s)
    return observed_fit(edges.n_edges, problem.used, x, strength, huber_s)


class InnerValidation:
    """Inner validation splits of the trips of a window's periods (each period's first
    ``inner_rounds`` of ``inner_folds`` folds held out in turn): the median absolute error over
    the validation trips of all of them, of RSM at any (λ, δ). Periods with fewer than
    ``5 inner_folds`` trips are left out."""

    def __init__(self, problems: Sequence[FitProblem], options: RsmOptions, seed: int):
        self.parts = []
        rounds = range(max(1, min(options.inner_rounds, options.inner_folds)))
        for problem in problems:
            if len(problem) < 5 * options.inner_folds:
                continue
            a, t_s = problem.routes, problem.duration_s
            folds = assign_folds(np.zeros(len(t_s), np.int64), options.inner_folds, seed)
            splits = []
            for f in rounds:
                train = folds != f
                a_avg, t_avg = average_by_key(a[train], t_s[train], problem.od_key[train])
                splits.append((folds == f, RsmProblem(a_avg, t_avg, problem.edges, options.kappa)))
            self.parts.append((problem, folds < len(rounds), splits))
        self.n = sum(int(validated.sum()) for _, validated, _ in self.parts)

    def score(self, strength: float, huber_s: float = np.inf) -> float:
        """Median absolute error of the validation trips at λ = ``strength``, δ = ``huber_s``."""
        errors = []
        for problem, validated, splits in self.parts:
            a, t_s, edges = problem.routes, problem.duration_s, problem.edges
            err = np.empty(len(t_s))
            for test, split in splits:
                fit = split.fit(strength, INNER_TOL, huber_s)
                err[test] = np.abs(a[test] @ (fit.factor * edges.free_time_s) - t_s[test])
            errors.append(err[validated])
        return float(np.median(np.concatenate(errors)))


def inner_scores(
    problem: FitProblem, options: RsmOptions = RsmOptions(), seed: int = 1
) -> tuple[dict[float, float], int]:
    """Median absolute error on the inner validation trips of each λ walked, weak to strong,
    with squares (δ = ∞).

    Returns the scores and the number of validation trips (see :class:`RsmOptions` for the
    walk and its stop).
    """
    inner = InnerValidation([problem], options, seed)
    scores = _strength_walk(inner, options.strengths, options.stop_errors, np.inf)
    return {strength: score for (strength, _), score in scores.items()}, inner.n


def _strength_walk(
    inner: InnerValidation, strengths: Sequence[float], stop_errors: float, huber_s: float
) -> dict[tuple[float, float], float]:
    """Scores by (λ, δ) of the λ walked from weak to strong at δ = ``huber_s``, until one has
    risen ``stop_errors`` standard errors (relative ``1/sqrt(n)`` each) above the best."""
    clearly_worse = 1.0 + stop_errors / np.sqrt(inner.n)
    scores: dict[tuple[float, float], float] = {}
    previous = np.inf
    for strength in sorted(strengths):
        score = scores[(float(strength), float(huber_s))] = inner.score(strength, huber_s)
        if score > previous and score > min(scores.values()) * clearly_worse:
            break
        previous = score
    return scores


def choose_strength(
    problem: FitProblem, options: RsmOptions = RsmOptions(), seed: int = 1
) -> float:
    """λ of the grid chosen by inner cross-validation on these trips, with squares
    (:func:`choose_rsm` of this one period with δ = ∞)."""
    return choose_rsm([problem], replace(options, huber_s=np.inf), seed)[0]


def choose_rsm(
    problems: Sequence[FitProblem], options: RsmOptions = RsmOptions(), seed: int = 1
) -> tuple[float, float]:
    """λ and δ of a window of periods, chosen by inner cross-validation on their trips (each
    unless fixed in ``options``).

    The score is the median absolute error over the validation trips of all the window's
    periods: pooled, it is steadier than any one period's. λ first: the walk of the grid
    (:func:`_strength_walk`) with the largest δ (squares unless δ is fixed); then each other δ
    at the best λ; the least score wins (λ = 0 stays with squares, SSM's loss). When no period
    has enough trips to split, the strongest λ and the largest δ.
    """
    strengths = options.strengths if options.strength is None else (options.strength,)
    deltas = options.huber_grid_s if options.huber_s is None else (options.huber_s,)
    deltas = sorted(map(float, deltas), reverse=True)
    if len(strengths) == 1 and len(deltas) == 1:
        return float(strengths[0]), deltas[0]
    inner = InnerValidation(problems, options, seed)
    if inner.n == 0:
        return float(max(strengths)), deltas[0]
    scores = _strength_walk(inner, strengths, options.stop_errors, deltas[0])
    strength = min(scores, key=lambda pair: (scores[pair], -pair[0]))[0]
    if strength > 0:
        for huber_s in deltas[1:]:
            scores[(strength, huber_s)] = inner.score(strength, huber_s)
    return min(scores, key=lambda pair: (scores[pair], -pair[0], -pair[1]))
