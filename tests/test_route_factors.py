import numpy as np
import scipy.sparse as sp

from sumo_scaling.calibration import route_factors
from sumo_scaling.calibration.edge_groups import EdgeGroups
from sumo_scaling.calibration.methods import used_columns
from sumo_scaling.calibration.problem import EdgeTerms, FitProblem
from sumo_scaling.calibration.route_factors import (
    FactoredRoutes,
    carry,
    carry_blocks,
    factor_once,
    factor_routes,
    route_products,
)


def _corridor_routes(
    n_routes: int = 3_000, n_edges: int = 80, seed: int = 0, free: bool = True
) -> sp.csr_matrix:
    """Routes along one corridor of edges, in free-flow seconds (else in shares): each drives a
    run of whole edges between a partly driven first and last edge, as trips do between two
    points."""
    rng = np.random.default_rng(seed)
    free_s = rng.uniform(5.0, 30.0, n_edges)
    start = rng.integers(0, n_edges - 12, n_routes)
    stop = start + rng.integers(10, 40, n_routes).clip(max=n_edges - 1 - start)
    rows, cols, shares = [], [], []
    for r, (a, b) in enumerate(zip(start, stop)):
        edges = np.arange(a, b + 1)
        share = np.ones(len(edges))
        share[0], share[-1] = rng.uniform(0.05, 0.95, 2)
        rows += [r] * len(edges)
        cols += edges.tolist()
        shares += share.tolist()
    a = sp.csr_matrix((shares, (rows, cols)), shape=(n_routes, n_edges))
    return (a @ sp.diags(free_s)).tocsr() if free else a


def test_factors_give_the_route_matrix_products_with_far_fewer_nonzeros():
    m = _corridor_routes()
    f = factor_routes(m)
    assert f.shape == m.shape
    assert f.nnz <= m.nnz / 3
    rng = np.random.default_rng(1)
    x, r = rng.uniform(1.0, 3.0, m.shape[1]), rng.normal(size=m.shape[0])
    np.testing.assert_allclose(f @ x, m @ x, rtol=1e-12)
    np.testing.assert_allclose(f.T @ r, m.T @ r, rtol=1e-12, atol=1e-12 * np.abs(m.T @ r).max())
    whole_and_partial = (f.outer @ f.inner).toarray()
    np.testing.assert_array_equal(whole_and_partial, m.toarray())  # entries kept exactly


def test_small_matrices_and_poor_factors_are_left_as_they_are(monkeypatch):
    m = _corridor_routes(200)
    assert route_products(m, factor=True)[0] is m  # below FACTOR_MIN_NNZ
    monkeypatch.setattr(route_factors, "FACTOR_MIN_NNZ", 0)
    assert route_products(m)[0] is m  # factored only when asked
    f = route_products(m, factor=True)[0]
    assert isinstance(f, FactoredRoutes)
    assert route_products(m)[0] is f  # factored once, kept with m
    scattered = sp.random(2_000, 500, density=0.02, random_state=0, format="csr")
    assert route_products(scattered, factor=True)[0] is scattered  # nothing shared to factor
    calls = []
    monkeypatch.setattr(
        route_factors, "factor_routes", lambda m: calls.append(m) or factor_routes(m)
    )
    rows = np.arange(0, 2_000, 2)
    derived = carry(scattered[rows], scattered, rows=rows)
    assert route_products(derived, factor=True)[0] is derived
    assert not calls  # what derives from poorly factored routes is not factored anew


def _same_products(m: sp.csr_matrix) -> None:
    f, ft = route_products(m)
    assert isinstance(f, FactoredRoutes)
    rng = np.random.default_rng(2)
    x, r = rng.uniform(1.0, 3.0, m.shape[1]), rng.normal(size=m.shape[0])
    np.testing.assert_allclose(f @ x, m @ x, rtol=1e-12)
    np.testing.assert_allclose(ft @ r, m.T @ r, rtol=1e-12, atol=1e-12 * np.abs(m.T @ r).max())


def test_matrices_derived_from_factored_routes_carry_exact_factors(monkeypatch):
    """A fold's rows, averages by origin-destination pair, the used columns in seconds, the edge
    groups and a window's blocks: each one's factors give its own products."""
    monkeypatch.setattr(route_factors, "FACTOR_MIN_NNZ", 0)
    shares = _corridor_routes(free=False)
    n, k = shares.shape
    rng = np.random.default_rng(3)
    free_s = rng.uniform(5.0, 30.0, k)
    edges = EdgeTerms(free_s, np.full(k, 5.0), sp.identity(k, format="csr"))
    od_key = rng.integers(0, n // 2, n)  # pairs of several trips, averaged
    problem = FitProblem(shares, rng.uniform(60, 900, n), od_key, edges)
    assert factor_once(problem.routes) is not None
    blocks = []
    for _ in range(2):
        sub = problem.subset(rng.random(n) < 0.8)
        a, _ = sub.averaged()
        assert a.shape[0] < sub.routes.shape[0]
        used, m = used_columns(a, free_s)
        grouped = EdgeGroups.of(m).matrix(m)
        for derived in (sub.routes, a, m, grouped):
            _same_products(derived)
        blocks.append(m)
    _same_products(carry_blocks(sp.block_diag(blocks, format="csr"), blocks))
