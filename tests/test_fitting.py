import numpy as np
import pytest
import scipy.sparse as sp
from synthetic import make_trips

from sumo_scaling.calibration.config import CalibrationConfig
from sumo_scaling.calibration.methods import Fit, fill, fit_edges
from sumo_scaling.calibration.pipeline import calibrate
from sumo_scaling.calibration.problem import EdgeTerms, average_by_key, upper_bounds
from sumo_scaling.core.errors import InputError
from sumo_scaling.core.network import load_network


def _calibrate(grid_net, tmp_path, factor, n, folds=0, seed=0, noise=0.0, **kw):
    trips, net = make_trips(grid_net, factor, n, seed=seed, noise_sd=noise)
    path = tmp_path / f"trips_{seed}.csv"
    trips.to_csv(path, index=False)
    cfg = CalibrationConfig(folds=folds, jobs=1, cell_m=kw.pop("cell_m", 400.0), **kw)
    return calibrate(net, path, cfg), net


def test_mfm_returns_the_true_global_factor(grid_net, tmp_path):
    net = load_network(grid_net)
    cal, _ = _calibrate(grid_net, tmp_path, np.full(net.n_edges, 1.7), 200, methods=("mfm",))
    np.testing.assert_allclose(cal.factors["mfm"], 1.7, rtol=0.01)


@pytest.mark.parametrize("method", ["ssm", "asm"])
def test_ssm_asm_recover_observed_edge_times(grid_net, tmp_path, method):
    net = load_network(grid_net)
    true = np.random.default_rng(7).uniform(1.0, 3.0, net.n_edges)
    cal, _ = _calibrate(grid_net, tmp_path, true, 900, methods=(method,))
    obs = cal.observed[0]
    assert obs.mean() > 0.9
    rel = np.abs(cal.factors[method][0][obs] - true[obs]) / true[obs]
    assert np.median(rel) < 0.05


def test_ssm_asm_beat_mfm_held_out_when_factors_vary_by_region(grid_net, tmp_path):
    net = load_network(grid_net)
    east = net.centroid_xy[:, 0] > 500
    true = np.where(east, 3.0, 1.2)
    cal, _ = _calibrate(grid_net, tmp_path, true, 500, folds=5, noise=0.05)
    held = {m: cal.summary["methods"][m]["held_out"]["p50_s"] for m in ("mfm", "ssm", "asm")}
    assert held["ssm"] < 0.7 * held["mfm"]
    assert held["asm"] < 0.7 * held["mfm"]
    assert cal.summary["methods"]["mfm"]["held_out"]["n"] == len(cal.trips)
    # the black-box baselines on the same folds, beside the methods
    assert cal.summary["baselines"]["knn15"]["held_out"]["n"] == len(cal.trips)
    assert np.isfinite(cal.trips.knn15_held_out_s).all()


def test_every_output_factor_respects_the_bounds(grid_net, tmp_path):
    net = load_network(grid_net)
    true = np.random.default_rng(1).uniform(1.0, 40.0, net.n_edges)  # some beyond S_min
    cal, _ = _calibrate(grid_net, tmp_path, true, 150, folds=2, min_speed_kmh=5.0)
    upper = upper_bounds(net.speed_mps, 5.0 / 3.6)
    for m, x in cal.factors.items():
        assert np.all(x >= 1.0 - 1e-9), m
        assert np.all(x <= upper + 1e-9), m
        tt = cal.traveltime_s(m)
        assert np.all(tt <= net.length_m / (5.0 / 3.6) + 1e-6)


