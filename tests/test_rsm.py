"""The regularised scaling method (RSM): generalises where SSM and ASM overfit."""

import json

import numpy as np
import pytest
from synthetic import geo_grid, make_trips

from sumo_scaling.calibration.config import CalibrationConfig
from sumo_scaling.calibration.methods import fill, fit_edges
from sumo_scaling.calibration.pipeline import calibrate
from sumo_scaling.calibration.problem import EdgeTerms, FitProblem
from sumo_scaling.calibration.rsm import RsmOptions, fit_rsm
from sumo_scaling.calibration.rsm_choice import choose_rsm, choose_strength, inner_scores
from sumo_scaling.core.network import load_network


@pytest.fixture(scope="module")
def big_grid(tmp_path_factory):
    """8 x 8 jittered grid (224 edges)."""
    return geo_grid(tmp_path_factory.mktemp("big_grid") / "grid8.net.xml", number=8, seed=3)


def _smooth_factors(net):
    x, y = net.centroid_xy.T
    return 1.3 + 1.5 * x / x.max() + 0.8 * (y > y.mean())


def test_rsm_beats_all_held_out_and_recovers_edges_better(big_grid, tmp_path):
    net = load_network(big_grid)
    true = _smooth_factors(net)
    trips, _ = make_trips(big_grid, true, 120, seed=21, noise_sd=0.12)
    path = tmp_path / "trips.csv"
    trips.to_csv(path, index=False)
    cfg = CalibrationConfig(methods=("mfm", "ssm", "asm", "rsm"), folds=5, jobs=1, cell_m=400.0)
    cal = calibrate(net, path, cfg)
    obs = cal.observed[0]
    assert len(cal.trips) < obs.sum(), "the case of interest: fewer trips than observed edges"
    held = {m: cal.summary["methods"][m]["held_out"] for m in cfg.methods}
    for other in ("mfm", "ssm", "asm"):
        assert held["rsm"]["p50_s"] < held[other]["p50_s"], (other, held)
    free = net.free_flow_time_s
    err = {
        m: np.median(np.abs(cal.factors[m][0][obs] - true[obs]) * free[obs]) for m in ("ssm", "rsm")
    }
    assert err["rsm"] < err["ssm"], err
    assert cal.summary["methods"]["rsm"]["strength"]["in_sample_per_period"][0] > 0


def _period(grid_file, n, noise, seed, factor=None):
    net = load_network(grid_file)
    true = _smooth_factors(net) if factor is None else factor
    trips, _ = make_trips(grid_file, true, n, seed=seed, noise_sd=noise)
    from sumo_scaling.core.matching import EdgeMatcher
    from sumo_scaling.core.routing import Router

    m = EdgeMatcher(net)
    px, py = net.lonlat_to_xy(trips.pickup_longitude, trips.pickup_latitude)
    dx, dy = net.lonlat_to_xy(trips.dropoff_longitude, trips.dropoff_latitude)
    routes = Router(net).route(
        m.candidates(px, py), m.candidates(dx, dy), trips.trip_distance.to_numpy() * 1609.344
    )
    assert routes.ok.all()
    a = routes.matrix(net.n_edges)
    t = trips.true_duration_s.to_numpy()
    key = routes.origin * net.n_edges + routes.destination
    return net, FitProblem(a, t, key, EdgeTerms.of(net, 1.609, 400.0))


def test_strength_vanishes_with_plentiful_exact_trips(grid_net):
    net = load_network(grid_net)
    true = np.random.default_rng(7).uniform(1.0, 3.0, net.n_edges)
    net, problem = _period(grid_net, 900, 0.0, 1, factor=true)
    strength = choose_strength(problem)
    assert strength == 0.0
    a_avg, t_avg = problem.averaged()
    rsm = fit_rsm(a_avg, t_avg, problem.edges, strength)
    ssm = fit_edges("ssm", a_avg, t_avg, problem.edges)
    np.testing.assert_allclose(rsm.factor[rsm.observed], ssm.factor[ssm.observed], rtol=1e-4)


