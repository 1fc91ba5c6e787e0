"""Solvers of the bounded fits: min over lo <= x <= hi of ||m x - t||² (SSM) or ||m x - t||₁
(ASM), with ``m`` the routes' free-flow times of the used edges."""

from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp

from .route_factors import route_products

#: Above this many observations HiGHS's interior point beats its dual simplex (benchmark).
HIGHS_IPM_ABOVE = 2000
#: With more observations than this per used edge, ASM's interior point solves the LP's dual
#: (one row per edge) instead of the primal (one row per observation): 3.2x faster at 7
#: observations per edge, 1.1-1.35x at 1.06-1.33, 0.9x at 0.83 (README, benchmarks).
DUAL_LP_ABOVE = 1.0
#: From this many observations on, ASM's default solver screens its LP
#: (:func:`_absolute_by_screening`): faster than the whole LP from 800 observations on, slower
#: up to 600 (README).
ABS_SCREEN_FROM = 700
#: Trips per used edge whose residuals keep their absolute value in a screened LP, and δ (s)
#: and L-BFGS-B iterations of the Huber fit that guesses a screened LP's signs and bounds: with
#: 1.5 and 3 s against 1.0 and 10 s, a period of 96,000 observations on 7,700 edges solves in
#: 0.67x the time, one of 53,000 in 0.77x, one of 9,300 in the same (README, benchmarks).
ABS_SCREEN_ROWS_PER_EDGE = 1.5
ABS_GUESS_HUBER_S = 3.0
ABS_GUESS_ITERATIONS = 300
#: Rounds of a screened LP before the whole LP is solved, and the whole LP's relative duality
#: gap that certifies a round.
ABS_SCREEN_ROUNDS = 8
ABS_SCREEN_GAP = 1e-9
#: With more observations than this per used edge, SSM's and RSM's QPs are set up on the normal
#: equations (variables: the edges only, whatever the number of trips) instead of with one
#: residual per observation; the same optimum, 2-8x faster from half as many observations as
#: edges on (benchmark).
NORMAL_EQUATIONS_ABOVE = 0.5
#: The same from this many observations per edge where the normal equations are screened (from
#: :data:`SCREEN_FROM` edges on): 2-2.8x faster at 0.40-0.45, mixed at 0.29-0.37, slower at
#: 0.18-0.23 (README).
SCREENED_NORMAL_ABOVE = 0.4


#: From this many bounded variables on, a QP on the normal equations is solved by screening
#: (:func:`screened_box_qp`) rather than whole: its factorisations grow as the cube of the
#: variables, and most edges of a dense period end at a bound (benchmark).
SCREEN_FROM = 2000
#: L-BFGS-B iterations that guess which bounds are active.
SCREEN_GUESS_ITERATIONS = 300
#: Rounds of reduced solves before a screened QP is solved whole.
SCREEN_ROUNDS = 8


#: From this many observations on, RSM's fits go first through the certified first-order path,
#: whatever the observations per edge: with the prior (λ > 0), 2-9x faster than Clarabel from
#: 858 observations on, 2x slower at 352-493 (README); without (λ = 0, to the inner validation's
#: tolerance), 2.5-4x faster from 1,674 observations on, as fast at 542-856 (README).
FIRST_ORDER_FROM = 700
#: Relative optimality gap the first-order path certifies before its result is used.
FIRST_ORDER_GAP = 1e-6
#: L-BFGS-B iterations of the first-order path before the exact solver takes over.
FIRST_ORDER_ITERATIONS = 3000
#: Iterations between two checks of the first-order path's gap.
GAP_CHECK_EVERY = 25
#: Newton steps over the variables off their bounds after L-BFGS-B, and conjugate-gradient
#: iterations per step, when L-BFGS-B stops short of the gap.
POLISH_STEPS = 3
POLISH_CG_ITERATIONS = 200
#: Largest relative residual of a Newton step's conjugate gradients; a step is solved to the
#: current relative gap where that is smaller (inexact Newton).
POLISH_CG_RTOL = 0.1
#: Halvings of a Newton step that does not lower F before the polish gives up.
POLISH_HALVINGS = 8
#: Relative distance from a bound within which the Newton polish holds a variable at it.
BOUND_ROUNDING = 1e-12
#: Newton steps tried before L-BFGS-B from a close start (a window's joint fit from its periods'
#: own fits): about twice as fast there (benchmark).
WARM_NEWTON_STEPS = 10
#: Share of the last relative gap each of those Newton steps must reach, else L-BFGS-B goes on
#: from the step's point: far from the optimum, Huber's kinks make the steps crawl (a dense
#: window's joint fit: 10 steps took the gap from 0.96 to 0.012 of F in 14 s, where L-BFGS-B
#: reached 1e-4 in 11 s; README).
WARM_NEWTON_SHRINK = 0.25


def huber_loss(r: np.ndarray, huber_s) -> np.ndarray:
    """r² within ±δ, 2δ|r| - δ² beyond (δ = ``huber_s``, per element or one; ∞: squares)."""
    a = np.abs(r)
    with np.errstate(invalid="ignore"):
        return np.where(a <= huber_s, r * r, huber_s * (2.0 * a - huber_s))