def test_fill_rules_hand_checked():
    # edges x cells: cells A, B, C
    cells = sp.csr_matrix(
        np.array(
            [
                [1, 0, 0],  # e0 observed, x=2, in A
                [1, 1, 0],  # e1 observed, x=4, in A and B: keeps its own factor
                [1, 0, 0],  # e2 unobserved in A -> mean(A) = 3
                [1, 1, 0],  # e3 unobserved in A and B -> mean(3, 4) = 3.5
                [0, 0, 1],  # e4 unobserved in C, which has no observed edge -> mean of all = 3
                [0, 1, 1],  # e5 unobserved in B and C -> B only = 4
            ],
            float,
        )
    )
    fit = Fit(
        np.array([2.0, 4.0, np.nan, np.nan, np.nan, np.nan]),
        np.array([True, True, False, False, False, False]),
    )

    def terms(upper):
        return EdgeTerms(np.ones(6), np.asarray(upper, float), cells)

    out = fill(fit, terms(np.full(6, 100.0)))
    np.testing.assert_allclose(out.factor, [2.0, 4.0, 3.0, 3.5, 3.0, 4.0])
    np.testing.assert_array_equal(out.observed, fit.observed)
    # the upper bound applies to filled edges too
    capped = fill(fit, terms([100, 100, 2.5, 100, 100, 100]))
    assert capped.factor[2] == 2.5


@pytest.mark.parametrize(
    "method,solvers", [("ssm", ("clarabel", "cvxpy")), ("asm", ("highs", "cvxpy"))]
)
def test_solvers_agree_on_the_objective(method, solvers):
    rng = np.random.default_rng(0)
    a = sp.random(60, 40, density=0.15, random_state=1, format="csr")
    a.data[:] = 1.0
    free = rng.uniform(5, 20, 40)
    t = a @ (free * rng.uniform(1, 3, 40)) + rng.normal(0, 2, 60)
    edges = EdgeTerms(free, np.full(40, 5.0), sp.identity(40, format="csr"))
    losses = []
    for s in solvers:
        x = fit_edges(method, a, t, edges, s).factor
        r = a @ (np.nan_to_num(x, nan=1.0) * free) - t
        losses.append(np.sum(r**2) if method == "ssm" else np.sum(np.abs(r)))
    np.testing.assert_allclose(losses[0], losses[1], rtol=1e-4)


def test_asm_dual_lp_reaches_the_primal_lp_optimum():
    from sumo_scaling.calibration import solvers

    rng = np.random.default_rng(3)
    m = sp.random(3000, 400, density=0.03, random_state=3, format="csr")
    m.data[:] = rng.uniform(5, 30, m.nnz)
    truth = rng.uniform(1, 4, 400)
    t = m @ truth + rng.laplace(0, 20, 3000)
    lo, hi = np.ones(400), np.full(400, 2.5)
    assert 3000 > solvers.DUAL_LP_ABOVE * 400
    dual = solvers.solve_absolute(m, t, lo, hi, "highs-ipm")
    primal = solvers._absolute_by_primal_lp(m, t, lo, hi, "highs-ds")
    assert np.all(dual >= lo) and np.all(dual <= hi) and (dual == hi).sum() > 20
    np.testing.assert_allclose(np.abs(m @ dual - t).sum(), np.abs(m @ primal - t).sum(), rtol=1e-9)


def test_a_failed_fit_is_reported_and_falls_back_to_mfm(grid_net, tmp_path, monkeypatch):
    from sumo_scaling.calibration import methods
    from sumo_scaling.calibration.solvers import FitError

    def fail(*args, **kw):
        raise FitError("HiGHS failed: time limit reached")

    monkeypatch.setattr(methods, "solve_absolute", fail)
    net = load_network(grid_net)
    cal, _ = _calibrate(grid_net, tmp_path, np.full(net.n_edges, 1.7), 200, methods=("mfm", "asm"))
    failed = cal.summary["methods"]["asm"]["failed_fits"]
    assert failed == [
        {
            "period_begin_s": float(cal.begin_s[0]),
            "fold": -1,
            "error": "HiGHS failed: time limit reached",
            "fallback": "mfm",
        }
    ]
    np.testing.assert_array_equal(cal.factors["asm"], cal.factors["mfm"])
    assert "failed_fits" not in cal.summary["methods"]["mfm"]


