"""The fits of a calibration: one per method, period and fold, run as independent jobs in this
process or in worker processes."""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..core.cluster import map_tasks
from ..core.progress import progress_bar
from .methods import Fit, fill, fit_edges
from .problem import EdgeTerms, FitProblem
from .rsm import RsmOptions, RsmProblem
from .rsm_choice import choose_rsm
from .rsm_window import WindowRsm
from .solvers import FitError

#: What a solver's failure on a period raises.
FAILURES = (FitError, ValueError, ArithmeticError)
#: Relative cost per method (the fit benchmark), to start the longest jobs first.
_COST = {"mfm": 0.01, "asm": 0.3, "ssm": 1.0, "rsm": 2.5}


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
    if method != "rsm":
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
    and μ chosen on all of their trips (:func:`~.rsm_choice.choose_rsm`), then the periods
    fitted jointly (:class:`~.rsm_window.WindowRsm`; alone at μ = 0); ``ssm``: each period's SSM
    fit by Clarabel, RSM's own at λ = 0 with squares, or None."""
    strength, huber_s, smoothing = choose_rsm(problems, rsm, seed, pairs)
    if strength <= 0 and np.isinf(huber_s) and ssm and all(fit is not None for fit in ssm):
        return [Fit(fit.factor, fit.observed, 0.0, np.inf, 0.0) for fit in ssm]
    parts = [RsmProblem(*problem.averaged(), problem.edges, rsm.kappa) for problem in problems]
    return WindowRsm(parts, pairs).fits(strength, huber_s, smoothing)


@dataclass(frozen=True)
class FitJob:
    """Fits of ``methods`` on the trips ``rows`` of each of ``periods`` in one fold (fold -1: all
    of the periods' trips): several periods for RSM's window, one for the others; ``nnz``: their
    routes' nonzeros, for the cost; ``pairs``: neighbouring periods, by position."""

    periods: tuple[int, ...]
    fold: int
    methods: tuple[str, ...]
    solvers: tuple[str, ...]
    rows: tuple[np.ndarray, ...]
    nnz: int
    pairs: tuple[tuple[int, int], ...] = ()

    def cost(self) -> float:
        return self.nnz * sum(_COST[m] for m in self.methods)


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
        """The job's fits, method by method and period by period; RSM reuses SSM's fits when
        it chooses λ = 0 with squares.

        BLAS runs on one thread: jobs run in parallel, and L-BFGS-B's many small BLAS calls
        are several times slower when their threads contend for the cores (benchmark).
        """
        from threadpoolctl import threadpool_limits

        with threadpool_limits(1, user_api="blas"):
            return self._run(task, edges)

    def _run(self, task: FitTask, edges: EdgeTerms) -> list[FitResult]:
        job, problems = task.job, task.problems(edges)
        out: list[FitResult] = []
        ssm: list[Fit | None] = [None] * len(problems)
        for method, solver in zip(job.methods, job.solvers):
            try:
                if method == "rsm":
                    fits = fit_rsm_window(problems, self.rsm, self.seed, ssm, job.pairs)
                else:
                    fits = [fit_period(method, problem, solver) for problem in problems]
            except FAILURES as exc:
                if method == "rsm" and len(problems) > 1:
                    out += self._rsm_alone(job, problems, ssm)
                else:
                    out += [FitResult(method, p, job.fold, None, f"{exc}") for p in job.periods]
                continue
            if method == "ssm":
                ssm = list(fits)
            out += [FitResult(method, p, job.fold, fit) for p, fit in zip(job.periods, fits)]
        return out

    def _rsm_alone(
        self, job: FitJob, problems: list[FitProblem], ssm: list[Fit | None]
    ) -> list[FitResult]:
        """RSM of each of a failed window's periods as a window of its own, so that only the
        periods that fail alone fall back."""
        out = []
        for p, problem, ssm_fit in zip(job.periods, problems, ssm):
            try:
                fit = fit_rsm_window([problem], self.rsm, self.seed, [ssm_fit])[0]
                out.append(FitResult("rsm", p, job.fold, fit))
            except FAILURES as exc:
                out.append(FitResult("rsm", p, job.fold, None, f"{exc}"))
        return out