def use_normal_equations(m: sp.spmatrix) -> bool:
    n, k = m.shape
    return n > (SCREENED_NORMAL_ABOVE if k >= SCREEN_FROM else NORMAL_EQUATIONS_ABOVE) * k


def use_first_order(m: sp.spmatrix, prior: bool) -> bool:
    """Whether a fit goes first through the certified first-order path: from
    :data:`FIRST_ORDER_FROM` observations on; without RSM's prior, also with more observations
    than :data:`NORMAL_EQUATIONS_ABOVE` per edge."""
    n, k = m.shape
    return n >= FIRST_ORDER_FROM or (not prior and n > NORMAL_EQUATIONS_ABOVE * k)


class FitError(RuntimeError):
    """A solver failed on a period."""


def solve_squares(m: sp.csr_matrix, t: np.ndarray, lo: np.ndarray, hi: np.ndarray, solver: str):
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
        return clarabel_bounded_lsq(m, t, lo, hi)
    return _cvxpy_solve(m, t, lo, hi, loss="squares")


def solve_absolute(m: sp.csr_matrix, t: np.ndarray, lo: np.ndarray, hi: np.ndarray, solver: str):
    """ASM's factors: with ``highs``, screened from :data:`ABS_SCREEN_FROM` observations on,
    else (or where the screening does not certify) the whole LP by HiGHS, as with
    ``highs-ipm`` (interior point, on the LP's dual with more observations than edges) and
    ``highs-ds`` (dual simplex); ``cvxpy``: the modelling layer's default solver."""
    if not solver.startswith("highs"):
        return _cvxpy_solve(m, t, lo, hi, loss="abs")
    n, k = m.shape
    if solver == "highs":
        x = _absolute_by_screening(m, t, lo, hi) if n >= ABS_SCREEN_FROM else None
        if x is not None:
            return x
        solver = "highs-ipm" if n > HIGHS_IPM_ABOVE else "highs-ds"
    if solver == "highs-ipm" and n > DUAL_LP_ABOVE * k:
        return _absolute_by_dual_lp(m, t, lo, hi)
    return _absolute_by_primal_lp(m, t, lo, hi, solver)


def _absolute_by_primal_lp(m, t, lo, hi, solver: str) -> np.ndarray:
    """min 1ᵀ(r⁺ + r⁻) s.t. m x + r⁺ - r⁻ = t, lo <= x <= hi, r± >= 0: one row per observation."""
    n, k = m.shape
    eye = sp.identity(n, format="csr")
    res = _highs(
        np.concatenate([np.zeros(k), np.ones(2 * n)]),
        np.concatenate([lo, np.zeros(2 * n)]),
        np.concatenate([hi, np.full(2 * n, np.inf)]),
        solver,
        A_eq=sp.hstack([m, eye, -eye], format="csc"),
        b_eq=t,
    )
    return res.x[:k]


def _absolute_by_dual_lp(m, t, lo, hi) -> np.ndarray:
    """ASM by the LP's dual (:func:`_dual_lp`) with x = lo + z."""
    return lo + _dual_lp(m, t - m @ lo, hi - lo, np.zeros(m.shape[1]))[0]


def _dual_lp(m, b, u, c) -> tuple[np.ndarray, np.ndarray]:
    """min ||b - m z||₁ + cᵀz over 0 <= z <= u by its dual, one row per edge:
    max bᵀy - uᵀs s.t. mᵀy - s <= c, -1 <= y <= 1, s >= 0; z is minus the rows' duals.
    Returns z and y."""
    n, k = m.shape
    res = _highs(
        np.concatenate([-b, u]),
        np.concatenate([-np.ones(n), np.zeros(k)]),
        np.concatenate([np.ones(n), np.full(k, np.inf)]),
        "highs-ipm",
        A_ub=sp.hstack([m.T, -sp.identity(k)], format="csc"),
        b_ub=c,
    )
    return np.clip(-res.ineqlin.marginals, 0.0, u), res.x[:n]