def test_normal_equations_reach_the_residual_forms_optimum(midtown_net, root, monkeypatch):
    from sumo_scaling.calibration import solvers
    from sumo_scaling.calibration.methods import used_columns
    from sumo_scaling.calibration.rsm import RsmProblem

    net = load_network(midtown_net)
    trips = root / "scenarios" / "data" / "yellow_tripdata_2016-06-09_2105.csv"
    cal = calibrate(net, trips, CalibrationConfig(methods=("mfm",), folds=0, jobs=1))
    edges = EdgeTerms.of(net, 1.609, 1000.0)
    a, t = average_by_key(cal.route_matrix, cal.trips.duration_s.to_numpy(), cal.trips.origin_edge)
    _, m = used_columns(a, edges.free_time_s)

    def solve(ratio: float) -> tuple[float, float]:
        """SSM's objective, and RSM's at its exact factors at λ = 100."""
        monkeypatch.setattr(solvers, "NORMAL_EQUATIONS_ABOVE", ratio)
        monkeypatch.setattr(solvers, "SCREENED_NORMAL_ABOVE", ratio)
        problem = RsmProblem(a, t, edges, kappa=0.1)
        assert solvers.use_normal_equations(problem.m) == (ratio == 0.0)
        x = problem.solve(0.0)
        rsm = problem._solve_exactly(100.0, None)
        penalty = problem._prior_terms(100.0)[0]
        return float(np.sum((m @ x - t) ** 2)), _rsm_objective(m, t, penalty, rsm)

    assert len(t) > 50
    (ssm_exact, rsm_exact), (ssm_normal, rsm_normal) = solve(np.inf), solve(0.0)
    np.testing.assert_allclose(ssm_normal, ssm_exact, rtol=1e-6)
    np.testing.assert_allclose(rsm_normal, rsm_exact, rtol=1e-6)


@pytest.mark.parametrize("guess_iterations", [3, 300])
def test_screening_reaches_the_whole_qps_optimum(midtown_net, root, monkeypatch, guess_iterations):
    """On the real June burst: SSM's and RSM's QPs on the normal equations solved by screening,
    from a poor and from a good guess of the active bounds and from the bounds alone, reach the
    whole QP's objective; the Hessian the screening forms through the routes has the whole
    QP's products and upper triangle."""
    from sumo_scaling.calibration import rsm, solvers

    net = load_network(midtown_net)
    trips = root / "scenarios" / "data" / "yellow_tripdata_2016-06-09_2105.csv"
    cal = calibrate(net, trips, CalibrationConfig(methods=("mfm",), folds=0, jobs=1))
    edges = EdgeTerms.of(net, 1.609, 1000.0)
    a, t = average_by_key(cal.route_matrix, cal.trips.duration_s.to_numpy(), cal.trips.origin_edge)
    monkeypatch.setattr(solvers, "NORMAL_EQUATIONS_ABOVE", 0.0)
    monkeypatch.setattr(solvers, "SCREENED_NORMAL_ABOVE", 0.0)
    monkeypatch.setattr(solvers, "SCREEN_GUESS_ITERATIONS", guess_iterations)
    monkeypatch.setattr(solvers, "SCREEN_FROM", 0)
    calls = []
    real = solvers.screened_box_qp
    monkeypatch.setattr(
        solvers, "screened_box_qp", lambda *a, **k: calls.append(1) or real(*a, **k)
    )
    problem = rsm.RsmProblem(a, t, edges, kappa=0.1)
    prior = 2.0 * 100.0 * problem._penalty()
    m, lo, hi, h_eta = problem.m, problem.lo, problem.hi, problem._n_cells + 1
    for prior_upper, n_free in ((None, 0), (prior, h_eta)):
        data, q = solvers.squares_terms(m, problem.t, n_free, normal=True)
        p = data if prior_upper is None else (prior_upper + data).tocsc()
        full = p + sp.triu(p, k=1).T
        exact = solvers.bounds_qp(lo, hi, "test", n_free).solve(p, q)
        screened = solvers.SquaresBoxQp(m, problem.t, lo, hi, "test", n_free).solve(prior_upper)
        hessian = solvers.SquaresHessian(m, n_free, prior_upper)
        probe = np.random.default_rng(0).random(full.shape[0])
        np.testing.assert_allclose(hessian.times(probe), full @ probe, rtol=1e-9)
        np.testing.assert_allclose(hessian.upper().toarray(), p.toarray(), rtol=1e-9, atol=1e-9)
        from_bounds = real(hessian, q, lo, hi, "test", n_free)
        for z in (screened, from_bounds):
            assert np.all(z[: len(lo)] >= lo) and np.all(z[: len(lo)] <= hi)
            # the QP's objective plus ||t||², the constant it leaves out
            value = [0.5 * y @ (full @ y) + q @ y + t @ t for y in (exact, z)]
            assert value[1] <= value[0] + 1e-6 * value[0]
    assert len(calls) == 2
    # RsmProblem's exact solves screen on the normal equations from SCREEN_FROM edges on
    rsm.RsmProblem(a, t, edges, kappa=0.1)._solve_exactly(100.0, None)
    assert len(calls) == 3


