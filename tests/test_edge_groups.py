import numpy as np
import pytest
import scipy.sparse as sp

from sumo_scaling.calibration.edge_groups import EdgeGroups
from sumo_scaling.calibration.methods import fit_edges
from sumo_scaling.calibration.problem import EdgeTerms
from sumo_scaling.calibration.solvers import solve_absolute, solve_squares


def _routes_with_chains(seed: int = 0):
    """Random routes over 60 edges, where edges 1 and 2 (and 3, 4, 5) are always driven
    together in full, edge 6 always with edge 7 but with a different share on one route, and
    edge 8 ends some routes with a share."""
    rng = np.random.default_rng(seed)
    a = sp.random(150, 60, density=0.12, random_state=seed, format="lil")
    a[a.nonzero()] = 1.0
    for chain in ([1, 2], [3, 4, 5], [6, 7]):
        for r in range(150):
            if rng.random() < 0.3:
                a[r, chain] = 1.0
            else:
                a[r, chain] = 0.0
    a[0, 6], a[0, 7] = 1.0, 0.4
    rows = np.flatnonzero(a[:, 8].toarray().ravel())
    a[rows[:3], 8] = 0.25
    a = a.tocsr()
    a.eliminate_zeros()
    free = rng.uniform(5, 20, 60)
    upper = rng.uniform(2.0, 6.0, 60)
    upper[[3, 4, 5]] = [1.5, 6.0, 6.0]  # a bound inside the chain's shared factor
    truth = rng.uniform(1.0, 3.0, 60)
    truth[[3, 4, 5]] = 3.0
    t = a @ (free * truth) + rng.normal(0, 3, 150)
    return a, free, upper, t


def test_groups_are_the_proportional_columns_only():
    a, free, _, _ = _routes_with_chains()
    m = a @ sp.diags(free)
    groups = EdgeGroups.of(m)
    g = groups.group
    assert g[1] == g[2] and g[3] == g[4] == g[5]
    assert g[6] != g[7]  # one route drives edge 7 for 0.4 of it: not proportional
    assert len(np.unique(g)) == groups.n_groups == 60 - 1 - 2
    np.testing.assert_allclose(
        groups.matrix(m) @ np.ones(groups.n_groups), m @ np.ones(60), rtol=1e-12
    )


@pytest.mark.parametrize("method", ["ssm", "asm"])
def test_fits_on_groups_reach_the_whole_problems_optimum(method):
    """The groups' fit has the optimum of the fit over every edge (one solver for both); each
    group's edges share one factor except where a bound holds one of them, and every factor
    stays within its bounds."""
    a, free, upper, t = _routes_with_chains(1)
    edges = EdgeTerms(free, upper, sp.identity(60, format="csr"))
    x = fit_edges(method, a, t, edges, "cvxpy").factor
    m = a @ sp.diags(free)
    lo = np.ones(60)
    whole = (solve_squares if method == "ssm" else solve_absolute)(m.tocsr(), t, lo, upper, "cvxpy")

    def loss(v):
        r = m @ v - t
        return r @ r if method == "ssm" else np.abs(r).sum()

    assert np.all(x >= lo - 1e-12) and np.all(x <= upper + 1e-12)
    np.testing.assert_allclose(loss(x), loss(np.clip(whole, lo, upper)), rtol=1e-7)
    assert x[1] == pytest.approx(x[2], rel=1e-9)
    # edge 3's bound of 1.5 holds it, and edges 4 and 5 carry the chain's time alike
    assert x[3] == pytest.approx(1.5) and x[4] == pytest.approx(x[5], rel=1e-9) and x[4] > 1.5