def _absolute_by_screening(m, t, lo, hi) -> np.ndarray | None:
    """ASM's LP over a few trips and edges, the others' guesses kept, certified by the whole LP.

    A Huber fit (:data:`ABS_GUESS_HUBER_S`) guesses each trip's residual sign and which edges
    stay at their lower bound. The LP is solved over the trips whose residuals are smallest
    (:data:`ABS_SCREEN_ROWS_PER_EDGE` per edge) and the edges not at a bound; each other trip's
    absolute residual is its residual times its sign, a linear term. Its result is the whole
    LP's optimum when the whole LP's duality gap, with the other trips' duals at their signs,
    is within :data:`ABS_SCREEN_GAP`. Otherwise the trips whose residuals changed sign and the
    edges whose reduced costs pull them inside join the LP (:class:`ScreenedDualLp`, which
    restarts from the previous round's basis), for up to :data:`ABS_SCREEN_ROUNDS` rounds; None
    when none certifies or HiGHS fails on one.
    """
    n, k = m.shape
    huber = BoxLeastSquares(m, t, lo, hi, None, 0, np.full(n, ABS_GUESS_HUBER_S))
    guess = np.clip(huber.lbfgsb(lo, ABS_GUESS_ITERATIONS), lo, hi)
    at_lo = (guess <= lo) & (huber.value_grad(guess)[1] > 0)
    mt = huber.mt
    r = t - m @ guess
    sign = np.sign(r)
    kept = np.zeros(n, bool)
    kept[np.argsort(np.abs(r), kind="stable")[: int(ABS_SCREEN_ROWS_PER_EDGE * k)]] = True
    b, u = t - m @ lo, hi - lo
    lp = ScreenedDualLp(m, b, u, sign)
    new_rows, new_cols = np.flatnonzero(kept), np.flatnonzero(~at_lo)
    for _ in range(ABS_SCREEN_ROUNDS):
        lp.add(new_rows, new_cols)
        try:
            z, y_kept = lp.solve()
        except FitError:
            return None
        x = lo.copy()
        x[lp.cols] += z
        y = sign.copy()
        y[lp.rows] = y_kept
        r, reduced = t - m @ x, mt @ y
        primal = float(np.abs(r).sum())
        gap = primal - float(b @ y - u @ np.maximum(reduced, 0.0))
        if gap <= ABS_SCREEN_GAP * max(primal, 1.0):
            return x
        flipped, freed = ~kept & (sign * r <= 0) & (r != 0), at_lo & (reduced > 0)
        if not (flipped.any() or freed.any()):
            return None
        new_rows, new_cols = np.flatnonzero(flipped), np.flatnonzero(freed)
        kept |= flipped
        at_lo &= ~freed
    return None


class ScreenedDualLp:
    """:func:`_dual_lp` over some trips (``rows``) and edges (``cols``) of ``m``, the other
    trips' duals fixed at ``sign``: max bᵀy − uᵀs s.t. m_rowsᵀ y − s <= −(m_othersᵀ sign) on
    the cols, −1 <= y <= 1, s >= 0, in one HiGHS model that trips and edges join
    (:meth:`add`). The first solve is by interior point and crossover (by the simplex up to
    :data:`HIGHS_IPM_ABOVE` trips); each later one by the simplex from the previous basis,
    the joining trips' duals starting at their signs."""

    def __init__(self, m: sp.csr_matrix, b: np.ndarray, u: np.ndarray, sign: np.ndarray):
        import highspy

        self.m, self.mc, self.b, self.u, self.sign = m, m.tocsc(), b, u, sign
        self.sign_sum = m.T @ sign  # each edge's m_cᵀ sign over every trip
        self.rows = np.zeros(0, np.int64)
        self.cols = np.zeros(0, np.int64)
        self._y_at = np.zeros(0, np.int32)  # the LP column of each of rows' duals
        self._rhs = np.zeros(0)
        self._highs = highspy.Highs()
        self._highs.setOptionValue("output_flag", False)
        self._solved = False

    def add(self, rows: np.ndarray, cols: np.ndarray) -> None:
        """Trips ``rows`` and edges ``cols`` (none of them in the LP yet) join it."""
        if len(rows):
            self._add_rows(rows)
        if len(cols):
            self._add_cols(cols)

    def solve(self) -> tuple[np.ndarray, np.ndarray]:
        """z of the cols (minus their constraints' duals, within 0..u) and y of the rows."""
        import highspy

        h = self._highs
        big = len(self.rows) > HIGHS_IPM_ABOVE
        h.setOptionValue("solver", "ipm" if big and not self._solved else "simplex")
        h.run()
        status = h.getModelStatus()
        if status != highspy.HighsModelStatus.kOptimal:
            raise FitError(f"HiGHS failed: {h.modelStatusToString(status)}")
        self._solved = True
        solution = h.getSolution()
        z = np.clip(-np.asarray(solution.row_dual), 0.0, self.u[self.cols])
        return z, np.asarray(solution.col_value)[self._y_at]

    def _add_rows(self, rows: np.ndarray) -> None:
        """The trips' duals as columns in the cols' constraints, whose right-hand sides no
        longer count them; in the basis at their signs."""
        import highspy

        h = self._highs
        first = h.getNumCol()
        entries = self.m[rows][:, self.cols].T.tocsc()  # cols x rows
        n = len(rows)
        h.addCols(
            n,
            -self.b[rows],
            np.full(n, -1.0),
            np.ones(n),
            entries.nnz,
            entries.indptr[:-1].astype(np.int32),
            entries.indices.astype(np.int32),
            entries.data,
        )
        self._rhs = self._rhs + entries @ self.sign[rows]
        if len(self.cols):
            at = np.arange(len(self.cols), dtype=np.int32)
            h.changeRowsBounds(len(at), at, np.full(len(at), -highspy.kHighsInf), self._rhs)
        if self._solved:
            basis = h.getBasis()
            status = list(basis.col_status)
            upper, lower = highspy.HighsBasisStatus.kUpper, highspy.HighsBasisStatus.kLower
            for j, q in enumerate(rows):
                status[first + j] = upper if self.sign[q] > 0 else lower
            basis.col_status = status
            h.setBasis(basis)
        self.rows = np.concatenate([self.rows, rows])
        self._y_at = np.concatenate([self._y_at, first + np.arange(n, dtype=np.int32)])

    def _add_cols(self, cols: np.ndarray) -> None:
        """The edges' s as columns and their constraints as rows over every dual y."""
        import highspy

        h, n = self._highs, len(cols)
        first = h.getNumCol()
        h.addCols(
            n,
            self.u[cols],
            np.zeros(n),
            np.full(n, highspy.kHighsInf),
            0,
            np.zeros(n, np.int32),
            np.zeros(0, np.int32),
            np.zeros(0),
        )
        entries = self.mc[:, cols][self.rows].T.tocsr()  # cols x rows
        rhs = -self.sign_sum[cols] + entries @ self.sign[self.rows]
        duals = sp.csr_matrix(
            (entries.data, self._y_at[entries.indices], entries.indptr), shape=(n, first)
        )
        coefficients = sp.hstack([duals, -sp.identity(n)], format="csr")
        h.addRows(
            n,
            np.full(n, -highspy.kHighsInf),
            rhs,
            coefficients.nnz,
            coefficients.indptr[:-1].astype(np.int32),
            coefficients.indices.astype(np.int32),
            coefficients.data,
        )
        self.cols = np.concatenate([self.cols, cols])
        self._rhs = np.concatenate([self._rhs, rhs])