def test_screened_asm_reaches_the_whole_lps_optimum(midtown_net, root, monkeypatch):
    """On the real June burst: ASM's LP over a few trips, the others' signs guessed, needs more
    than one round, each from the previous one's basis, and reaches the whole LP's objective;
    out of rounds, or when HiGHS fails on a round, the whole LP is solved."""
    from sumo_scaling.calibration import solvers
    from sumo_scaling.calibration.methods import used_columns

    a, t, edges = _june_burst_busiest_period(midtown_net, root)
    used, m = used_columns(a, edges.free_time_s)
    lo, hi = np.ones(len(used)), edges.upper[used]

    def value(x):
        assert np.all(x >= lo) and np.all(x <= hi)
        return float(np.abs(m @ x - t).sum())

    best = value(solvers._absolute_by_dual_lp(m, t, lo, hi))
    monkeypatch.setattr(solvers, "ABS_SCREEN_ROWS_PER_EDGE", 0.1)
    rounds, whole = [], []
    real_round, real_whole = solvers.ScreenedDualLp.solve, solvers._absolute_by_dual_lp

    def counted_round(self):
        rounds.append((len(self.rows), len(self.cols)))
        return real_round(self)

    monkeypatch.setattr(solvers.ScreenedDualLp, "solve", counted_round)
    monkeypatch.setattr(
        solvers, "_absolute_by_dual_lp", lambda *args: whole.append(1) or real_whole(*args)
    )
    screened = solvers._absolute_by_screening(m, t, lo, hi)
    assert screened is not None and len(rounds) >= 2
    assert all(np.greater_equal(later, earlier).all() for earlier, later in zip(rounds, rounds[1:]))
    assert rounds[-1][0] < len(t), "trips were left out of the LP"
    assert value(screened) <= best * (1 + 1e-9)
    monkeypatch.setattr(solvers, "ABS_SCREEN_ROUNDS", 1)
    assert solvers._absolute_by_screening(m, t, lo, hi) is None
    monkeypatch.setattr(solvers, "ABS_SCREEN_FROM", 0)
    monkeypatch.setattr(solvers, "HIGHS_IPM_ABOVE", 0)
    monkeypatch.setattr(solvers, "DUAL_LP_ABOVE", 0.0)
    rounds.clear()
    assert value(solvers.solve_absolute(m, t, lo, hi, "highs")) <= best * (1 + 1e-9)
    assert len(rounds) == 1 and len(whole) == 1  # the screening's one round, then the whole LP

    def fails(self):
        rounds.append(1)
        raise solvers.FitError("HiGHS failed")

    monkeypatch.setattr(solvers, "ABS_SCREEN_ROUNDS", 8)
    monkeypatch.setattr(solvers.ScreenedDualLp, "solve", fails)
    rounds.clear()
    whole.clear()
    assert value(solvers.solve_absolute(m, t, lo, hi, "highs")) <= best * (1 + 1e-9)
    assert len(rounds) == 1 and len(whole) == 1  # a failed round leaves the whole LP to solve


def _june_burst_busiest_period(midtown_net, root):
    """The real June burst's busiest period on midtown: routes and durations averaged by
    origin-destination pair, and the network's edge terms."""
    net = load_network(midtown_net)
    trips = root / "scenarios" / "data" / "yellow_tripdata_2016-06-09_2105.csv"
    cal = calibrate(net, trips, CalibrationConfig(methods=("mfm",), folds=0, jobs=1))
    periods = cal.trips.period.to_numpy()
    rows = periods == np.bincount(periods).argmax()
    key = cal.trips.origin_edge.to_numpy()[rows] + "|" + cal.trips.destination_edge[rows]
    a, t = average_by_key(cal.route_matrix[rows], cal.trips.duration_s.to_numpy()[rows], key)
    return a, t, EdgeTerms.of(net, 1.609, 1000.0)


