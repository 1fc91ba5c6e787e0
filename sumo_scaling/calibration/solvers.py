"""Solvers of the bounded fits: min over lo <= x <= hi of ||m x - t||² (SSM) or ||m x - t||₁
(ASM), with ``m`` the routes' free-flow times of the used edges."""

from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp

SOLVERS = {
    "ssm": ("clarabel", "cvxpy", "lsq"),
    "asm": ("highs", "highs-ds", "highs-ipm", "cvxpy"),
    "mfm": ("closed-form",),
    "rsm": ("clarabel",),
}
DEFAULT_SOLVER = {"mfm": "closed-form", "ssm": "clarabel", "asm": "highs", "rsm": "clarabel"}
#: Above this many observations HiGHS's interior point beats its dual simplex (benchmark).
HIGHS_IPM_ABOVE = 2000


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
    if not solver.startswith("highs"):
        return _cvxpy_solve(m, t, lo, hi, loss="abs")
    from scipy.optimize import linprog

    n, k = m.shape
    eye = sp.identity(n, format="csr")
    a_eq = sp.hstack([m, eye, -eye], format="csc")
    c = np.concatenate([np.zeros(k), np.ones(2 * n)])
    bounds = np.column_stack(
        [np.concatenate([lo, np.zeros(2 * n)]), np.concatenate([hi, np.full(2 * n, np.inf)])]
    )
    if solver == "highs":
        solver = "highs-ipm" if n > HIGHS_IPM_ABOVE else "highs-ds"
    res = linprog(c, A_eq=a_eq, b_eq=t, bounds=bounds, method=solver)
    if res.status != 0:
        raise FitError(f"HiGHS failed: {res.message}")
    return res.x[:k]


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


def clarabel_bounded_lsq(
    m: sp.csr_matrix, t: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: float | None = None
):
    """min ||r||^2 with r = m x - t, lo <= x <= hi, as a Clarabel QP in (x, r)."""
    n, k = m.shape
    p = sp.block_diag([sp.csc_matrix((k, k)), 2.0 * sp.identity(n)], format="csc")
    return residual_qp(m, t, lo, hi, "ssm", tol=tol).solve(p)[:k]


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
                return ClarabelQp(self.a, self.b, n_equal, n_nonneg, self.what).solve(p)
            raise FitError(f"Clarabel ({self.what}): {sol.status}")
        return np.asarray(sol.x)