def _highs(c, lower, upper, method: str, **constraints):
    """scipy's linprog by HiGHS over lower <= variables <= upper; FitError unless optimal."""
    from scipy.optimize import linprog

    res = linprog(c, bounds=np.column_stack([lower, upper]), method=method, **constraints)
    if res.status != 0:
        raise FitError(f"HiGHS failed: {res.message}")
    return res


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


def residual_qp(
    m: sp.csr_matrix,
    t: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    what: str,
    n_free: int = 0,
    tol: float | None = None,
) -> ClarabelQp:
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
    return ClarabelQp(a, np.concatenate([t, -lo, hi]), n, 2 * k, what, tol)


def bounds_qp(
    lo: np.ndarray, hi: np.ndarray, what: str, n_free: int = 0, tol: float | None = None
) -> ClarabelQp:
    """Constraints lo <= x <= hi over z = (x, ``n_free`` other variables)."""
    k = len(lo)
    eye_k = sp.identity(k, format="csc")
    a = sp.vstack(
        [
            sp.hstack([-eye_k, sp.csc_matrix((k, n_free))]),
            sp.hstack([eye_k, sp.csc_matrix((k, n_free))]),
        ],
        format="csc",
    )
    return ClarabelQp(a, np.concatenate([-lo, hi]), 0, 2 * k, what, tol)


def symmetric(upper: sp.spmatrix) -> sp.csr_matrix:
    """The whole symmetric matrix of which ``upper`` is the upper triangle."""
    return (upper + sp.triu(upper, k=1).T).tocsr()


def squares_linear_term(m: sp.csr_matrix, t: np.ndarray, n_free: int = 0) -> np.ndarray:
    """||m x - t||² = xᵀ(mᵀm)x - 2(mᵀt)ᵀx + tᵀt: the linear term -2mᵀt of its QP over
    z = (x, ``n_free`` other variables), zero on the others."""
    return np.concatenate([-2.0 * (m.T @ t), np.zeros(n_free)])


def squares_terms(
    m: sp.csr_matrix, t: np.ndarray, n_free: int, normal: bool
) -> tuple[sp.csc_matrix, np.ndarray | None]:
    """||m x - t||² as ½ zᵀ data z + qᵀz for the exact solvers, upper triangle: with ``normal``,
    on the normal equations over z = (x, ``n_free`` other variables); else as ||r||² over
    z = (x, the others, r = m x - t), with q None (zero)."""
    n, k = m.shape
    if normal:
        data = sp.triu(2.0 * (m.T @ m), format="csc")  # the Hessian 2mᵀm
        if n_free:
            data = sp.block_diag([data, sp.csc_matrix((n_free, n_free))], format="csc")
        return data, squares_linear_term(m, t, n_free)
    z = k + n_free
    return sp.block_diag([sp.csc_matrix((z, z)), 2.0 * sp.identity(n)], format="csc"), None


