"""Cross-validation folds and the trips' predicted times, in sample and held out."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import scipy.sparse as sp

from ..core.errors import InputError


def assign_folds(group: np.ndarray, folds: int, seed: int = 0) -> np.ndarray:
    """Fold 0..folds-1 of every item, balanced within each group (period), reproducible by seed."""
    group = np.asarray(group)
    rng = np.random.default_rng(seed)
    order = np.lexsort((rng.random(len(group)), group))
    rank = np.empty(len(group), np.int64)
    sorted_g = group[order]
    start = np.searchsorted(sorted_g, sorted_g, side="left")
    rank[order] = np.arange(len(group)) - start
    return rank % max(folds, 1)


def day_folds(day: np.ndarray, folds: int, seed: int = 0) -> np.ndarray:
    """Fold 0..folds-1 of every item by its ``day`` (any sortable label): whole days to a fold,
    the days shuffled by seed and dealt round; InputError with fewer days than folds."""
    days, of_item = np.unique(np.asarray(day), return_inverse=True)
    if len(days) < folds:
        raise InputError(
            f"holding out days needs at least as many days as folds: the trips span {len(days)}"
            f" day(s), folds {folds}"
        )
    fold_of_day = np.empty(len(days), np.int64)
    fold_of_day[np.random.default_rng(seed).permutation(len(days))] = np.arange(len(days)) % folds
    return fold_of_day[of_item.ravel()]


def in_sample_times(
    routes: sp.csr_matrix,
    free_time_s: np.ndarray,
    rows_of_period: Sequence[np.ndarray],
    factors: np.ndarray,
) -> np.ndarray:
    """Every trip's route time on its period's factors (``factors``: periods x edges)."""
    out = np.full(routes.shape[0], np.nan)
    for p, rows in enumerate(rows_of_period):
        out[rows] = routes[rows] @ (factors[p] * free_time_s)
    return out


def held_out_times(
    routes: sp.csr_matrix,
    free_time_s: np.ndarray,
    rows_of_period: Sequence[np.ndarray],
    fold_of_trip: np.ndarray,
    fold_factors: Mapping[tuple[int, int], np.ndarray],
) -> np.ndarray:
    """Every trip's route time on the factors fitted without its fold: ``fold_factors[(p, f)]``
    for period ``p`` without fold ``f`` (NaN where there is none)."""
    out = np.full(routes.shape[0], np.nan)
    for (p, f), factor in fold_factors.items():
        rows = rows_of_period[p]
        test = rows[fold_of_trip[rows] == f]
        if len(test):
            out[test] = routes[test] @ (factor * free_time_s)
    return out
