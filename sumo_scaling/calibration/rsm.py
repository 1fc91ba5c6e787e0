"""RSM, regularised scaling: SSM's bounds, a hierarchical pace prior of strength λ and Huber's
loss of the trips (δ; ∞: SSM's squares), on one period's trips; fitted jointly over a window of
periods in :mod:`.rsm_window`, its choices made in :mod:`.rsm_choice`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..core.settings import setting
from .edge_groups import solve_grouped
from .methods import Fit, fill, observed_fit, used_columns
from .problem import EdgeTerms
from .rsm_huber import HuberQp, pace_prior
from .solvers import (
    FIRST_ORDER_GAP,
    SquaresBoxQp,
    clarabel_bounded_lsq,
    first_order_box_lsq,
    symmetric,
    use_first_order,
)


@dataclass(frozen=True)
class RsmOptions:
    """RSM's choices: the λ grid searched by inner cross-validation, or one fixed λ; likewise
    the Huber loss's δ in seconds (``huber_grid_s``, ``huber_s``; ∞: squares) and the smoothing
    μ between neighbouring periods (``smoothings``, ``smoothing``; 0: periods fitted alone).

    A window of ``window_periods`` consecutive periods is fitted jointly (see
    :mod:`.rsm_window`), and λ, δ and μ are chosen for it on the validation trips of all of
    its periods (see :func:`~.rsm_choice.choose_rsm`). ``kappa`` weighs the cell level (cell paces
    toward one network pace) against the edge level (edge times toward their cell's pace);
    ``inner_folds`` splits each period's training trips, of which the first ``inner_rounds``
    are held out in turn (1: one validation split, the cheapest). λ is walked from weak to
    strong and the walk stops at a rising score ``stop_errors`` standard errors (relative
    ``1/sqrt(n)`` each) above the best: such a λ is clearly worse and, past the minimum of the
    score curve, so is every stronger one (``inf`` walks the whole grid); μ is walked alike.
    """

    strengths: tuple[float, ...] = setting(
        (0.0, 10.0, 100.0, 1000.0),
        "grid of the regularisation strength λ searched by inner cross-validation",
        low=0,
    )
    strength: float | None = setting(
        None, "fixed λ (none: chosen from the grid by inner cross-validation)", low=0
    )
    huber_grid_s: tuple[float, ...] = setting(
        (60.0, 120.0, 240.0, np.inf),
        "grid of the Huber loss's δ searched by inner cross-validation (inf: squares)",
        unit="s",
        above=0,
    )
    huber_s: float | None = setting(
        None, "fixed δ (inf: squares; none: chosen from the grid)", unit="s", above=0
    )
    smoothings: tuple[float, ...] = setting(
        (0.0, 10.0, 100.0),
        "grid of the smoothing μ between neighbouring periods' edge times (0: periods alone)",
        low=0,
    )
    smoothing: float | None = setting(None, "fixed μ (none: chosen from the grid)", low=0)
    window_periods: int = setting(6, "consecutive periods fitted jointly", low=1)
    kappa: float = setting(0.1, "weight of the cell level against the edge level", above=0)
    inner_folds: int = setting(2, "inner splits of each period's training trips", low=2)
    inner_rounds: int = setting(1, "inner splits held out in turn (1: one validation split)", low=1)
    stop_errors: float = setting(
        3.0,
        "the λ and μ walks stop at a score this many standard errors above the best (inf: the "
        "whole grid)",
        above=0,
    )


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
        self._penalty_upper: sp.csc_matrix | None = None
        self._penalty_whole: sp.csr_matrix | None = None
        self._n_cells = 0
        self._exact: SquaresBoxQp | None = None
        self._huber: dict[float, HuberQp] = {}
        self._last: np.ndarray | None = None  # the latest solve's factors: a screening's start

    def solve(
        self, strength: float, tol: float | None = None, huber_s: float = np.inf
    ) -> np.ndarray:
        """Factors of the used edges at λ = ``strength``; ``tol`` as in :class:`ClarabelQp`;
        with Huber's loss at a finite δ = ``huber_s``, by :meth:`solve_huber`.

        Where :func:`~.solvers.use_first_order` says (from a few hundred observations on; at
        λ = 0, also with more than half as many observations as edges), solved
        first by the certified first-order path (:func:`first_order_box_lsq`, to ``tol`` or
        :data:`FIRST_ORDER_GAP`), except SSM's exact fit (λ = 0 without ``tol``); otherwise, or
        without a certificate, by Clarabel. At λ = 0 (SSM), over the edge groups as
        :func:`~.methods.fit_edges` fits SSM.
        """
        if np.isfinite(huber_s):
            return self.solve_huber(strength, huber_s, tol)
        if strength <= 0:
            x = solve_grouped(_squares_fit, self.m, self.t, self.lo, self.hi, tol)
            self._last = x = np.clip(x, self.lo, self.hi)
            return x
        x = None
        if use_first_order(self.m, prior=True):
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
        if strength <= 0:
            return clarabel_bounded_lsq(self.m, self.t, self.lo, self.hi, tol)
        penalty = self._penalty()
        if self._exact is None:
            h_eta = self._n_cells + 1  # the cells' paces h and η
            self._exact = SquaresBoxQp(self.m, self.t, self.lo, self.hi, "rsm", h_eta)
        return self._exact.solve(2.0 * strength * penalty, tol, self._last)[: len(self.used)]

    def solve_huber(
        self,
        strength: float,
        huber_s: float,
        tol: float | None = None,
        start: np.ndarray | None = None,
    ) -> np.ndarray:
        """Factors of the used edges at λ = ``strength`` with Huber's loss at δ = ``huber_s``
        (:class:`~.rsm_huber.HuberQp`, one per λ). ``start``: factors close to them, such as
        the squares fit at the same λ; on small periods, where Clarabel would solve, the
        certified first-order path starts there, Newton steps first. Larger periods keep their
        first-order path from the bounds: on a dense period, Newton steps from the squares fit
        took 16-20 s per fit against 3-6 s (2.8-5.1x)."""
        if strength not in self._huber:
            penalty, n_free = self._prior_terms(strength)
            self._huber[strength] = HuberQp(self.m, self.t, self.lo, self.hi, penalty, n_free)
        if start is None or use_first_order(self.m, prior=True):
            return self._huber[strength].solve(huber_s, tol)
        return self._huber[strength].solve(huber_s, tol, start, first_order=True)

    def fit(self, strength: float, tol: float | None = None, huber_s: float = np.inf) -> Fit:
        """All edges' factors at λ = ``strength`` and δ = ``huber_s`` (∞: squares), unobserved
        ones filled."""
        return self.filled(self.solve(strength, tol, huber_s), strength, huber_s)

    def filled(self, x: np.ndarray, strength: float, huber_s: float, smoothing: float = 0.0) -> Fit:
        """The Fit of the used edges' factors ``x`` found at λ, δ and μ, unobserved edges
        filled."""
        fit = observed_fit(self.edges.n_edges, self.used, x, strength, huber_s, smoothing)
        return fill(fit, self.edges)

    def prior(self) -> tuple[sp.csr_matrix, int]:
        """The prior's matrix in (x, h, η), whole (the prior at λ is λ zᵀ(it)z), and the number
        of cell paces h and η."""
        return self._symmetric_penalty(), self._n_cells + 1

    def _prior_terms(self, strength: float) -> tuple[sp.csr_matrix | None, int]:
        """The prior at λ = ``strength`` as the first-order path takes it: 2λ times its matrix,
        whole, and the number of cell paces (None and 0 at λ = 0)."""
        if strength <= 0:
            return None, 0
        prior, n_free = self.prior()
        return 2.0 * strength * prior, n_free

    def _penalty(self) -> sp.csc_matrix:
        """The prior's matrix in (x, h, η), upper triangle: the prior at λ is λ zᵀ(it)z."""
        if self._penalty_upper is None:
            self._penalty_upper, self._n_cells = pace_prior(self.edges, self.used, self.kappa)
        return self._penalty_upper

    def _symmetric_penalty(self) -> sp.csr_matrix:
        """:meth:`_penalty` whole, built once."""
        if self._penalty_whole is None:
            self._penalty_whole = symmetric(self._penalty())
        return self._penalty_whole


def _squares_fit(m: sp.csr_matrix, t: np.ndarray, lo, hi, tol: float | None) -> np.ndarray:
    """SSM's factors: to ``tol`` by the certified first-order path where
    :func:`~.solvers.use_first_order` says, else (or without a certificate) by Clarabel."""
    x = None
    if tol is not None and use_first_order(m, prior=False):
        x = first_order_box_lsq(m, t, lo, hi, None, 0, tol)
    return clarabel_bounded_lsq(m, t, lo, hi, tol) if x is None else x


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
    return observed_fit(edges.n_edges, problem.used, x, strength, huber_s, 0.0)