class SquaresBoxQp:
    """min ||m x - t||² + ½ zᵀ(prior)z over z = (x, ``n_free`` unbounded variables),
    lo <= x <= hi, by Clarabel: on the normal equations when observations outnumber half the
    edges (screened from :data:`SCREEN_FROM` edges on), else with the residuals r = m x - t as
    variables. Solves of one tolerance share one Clarabel setup."""

    def __init__(self, m: sp.csr_matrix, t: np.ndarray, lo, hi, what: str, n_free: int = 0):
        self.m, self.t, self.lo, self.hi, self.what, self.n_free = m, t, lo, hi, what, n_free
        self.normal = use_normal_equations(m)
        self._terms: tuple[sp.csc_matrix, np.ndarray | None] | None = None
        self._qps: dict[float | None, ClarabelQp] = {}

    def solve(
        self,
        prior_upper: sp.csc_matrix | None = None,
        tol: float | None = None,
        x0: np.ndarray | None = None,
    ) -> np.ndarray:
        """z at the prior's Hessian ``prior_upper`` over (x, the others), upper triangle (None:
        no prior), and the residuals r after z without the normal equations; ``tol`` as in
        :class:`ClarabelQp`; ``x0``: a screening's start."""
        if self.normal and len(self.lo) >= SCREEN_FROM:
            hessian = SquaresHessian(self.m, self.n_free, prior_upper)
            q = squares_linear_term(self.m, self.t, self.n_free)
            guess = self._guess(hessian.prior, x0)
            return screened_box_qp(hessian, q, self.lo, self.hi, self.what, self.n_free, tol, guess)
        if self._terms is None:
            self._terms = squares_terms(self.m, self.t, self.n_free, self.normal)
        data, q = self._terms
        p = data
        if prior_upper is not None:
            if not self.normal:
                n = len(self.t)
                prior_upper = sp.block_diag([prior_upper, sp.csc_matrix((n, n))], format="csc")
            p = (prior_upper + data).tocsc()
        if tol not in self._qps:
            self._qps[tol] = (
                bounds_qp(self.lo, self.hi, self.what, self.n_free, tol)
                if self.normal
                else residual_qp(self.m, self.t, self.lo, self.hi, self.what, self.n_free, tol)
            )
        return self._qps[tol].solve(p, q)

    def _guess(self, prior: sp.csr_matrix | None, x0: np.ndarray | None) -> np.ndarray:
        """z after :data:`SCREEN_GUESS_ITERATIONS` L-BFGS-B iterations on Jacobi-scaled
        variables (:meth:`BoxLeastSquares.lbfgsb`) from ``x0``, else the lower bounds, with the
        whole ``prior``; the start itself when the prior leaves the other variables not strictly
        convex."""
        start = box_start(self.lo, self.hi, self.n_free, x0)
        try:
            problem = BoxLeastSquares(self.m, self.t, self.lo, self.hi, prior, self.n_free)
        except (np.linalg.LinAlgError, ValueError):
            return start
        return problem.lbfgsb(start, SCREEN_GUESS_ITERATIONS)


def clarabel_bounded_lsq(
    m: sp.csr_matrix, t: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: float | None = None
):
    """min ||m x - t||² over lo <= x <= hi by Clarabel (:class:`SquaresBoxQp`)."""
    return SquaresBoxQp(m, t, lo, hi, "ssm").solve(tol=tol)[: m.shape[1]]


class ClarabelQp:
    """min ½ zᵀpz s.t. a z + s = b, s in (zero cone of n_equal) x (n_nonneg orthant), by Clarabel.

    ``p`` may change between solves if its pattern does not: later solves reuse the first one's
    setup (equilibration and the factorisation's analysis). ``tol``: Clarabel's gap tolerances,
    when less than its default 1e-8 is enough; a solve that ends otherwise than solved at ``tol``
    is repeated afresh at the default.
    """

    def __init__(self, a, b, n_equal: int, n_nonneg: int, what: str, tol: float | None = None):
        import clarabel

        self.a, self.b, self.what, self.tol = a, b, what, tol
        self.n_equal, self.n_nonneg = n_equal, n_nonneg
        self.cones = [clarabel.NonnegativeConeT(n_nonneg)]
        if n_equal:
            self.cones.insert(0, clarabel.ZeroConeT(n_equal))
        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False
        # supernodal factorisation: 5.5x faster than QDLDL on the densest period (benchmark);
        # one thread, since periods are fitted in parallel processes
        self.settings.direct_solve_method = "faer"
        self.settings.max_threads = 1
        if tol is not None:
            self.settings.tol_gap_abs = self.settings.tol_gap_rel = tol
        self._solver = None

    def solve(self, p, q: np.ndarray | None = None) -> np.ndarray:
        """The minimiser of ½ zᵀpz + qᵀz (``q`` zero if never given; a later solve without
        ``q`` keeps the last one)."""
        import clarabel

        if self._solver is not None and self._solver.is_data_update_allowed():
            if q is None:
                self._solver.update(P=p)
            else:
                self._q = q
                self._solver.update(P=p, q=q)
        else:
            self._q = np.zeros(p.shape[0]) if q is None else q
            self._solver = clarabel.DefaultSolver(
                p, self._q, self.a, self.b, self.cones, self.settings
            )
        sol = self._solver.solve()
        if str(sol.status) not in ("Solved", "AlmostSolved"):
            if self.tol is not None:
                fresh = ClarabelQp(self.a, self.b, self.n_equal, self.n_nonneg, self.what)
                return fresh.solve(p, self._q)
            raise FitError(f"Clarabel ({self.what}): {sol.status}")
        return np.asarray(sol.x)