@pytest.mark.parametrize("factored", [False, True])
def test_first_order_path_reaches_the_exact_objective(midtown_net, root, monkeypatch, factored):
    """On the real June burst: RSM's certified first-order solves (those of dense periods), and
    λ = 0 at the inner fits' tolerance, reach the exact solver's objective within their gap
    (1e-6 relative for RSM's fits), with products through m or through its factors (those of
    large matrices); without a certificate, the exact solver's optimum is used."""
    from sumo_scaling.calibration import route_factors, solvers
    from sumo_scaling.calibration.rsm import RsmProblem
    from sumo_scaling.calibration.rsm_choice import INNER_TOL

    def objective(problem: RsmProblem, strength: float, x: np.ndarray) -> float:
        return _rsm_objective(problem.m, problem.t, problem._prior_terms(strength)[0], x)

    monkeypatch.setattr(solvers, "NORMAL_EQUATIONS_ABOVE", 0.0)  # the path of dense periods
    monkeypatch.setattr(solvers, "FIRST_ORDER_FROM", 0)
    factorings = []
    if factored:
        monkeypatch.setattr(route_factors, "FACTOR_MIN_NNZ", 0)
        monkeypatch.setattr(route_factors, "MAX_FACTORED_SHARE", 1.0)
        real_factor = route_factors.factor_routes
        monkeypatch.setattr(
            route_factors,
            "factor_routes",
            lambda m: factorings.append(f := real_factor(m)) or f,
        )
    calls = []
    real = solvers.first_order_box_lsq
    monkeypatch.setattr(
        "sumo_scaling.calibration.rsm.first_order_box_lsq",
        lambda *a, **k: calls.append(z := real(*a, **k)) or z,
    )
    a, t, edges = _june_burst_busiest_period(midtown_net, root)
    assert len(t) > 100
    for strength, tol in ((0.0, INNER_TOL), (10.0, None), (100.0, None), (1000.0, None)):
        problem = RsmProblem(a, t, edges, kappa=0.1)
        fast = problem.solve(strength, tol)
        exact = np.clip(problem._solve_exactly(strength, None), problem.lo, problem.hi)
        assert np.all(fast >= problem.lo) and np.all(fast <= problem.hi)
        gap = solvers.FIRST_ORDER_GAP if tol is None else tol
        value = objective(problem, strength, fast)
        assert value <= objective(problem, strength, exact) * (1 + gap)
    assert sum(z is not None for z in calls) >= 3  # most solves certified
    assert bool(factorings) == factored
    # no certificate within the iterations: the exact solver's optimum
    monkeypatch.setattr(solvers, "FIRST_ORDER_ITERATIONS", 1)
    monkeypatch.setattr(solvers, "POLISH_STEPS", 0)
    problem = RsmProblem(a, t, edges, kappa=0.1)
    x = problem.solve(10.0)
    assert calls[-1] is None
    exact = np.clip(problem._solve_exactly(10.0, None), problem.lo, problem.hi)
    np.testing.assert_allclose(objective(problem, 10.0, x), objective(problem, 10.0, exact))


def test_newton_polish_holds_variables_a_rounding_off_their_bounds():
    """Newton steps from near a box least-squares optimum certify it when the variables at
    their upper bound come back a rounding below it (as from L-BFGS-B's scaled variables),
    rather than stepping them out of the box."""
    from scipy.optimize import lsq_linear

    from sumo_scaling.calibration.solvers import BoxLeastSquares

    rng = np.random.default_rng(0)
    n, k = 80, 30
    m = sp.random(n, k, 0.2, "csr", random_state=rng, data_rvs=lambda s: rng.uniform(10, 100, s))
    lo, hi = np.ones(k), np.full(k, 2.0)
    t = m @ rng.uniform(1.0, 2.3, k) + rng.normal(0.0, 5.0, n)
    exact = lsq_linear(m.toarray(), t, bounds=(lo, hi), tol=1e-14, method="bvls").x
    problem = BoxLeastSquares(m, t, lo, hi, None, 0)
    pushed_up = (exact >= hi - 1e-9) & (problem.value_grad(exact)[1] < 0)
    start = np.clip(exact * (1 + 1e-4 * rng.standard_normal(k)), lo, hi)
    start[pushed_up] = hi[pushed_up] * (1 - 16 * np.finfo(float).eps)
    assert pushed_up.sum() >= 5
    z = problem.newton_polished(start, 1e-9, steps=10)
    assert z is not None
    np.testing.assert_allclose(z, exact, atol=1e-6)


