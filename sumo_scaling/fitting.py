"""Per-period travel-time factors: MFM, SSM, ASM, and the fill of edges no route used.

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

METHODS = ("mfm", "ssm", "asm")
SOLVERS = {
    "ssm": ("clarabel", "cvxpy", "lsq"),
    "asm": ("highs", "highs-ipm", "cvxpy"),
    "mfm": ("closed-form",),
}
DEFAULT_SOLVER = {"mfm": "closed-form", "ssm": "clarabel", "asm": "highs"}


class FitError(RuntimeError):
    """A solver failed on a period."""


@dataclass(frozen=True)
class Fit:
    """Factors of one period: ``factor`` for every edge, ``observed`` where a route used it."""

    factor: np.ndarray
    observed: np.ndarray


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


def _clarabel_bounded_lsq(m: sp.csr_matrix, t: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """min ||r||^2 with r = m x - t, lo <= x <= hi, as a Clarabel QP in (x, r)."""
    import clarabel

    n, k = m.shape
    p = sp.block_diag([sp.csc_matrix((k, k)), 2.0 * sp.identity(n)], format="csc")
    q = np.zeros(k + n)
    eye_k = sp.identity(k, format="csc")
    a = sp.vstack(
        [
            sp.hstack([m, -sp.identity(n)]),
            sp.hstack([-eye_k, sp.csc_matrix((k, n))]),
            sp.hstack([eye_k, sp.csc_matrix((k, n))]),
        ],
        format="csc",
    )
    b = np.concatenate([t, -lo, hi])
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    cones = [clarabel.ZeroConeT(n), clarabel.NonnegativeConeT(2 * k)]
    sol = clarabel.DefaultSolver(p, q, a, b, cones, settings).solve()
    if str(sol.status) not in ("Solved", "AlmostSolved"):
        raise FitError(f"Clarabel: {sol.status}")
    return np.asarray(sol.x[:k])


def _solve_asm(m: sp.csr_matrix, t: np.ndarray, lo: np.ndarray, hi: np.ndarray, solver: str):
    if solver in ("highs", "highs-ipm"):
        from scipy.optimize import linprog

        n, k = m.shape
        eye = sp.identity(n, format="csr")
        a_eq = sp.hstack([m, eye, -eye], format="csc")
        c = np.concatenate([np.zeros(k), np.ones(2 * n)])
        bounds = np.column_stack(
            [np.concatenate([lo, np.zeros(2 * n)]), np.concatenate([hi, np.full(2 * n, np.inf)])]
        )
        res = linprog(
            c, A_eq=a_eq, b_eq=t, bounds=bounds, method="highs-ds" if solver == "highs" else solver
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
    if method == "mfm":
        return fit_mfm(a, t_s, free_time_s, upper)
    solver = solver or DEFAULT_SOLVER[method]
    if solver not in SOLVERS[method]:
        raise ValueError(f"solver {solver!r} is not one of {SOLVERS[method]} for {method}")
    used, m = _columns(a, free_time_s)
    lo, hi = np.ones(len(used)), upper[used]
    x = (_solve_ssm if method == "ssm" else _solve_asm)(m, np.asarray(t_s, float), lo, hi, solver)
    factor = np.full(len(free_time_s), np.nan)
    factor[used] = np.clip(x, lo, hi)
    observed = np.zeros(len(free_time_s), bool)
    observed[used] = True
    return Fit(factor, observed)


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
    return Fit(factor, obs)