@dataclass(frozen=True)
class Window:
    """Consecutive periods fitted together by RSM, in time order; ``cyclic``: the last
    neighbours the first (a whole pooled day)."""

    periods: tuple[int, ...]
    cyclic: bool = False

    def pairs(self, present: Sequence[bool]) -> list[tuple[int, int]]:
        """Neighbouring positions among the ``present`` ones, numbered among those alone."""
        at = np.cumsum(present) - 1
        n = len(self.periods)
        ends = [(i, i + 1) for i in range(n - 1)] + ([(n - 1, 0)] if self.cyclic else [])
        return [(int(at[i]), int(at[j])) for i, j in ends if present[i] and present[j]]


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
) -> list[FitJob]:
    """Every (period, fold) job of every method, and RSM's by (window, fold), largest first.

    SSM and RSM of the same trips share a job when SSM uses Clarabel: RSM's fit with λ = 0 is
    then SSM's (the same problem and solver), which dense periods usually choose.
    """
    groups = [(m,) for m in methods]
    if {"ssm", "rsm"} <= set(methods) and solvers["ssm"] == "clarabel":
        groups = [g for g in groups if g[0] not in ("ssm", "rsm")] + [("ssm", "rsm")]
    singles = [Window((p,)) for p in range(len(rows_of_period))]
    row_nnz = np.diff(problem.routes.indptr)
    jobs = []
    for group in groups:
        for window in windows if windows is not None and "rsm" in group else singles:
            for f in range(-1, folds):
                # the window's periods with trips to fit and, in a fold, trips to predict
                kept = [
                    rows if f < 0 else rows[fold_of_trip[rows] != f]
                    for rows in (rows_of_period[p] for p in window.periods)
                ]
                present = [
                    len(k) > 0 and (f < 0 or len(k) < len(rows_of_period[p]))
                    for p, k in zip(window.periods, kept)
                ]
                if any(present):
                    periods = tuple(p for p, ok in zip(window.periods, present) if ok)
                    train = tuple(k for k, ok in zip(kept, present) if ok)
                    solver = tuple(solvers[m] for m in group)
                    nnz = int(sum(row_nnz[r].sum() for r in train))
                    pairs = tuple(window.pairs(present))
                    jobs.append(FitJob(periods, f, group, solver, train, nnz, pairs))
    jobs.sort(key=lambda job: (-job.cost(), job.methods, job.periods, job.fold))
    return jobs


def run_jobs(
    jobs: list[FitJob],
    runner: FitRunner,
    trips: FitProblem,
    n_workers: int = 0,
    client: Any = None,
    progress: bool = False,
) -> Iterator[FitResult]:
    """Every fit of ``jobs`` on ``trips``, in the order they finish: as tasks of a Dask
    ``client`` if given (:func:`sumo_scaling.core.cluster.connect`), else in ``n_workers`` local
    processes (0: one per core; 1: this process). A job's trips are copied out when it is sent,
    a few jobs ahead of the workers, so that memory holds the trips about once."""
    total = sum(_n_fits(job) for job in jobs)
    tasks = (FitTask.of(job, trips) for job in jobs)
    with progress_bar(progress, "fit", " fits", total) as bar:
        if client is not None:
            shared = {"edges": trips.edges}
            for i, results in map_tasks(client, runner.run, tasks, shared, window=64):
                yield from results
                bar.update(_n_fits(jobs[i]))
            return
        n_workers = min(n_workers or os.cpu_count() or 1, max(1, len(jobs)))
        if n_workers <= 1:
            for task in tasks:
                yield from runner.run(task, trips.edges)
                bar.update(_n_fits(task.job))
            return
        run = partial(runner.run, edges=trips.edges)
        with ProcessPoolExecutor(n_workers, mp_context=mp.get_context("fork")) as pool:
            pending = {}
            for task in itertools.islice(tasks, 2 * n_workers):
                pending[pool.submit(run, task)] = task.job
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    job = pending.pop(future)
                    yield from future.result()
                    bar.update(_n_fits(job))
                    following = next(tasks, None)
                    if following is not None:
                        pending[pool.submit(run, following)] = following.job


def _n_fits(job: FitJob) -> int:
    return len(job.methods) * len(job.periods)
