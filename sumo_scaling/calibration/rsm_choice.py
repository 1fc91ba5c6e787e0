"""RSM's choices for a window of periods, λ, δ and μ, by inner cross-validation on the training
trips of all of its periods."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from functools import partial

import numpy as np

from .evaluation import assign_folds
from .problem import FitProblem
from .rsm import RsmOptions, RsmProblem
from .rsm_window import WindowRsm, among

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
        enough = [len(problem) >= 5 * options.inner_folds for problem in problems]
        kept = [i for i, ok in enumerate(enough) if ok]
        self.pairs = among(pairs, enough)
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
                a_avg, t_avg = problem.subset(train).averaged()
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
    cross-validation on their trips (:class:`InnerValidation`, then :func:`choose`)."""
    if _fixed(options):
        return _defaults(options)
    inner = InnerValidation(problems, options, seed, pairs)
    return choose(inner.score, inner.n, options, bool(inner.pairs))


def choose(
    score: Callable[[float, float, float], float],
    n: int,
    options: RsmOptions,
    coupled: bool,
) -> tuple[float, float, float]:
    """λ, δ and μ by ``score`` (λ, δ, μ) of ``n`` validation trips, each unless fixed in
    ``options``; ``coupled``: the periods have neighbours, so that μ matters.

    λ first: the grid walked from weak to strong (:func:`_walk`) with the largest δ (squares
    unless δ is fixed) and the least μ (0 unless μ is fixed); then each other δ at the best λ;
    then μ walked up its grid at the best λ and δ. The least score wins; ties go to the stronger
    λ, δ and μ (λ = 0 stays with squares and periods alone, SSM). Without validation trips, the
    strongest λ, the largest δ and the least μ.
    """
    strengths, deltas, smoothings = _grids(options)
    if n == 0 or _fixed(options):
        return _defaults(options)
    huber_s, smoothing = deltas[0], smoothings[0]
    walked = _walk(
        lambda value: score(value, huber_s, smoothing), strengths, options.stop_errors, n
    )
    scores = {(strength, huber_s, smoothing): value for strength, value in walked.items()}

    def best() -> tuple[float, float, float]:
        return min(scores, key=lambda key: (scores[key], *(-v for v in key)))

    strength = best()[0]
    if strength <= 0:
        return best()
    for other in deltas[1:]:
        scores[(strength, other, smoothing)] = score(strength, other, smoothing)
    strength, huber_s, _ = best()
    if coupled and len(smoothings) > 1:
        walked = _walk(
            lambda value: score(strength, huber_s, value), smoothings, options.stop_errors, n
        )
        scores.update({(strength, huber_s, mu): value for mu, value in walked.items()})
    return best()


def _grids(options: RsmOptions) -> tuple[list[float], list[float], list[float]]:
    """The λ, δ (greatest first) and μ (least first) to choose from."""
    strengths = options.strengths if options.strength is None else (options.strength,)
    deltas = options.huber_grid_s if options.huber_s is None else (options.huber_s,)
    smoothings = options.smoothings if options.smoothing is None else (options.smoothing,)
    return (
        [float(v) for v in strengths],
        sorted(map(float, deltas), reverse=True),
        sorted(map(float, smoothings)),
    )


def _fixed(options: RsmOptions) -> bool:
    return all(len(grid) == 1 for grid in _grids(options))


def _defaults(options: RsmOptions) -> tuple[float, float, float]:
    """The strongest λ, the largest δ and the least μ: the choice without validation trips."""
    strengths, deltas, smoothings = _grids(options)
    return max(strengths), deltas[0], smoothings[0]


