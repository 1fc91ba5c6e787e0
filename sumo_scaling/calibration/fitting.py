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
from .rsm import RsmOptions, RsmProblem, choose_strength
from .solvers import FitError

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
    RSM's when RSM chooses λ = 0.
    """
    if method != "rsm":
        a_avg, t_avg = problem.averaged()
        return fill(fit_edges(method, a_avg, t_avg, problem.edges, solver), problem.edges)
    strength = rsm.strength
    if strength is None:
        strength = choose_strength(problem, rsm, seed)
    if strength <= 0 and ssm is not None:
        return Fit(ssm.factor, ssm.observed, 0.0)
    a_avg, t_avg = problem.averaged()
    return RsmProblem(a_avg, t_avg, problem.edges, rsm.kappa).fit(strength)


@dataclass(frozen=True)
class FitJob:
    """Fits of ``methods`` on the trips ``rows`` of one period and fold (fold -1: all of the
    period's trips); ``nnz``: their routes' nonzeros, for the cost."""

    period: int
    fold: int
    methods: tuple[str, ...]
    solvers: tuple[str, ...]
    rows: np.ndarray
    nnz: int

    def cost(self) -> float:
        return self.nnz * sum(_COST[m] for m in self.methods)


@dataclass(frozen=True)
class FitTask:
    """A job with its trips' ``routes``, ``duration_s`` and ``od_key``: what goes to a worker
    (the network's edge terms travel apart, once per worker)."""

    job: FitJob
    routes: sp.csr_matrix
    duration_s: np.ndarray
    od_key: np.ndarray

    @classmethod
    def of(cls, job: FitJob, trips: FitProblem) -> FitTask:
        sub = trips.subset(job.rows)
        return cls(job, sub.routes, sub.duration_s, sub.od_key)

    def problem(self, edges: EdgeTerms) -> FitProblem:
        return FitProblem(self.routes, self.duration_s, self.od_key, edges)


@dataclass(frozen=True)
class FitResult:
    """One fit of a job, or the solver's message where it failed."""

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
        """The job's fits in order; RSM reuses SSM's fit when it chooses λ = 0."""
        job, problem = task.job, task.problem(edges)
        out, ssm = [], None
        for method, solver in zip(job.methods, job.solvers):
            try:
                fit = fit_period(method, problem, solver, self.rsm, self.seed, ssm)
            except (FitError, ValueError, ArithmeticError) as exc:
                out.append(FitResult(method, job.period, job.fold, None, f"{exc}"))
                continue
            if method == "ssm":
                ssm = fit
            out.append(FitResult(method, job.period, job.fold, fit))
        return out


def plan_jobs(
    problem: FitProblem,
    rows_of_period: Sequence[np.ndarray],
    fold_of_trip: np.ndarray,
    folds: int,
    methods: Sequence[str],
    solvers: dict[str, str],
) -> list[FitJob]:
    """Every (period, fold) job of every method, largest first.

    SSM and RSM of the same trips share a job when SSM uses Clarabel: RSM's fit with λ = 0 is
    then SSM's (the same problem and solver), which dense periods usually choose.
    """
    groups = [(m,) for m in methods]
    if {"ssm", "rsm"} <= set(methods) and solvers["ssm"] == "clarabel":
        groups = [g for g in groups if g[0] not in ("ssm", "rsm")] + [("ssm", "rsm")]
    row_nnz = np.diff(problem.routes.indptr)
    jobs = []
    for group in groups:
        for p, rows in enumerate(rows_of_period):
            subsets = [(-1, rows)] + [(f, rows[fold_of_trip[rows] != f]) for f in range(folds)]
            for f, train in subsets:
                if len(train) and (f < 0 or len(train) < len(rows)):
                    solver = tuple(solvers[m] for m in group)
                    nnz = int(row_nnz[train].sum())
                    jobs.append(FitJob(p, f, group, solver, train, nnz))
    jobs.sort(key=lambda job: (-job.cost(), job.methods, job.period, job.fold))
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
    total = sum(len(job.methods) for job in jobs)
    tasks = (FitTask.of(job, trips) for job in jobs)
    with progress_bar(progress, "fit", " fits", total) as bar:
        if client is not None:
            shared = {"edges": trips.edges}
            for i, results in map_tasks(client, runner.run, tasks, shared, window=64):
                yield from results
                bar.update(len(jobs[i].methods))
            return
        n_workers = min(n_workers or os.cpu_count() or 1, max(1, len(jobs)))
        if n_workers <= 1:
            for task in tasks:
                yield from runner.run(task, trips.edges)
                bar.update(len(task.job.methods))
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
                    bar.update(len(job.methods))
                    following = next(tasks, None)
                    if following is not None:
                        pending[pool.submit(run, following)] = following.job
