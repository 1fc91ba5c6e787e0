"""RSM's choices for a window of periods, λ, δ and μ, by inner cross-validation on the training
trips of all of its periods."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from .evaluation import assign_folds
from .problem import FitProblem, average_by_key
from .rsm import RsmOptions, RsmProblem
from .rsm_window import WindowRsm

#: Duality-gap tolerance of the inner fits that only rank λ: the same λ as at 1e-8 on the dense
#: periods of a Manhattan weekday, with about a fifth fewer solver iterations.
INNER_TOL = 1e-4


class InnerValidation:
    """Inner validation splits of the trips of a window's periods (each period's first
    ``inner_rounds`` of ``inner_folds`` folds held out in turn; a window's split fitted as one
    :class:`~.rsm_window.WindowRsm` with the neighbours ``pairs``): the median absolute error
    over the validation trips of all of them, of RSM at any (λ, δ, μ). Periods with fewer than
    ``5 inner_folds`` trips are left out."""

    def __init__(
        self,
        problems: Sequence[FitProblem],
        options: RsmOptions,
        seed: int,
        pairs: Sequence[tuple[int, int]] = (),
    ):
        kept = [i for i, problem in enumerate(problems) if len(problem) >= 5 * options.inner_folds]
        at = {i: j for j, i in enumerate(kept)}
        self.pairs = [(at[p], at[q]) for p, q in pairs if p in at and q in at]
        self.problems = [problems[i] for i in kept]
        rounds = range(max(1, min(options.inner_rounds, options.inner_folds)))
        folds = [
            assign_folds(np.zeros(len(problem), np.int64), options.inner_folds, seed)
            for problem in self.problems
        ]
        self.validated = [fold < len(rounds) for fold in folds]
        self.rounds = []
        for f in rounds:
            parts = []
            for problem, fold in zip(self.problems, folds):
                train = fold != f
                a_avg, t_avg = average_by_key(
                    problem.routes[train], problem.duration_s[train], problem.od_key[train]
                )
                parts.append(RsmProblem(a_avg, t_avg, problem.edges, options.kappa))
            self.rounds.append((WindowRsm(parts, self.pairs), [fold == f for fold in folds]))
        self.n = sum(int(validated.sum()) for validated in self.validated)

    def score(self, strength: float, huber_s: float = np.inf, smoothing: float = 0.0) -> float:
        """Median absolute error of the validation trips at λ = ``strength``, δ = ``huber_s``
        and μ = ``smoothing``."""
        errors = [np.empty(len(problem)) for problem in self.problems]
        for window, tests in self.rounds:
            fits = window.fits(strength, huber_s, smoothing, INNER_TOL)
            for problem, err, test, fit in zip(self.problems, errors, tests, fits):
                a, t_s, free_s = problem.routes, problem.duration_s, problem.edges.free_time_s
                err[test] = np.abs(a[test] @ (fit.factor * free_s) - t_s[test])
        return float(np.median(np.concatenate([e[v] for e, v in zip(errors, self.validated)])))


def inner_scores(
    problem: FitProblem, options: RsmOptions = RsmOptions(), seed: int = 1
) -> tuple[dict[float, float], int]:
    """Median absolute error on the inner validation trips of each λ walked, weak to strong,
    with squares (δ = ∞).

    Returns the scores and the number of validation trips (see :class:`RsmOptions` for the
    walk and its stop).
    """
    inner = InnerValidation([problem], options, seed)
    return _walk(inner.score, options.strengths, options.stop_errors, inner.n), inner.n


def _walk(
    score: Callable[[float], float], values: Sequence[float], stop_errors: float, n: int
) -> dict[float, float]:
    """Scores of ``values`` walked from least to greatest, until one has risen ``stop_errors``
    standard errors (relative ``1/sqrt(n)`` each, n validation trips) above the best."""
    clearly_worse = 1.0 + stop_errors / np.sqrt(n)
    scores: dict[float, float] = {}
    previous = np.inf
    for value in sorted(values):
        current = scores[float(value)] = score(value)
        if current > previous and current > min(scores.values()) * clearly_worse:
            break
        previous = current
    return scores


def choose_strength(
    problem: FitProblem, options: RsmOptions = RsmOptions(), seed: int = 1
) -> float:
    """λ of the grid chosen by inner cross-validation on these trips, with squares
    (:func:`choose_rsm` of this one period with δ = ∞)."""
    return choose_rsm([problem], replace(options, huber_s=np.inf), seed)[0]


def choose_rsm(
    problems: Sequence[FitProblem],
    options: RsmOptions = RsmOptions(),
    seed: int = 1,
    pairs: Sequence[tuple[int, int]] = (),
) -> tuple[float, float, float]:
    """λ, δ and μ of a window of periods (neighbours ``pairs``), chosen by inner
    cross-validation on their trips (each unless fixed in ``options``).

    The score is the median absolute error over the validation trips of all the window's
    periods: pooled, it is steadier than any one period's. λ first: the grid walked from weak to
    strong (:func:`_walk`) with the largest δ (squares unless δ is fixed) and the least μ (0
    unless μ is fixed); then each other δ at the best λ; then μ walked up its grid at the best
    λ and δ. The least score wins; ties go to the stronger λ, δ and μ (λ = 0 stays with squares
    and periods alone, SSM). When no period has enough trips to split, the strongest λ, the
    largest δ and the least μ.
    """
    strengths = options.strengths if options.strength is None else (options.strength,)
    deltas = options.huber_grid_s if options.huber_s is None else (options.huber_s,)
    deltas = sorted(map(float, deltas), reverse=True)
    smoothings = options.smoothings if options.smoothing is None else (options.smoothing,)
    smoothings = sorted(map(float, smoothings))
    if len(strengths) == 1 and len(deltas) == 1 and len(smoothings) == 1:
        return float(strengths[0]), deltas[0], smoothings[0]
    inner = InnerValidation(problems, options, seed, pairs)
    if inner.n == 0:
        return float(max(strengths)), deltas[0], smoothings[0]
    huber_s, smoothing = deltas[0], smoothings[0]
    walked = _walk(
        lambda value: inner.score(value, huber_s, smoothing),
        strengths,
        options.stop_errors,
        inner.n,
    )
    scores = {(strength, huber_s, smoothing): score for strength, score in walked.items()}

    def best() -> tuple[float, float, float]:
        return min(scores, key=lambda key: (scores[key], *(-v for v in key)))

    strength = best()[0]
    if strength <= 0:
        return best()
    for other in deltas[1:]:
        scores[(strength, other, smoothing)] = inner.score(strength, other, smoothing)
    strength, huber_s, _ = best()
    if inner.pairs and len(smoothings) > 1:
        walked = _walk(
            lambda value: inner.score(strength, huber_s, value),
            smoothings,
            options.stop_errors,
            inner.n,
        )
        scores.update({(strength, huber_s, mu): score for mu, score in walked.items()})
    return best()