class SquaresHessian:
    """The Hessian of ||m x - t||² + ½ zᵀ(prior)z over z = (x, ``n_free`` other variables),
    2mᵀm beside the prior (given by its upper triangle; None: none): its products and its
    blocks over some variables, through m, so that mᵀm over every edge is formed only when the
    whole is asked for (:meth:`upper`)."""

    def __init__(self, m: sp.csr_matrix, n_free: int = 0, prior_upper: sp.spmatrix | None = None):
        self.m, self.mc, self.k, self.n = m, m.tocsc(), m.shape[1], m.shape[1] + n_free
        self.prior_upper = None if prior_upper is None else sp.csc_matrix(prior_upper)
        self.prior = None if self.prior_upper is None else symmetric(self.prior_upper)

    def times(self, z: np.ndarray) -> np.ndarray:
        out = np.zeros(self.n)
        out[: self.k] = 2.0 * (self.m.T @ (self.m @ z[: self.k]))
        return out if self.prior is None else out + self.prior @ z

    def block_upper(self, at: np.ndarray) -> sp.csc_matrix:
        """The upper triangle of the Hessian's block over the variables ``at`` (ascending)."""
        edges = at[at < self.k]
        columns = self.mc[:, edges]
        gram = sp.triu(2.0 * (columns.T @ columns), format="csc")
        others = len(at) - len(edges)
        block = sp.block_diag([gram, sp.csc_matrix((others, others))], format="csc")
        if self.prior_upper is None:
            return block
        return (block + self.prior_upper[at][:, at]).tocsc()

    def upper(self) -> sp.csc_matrix:
        return self.block_upper(np.arange(self.n))


def screened_box_qp(
    hessian: SquaresHessian,
    q: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    what: str,
    n_free: int = 0,
    tol: float | None = None,
    guess: np.ndarray | None = None,
) -> np.ndarray:
    """min ½ zᵀpz + qᵀz over z = (x, ``n_free`` unbounded variables), lo <= x <= hi, with p
    the ``hessian``, by screening.

    A point near the optimum (``guess``, else the lower bounds) says which bounds hold there;
    Clarabel solves the QP over the other variables with those fixed (on p's block over them
    alone); a fixed variable whose gradient pulls it inside the box (the optimality conditions
    fail) is freed, and the reduced QP solved again, until none does: the result is the whole
    QP's optimum, at a fraction of the cost when most variables end at a bound. After
    :data:`SCREEN_ROUNDS` rounds the QP is solved whole.
    """
    k = len(lo)
    low = np.concatenate([lo, np.full(n_free, -np.inf)])
    high = np.concatenate([hi, np.full(n_free, np.inf)])
    if guess is None:
        guess = np.concatenate([lo, np.zeros(n_free)])
    guess = np.clip(guess, low, high)
    grad = hessian.times(guess) + q
    at_lo = np.zeros(k + n_free, bool)
    at_hi = np.zeros(k + n_free, bool)
    at_lo[:k] = (guess[:k] <= lo) & (grad[:k] > 0)
    at_hi[:k] = (guess[:k] >= hi) & (grad[:k] < 0)
    slack = 1e-7 * max(float(np.abs(q).max()), 1.0)
    for _ in range(SCREEN_ROUNDS):
        fixed = at_lo | at_hi
        z = np.where(at_lo, low, np.where(at_hi, high, 0.0))
        free = np.flatnonzero(~fixed)
        box = free[free < k]
        if len(free):
            z[free] = _reduced_qp(hessian, q, z, free, lo[box], hi[box], what, tol)
        z[box] = np.clip(z[box], lo[box], hi[box])
        grad = hessian.times(z) + q
        pulled_in = (at_lo & (grad < -slack)) | (at_hi & (grad > slack))
        if not pulled_in.any():
            return z
        # free variables the solve took to a bound that holds them there stay fixed next round
        near = np.zeros(k + n_free, bool)
        near[:k] = z[:k] <= lo + 1e-6 * np.maximum(1.0, lo)
        at_lo = (at_lo & ~pulled_in) | (~fixed & near & (grad > slack))
        near[:k] = z[:k] >= hi - 1e-6 * np.maximum(1.0, hi)
        at_hi = (at_hi & ~pulled_in) | (~fixed & near & (grad < -slack))
    return bounds_qp(lo, hi, what, n_free, tol).solve(hessian.upper(), q)


def _reduced_qp(hessian: SquaresHessian, q, z, free, lo, hi, what, tol) -> np.ndarray:
    """The QP over the ``free`` variables (bounded ones first) with the others at ``z`` (zero
    on the free ones)."""
    n_box = len(lo)
    q_f = q[free] + hessian.times(z)[free]
    p_ff = hessian.block_upper(free)
    return bounds_qp(lo, hi, what, len(free) - n_box, tol).solve(p_ff, q_f)


def box_start(lo: np.ndarray, hi: np.ndarray, n_free: int, x0: np.ndarray | None) -> np.ndarray:
    """z = (x, ``n_free`` unbounded variables) with x the bounded part of ``x0`` clipped into
    [lo, hi] (the lower bounds without ``x0``) and the unbounded variables at 0."""
    x = lo if x0 is None else np.clip(x0[: len(lo)], lo, hi)
    return np.concatenate([x, np.zeros(n_free)])


