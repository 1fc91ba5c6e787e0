"""Black-box baselines scored on the calibration's own folds, so that a user sees whether the
network model beats them on their data.

- ``knn15``: the mean recorded duration of the 15 trips of the same period, outside the trip's
  fold, whose pickup and drop-off points are nearest (Euclidean in the four coordinates, metres),
  the baseline of Bertsimas, Delarue, Jaillet and Martin, "Travel Time Estimation in the Age of
  Big Data", Operations Research 67(2), 2019. scipy only.
- ``gbm``: scikit-learn's ``HistGradientBoostingRegressor`` (300 iterations) of log duration on
  the pickup and drop-off points, the network distance, the free-flow time and the time of day,
  trained on every period's trips outside the fold (it learns across periods; at most
  :data:`GBM_MAX_TRAIN` of them, drawn with the seed). Only where scikit-learn is installed
  (``pip install 'sumo-scaling[baselines]'``).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree
from threadpoolctl import threadpool_limits

from ..core.accuracy import error_stats
from ..core.clock import DAY_S

#: Neighbours of the k-nearest-neighbour baseline.
NEIGHBOURS = 15
#: Boosting iterations of the gradient-boosting baseline.
GBM_ITERATIONS = 300
#: Most trips a fold's regressor is trained on.
GBM_MAX_TRAIN = 200_000
POINTS = ["pickup_x", "pickup_y", "dropoff_x", "dropoff_y"]
#: What a baseline whose library is missing reports.
MISSING_LIBRARY = "needs scikit-learn: pip install 'sumo-scaling[baselines]'"


def knn_held_out_s(trips: pd.DataFrame, k: int = NEIGHBOURS) -> np.ndarray:
    """Each trip's mean duration over its ``k`` nearest trips of the same period in the other
    folds (NaN where the period has none there); ``trips`` has ``period``, ``fold`` (>= 0) and
    the columns of :data:`POINTS`."""
    xy = trips[POINTS].to_numpy(float)
    duration = trips.duration_s.to_numpy(float)
    period, fold = trips.period.to_numpy(), trips.fold.to_numpy()
    out = np.full(len(trips), np.nan)
    order = np.lexsort((fold, period))
    starts = np.flatnonzero(np.r_[True, period[order][1:] != period[order][:-1]])
    for rows in np.split(order, starts[1:]):
        for f in np.unique(fold[rows]):
            test, train = rows[fold[rows] == f], rows[fold[rows] != f]
            if len(train) == 0:
                continue
            n = min(k, len(train))
            _, nearest = cKDTree(xy[train]).query(xy[test], k=n)
            out[test] = duration[train][np.asarray(nearest).reshape(len(test), n)].mean(axis=1)
    return out


def gbm_held_out_s(trips: pd.DataFrame, seed: int = 0) -> np.ndarray | None:
    """Each trip's duration predicted by a gradient-boosted regressor of log duration trained on
    the trips outside its fold; None without scikit-learn."""
    try:
        from sklearn.ensemble import HistGradientBoostingRegressor
    except ImportError:
        return None
    features = np.column_stack(
        [
            trips[POINTS].to_numpy(float),
            trips.network_distance_m.to_numpy(float),
            trips.free_flow_s.to_numpy(float),
            np.mod(trips.period_begin_s.to_numpy(float), DAY_S),
        ]
    )
    target = np.log(np.maximum(trips.duration_s.to_numpy(float), 1.0))
    fold = trips.fold.to_numpy()
    rng = np.random.default_rng(seed)
    out = np.full(len(trips), np.nan)
    for f in np.unique(fold):
        test, train = fold == f, np.flatnonzero(fold != f)
        if len(train) == 0:
            continue
        if len(train) > GBM_MAX_TRAIN:
            train = np.sort(rng.choice(train, GBM_MAX_TRAIN, replace=False))
        model = HistGradientBoostingRegressor(max_iter=GBM_ITERATIONS, random_state=seed)
        with threadpool_limits(1):  # OpenMP threads spin against the fit jobs beside it
            model.fit(features[train], target[train])
            out[test] = np.exp(model.predict(features[test]))
    return out


def baseline_held_out_s(trips: pd.DataFrame, seed: int = 0) -> dict[str, np.ndarray | None]:
    """Held-out predictions of every baseline by name (None: its library is not installed)."""
    return {"knn15": knn_held_out_s(trips), "gbm": gbm_held_out_s(trips, seed)}


def score_baselines(
    trips: pd.DataFrame, seed: int = 0, scorer=error_stats
) -> tuple[dict, dict[str, np.ndarray]]:
    """Each baseline's held-out ``scorer`` table by name (one whose library is missing says so)
    and the held-out predictions of those that ran."""
    recorded = trips.duration_s.to_numpy(float)
    summary, predicted = {}, {}
    for name, held in baseline_held_out_s(trips, seed).items():
        if held is None:
            summary[name] = {"skipped": MISSING_LIBRARY}
            continue
        predicted[name] = held
        summary[name] = {"held_out": scorer(held, recorded)}
    return summary, predicted