def test_warm_newton_steps_that_crawl_hand_over_to_lbfgsb():
    """From a start far off a Huber fit's optimum, the warm Newton steps stop at the first step
    that leaves more than the allowed share of the gap, and L-BFGS-B goes on from that step's
    point to Clarabel's optimum."""
    from sumo_scaling.calibration.rsm_huber import HuberQp
    from sumo_scaling.calibration.solvers import (
        WARM_NEWTON_SHRINK,
        BoxLeastSquares,
        first_order_box_lsq,
    )

    rng = np.random.default_rng(1)
    n, k = 400, 60
    m = sp.random(n, k, 0.15, "csr", random_state=rng, data_rvs=lambda s: rng.uniform(10, 100, s))
    lo, hi = np.ones(k), np.full(k, 3.0)
    t = m @ rng.uniform(1.0, 2.5, k) + 30.0 * rng.standard_t(2, n)
    huber_s = np.full(n, 60.0)
    problem = BoxLeastSquares(m, t, lo, hi, None, 0, huber_s)
    start = rng.uniform(1.0, 3.0, k)
    one_step, _ = problem.newton_steps(start, 1e-9, 1)
    stopped, certified = problem.newton_steps(start, 1e-9, 10, WARM_NEWTON_SHRINK)
    assert not certified
    np.testing.assert_array_equal(stopped, one_step)
    assert problem.value_grad(stopped)[0] < problem.value_grad(start)[0]
    assert not np.array_equal(problem.newton_steps(start, 1e-9, 10)[0], one_step)

    x = first_order_box_lsq(m, t, lo, hi, None, 0, 1e-9, start, huber_s, close=True)
    exact = np.clip(HuberQp(m, t, lo, hi, None, 0)._clarabel(60.0, None)[:k], lo, hi)
    assert x is not None and np.all(x >= lo) and np.all(x <= hi)
    found, best = (_rsm_objective(m, t, None, v, 60.0) for v in (x, exact))
    assert found <= best * (1 + 1e-8)


def _rsm_objective(m, t, penalty, x: np.ndarray, huber_s: float = np.inf) -> float:
    """The trips' loss (squares, or Huber's at δ = ``huber_s``) plus ½ zᵀ penalty z with the cell
    paces at their best for factors x (``penalty`` None: no prior)."""
    from scipy.linalg import solve

    from sumo_scaling.calibration.solvers import huber_loss

    value = float(huber_loss(m @ x - t, huber_s).sum())
    if penalty is None:
        return value
    k = len(x)
    z = np.concatenate([x, solve(penalty[k:, k:].toarray(), -(penalty[k:, :k] @ x))])
    return value + 0.5 * float(z @ (penalty @ z))


def test_huber_paths_reach_the_same_objective(midtown_net, root, monkeypatch):
    """On the real June burst: RSM with Huber's loss reaches one objective by the certified
    first-order path and by Clarabel's QP with the Huber pieces as variables, within 1e-6."""
    from sumo_scaling.calibration import rsm_huber
    from sumo_scaling.calibration.rsm import RsmProblem

    calls = []
    real = rsm_huber.first_order_box_lsq
    monkeypatch.setattr(
        rsm_huber, "first_order_box_lsq", lambda *a, **k: calls.append(z := real(*a, **k)) or z
    )
    a, t, edges = _june_burst_busiest_period(midtown_net, root)
    problem = RsmProblem(a, t, edges, kappa=0.1)
    for strength, huber_s in ((10.0, 120.0), (100.0, 240.0)):
        monkeypatch.setattr(rsm_huber, "use_first_order", lambda m, prior: True)
        fast = problem.solve_huber(strength, huber_s)
        monkeypatch.setattr(rsm_huber, "use_first_order", lambda m, prior: False)
        exact = problem.solve_huber(strength, huber_s)
        for x in (fast, exact):
            assert np.all(x >= problem.lo) and np.all(x <= problem.hi)
        pen = problem._prior_terms(strength)[0]
        exact_value = _rsm_objective(problem.m, problem.t, pen, exact, huber_s)
        fast_value = _rsm_objective(problem.m, problem.t, pen, fast, huber_s)
        assert abs(fast_value - exact_value) <= 1e-6 * exact_value
    assert len(calls) == 2 and all(z is not None for z in calls)  # both certified


