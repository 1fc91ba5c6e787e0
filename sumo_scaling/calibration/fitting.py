"""The fits of a calibration: one per method, period and fold, run as independent jobs in this
process or in worker processes."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np
import scipy.sparse as sp

from ..core.executor import Executor
from ..core.progress import progress_bar
from .methods import Fit, fill, fit_edges
from .problem import EdgeTerms, FitProblem
from .registry import REGISTRY
from .route_factors import factor_once
from .rsm import RsmOptions, RsmProblem
from .rsm_choice import choose_rsm, choose_shared, shared_inner_folds
from .rsm_window import WindowRsm, among
from .solvers import FitError

#: What a solver's failure on a period raises.
FAILURES = (FitError, ValueError, ArithmeticError)


def fit_period(
    method: str,
    problem: FitProblem,
    solver: str | None = None,
    rsm: RsmOptions = RsmOptions(),
    seed: int = 1,
    ssm: Fit | None = None,
) -> Fit:
    """Fit one period from its trips: average by origin-destination, fit ``method``, fill.

    ``seed``: RSM's inner folds; ``ssm``: SSM's fit of the same trips with Clarabel, which is
    RSM's when RSM chooses λ = 0 with squares.
    """
    if not REGISTRY[method].windowed:
        a_avg, t_avg = problem.averaged()
        return fill(fit_edges(method, a_avg, t_avg, problem.edges, solver), problem.edges)
    return fit_rsm_window([problem], rsm, seed, [ssm])[0]


def fit_rsm_window(
    problems: Sequence[FitProblem],
    rsm: RsmOptions = RsmOptions(),
    seed: int = 1,
    ssm: Sequence[Fit | None] | None = None,
    pairs: Sequence[tuple[int, int]] = (),
) -> list[Fit]:
    """RSM of a window of periods with neighbours ``pairs`` (positions in ``problems``): λ, δ
    and μ chosen on all of their trips (:func:`~.rsm_choice.choose_rsm`), then
    :func:`rsm_window_fits`."""
    return rsm_window_fits(problems, choose_rsm(problems, rsm, seed, pairs), rsm.kappa, ssm, pairs)


def rsm_window_fits(
    problems: Sequence[FitProblem],
    choice: tuple[float, float, float],
    kappa: float = RsmOptions.kappa,
    ssm: Sequence[Fit | None] | None = None,
    pairs: Sequence[tuple[int, int]] = (),
) -> list[Fit]:
    """RSM of a window of periods at ``choice`` (λ, δ, μ), fitted jointly
    (:class:`~.rsm_window.WindowRsm`; alone at μ = 0); ``ssm``: each period's SSM fit by
    Clarabel, RSM's own at λ = 0 with squares, or None."""
    strength, huber_s, smoothing = choice
    if strength <= 0 and np.isinf(huber_s) and ssm and all(fit is not None for fit in ssm):
        return [Fit(fit.factor, fit.observed, 0.0, np.inf, 0.0) for fit in ssm]
    parts = [RsmProblem(*problem.averaged(), problem.edges, kappa) for problem in problems]
    return WindowRsm(parts, pairs).fits(strength, huber_s, smoothing)


@dataclass(frozen=True)
class FitJob:
    """Fits of ``methods`` on each of ``periods`` in each of ``folds`` (fold -1: all of a
    period's trips; fold f: those of the other folds): several periods for RSM's window, one for
    the others. ``rows``: each period's trips, ``labels``: their folds; ``nnz``: the nonzeros of
    the routes fitted, for the cost; ``pairs``: neighbouring periods, by position; ``inner``:
    the folds RSM's shared inner validation trains on (:func:`~.rsm_choice.shared_inner_folds`;
    empty: each fold's own inner split)."""

    periods: tuple[int, ...]
    folds: tuple[int, ...]
    methods: tuple[str, ...]
    solvers: tuple[str, ...]
    rows: tuple[np.ndarray, ...]
    labels: tuple[np.ndarray, ...]
    nnz: int
    pairs: tuple[tuple[int, int], ...] = ()
    inner: tuple[int, ...] = ()

    def cost(self) -> float:
        return self.nnz * sum(REGISTRY[m].cost for m in self.methods)

    def training(self, fold: int) -> list[np.ndarray | None]:
        """Each period's trips to fit in ``fold``, as positions among its rows; None where it
        has none or, in a fold, no trip to predict."""
        out: list[np.ndarray | None] = []
        for labels in self.labels:
            train = labels != fold
            out.append(np.flatnonzero(train) if _fits_in(train, fold) else None)
        return out

    def fits(self) -> Iterator[tuple[int, int, np.ndarray]]:
        """(period, fold, rows fitted) of each of the job's fits of one method."""
        for fold in self.folds:
            for period, rows, train in zip(self.periods, self.rows, self.training(fold)):
                if train is not None:
                    yield period, fold, rows[train]


def _fits_in(train: np.ndarray, fold: int) -> bool:
    """A period is fitted in ``fold`` with trips to fit (``train``) and, in a fold, to predict."""
    return bool(train.any()) and (fold < 0 or not bool(train.all()))


