"""Trip-time error statistics (the paper's table) and cross-validation folds."""

from __future__ import annotations

import numpy as np

PERCENTILES = (5, 25, 50, 75, 95)


def error_stats(predicted_s: np.ndarray, recorded_s: np.ndarray, exact_s: float = 1.0) -> dict:
    """Absolute trip-time error percentiles, maximum and share within ``exact_s`` (seconds)."""
    err = np.abs(np.asarray(predicted_s, float) - np.asarray(recorded_s, float))
    err = err[np.isfinite(err)]
    if len(err) == 0:
        return {
            **{f"p{p}_s": None for p in PERCENTILES},
            "max_s": None,
            "exact_share": None,
            "n": 0,
        }
    q = np.percentile(err, PERCENTILES)
    out = {f"p{p}_s": round(float(v), 3) for p, v in zip(PERCENTILES, q)}
    out["max_s"] = round(float(err.max()), 3)
    out["exact_share"] = round(float(np.mean(err <= exact_s)), 5)
    out["n"] = int(len(err))
    return out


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