def test_strength_walk_stops_only_where_no_stronger_strength_can_win(grid_net, big_grid):
    # plentiful exact trips, fewer noisy ones, scarce noisy ones
    exact = np.random.default_rng(7).uniform(1.0, 3.0, load_network(grid_net).n_edges)
    cases = (
        (grid_net, 900, 0.0, exact, [0.0, 10.0]),
        (big_grid, 300, 0.05, None, [0.0, 10.0, 100.0]),
        (big_grid, 15, 0.3, None, [0.0, 10.0, 100.0, 1000.0]),
    )
    for grid_file, n, noise, factor, walked in cases:
        _, problem = _period(grid_file, n, noise, 5, factor)
        whole = RsmOptions(stop_errors=np.inf)
        scores, _ = inner_scores(problem, RsmOptions())
        all_scores, _ = inner_scores(problem, whole)
        assert list(scores) == walked, (n, scores)
        assert all(scores[s] == all_scores[s] for s in scores)
        # the strengths skipped score clearly worse than the best, and the choice is the same
        skipped = [all_scores[s] for s in all_scores if s not in scores]
        assert all(v > 1.3 * min(scores.values()) for v in skipped), (scores, all_scores)
        assert choose_strength(problem, RsmOptions()) == choose_strength(problem, whole)


def test_strength_grows_and_speeds_approach_cell_means_when_data_are_scarce(big_grid):
    chosen = {}
    for n, noise in ((15, 0.3), (300, 0.05)):
        chosen[n] = []
        for seed in (5, 6, 7, 8):
            _, problem = _period(big_grid, n, noise, seed)
            chosen[n].append(choose_strength(problem, RsmOptions()))
    # scarce, noisy periods get (on average) a much stronger pull toward the cells
    assert np.median(chosen[15]) >= 30.0
    assert np.median(chosen[15]) > 3 * np.median(chosen[300])

    net, problem = _period(big_grid, 15, 0.3, 5)
    a_avg, t_avg = problem.averaged()
    edges, cells, free = problem.edges, problem.edges.cells, problem.edges.free_time_s

    def spread_within_cells(strength):
        """Mean deviation of the observed edges' paces (s/m) from their cell's mean pace."""
        fit = fill(fit_rsm(a_avg, t_avg, edges, strength), edges)
        single = np.asarray(cells.sum(axis=1)).ravel() == 1
        cell_of = cells.indices[cells.indptr[:-1]]
        ok = fit.observed & single
        pace = fit.factor * free / net.length_m
        means = np.bincount(cell_of[ok], pace[ok]) / np.maximum(np.bincount(cell_of[ok]), 1)
        return np.mean(np.abs(pace[ok] - means[cell_of[ok]]))

    assert spread_within_cells(max(chosen[15])) < 0.2 * spread_within_cells(0.0)


def test_rsm_beside_ssm_equals_rsm_alone(grid_net, tmp_path):
    # beside SSM, RSM takes SSM's fit when it chooses λ = 0: that must change nothing
    net = load_network(grid_net)
    true = np.random.default_rng(7).uniform(1.0, 3.0, net.n_edges)
    trips, _ = make_trips(grid_net, true, 900, seed=1, noise_sd=0.0)
    path = tmp_path / "trips.csv"
    trips.to_csv(path, index=False)
    both = calibrate(net, path, CalibrationConfig(methods=("ssm", "rsm"), folds=2, jobs=2))
    alone = calibrate(net, path, CalibrationConfig(methods=("rsm",), folds=2, jobs=1))
    assert both.summary["methods"]["rsm"]["strength"]["in_sample_per_period"] == [0.0]
    np.testing.assert_array_equal(both.factors["rsm"], alone.factors["rsm"])
    np.testing.assert_array_equal(both.factors["rsm"], both.factors["ssm"])
    for key in ("in_sample", "held_out"):
        assert both.summary["methods"]["rsm"][key] == alone.summary["methods"]["rsm"][key]


def _with_meter_running(problem: FitProblem, share: float, extra_s: float, seed: int):
    """The trips with ``extra_s`` seconds added to a random ``share`` of them."""
    hit = np.random.default_rng(seed).random(len(problem)) < share
    t = problem.duration_s + extra_s * hit
    return FitProblem(problem.routes, t, problem.od_key, problem.edges)