@dataclass(frozen=True)
class FitTask:
    """A job with its periods' trips, ``routes``, ``duration_s`` and ``od_key`` each: what
    goes to a worker (the network's edge terms travel apart, once per worker)."""

    job: FitJob
    parts: tuple[tuple[sp.csr_matrix, np.ndarray, np.ndarray], ...]

    @classmethod
    def of(cls, job: FitJob, trips: FitProblem) -> FitTask:
        subs = [trips.subset(rows) for rows in job.rows]
        return cls(job, tuple((sub.routes, sub.duration_s, sub.od_key) for sub in subs))

    def problems(self, edges: EdgeTerms) -> list[FitProblem]:
        return [FitProblem(routes, t, key, edges) for routes, t, key in self.parts]


@dataclass(frozen=True)
class FitResult:
    """One fit of a job's period, or the solver's message where it failed."""

    method: str
    period: int
    fold: int
    fit: Fit | None
    error: str = ""


@dataclass(frozen=True)
class FitRunner:
    """Runs jobs with the calibration's RSM options (``seed``: RSM's inner folds)."""

    rsm: RsmOptions = RsmOptions()
    seed: int = 1

    def run(self, task: FitTask, edges: EdgeTerms) -> list[FitResult]:
        """The job's fits, method by method, fold by fold and period by period; RSM reuses
        SSM's fits when it chooses λ = 0 with squares.

        BLAS runs on one thread: jobs run in parallel, and L-BFGS-B's many small BLAS calls
        are several times slower when their threads contend for the cores (benchmark).
        """
        from threadpoolctl import threadpool_limits

        with threadpool_limits(1, user_api="blas"):
            return self._run(task.job, task.problems(edges))

    def _run(self, job: FitJob, problems: list[FitProblem]) -> list[FitResult]:
        if "rsm" in job.methods:  # RSM's many fits of each period repay factoring its routes
            for problem in problems:
                factor_once(problem.routes)
        out: list[FitResult] = []
        work = _JobTrips(job, problems, {fold: job.training(fold) for fold in job.folds}, {})
        for method, solver in zip(job.methods, job.solvers):
            if method == "rsm":
                out += self._rsm(work, list(range(len(problems))))
                continue
            for fold, train in work.trainings.items():
                for i, rows in enumerate(train):
                    if rows is None:
                        continue
                    try:
                        fit = fit_period(method, problems[i].subset(rows), solver)
                    except FAILURES as exc:
                        out.append(FitResult(method, job.periods[i], fold, None, f"{exc}"))
                        continue
                    if method == "ssm":
                        work.ssm[(i, fold)] = fit
                    out.append(FitResult(method, job.periods[i], fold, fit))
        return out

    def _rsm(self, work: _JobTrips, at: list[int]) -> list[FitResult]:
        """RSM of the job's periods at positions ``at`` as one window; where it fails, each of
        them as a window of its own, so that only the periods that fail alone fall back."""
        try:
            return self._rsm_window(work, at)
        except FAILURES as exc:
            if len(at) > 1:
                return [r for i in at for r in self._rsm(work, [i])]
            return [
                FitResult("rsm", work.job.periods[at[0]], fold, None, f"{exc}")
                for fold, train in work.trainings.items()
                if train[at[0]] is not None
            ]

    def _rsm_window(self, work: _JobTrips, at: list[int]) -> list[FitResult]:
        """RSM's choices for each of the job's folds (shared, or per fold), then its fits."""
        job, problems = work.job, work.problems
        pairs = list(job.pairs) if len(at) == len(problems) else []
        choices = {}
        if job.inner:
            subs, labels = [problems[i] for i in at], [job.labels[i] for i in at]
            choices = choose_shared(subs, labels, job.inner, job.folds, self.rsm, pairs)
        out = []
        for fold, train in work.trainings.items():
            fitted = [i for i in at if train[i] is not None]
            if not fitted:
                continue
            fold_problems = [problems[i].subset(train[i]) for i in fitted]
            fold_pairs = among(pairs, [train[i] is not None for i in at])
            choice = choices.get(fold)
            if choice is None:
                choice = choose_rsm(fold_problems, self.rsm, self.seed, fold_pairs)
            ssm_fits = [work.ssm.get((i, fold)) for i in fitted]
            fits = rsm_window_fits(fold_problems, choice, self.rsm.kappa, ssm_fits, fold_pairs)
            out += [FitResult("rsm", job.periods[i], fold, fit) for i, fit in zip(fitted, fits)]
        return out


@dataclass(frozen=True)
class _JobTrips:
    """A job at work: its periods' trips, each fold's training trips (see
    :meth:`FitJob.training`) and the SSM fits made so far, by (position, fold)."""

    job: FitJob
    problems: list[FitProblem]
    trainings: dict[int, list[np.ndarray | None]]
    ssm: dict[tuple[int, int], Fit]