def first_order_box_lsq(
    m: sp.csr_matrix,
    t: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    penalty: sp.csr_matrix | None = None,
    n_free: int = 0,
    rel_gap: float = FIRST_ORDER_GAP,
    x0: np.ndarray | None = None,
    huber_s: np.ndarray | None = None,
    close: bool = False,
) -> np.ndarray | None:
    """min F(z) = ||m x - t||² + ½ zᵀ penalty z over z = (x, ``n_free`` unbounded variables),
    lo <= x <= hi, by L-BFGS-B on Jacobi-scaled variables, from ``x0`` (else the lower bounds);
    with ``huber_s`` (δ per observation), the squares are Huber's (see :class:`BoxLeastSquares`).

    Every :data:`GAP_CHECK_EVERY` iterations the result so far is certified
    (:meth:`BoxLeastSquares.certified`); where L-BFGS-B stops short of ``rel_gap``, a few Newton
    steps follow. With ``close`` (``x0`` near the optimum), up to :data:`WARM_NEWTON_STEPS`
    Newton steps are tried first, while each shrinks the gap enough
    (:data:`WARM_NEWTON_SHRINK`). Returns z, or None when no certificate is reached (the caller
    then solves exactly).
    """
    try:
        problem = BoxLeastSquares(m, t, lo, hi, penalty, n_free, huber_s, factored=True)
    except (np.linalg.LinAlgError, ValueError):  # unbounded variables not strictly convex
        return None
    scale = problem.scale
    found: list[np.ndarray] = []
    count = [0]

    def check(w: np.ndarray) -> None:
        count[0] += 1
        if count[0] % GAP_CHECK_EVERY == 0:
            z = problem.certified(w / scale, rel_gap)
            if z is not None:
                found.append(z)
                raise StopIteration

    start = box_start(lo, hi, n_free, x0)
    if close and x0 is not None:
        start, certified = problem.newton_steps(
            start, rel_gap, WARM_NEWTON_STEPS, WARM_NEWTON_SHRINK
        )
        if certified:
            return start
    z = problem.lbfgsb(start, FIRST_ORDER_ITERATIONS, check)
    return found[0] if found else problem.newton_polished(z, rel_gap)


