"""The paper's methods on one period: MFM, SSM and ASM, and the fill of edges no route used.

A period's data is a sparse matrix ``a`` (observations x edges) of driven edge shares and the
recorded durations ``t_s``. Every method returns one factor per edge, ``x_e``, with the scaled
travel time ``x_e * free_time_s[e]``, and respects ``1 <= x_e <= upper[e]``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp

from ..core.errors import InputError
from .edge_groups import solve_grouped
from .problem import EdgeTerms
from .registry import DEFAULT_SOLVER, SOLVERS
from .route_factors import carry
from .solvers import solve_absolute, solve_squares


@dataclass(frozen=True)
class Fit:
    """Factors of one period: ``factor`` for every edge, ``observed`` where a route used it.

    ``strength`` is RSM's regularisation strength λ, ``huber_s`` its Huber loss's δ (∞:
    squares) and ``smoothing`` its μ between neighbouring periods; NaN for the other methods.
    """

    factor: np.ndarray
    observed: np.ndarray
    strength: float = float("nan")
    huber_s: float = float("nan")
    smoothing: float = float("nan")


def observed_fit(
    n_edges: int,
    used: np.ndarray,
    x: np.ndarray,
    strength: float = np.nan,
    huber_s: float = np.nan,
    smoothing: float = np.nan,
) -> Fit:
    """A Fit with factors ``x`` on the ``used`` edges and NaN elsewhere."""
    factor = np.full(n_edges, np.nan)
    factor[used] = x
    observed = np.zeros(n_edges, bool)
    observed[used] = True
    return Fit(factor, observed, float(strength), float(huber_s), float(smoothing))


def used_columns(a: sp.csr_matrix, free_time_s: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
    """The edges some route uses, and the routes' free-flow seconds on them."""
    used = np.flatnonzero(a.getnnz(axis=0) > 0)
    m = (a[:, used] @ sp.diags(free_time_s[used])).tocsr()
    return used, carry(m, a, cols=used, scale=free_time_s[used])


def fit_mfm(a: sp.csr_matrix, t_s: np.ndarray, edges: EdgeTerms) -> Fit:
    """One factor for the whole network: sum of recorded over sum of free-flow route times."""
    factor = float(t_s.sum() / (a @ edges.free_time_s).sum())
    observed = np.asarray(a.getnnz(axis=0) > 0).ravel()
    return Fit(np.clip(np.full(edges.n_edges, factor), 1.0, edges.upper), observed)


def fit_edges(
    method: str, a: sp.csr_matrix, t_s: np.ndarray, edges: EdgeTerms, solver: str | None = None
) -> Fit:
    """Fit one period with MFM, SSM or ASM; unobserved edges get NaN (see :func:`fill`). SSM
    and ASM solve for each group of edges the routes only drive together, whose edges then
    share one factor (:func:`~.edge_groups.solve_grouped`)."""
    if method not in ("mfm", "ssm", "asm"):
        raise InputError(f"fit_edges fits mfm, ssm or asm, not {method!r}")
    if method == "mfm":
        return fit_mfm(a, t_s, edges)
    solver = solver or DEFAULT_SOLVER[method]
    if solver not in SOLVERS[method]:
        raise InputError(f"solver {solver!r} is not one of {SOLVERS[method]} for {method}")
    used, m = used_columns(a, edges.free_time_s)
    lo, hi = np.ones(len(used)), edges.upper[used]
    solve = solve_squares if method == "ssm" else solve_absolute
    x = solve_grouped(solve, m, np.asarray(t_s, float), lo, hi, solver)
    return observed_fit(edges.n_edges, used, np.clip(x, lo, hi))


def fill(fit: Fit, edges: EdgeTerms) -> Fit:
    """Give unobserved edges the mean factor of the observed edges in their grid cells.

    An edge in several cells takes the mean over those cells that have observed edges; an edge with
    none takes the mean of all fitted factors. Observed edges keep their own factor.
    """
    obs = fit.observed
    if np.all(obs) or not obs.any():
        return fit
    x_obs = np.where(obs, fit.factor, 0.0)
    cell_sum = edges.cells.T @ x_obs
    cell_n = edges.cells.T @ obs.astype(float)
    has = cell_n > 0
    cell_mean = np.divide(cell_sum, cell_n, out=np.zeros_like(cell_sum), where=has)
    s = edges.cells @ cell_mean
    c = edges.cells @ has.astype(float)
    overall = float(fit.factor[obs].mean())
    filled = np.divide(s, c, out=np.full(len(s), overall), where=c > 0)
    factor = np.where(obs, fit.factor, np.clip(filled, 1.0, edges.upper))
    return replace(fit, factor=factor)