def test_the_plan_fits_every_period_and_fold_once_per_method():
    from sumo_scaling.calibration.fitting import plan_jobs, rsm_windows
    from sumo_scaling.calibration.problem import FitProblem

    rng = np.random.default_rng(0)
    n, periods, folds = 400, 8, 5
    routes = sp.random(n, 30, density=0.2, format="csr", random_state=0)
    problem = FitProblem(routes, rng.random(n), np.arange(n), None)
    period = rng.integers(0, periods, n)
    fold = rng.integers(0, folds, n)
    rows_of = [np.flatnonzero(period == p) for p in range(periods)]
    windows = rsm_windows(np.arange(periods) * 1800.0, 1800.0, 3)
    methods = ("mfm", "ssm", "asm", "rsm")
    solvers = {"mfm": "closed-form", "ssm": "clarabel", "asm": "highs", "rsm": "clarabel"}
    jobs = plan_jobs(problem, rows_of, fold, folds, methods, solvers, windows)
    for method in methods:
        mine = [job for job in jobs if method in job.methods]
        fitted = [(p, f, tuple(r)) for job in mine for p, f, r in job.fits()]
        expected = [
            (p, f, tuple(rows_of[p][fold[rows_of[p]] != f]))
            for p in range(periods)
            for f in range(-1, folds)
        ]
        assert sorted(fitted) == sorted(expected), method


def test_holding_out_days_scores_each_day_on_a_fit_of_the_others(grid_net, tmp_path):
    """Four days pooled, the third twice as slow: with whole days held out its trips are
    predicted by a fit of the other days alone (their factor, 1.5); with folds of each period's
    trips, by a fit that saw most of that day's trips too."""
    import pandas as pd

    net = load_network(grid_net)
    parts = []
    for day in range(4):
        factor = np.full(net.n_edges, 3.0 if day == 2 else 1.5)
        trips, _ = make_trips(grid_net, factor, 60, seed=day, start=f"2016-06-0{6 + day} 08:00:00")
        parts.append(trips)
    path = tmp_path / "days.csv"
    pd.concat(parts, ignore_index=True).to_csv(path, index=False)
    factor_of_slow_day = {}
    for holdout in ("folds", "days"):
        cfg = CalibrationConfig(
            methods=("mfm",), folds=4, jobs=1, pool="all", holdout=holdout,
            baselines=holdout == "days",
        )  # fmt: skip
        cal = calibrate(net, path, cfg)
        assert ("baselines" in cal.summary) == cfg.baselines  # --no-baselines leaves them out
        day = pd.to_datetime(cal.trips.pickup_time).dt.day.to_numpy()
        ratio = (cal.trips.mfm_held_out_s / cal.trips.free_flow_s).to_numpy()
        factor_of_slow_day[holdout] = np.median(ratio[day == 8])
        if holdout == "days":  # every day is one fold
            assert (cal.trips.groupby(day).fold.nunique() == 1).all()
            assert cal.trips.fold.nunique() == 4
    assert abs(factor_of_slow_day["days"] - 1.5) < 0.03
    assert factor_of_slow_day["folds"] > 1.7
    with pytest.raises(InputError, match="holdout days needs a pooled file"):
        CalibrationConfig(holdout="days").validated()
    with pytest.raises(InputError, match="the trips span 4 day"):
        calibrate(
            net, path, CalibrationConfig(methods=("mfm",), folds=5, pool="all", holdout="days")
        )