class BoxLeastSquares:
    """F(z) = Σ_c ρ(m x - t)_c + ½ zᵀ penalty z over z = (x, ``n_free`` unbounded variables),
    lo <= x <= hi: value, gradient, Hessian products, and the certificate of a point.

    ρ(r) = r², or Huber's r² within ±δ_c and 2δ_c|r| - δ_c² beyond with ``huber_s`` (δ_c per
    observation, ∞ for squares). ``scale``: the square root of the squares' Hessian diagonal. The
    unbounded variables' block of ``penalty`` must be positive definite (else LinAlgError).
    Products with m go through m's factors where it carries some, and with ``factored`` (for
    fits of many iterations, which repay factoring m) where it is large
    (:func:`~.route_factors.route_products`).
    """

    def __init__(
        self, m, t, lo, hi, penalty: sp.csr_matrix | None, n_free: int, huber_s=None, factored=False
    ):
        import scipy.linalg as sla

        self.m, self.mt = route_products(m, factor=factored)
        self.t, self.lo, self.hi = t, lo, hi
        self.huber_s, self._outside = huber_s, None
        self.penalty, self.k, self.n = penalty, m.shape[1], m.shape[1] + n_free
        diag = np.zeros(self.n)
        diag[: self.k] = 2.0 * np.asarray(m.multiply(m).sum(axis=0)).ravel()
        if penalty is not None:
            diag += penalty.diagonal()
        self.scale = np.sqrt(np.maximum(diag, 1e-12 * max(float(diag.max()), 1.0)))
        self.lower = np.concatenate([lo, np.full(n_free, -np.inf)])
        self.upper = np.concatenate([hi, np.full(n_free, np.inf)])
        self._chol = sla.cho_factor(penalty[self.k :, self.k :].toarray()) if n_free else None
        self._coupling = penalty[self.k :, : self.k] if n_free else None

    def value_grad(self, z: np.ndarray) -> tuple[float, np.ndarray]:
        k = self.k
        r = self.m @ z[:k] - self.t
        grad = np.zeros_like(z)
        if self.huber_s is None:
            value = float(r @ r)
        else:
            self._outside = np.abs(r) > self.huber_s  # the Hessian's at the latest point
            value = float(huber_loss(r, self.huber_s).sum())
            r = np.clip(r, -self.huber_s, self.huber_s)
        grad[:k] = 2.0 * (self.mt @ r)
        if self.penalty is not None:
            pz = self.penalty @ z
            value += 0.5 * float(z @ pz)
            grad += pz
        return value, grad

    def scaled_value_grad(self, w: np.ndarray) -> tuple[float, np.ndarray]:
        """:meth:`value_grad` in the variables w = z ``scale``."""
        value, grad = self.value_grad(w / self.scale)
        return value, grad / self.scale

    def lbfgsb(self, start: np.ndarray, iterations: int, callback=None) -> np.ndarray:
        """z after up to ``iterations`` L-BFGS-B iterations from z = ``start``, on the scaled
        variables (which ``callback`` gets); the bounds as a ``Bounds``, which scipy converts
        with fewer loops over the variables than an array of pairs."""
        from scipy.optimize import Bounds, minimize

        res = minimize(
            self.scaled_value_grad,
            start * self.scale,
            jac=True,
            method="L-BFGS-B",
            bounds=Bounds(self.lower * self.scale, self.upper * self.scale),
            callback=callback,
            options={"maxiter": iterations, "ftol": 0.0, "gtol": 0.0, "maxcor": 10},
        )
        return res.x / self.scale

    def hessian_times(self, v: np.ndarray) -> np.ndarray:
        out = np.zeros_like(v)
        mv = self.m @ v[: self.k]
        if self.huber_s is not None:
            mv[self._outside] = 0.0
        out[: self.k] = 2.0 * (self.mt @ mv)
        return out if self.penalty is None else out + self.penalty @ v

    def projected(self, z: np.ndarray) -> np.ndarray:
        """z with x clipped to the box and the unbounded variables at their exact minimiser."""
        import scipy.linalg as sla

        k, z = self.k, z.copy()
        z[:k] = np.clip(z[:k], self.lo, self.hi)
        if self._chol is not None:
            z[k:] = sla.cho_solve(self._chol, -(self._coupling @ z[:k]))
        return z

    def gap(self, z: np.ndarray) -> tuple[float, float, np.ndarray]:
        """F(z), the Frank-Wolfe gap Σ_e g_e (x_e - the bound g_e pushes x_e to) and the
        gradient g, at a z whose unbounded variables are at their minimiser: for convex F the
        gap bounds F(z) - min F from above."""
        value, grad = self.value_grad(z)
        g, x = grad[: self.k], z[: self.k]
        return value, float(np.where(g > 0, g * (x - self.lo), g * (x - self.hi)).sum()), grad

    def certified(self, z: np.ndarray, rel_gap: float) -> np.ndarray | None:
        """The projection of z if its gap is within ``rel_gap`` F, else None."""
        z = self.projected(z)
        value, fw, _ = self.gap(z)
        return z if fw <= rel_gap * value else None

    def at_bounds(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which of x are at their lower and upper bounds, within :data:`BOUND_ROUNDING`
        relative (L-BFGS-B's scaled variables come back a rounding off their bounds)."""
        lo, hi = self.lo, self.hi
        with np.errstate(invalid="ignore"):  # infinite bounds: never at them
            at_lo = x <= lo + BOUND_ROUNDING * np.maximum(np.abs(lo), 1.0)
            at_hi = x >= hi - BOUND_ROUNDING * np.maximum(np.abs(hi), 1.0)
        return at_lo, at_hi

    def newton_polished(
        self, z: np.ndarray, rel_gap: float, steps: int | None = None
    ) -> np.ndarray | None:
        """z after up to ``steps`` (:data:`POLISH_STEPS`) Newton steps (:meth:`newton_steps`)
        if they certify it, else None."""
        z, certified = self.newton_steps(z, rel_gap, POLISH_STEPS if steps is None else steps)
        return z if certified else None

    def newton_steps(
        self, z: np.ndarray, rel_gap: float, steps: int, shrink: float = np.inf
    ) -> tuple[np.ndarray, bool]:
        """Up to ``steps`` Newton steps (by conjugate gradients) over the variables not held at
        a bound, until z is certified, a step (halved up to :data:`POLISH_HALVINGS` times)
        neither lowers F nor certifies, or a step leaves more than ``shrink`` of the last
        relative gap (default: never). Returns the last point reached and whether it is
        certified."""
        import scipy.sparse.linalg as spla

        k = self.k
        z = self.projected(z)
        value, fw, grad = self.gap(z)
        for _ in range(steps):
            if fw <= rel_gap * value:
                return z, True
            held = np.zeros(self.n, bool)
            at_lo, at_hi = self.at_bounds(z[:k])
            held[:k] = (at_lo & (grad[:k] > 0)) | (at_hi & (grad[:k] < 0))
            moving = np.flatnonzero(~held)
            if not np.any(grad[moving]):
                return z, False

            def restricted(v, moving=moving):
                full = np.zeros(self.n)
                full[moving] = v
                return self.hessian_times(full)[moving]

            op = spla.LinearOperator((len(moving), len(moving)), matvec=restricted)
            inverse = 1.0 / self.scale[moving] ** 2
            pre = spla.LinearOperator(op.shape, matvec=lambda v, inverse=inverse: v * inverse)
            with np.errstate(divide="ignore", invalid="ignore"):
                rtol = max(min(POLISH_CG_RTOL, fw / value), 1e-12)
                step, _ = spla.cg(op, -grad[moving], rtol=rtol, maxiter=POLISH_CG_ITERATIONS, M=pre)
            if not np.all(np.isfinite(step)):
                return z, False
            for _ in range(POLISH_HALVINGS + 1):  # a Huber loss's kinks may need a shorter step
                trial = z.copy()
                trial[moving] += step
                trial = self.projected(trial)
                trial_value, trial_fw, trial_grad = self.gap(trial)
                # near the optimum a certifying step may round F a few ulps up
                if trial_value <= value or trial_fw <= rel_gap * trial_value:
                    break
                step = 0.5 * step
            else:
                return z, False
            crawled = shrink < np.inf and trial_fw * value > shrink * fw * trial_value
            z, value, fw, grad = trial, trial_value, trial_fw, trial_grad
            if crawled:
                break
        return z, fw <= rel_gap * value