def test_huber_loss_resists_trips_with_the_meter_left_running(big_grid):
    net, clean = _period(big_grid, 300, 0.05, 5)
    noisy = _with_meter_running(clean, 0.1, 900.0, 1)  # a tenth of the trips 15 min long
    edges, true, free = noisy.edges, _smooth_factors(net), noisy.edges.free_time_s
    a, t = noisy.averaged()

    def edge_time_error(fit):
        obs = fit.observed
        return np.median(np.abs(fit.factor[obs] - true[obs]) * free[obs])

    squares = fill(fit_rsm(a, t, edges, 10.0), edges)
    huber = fill(fit_rsm(a, t, edges, 10.0, huber_s=60.0), edges)
    assert huber.huber_s == 60.0 and np.all(huber.factor >= 1.0)
    assert edge_time_error(huber) < 0.5 * edge_time_error(squares)
    # a δ far above every residual is squares
    wide = fill(fit_rsm(a, t, edges, 10.0, huber_s=1e7), edges)
    np.testing.assert_allclose(wide.factor, squares.factor, rtol=1e-4)
    # the inner validation leaves squares for the trips with outliers
    assert np.isfinite(choose_rsm([noisy])[1])


def test_huber_choice_is_fixed_by_the_options(big_grid):
    _, problem = _period(big_grid, 300, 0.05, 5)
    fixed = RsmOptions(strength=10.0, huber_s=120.0, smoothing=10.0)
    assert choose_rsm([problem], fixed) == (10.0, 120.0, 10.0)
    strength, huber_s, _ = choose_rsm([problem], RsmOptions(huber_grid_s=(np.inf,)))
    assert huber_s == np.inf and strength == choose_strength(problem)


def test_windows_are_runs_of_consecutive_periods():
    from sumo_scaling.calibration.fitting import rsm_windows

    def periods(windows):
        return [list(window.periods) for window in windows]

    begin_s = np.array([0.0, 1800.0, 3600.0, 9000.0, 10800.0, 12600.0])
    assert periods(rsm_windows(begin_s, 1800.0, 2)) == [[0, 1], [2], [3, 4], [5]]
    assert periods(rsm_windows(begin_s, 1800.0, 6)) == [[0, 1, 2], [3, 4, 5]]
    assert periods(rsm_windows(begin_s, 1800.0, 1)) == [[p] for p in range(6)]
    # a pooled day: the last period precedes the first
    day = np.arange(8) * 10800.0
    assert periods(rsm_windows(day, 10800.0, 4, 86400.0)) == [[6, 7, 0, 1], [2, 3, 4, 5]]
    whole = rsm_windows(day, 10800.0, 8, 86400.0)
    assert whole[0].cyclic and whole[0].pairs([True] * 8)[-1] == (7, 0)
    assert not rsm_windows(day, 10800.0, 8)[0].cyclic  # calendar days do not wrap
    evening_and_morning = day[[0, 1, 5, 6, 7]]
    assert periods(rsm_windows(evening_and_morning, 10800.0, 6, 86400.0)) == [[2, 3, 4, 0, 1]]
    # a period missing from a fold breaks its pairs
    assert whole[0].pairs([True, False] + [True] * 6) == [
        (1, 2),
        (2, 3),
        (3, 4),
        (4, 5),
        (5, 6),
        (6, 0),
    ]


def test_a_window_shares_its_choice_and_records_it(big_grid, tmp_path):
    # four 10-minute periods of one smooth city: one window chooses λ and δ for all of them
    net = load_network(big_grid)
    trips, _ = make_trips(big_grid, _smooth_factors(net), 200, seed=4, noise_sd=0.1, spread_s=2400)
    path = tmp_path / "trips.csv"
    trips.to_csv(path, index=False)
    cfg = CalibrationConfig(methods=("mfm", "rsm"), folds=2, jobs=1, cell_m=400.0, period_min=10)
    summary = calibrate(net, path, cfg).summary
    rsm = summary["methods"]["rsm"]
    assert summary["n_periods"] == 4
    for name in ("strength", "huber_s", "smoothing"):
        assert len(set(map(str, rsm[name]["in_sample_per_period"]))) == 1, rsm
        assert rsm[name]["held_out_folds_median"] is not None
    json.dumps(summary, allow_nan=False)  # δ = ∞ is written as "inf"


def _window(grid_file, n, seeds, noise=0.12):
    """Periods of ``n`` trips each (one per seed) of one smooth city, as one window."""
    from sumo_scaling.calibration.rsm import RsmProblem
    from sumo_scaling.calibration.rsm_window import WindowRsm

    periods = [_period(grid_file, n, noise, seed)[1] for seed in seeds]
    parts = [RsmProblem(*p.averaged(), p.edges, 0.1) for p in periods]
    return WindowRsm(parts, [(i, i + 1) for i in range(len(seeds) - 1)])