@dataclass(frozen=True)
class Window:
    """Consecutive periods fitted together by RSM, in time order; ``cyclic``: the last
    neighbours the first (a whole pooled day)."""

    periods: tuple[int, ...]
    cyclic: bool = False

    def pairs(self, present: Sequence[bool]) -> list[tuple[int, int]]:
        """Neighbouring positions among the ``present`` ones, numbered among those alone."""
        n = len(self.periods)
        ends = [(i, i + 1) for i in range(n - 1)] + ([(n - 1, 0)] if self.cyclic else [])
        return among(ends, present)


def rsm_windows(
    begin_s: np.ndarray, period_s: float, window_periods: int, day_s: float | None = None
) -> list[Window]:
    """Periods in windows of up to ``window_periods`` consecutive ones (a gap of a period or
    more without trips starts a new window). With ``day_s`` (a pooled day), the day's last
    period precedes its first: a whole day of periods is a cycle, cut so that one window
    spans midnight, and otherwise the evening's run continues into the morning's."""
    runs: list[list[int]] = []
    for p, begin in enumerate(begin_s):
        if runs and begin - begin_s[runs[-1][-1]] <= period_s * (1 + 1e-9):
            runs[-1].append(p)
        else:
            runs.append([p])
    wraps = (
        day_s is not None
        and len(runs)
        and (begin_s[0] + day_s - begin_s[-1] <= period_s * (1 + 1e-9))
    )
    if wraps and len(runs) == 1:
        run, w = runs[0], min(window_periods, len(runs[0]))
        if w == len(run):
            return [Window(tuple(run), cyclic=len(run) > 2)]
        runs = [run[len(run) - w // 2 :] + run[: len(run) - w // 2]]
    elif wraps:
        runs = [runs[-1] + runs[0]] + runs[1:-1]
    return [
        Window(tuple(run[i : i + window_periods]))
        for run in runs
        for i in range(0, len(run), window_periods)
    ]


def plan_jobs(
    problem: FitProblem,
    rows_of_period: Sequence[np.ndarray],
    fold_of_trip: np.ndarray,
    folds: int,
    methods: Sequence[str],
    solvers: dict[str, str],
    windows: Sequence[Window] | None = None,
    rsm: RsmOptions = RsmOptions(),
) -> list[FitJob]:
    """Every (period, fold) job of every method, and RSM's by window and group of folds that
    share an inner validation (:func:`~.rsm_choice.shared_inner_folds`), largest first.

    SSM and RSM of the same trips share a job when SSM uses Clarabel: RSM's fit with λ = 0 is
    then SSM's (the same problem and solver), which dense periods usually choose.
    """
    groups = [(m,) for m in methods]
    if {"ssm", "rsm"} <= set(methods) and solvers["ssm"] == "clarabel":
        groups = [g for g in groups if g[0] not in ("ssm", "rsm")] + [("ssm", "rsm")]
    singles = [Window((p,)) for p in range(len(rows_of_period))]
    each_fold = [((f,), ()) for f in range(-1, folds)]
    row_nnz = np.diff(problem.routes.indptr)
    jobs = []
    for group in groups:
        by_rsm = windows is not None and "rsm" in group
        fold_groups = shared_inner_folds(folds, rsm) if "rsm" in group else each_fold
        for window in windows if by_rsm else singles:
            rows = [rows_of_period[p] for p in window.periods]
            labels = [fold_of_trip[r] for r in rows]
            for fold_set, inner in fold_groups:
                present = [any(_fits_in(la != f, f) for f in fold_set) for la in labels]
                if not any(present):
                    continue
                nnz = sum(
                    int(row_nnz[r[la != f]].sum())
                    for r, la, ok in zip(rows, labels, present)
                    for f in fold_set
                    if ok
                )
                jobs.append(
                    FitJob(
                        tuple(p for p, ok in zip(window.periods, present) if ok),
                        fold_set,
                        group,
                        tuple(solvers[m] for m in group),
                        tuple(r for r, ok in zip(rows, present) if ok),
                        tuple(la for la, ok in zip(labels, present) if ok),
                        nnz,
                        tuple(window.pairs(present)),
                        inner,
                    )
                )
    jobs.sort(key=lambda job: (-job.cost(), job.methods, job.periods, job.folds))
    return jobs


def run_jobs(
    jobs: list[FitJob],
    runner: FitRunner,
    trips: FitProblem,
    executor: Executor = Executor(),
) -> Iterator[FitResult]:
    """Every fit of ``jobs`` on ``trips``, in the order they finish, on ``executor`` (local
    processes: at most one per job). A job's trips are copied out by the process that fits
    them, or just before they are sent to a Dask worker, two jobs per worker (thread) ahead, so
    that memory holds the trips about once."""
    total = sum(_n_fits(job) for job in jobs)
    if not executor.on_cluster:
        executor = executor.local(min(executor.workers, max(1, len(jobs))))
    with progress_bar(executor.progress, "fit", " fits", total) as bar:
        load = partial(FitTask.of, trips=trips)
        done = executor.as_completed(runner.run, jobs, {"edges": trips.edges}, 2, load)
        for i, results in done:
            yield from results
            bar.update(_n_fits(jobs[i]))


def _n_fits(job: FitJob) -> int:
    trained = sum(t is not None for fold in job.folds for t in job.training(fold))
    return len(job.methods) * trained