def shared_inner_folds(
    folds: int, options: RsmOptions
) -> list[tuple[tuple[int, ...], tuple[int, ...]]]:
    """Groups of outer folds (−1: all trips) whose RSM choices share one inner validation
    (:class:`SharedValidation`), each with the outer folds its inner fits train on.

    With 3 or more outer folds and the default inner split (2 inner folds, 1 round), the first
    ⌊(k−1)/2⌋ folds train the inner fits of all trips and of every later fold, and the next as
    many those of the first ones: 2 inner trainings per window instead of k + 1. Each outer
    fold's validation trips are then those of neither it nor the training folds: at k = 5, half
    of the fold's training trips, and 3/5 of all trips for all trips' choice. Otherwise each
    outer fold alone, with ``()``: its own inner split (:class:`InnerValidation`).
    """
    if folds < 3 or options.inner_folds != 2 or options.inner_rounds != 1:
        return [((f,), ()) for f in range(-1, folds)]
    half = (folds - 1) // 2
    first, second = tuple(range(half)), tuple(range(half, 2 * half))
    return [((-1, *range(half, folds)), first), (first, second)]


class SharedValidation:
    """One inner validation for several outer folds: RSM fitted on the trips of the outer folds
    ``train_folds`` of a window's periods (as one :class:`~.rsm_window.WindowRsm` with the
    neighbours ``pairs``), scored for outer fold f on the trips of neither f nor
    ``train_folds`` (``fold_of_trip``: each period's trips' outer folds). Periods with fewer
    than 5 trips to train on are left out."""

    def __init__(
        self,
        problems: Sequence[FitProblem],
        fold_of_trip: Sequence[np.ndarray],
        train_folds: Sequence[int],
        options: RsmOptions,
        pairs: Sequence[tuple[int, int]] = (),
    ):
        trains = [np.isin(fold, train_folds) for fold in fold_of_trip]
        enough = [train.sum() >= 5 for train in trains]
        kept = [i for i, ok in enumerate(enough) if ok]
        self.pairs = among(pairs, enough)
        parts, self._tests = [], []
        for i in kept:
            problem, train = problems[i], trains[i]
            a_avg, t_avg = problem.subset(train).averaged()
            parts.append(RsmProblem(a_avg, t_avg, problem.edges, options.kappa))
            self._tests.append(
                (problem.routes[~train], problem.duration_s[~train], fold_of_trip[i][~train])
            )
        self.window = WindowRsm(parts, self.pairs)
        self._free_s = problems[0].edges.free_time_s if problems else np.empty(0)
        self._errors: dict[tuple[float, float, float], list[np.ndarray]] = {}

    def n(self, fold: int) -> int:
        """The number of validation trips of outer fold ``fold``."""
        return sum(int((folds != fold).sum()) for _, _, folds in self._tests)

    def score(
        self, fold: int, strength: float, huber_s: float = np.inf, smoothing: float = 0.0
    ) -> float:
        """Median absolute error of outer fold ``fold``'s validation trips at λ = ``strength``,
        δ = ``huber_s`` and μ = ``smoothing`` (each setting fitted once for all folds)."""
        setting = (float(strength), float(huber_s), float(smoothing))
        if setting not in self._errors:
            fits = self.window.fits(*setting, INNER_TOL)
            self._errors[setting] = [
                np.abs(a @ (fit.factor * self._free_s) - t_s)
                for (a, t_s, _), fit in zip(self._tests, fits)
            ]
        errors = [e[folds != fold] for e, (_, _, folds) in zip(self._errors[setting], self._tests)]
        return float(np.median(np.concatenate(errors)))


def choose_shared(
    problems: Sequence[FitProblem],
    fold_of_trip: Sequence[np.ndarray],
    train_folds: Sequence[int],
    outer_folds: Sequence[int],
    options: RsmOptions = RsmOptions(),
    pairs: Sequence[tuple[int, int]] = (),
) -> dict[int, tuple[float, float, float]]:
    """λ, δ and μ for each of ``outer_folds`` of a window of periods (all of their trips, of
    outer folds ``fold_of_trip``), chosen on one :class:`SharedValidation` trained on
    ``train_folds`` (:func:`choose` on each fold's validation trips)."""
    if _fixed(options):
        return {f: _defaults(options) for f in outer_folds}
    inner = SharedValidation(problems, fold_of_trip, train_folds, options, pairs)
    return {
        f: choose(partial(inner.score, f), inner.n(f), options, bool(inner.pairs))
        for f in outer_folds
    }