def test_smoothing_shares_edge_times_between_neighbouring_periods(big_grid):
    net = load_network(big_grid)
    window = _window(big_grid, 60, (31, 32, 33))
    true, free = _smooth_factors(net), window.parts[0].edges.free_time_s

    def edge_time_error(fits):
        return np.median(
            np.concatenate([np.abs(f.factor - true)[f.observed] * free[f.observed] for f in fits])
        )

    alone, smoothed = window.fits(10.0), window.fits(10.0, smoothing=100.0)
    assert [f.smoothing for f in alone + smoothed] == [0.0] * 3 + [100.0] * 3
    assert edge_time_error(smoothed) < 0.9 * edge_time_error(alone)
    # a strong μ gives the edges both neighbours observe one time
    tied = window.fits(10.0, smoothing=1e6)
    both = tied[0].observed & tied[1].observed
    assert both.sum() > 20
    np.testing.assert_allclose(tied[0].factor[both], tied[1].factor[both], rtol=1e-3)
    # no smoothing without a prior, or without neighbours
    assert [f.smoothing for f in window.fits(0.0, smoothing=100.0)] == [0.0] * 3


def test_joint_fit_reaches_the_exact_objective(big_grid, monkeypatch):
    """The window's joint fit by the certified first-order path and by Clarabel reach one
    objective within 1e-6, with squares and with Huber's loss."""
    from sumo_scaling.calibration import rsm_huber

    window = _window(big_grid, 300, (41, 42, 43))
    m, t, lo, hi, prior, coupling, n_free = window._stack()
    assert m.shape[0] > 0.5 * m.shape[1]  # the first-order path's case
    calls = []
    real = rsm_huber.first_order_box_lsq
    monkeypatch.setattr(
        rsm_huber, "first_order_box_lsq", lambda *a, **k: calls.append(z := real(*a, **k)) or z
    )

    def objective(x, strength, huber_s, smoothing):
        return _objective(m, t, 2.0 * strength * prior + smoothing * coupling, x, huber_s)

    for huber_s in (np.inf, 120.0):
        monkeypatch.setattr(rsm_huber, "use_first_order", lambda m, prior: True)
        fast = np.concatenate(window.solve(100.0, huber_s, 10.0))
        monkeypatch.setattr(rsm_huber, "use_first_order", lambda m, prior: False)
        exact = np.concatenate(window.solve(100.0, huber_s, 10.0))
        assert np.all(fast >= lo) and np.all(fast <= hi)
        value, best = objective(fast, 100.0, huber_s, 10.0), objective(exact, 100.0, huber_s, 10.0)
        assert abs(value - best) <= 1e-6 * best, (huber_s, value, best)
    assert sum(z is not None for z in calls) >= 1  # certified


def test_huber_fits_from_the_squares_fit_reach_the_exact_objective(big_grid):
    """A sparse period fitted alone with Huber's loss after its squares fit (the inner
    validation's δ step) starts from that fit on the first-order path instead of Clarabel, and
    reaches Clarabel's objective."""
    from sumo_scaling.calibration.rsm_huber import HuberQp
    from sumo_scaling.calibration.solvers import use_first_order

    window = _window(big_grid, 60, (51, 52))
    tol, strength, huber_s = 1e-6, 100.0, 60.0
    window.solve(strength, np.inf, 0.0, tol)
    started = window.solve(strength, huber_s, 0.0, tol)
    for part, x in zip(window.parts, started):
        assert not use_first_order(part.m, prior=True)  # a small period: Clarabel's case
        penalty = 2.0 * strength * part.prior()[0]
        qp = HuberQp(part.m, part.t, part.lo, part.hi, penalty, part.prior()[1])
        exact = qp.solve(huber_s, tol, first_order=False)  # Clarabel
        assert not np.allclose(x, exact, atol=1e-12, rtol=0)  # another solver's path
        value, best = (_objective(part.m, part.t, penalty, v, huber_s) for v in (x, exact))
        assert abs(value - best) <= 10 * tol * best, (value, best)


def _objective(m, t, penalty, x, huber_s):
    """RSM's objective at the factors ``x``, the other variables (cell paces, η) at their best:
    Huber's loss (δ = ``huber_s``) of the trips plus ½ zᵀ ``penalty`` z."""
    from scipy.linalg import solve

    from sumo_scaling.calibration.solvers import huber_loss

    penalty, k = penalty.tocsr(), len(x)
    z = np.concatenate([x, solve(penalty[k:, k:].toarray(), -(penalty[k:, :k] @ x))])
    return float(huber_loss(m @ x - t, huber_s).sum()) + 0.5 * float(z @ (penalty @ z))


