"""Per-period travel-time factors: MFM, SSM, ASM, RSM, and the fill of edges no route used.

A period's data is a sparse matrix ``A`` (observations x edges) of traversed edge fractions and the
recorded durations ``t_s``. Every method returns one factor per edge, ``x_e``, with the scaled
travel time ``x_e * free_flow_time_s[e]``, and respects ``1 <= x_e <= upper[e]`` where
``upper = speed / S_min`` (the paper's ``x_e t_e <= length_e / S_min``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

METHODS = ("mfm", "ssm", "asm", "rsm")
SOLVERS = {
    "ssm": ("clarabel", "cvxpy", "lsq"),
    "asm": ("highs", "highs-ds", "highs-ipm", "cvxpy"),
    "mfm": ("closed-form",),
    "rsm": ("clarabel",),
}
DEFAULT_SOLVER = {"mfm": "closed-form", "ssm": "clarabel", "asm": "highs", "rsm": "clarabel"}


class FitError(RuntimeError):
    """A solver failed on a period."""


@dataclass(frozen=True)
class Fit:
    """Factors of one period: ``factor`` for every edge, ``observed`` where a route used it.

    ``strength`` is RSM's regularisation strength λ (NaN for the other methods).
    """

    factor: np.ndarray
    observed: np.ndarray
    strength: float = float("nan")


@dataclass(frozen=True)
class RsmOptions:
    """Regularised scaling (RSM): the λ grid searched by inner cross-validation, or one fixed λ.

    ``kappa`` weighs the cell level (cell paces toward one network pace) against the edge level
    (edge times toward their cell's pace); ``inner_folds`` splits the training trips for choosing
    λ, of which the first ``inner_rounds`` are held out in turn (1: one validation split, the
    cheapest). The grid is walked from weak to strong and the walk stops at a rising score
    ``stop_errors`` standard errors (relative ``1/sqrt(n)`` each) above the best: such a λ is
    clearly worse and, past the minimum of the score curve, so is every stronger one (``inf``
    walks the whole grid).
    """

    strengths: tuple[float, ...] = (0.0, 10.0, 100.0, 1000.0)
    fixed_strength: float | None = None
    kappa: float = 0.1
    inner_folds: int = 2
    inner_rounds: int = 1
    seed: int = 1
    stop_errors: float = 3.0


def upper_bounds(speed_mps: np.ndarray, min_speed_mps: float) -> np.ndarray:
    """Largest factor per edge: the one that brings it down to the minimum speed (at least 1)."""
    return np.maximum(speed_mps / min_speed_mps, 1.0)


def average_by_key(a: sp.csr_matrix, t_s: np.ndarray, key: np.ndarray):
    """Average the rows (and durations) that share a key, e.g. one origin-destination pair."""
    uniq, inv = np.unique(key, return_inverse=True)
    if len(uniq) == len(key):
        return a, t_s
    counts = np.bincount(inv)
    g = sp.csr_matrix((1.0 / counts[inv], (inv, np.arange(len(key)))), shape=(len(uniq), len(key)))
    return (g @ a).tocsr(), g @ t_s


def fit_mfm(a: sp.csr_matrix, t_s: np.ndarray, free_time_s: np.ndarray, upper: np.ndarray) -> Fit:
    """One factor for the whole network: sum of recorded over sum of free-flow route times."""
    free = a @ free_time_s
    factor = float(t_s.sum() / free.sum())
    observed = np.asarray(a.getnnz(axis=0) > 0).ravel()
    return Fit(np.clip(np.full(len(free_time_s), factor), 1.0, upper), observed)


def _columns(a: sp.csr_matrix, free_time_s: np.ndarray):
    used = np.flatnonzero(a.getnnz(axis=0) > 0)
    m = (a[:, used] @ sp.diags(free_time_s[used])).tocsr()
    return used, m


def _solve_ssm(m: sp.csr_matrix, t: np.ndarray, lo: np.ndarray, hi: np.ndarray, solver: str):
    if solver == "lsq":
        from scipy.optimize import lsq_linear

        res = lsq_linear(
            m,
            t,
            bounds=(lo, hi),
            method="trf",
            lsq_solver="lsmr",
            tol=1e-10,
            lsmr_tol="auto",
            max_iter=500,
        )
        if res.status < 0:
            raise FitError(f"lsq_linear failed: {res.message}")
        return res.x
    if solver == "clarabel":
        return _clarabel_bounded_lsq(m, t, lo, hi)
    return _cvxpy_solve(m, t, lo, hi, loss="squares")


def _residual_qp(
    m: sp.csr_matrix,
    t: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    what: str,
    n_free: int = 0,
    tol: float | None = None,
) -> _ClarabelQp:
    """Constraints r = m x - t, lo <= x <= hi over z = (x, ``n_free`` other variables, r)."""
    n, k = m.shape
    eye_k = sp.identity(k, format="csc")
    a = sp.vstack(
        [
            sp.hstack([m, sp.csc_matrix((n, n_free)), -sp.identity(n)]),
            sp.hstack([-eye_k, sp.csc_matrix((k, n_free + n))]),
            sp.hstack([eye_k, sp.csc_matrix((k, n_free + n))]),
        ],
        format="csc",
    )
    return _ClarabelQp(a, np.concatenate([t, -lo, hi]), n, 2 * k, what, tol)


def _clarabel_bounded_lsq(
    m: sp.csr_matrix, t: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: float | None = None
):
    """min ||r||^2 with r = m x - t, lo <= x <= hi, as a Clarabel QP in (x, r)."""
    n, k = m.shape
    p = sp.block_diag([sp.csc_matrix((k, k)), 2.0 * sp.identity(n)], format="csc")
    return _residual_qp(m, t, lo, hi, "ssm", tol=tol).solve(p)[:k]


class _ClarabelQp:
    """min ½ zᵀpz s.t. a z + s = b, s in (zero cone of n_equal) x (n_nonneg orthant), by Clarabel.

    ``p`` may change between solves if its pattern does not: later solves reuse the first one's
    setup (equilibration and the factorisation's analysis). ``tol``: Clarabel's gap tolerances,
    when less than its default 1e-8 is enough; a solve that ends otherwise than solved at ``tol``
    is repeated afresh at the default.
    """

    def __init__(self, a, b, n_equal: int, n_nonneg: int, what: str, tol: float | None = None):
        import clarabel

        self.a, self.b, self.what, self.tol = a, b, what, tol
        self.cones = [clarabel.ZeroConeT(n_equal), clarabel.NonnegativeConeT(n_nonneg)]
        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False
        # supernodal factorisation: 5.5x faster than QDLDL on the densest period (benchmark);
        # one thread, since periods are fitted in parallel processes
        self.settings.direct_solve_method = "faer"
        self.settings.max_threads = 1
        if tol is not None:
            self.settings.tol_gap_abs = self.settings.tol_gap_rel = tol
        self._solver = None

    def solve(self, p) -> np.ndarray:
        import clarabel

        if self._solver is not None and self._solver.is_data_update_allowed():
            self._solver.update(P=p)
        else:
            q = np.zeros(p.shape[0])
            self._solver = clarabel.DefaultSolver(p, q, self.a, self.b, self.cones, self.settings)
        sol = self._solver.solve()
        if str(sol.status) not in ("Solved", "AlmostSolved"):
            if self.tol is not None:
                n_equal, n_nonneg = self.cones[0].dim, self.cones[1].dim
                return _ClarabelQp(self.a, self.b, n_equal, n_nonneg, self.what).solve(p)
            raise FitError(f"Clarabel ({self.what}): {sol.status}")
        return np.asarray(sol.x)


class _RsmProblem:
    """One set of averaged trips as RSM's QP, solved for any λ (the matrices are built once).

    min ||m x - t||² + λ ||d x - e h||² + λ κ ||w_cell (h - η)||² over lo <= x <= hi: ``d x`` are
    the edges' scaled times, ``e h`` the times their cells' paces ``h`` (s/m) give them, ``η`` one
    pace for the network. QP variables: x, h, η and the trip residuals r; the penalties go into the
    quadratic form directly. λ = 0 is SSM's smaller QP in (x, r); solves at λ > 0 with the same
    tolerance share one Clarabel setup.
    """

    def __init__(self, a, t_s, free_time_s, upper, edge_cells, kappa: float, length_m=None):
        self.used, self.m = _columns(a, free_time_s)
        self.lo, self.hi = np.ones(len(self.used)), upper[self.used]
        self.t = np.asarray(t_s, float)
        self._inputs = (free_time_s, edge_cells, kappa, length_m)
        self._quadratic = None
        self._n_cells = 0
        self._qps: dict[float | None, _ClarabelQp] = {}

    def solve(self, strength: float, tol: float | None = None) -> np.ndarray:
        """Factors of the used edges at λ = ``strength``; ``tol`` as in :class:`_ClarabelQp`."""
        if strength <= 0:
            x = _clarabel_bounded_lsq(self.m, self.t, self.lo, self.hi, tol)
        else:
            penalty, data = self._quadratic or self._build()
            if tol not in self._qps:
                # the free variables between x and r: the cells' paces h and η
                h_eta = self._n_cells + 1
                self._qps[tol] = _residual_qp(self.m, self.t, self.lo, self.hi, "rsm", h_eta, tol)
            x = self._qps[tol].solve((2.0 * strength * penalty + data).tocsc())
        return np.clip(x[: len(self.used)], self.lo, self.hi)

    def _build(self):
        free_time_s, edge_cells, kappa, length_m = self._inputs
        used, (n, k) = self.used, self.m.shape
        length = (free_time_s if length_m is None else length_m)[used]
        cells = edge_cells[used]
        cells = cells[:, np.flatnonzero(cells.getnnz(axis=0) > 0)]
        b = sp.diags(1.0 / np.asarray(cells.sum(axis=1)).ravel()) @ cells
        e = (sp.diags(length) @ b).tocsc()
        w2 = b.T @ length**2
        dd = sp.diags(free_time_s[used])
        n_cells = self._n_cells = e.shape[1]
        # ½ zᵀ p z for z = (x, h, η, r), upper triangle: the penalties' Hessian, then ||r||²
        penalty = sp.bmat(
            [
                [dd @ dd, -(dd @ e), None],
                [None, e.T @ e + kappa * sp.diags(w2), -kappa * sp.csc_matrix(w2[:, None])],
                [None, None, sp.csc_matrix([[kappa * w2.sum()]])],
            ]
        )
        z = k + n_cells + 1
        penalty = sp.triu(sp.block_diag([penalty, sp.csc_matrix((n, n))]), format="csc")
        data = sp.block_diag([sp.csc_matrix((z, z)), 2.0 * sp.identity(n)], format="csc")
        self._quadratic = penalty, data
        return self._quadratic


def fit_rsm(
    a: sp.csr_matrix,
    t_s: np.ndarray,
    free_time_s: np.ndarray,
    upper: np.ndarray,
    edge_cells: sp.csr_matrix,
    strength: float,
    kappa: float = 0.1,
    length_m: np.ndarray | None = None,
    tol: float | None = None,
) -> Fit:
    """RSM with a given λ: edge paces shrunk toward their cells' paces, cells toward one pace.

    The penalty is in seconds: λ Σ_e (x_e t_e − length_e h_cell(e))² + λ κ Σ_g w_g² (h_g − η)²,
    beside SSM's squared trip-time residuals and with its bounds; w_g² sums the squared lengths
    of the cell's edges (an edge in several cells shared equally). λ = 0 is SSM; a large λ makes
    all edges of a cell move at one speed (where the bounds allow), then the whole network.
    ``length_m`` defaults to ``free_time_s`` (unit speed), which makes h a factor instead of a
    pace. ``tol``: the solver's tolerance (see :class:`_ClarabelQp`). Unobserved edges get NaN
    (see :func:`fill`).
    """
    problem = _RsmProblem(a, t_s, free_time_s, upper, edge_cells, kappa, length_m)
    return _observed_fit(len(free_time_s), problem.used, problem.solve(strength, tol), strength)


def _observed_fit(n_edges: int, used: np.ndarray, x: np.ndarray, strength: float = np.nan) -> Fit:
    """A Fit with factors ``x`` on the ``used`` edges and NaN elsewhere."""
    factor = np.full(n_edges, np.nan)
    factor[used] = x
    observed = np.zeros(n_edges, bool)
    observed[used] = True
    return Fit(factor, observed, float(strength))


#: Duality-gap tolerance of the inner fits that only rank λ: the same λ as at 1e-8 on the dense
#: periods of a Manhattan weekday, with about a fifth fewer solver iterations.
INNER_TOL = 1e-4


def inner_scores(
    a: sp.csr_matrix,
    t_s: np.ndarray,
    od_key: np.ndarray,
    free_time_s: np.ndarray,
    upper: np.ndarray,
    edge_cells: sp.csr_matrix,
    options: RsmOptions = RsmOptions(),
    length_m: np.ndarray | None = None,
) -> tuple[dict[float, float], int]:
    """Median absolute error on the inner validation trips of each λ walked, weak to strong.

    Returns the scores and the number of validation trips (see :class:`RsmOptions` for the
    walk and its stop).
    """
    from .evaluation import assign_folds

    folds = assign_folds(np.zeros(len(t_s), np.int64), options.inner_folds, options.seed)
    rounds = range(max(1, min(options.inner_rounds, options.inner_folds)))
    validated = folds < len(rounds)
    clearly_worse = 1.0 + options.stop_errors / np.sqrt(validated.sum())
    problems = []
    for f in rounds:
        train = folds != f
        a_avg, t_avg = average_by_key(a[train], t_s[train], od_key[train])
        problems.append(
            _RsmProblem(a_avg, t_avg, free_time_s, upper, edge_cells, options.kappa, length_m)
        )
    err = np.empty(len(t_s))
    scores: dict[float, float] = {}
    previous = np.inf
    for strength in sorted(options.strengths):
        for f, problem in zip(rounds, problems):
            fit = _observed_fit(len(free_time_s), problem.used, problem.solve(strength, INNER_TOL))
            fit = fill(fit, edge_cells, upper)
            test = folds == f
            err[test] = np.abs(a[test] @ (fit.factor * free_time_s) - t_s[test])
        score = scores[float(strength)] = float(np.median(err[validated]))
        if score > previous and score > min(scores.values()) * clearly_worse:
            break
        previous = score
    return scores, int(validated.sum())


def choose_strength(
    a: sp.csr_matrix,
    t_s: np.ndarray,
    od_key: np.ndarray,
    free_time_s: np.ndarray,
    upper: np.ndarray,
    edge_cells: sp.csr_matrix,
    options: RsmOptions = RsmOptions(),
    length_m: np.ndarray | None = None,
) -> float:
    """λ of the grid chosen by inner cross-validation on these trips.

    The score is the median absolute error on the inner folds (:func:`inner_scores`); the strongest
    λ whose score is within a relative ``1/sqrt(n)`` of the best wins (a one-standard-error rule),
    so that scarce, noisy data lean toward the cells' paces. With too few trips to split, the
    strongest λ.
    """
    if len(t_s) < 5 * options.inner_folds:
        return float(max(options.strengths))
    scores, n_validated = inner_scores(
        a, t_s, od_key, free_time_s, upper, edge_cells, options, length_m
    )
    near_best = min(scores.values()) * (1.0 + 1.0 / np.sqrt(n_validated))
    return max(strength for strength, score in scores.items() if score <= near_best)


def fit_period(
    method: str,
    a: sp.csr_matrix,
    t_s: np.ndarray,
    od_key: np.ndarray,
    free_time_s: np.ndarray,
    upper: np.ndarray,
    edge_cells: sp.csr_matrix,
    solver: str | None = None,
    rsm: RsmOptions = RsmOptions(),
    length_m: np.ndarray | None = None,
    ssm: Fit | None = None,
) -> Fit:
    """Fit one period from its trips: average by origin-destination, fit ``method``, fill.

    ``ssm``: SSM's fit of the same trips with Clarabel, which is RSM's when RSM chooses λ = 0.
    """
    if method != "rsm":
        a_avg, t_avg = average_by_key(a, t_s, od_key)
        return fill(fit_edges(method, a_avg, t_avg, free_time_s, upper, solver), edge_cells, upper)
    strength = rsm.fixed_strength
    if strength is None:
        strength = choose_strength(a, t_s, od_key, free_time_s, upper, edge_cells, rsm, length_m)
    if strength <= 0 and ssm is not None:
        return Fit(ssm.factor, ssm.observed, 0.0)
    a_avg, t_avg = average_by_key(a, t_s, od_key)
    fit = fit_rsm(a_avg, t_avg, free_time_s, upper, edge_cells, strength, rsm.kappa, length_m)
    return fill(fit, edge_cells, upper)


#: Above this many observations HiGHS's interior point beats its dual simplex (benchmark).
HIGHS_IPM_ABOVE = 2000


def _auto_highs(n_obs: int) -> str:
    return "highs-ipm" if n_obs > HIGHS_IPM_ABOVE else "highs-ds"


def _solve_asm(m: sp.csr_matrix, t: np.ndarray, lo: np.ndarray, hi: np.ndarray, solver: str):
    if solver.startswith("highs"):
        from scipy.optimize import linprog

        n, k = m.shape
        eye = sp.identity(n, format="csr")
        a_eq = sp.hstack([m, eye, -eye], format="csc")
        c = np.concatenate([np.zeros(k), np.ones(2 * n)])
        bounds = np.column_stack(
            [np.concatenate([lo, np.zeros(2 * n)]), np.concatenate([hi, np.full(2 * n, np.inf)])]
        )
        res = linprog(
            c,
            A_eq=a_eq,
            b_eq=t,
            bounds=bounds,
            method=solver if solver != "highs" else _auto_highs(n),
        )
        if res.status != 0:
            raise FitError(f"HiGHS failed: {res.message}")
        return res.x[:k]
    return _cvxpy_solve(m, t, lo, hi, loss="abs")


def _cvxpy_solve(m, t, lo, hi, loss: str) -> np.ndarray:
    import cvxpy as cp

    x = cp.Variable(m.shape[1])
    r = m @ x - t
    objective = cp.sum_squares(r) if loss == "squares" else cp.norm1(r)
    prob = cp.Problem(cp.Minimize(objective), [x >= lo, x <= hi])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prob.solve(solver=cp.CLARABEL)
    if x.value is None or prob.status not in ("optimal", "optimal_inaccurate"):
        raise FitError(f"Clarabel: {prob.status}")
    return np.asarray(x.value)


def fit_edges(
    method: str,
    a: sp.csr_matrix,
    t_s: np.ndarray,
    free_time_s: np.ndarray,
    upper: np.ndarray,
    solver: str | None = None,
) -> Fit:
    """Fit one period with ``method``; unobserved edges get NaN (see :func:`fill`)."""
    if method == "rsm":
        raise ValueError("rsm needs the edges' grid cells: use fit_rsm or fit_period")
    if method == "mfm":
        return fit_mfm(a, t_s, free_time_s, upper)
    solver = solver or DEFAULT_SOLVER[method]
    if solver not in SOLVERS[method]:
        raise ValueError(f"solver {solver!r} is not one of {SOLVERS[method]} for {method}")
    used, m = _columns(a, free_time_s)
    lo, hi = np.ones(len(used)), upper[used]
    x = (_solve_ssm if method == "ssm" else _solve_asm)(m, np.asarray(t_s, float), lo, hi, solver)
    return _observed_fit(len(free_time_s), used, np.clip(x, lo, hi))


def fill(fit: Fit, edge_cells: sp.csr_matrix, upper: np.ndarray) -> Fit:
    """Give unobserved edges the mean factor of the observed edges in their grid cells.

    An edge in several cells takes the mean over those cells that have observed edges; an edge with
    none takes the mean of all fitted factors. Observed edges keep their own factor.
    """
    obs = fit.observed
    if np.all(obs) or not obs.any():
        return fit
    x_obs = np.where(obs, fit.factor, 0.0)
    cell_sum = edge_cells.T @ x_obs
    cell_n = edge_cells.T @ obs.astype(float)
    has = cell_n > 0
    cell_mean = np.divide(cell_sum, cell_n, out=np.zeros_like(cell_sum), where=has)
    s = edge_cells @ cell_mean
    c = edge_cells @ has.astype(float)
    overall = float(fit.factor[obs].mean())
    filled = np.divide(s, c, out=np.full(len(s), overall), where=c > 0)
    factor = np.where(obs, fit.factor, np.clip(filled, 1.0, upper))
    return Fit(factor, obs, fit.strength)