def test_a_failed_joint_fit_leaves_the_periods_alone(big_grid, monkeypatch):
    from sumo_scaling.calibration import rsm_window
    from sumo_scaling.calibration.solvers import FitError

    window = _window(big_grid, 60, (31, 32, 33))
    alone = window.fits(10.0)

    def fail(*args, **kw):
        raise FitError("Clarabel (rsm): MaxIterations")

    monkeypatch.setattr(rsm_window.HuberQp, "solve", fail)
    fits = window.fits(10.0, smoothing=100.0)
    assert [f.smoothing for f in fits] == [0.0] * 3
    for fit, own in zip(fits, alone):
        np.testing.assert_array_equal(fit.factor, own.factor)


def test_a_failed_window_is_fitted_period_by_period(big_grid, tmp_path, monkeypatch):
    from sumo_scaling.calibration import fitting
    from sumo_scaling.calibration.solvers import FitError

    real = fitting.choose_rsm

    def fail_windows(problems, *args, **kw):
        if len(problems) > 1:
            raise FitError("Clarabel (rsm): NumericalError")
        return real(problems, *args, **kw)

    monkeypatch.setattr(fitting, "choose_rsm", fail_windows)
    net = load_network(big_grid)
    trips, _ = make_trips(big_grid, _smooth_factors(net), 200, seed=4, noise_sd=0.1, spread_s=2400)
    path = tmp_path / "trips.csv"
    trips.to_csv(path, index=False)
    cfg = CalibrationConfig(methods=("mfm", "rsm"), folds=0, jobs=1, cell_m=400.0, period_min=10)
    cal = calibrate(net, path, cfg)
    rsm = cal.summary["methods"]["rsm"]
    assert cal.summary["n_periods"] == 4 and "failed_fits" not in rsm
    assert all(v is not None for v in rsm["strength"]["in_sample_per_period"])
    assert not np.array_equal(cal.factors["rsm"], cal.factors["mfm"])


@pytest.mark.parametrize("folds", [3, 4, 5, 10])
def test_shared_inner_folds_keep_each_held_out_fold_out_of_its_choice(folds):
    from sumo_scaling.calibration.rsm_choice import shared_inner_folds

    groups = shared_inner_folds(folds, RsmOptions())
    assert len(groups) == 2
    served = sorted(f for outer, _ in groups for f in outer)
    assert served == list(range(-1, folds))
    for outer, train in groups:
        for f in outer:
            validation = set(range(folds)) - set(train) - {f}
            assert f not in train and train and validation, (outer, train)
    # other inner splits than the default keep each fold's own split
    alone = shared_inner_folds(5, RsmOptions(inner_folds=3))
    assert alone == [((f,), ()) for f in range(-1, 5)]
    assert shared_inner_folds(2, RsmOptions()) == [((-1,), ()), ((0,), ()), ((1,), ())]


def test_a_shared_validation_scores_each_fold_without_its_trips(big_grid):
    from dataclasses import replace

    from sumo_scaling.calibration.evaluation import assign_folds
    from sumo_scaling.calibration.rsm_choice import SharedValidation

    problems = [_period(big_grid, 150, 0.15, seed)[1] for seed in (41, 42)]
    labels = [assign_folds(np.zeros(len(p), np.int64), 5, i) for i, p in enumerate(problems)]

    def scores(problems):
        inner = SharedValidation(problems, labels, (0, 1), RsmOptions(), [(0, 1)])
        return {f: inner.score(f, 10.0, 120.0, 10.0) for f in (-1, 2, 3, 4)}

    def with_fold_slowed(fold):
        return [
            replace(p, duration_s=np.where(la == fold, 3.0 * p.duration_s, p.duration_s))
            for p, la in zip(problems, labels)
        ]

    base = scores(problems)
    slowed = scores(with_fold_slowed(2))
    assert slowed[2] == base[2]  # fold 2's own choice never sees its trips
    assert all(slowed[f] > 1.1 * base[f] for f in (-1, 3, 4))  # they validate on them
    trained = scores(with_fold_slowed(0))  # the inner fits train on folds 0 and 1
    assert all(trained[f] != base[f] for f in (-1, 2, 3, 4))
