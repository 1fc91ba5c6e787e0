"""Score weight files on trips: each trip on its own route, timed by the interval of its pickup.

:func:`evaluate_weights` places any trip file (coordinates or zones, as a calibration does)
and predicts every trip's time from each weight file: the route's share of every edge times the
edge's time in the interval holding the pickup (free flow outside every interval, as SUMO
does). This checks a calibration on trips it has not seen, such as March's weights on April.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.clock import seconds_of_day
from ..core.executor import Executor
from ..core.files import write_table, write_text_atomic
from ..core.network import Network, load_network
from ..core.weights import traveltime_matrix
from ..core.zones import ZoneMap
from .baselines import score_baselines
from .config import CalibrationConfig
from .evaluation import assign_folds
from .pipeline import TripInputs, read_and_place


@dataclass(frozen=True)
class Evaluation:
    """``summary``: what ``evaluation.json`` holds; ``predictions``: a row per trip and weight
    file (``weights``, ``source_row``, ``pickup_time``, ``time_of_day_s``, ``duration_s``,
    ``predicted_s``)."""

    summary: dict
    predictions: pd.DataFrame


def score(predicted_s: np.ndarray, recorded_s: np.ndarray) -> dict:
    """``n``, ``p50_s``, ``p95_s``, ``mean_abs_s`` of the absolute error and the RMSLE."""
    err = np.abs(predicted_s - recorded_s)
    if len(err) == 0:
        return {"n": 0, "p50_s": None, "p95_s": None, "mean_abs_s": None, "rmsle": None}
    log_gap = np.log1p(predicted_s) - np.log1p(recorded_s)
    return {
        "n": int(len(err)),
        "p50_s": round(float(np.percentile(err, 50)), 3),
        "p95_s": round(float(np.percentile(err, 95)), 3),
        "mean_abs_s": round(float(err.mean()), 3),
        "rmsle": round(float(np.sqrt(np.mean(log_gap**2))), 5),
    }


def evaluate_weights(
    network: Network | str | Path,
    weight_files: Sequence[str | Path],
    trip_files: str | Path | Sequence[str | Path],
    config: CalibrationConfig = CalibrationConfig(pool="all"),
    boundary: str | Path | None = None,
    columns: Mapping[str, str] | None = None,
    zones: ZoneMap | str | Path | None = None,
    progress: bool = False,
) -> Evaluation:
    """Predict every trip of ``trip_files`` by each weight file and score the predictions.

    The trips are read, cleaned and placed by ``config`` (its ``pool`` says which clock the
    weight files' intervals are on: ``all`` and ``weekdays`` the time of day, ``none`` seconds
    from midnight of the trips' first day). With ``config.baselines`` (and at least 2
    ``folds``) the black-box baselines are trained and scored on these trips, held out by
    folds of their periods, beside the weight files (``baselines`` in the summary, their
    predictions in rows of their own name).
    """
    config = config.validated()
    folds, config = config.folds, replace(config, folds=0)
    net = network if isinstance(network, Network) else load_network(network)
    for path in weight_files:
        traveltime_matrix(path, net)  # a file of another network is refused before any work
    inputs = TripInputs(trip_files, boundary, columns, zones)
    with Executor.open("", config.jobs, progress) as executor:
        placed, read = read_and_place(net, inputs, config, executor)
    trips, routes = placed.trips, placed.route_matrix
    second, _ = seconds_of_day(trips.pickup_time.to_numpy(), config.pool, read["day"])
    recorded = trips.duration_s.to_numpy(float)
    parts, scores = [], {}
    for path in weight_files:
        begins, ends, tt = traveltime_matrix(path, net)
        predicted = trips.free_flow_s.to_numpy(float).copy()
        k = np.searchsorted(begins, second, side="right") - 1
        inside = (k >= 0) & (second < ends[np.maximum(k, 0)])
        for interval in np.unique(k[inside]):
            rows = np.flatnonzero(inside & (k == interval))
            predicted[rows] = routes[rows] @ tt[interval]
        scores[str(path)] = score(predicted, recorded)
        parts.append(
            pd.DataFrame(
                {
                    "weights": str(path),
                    "source_row": trips.source_row.to_numpy(),
                    "pickup_time": trips.pickup_time.to_numpy(),
                    "time_of_day_s": second.astype(float),
                    "duration_s": recorded,
                    "predicted_s": predicted,
                }
            )
        )
    baselines = {}
    if config.baselines and folds >= 2:
        _, period = np.unique(trips.period_begin_s.to_numpy(), return_inverse=True)
        folded = trips.assign(period=period, fold=assign_folds(period, folds, config.seed))
        baselines, predicted = score_baselines(folded, config.seed, score)
        for name, held in predicted.items():
            parts.append(parts[0].assign(weights=name, predicted_s=held))
    summary = {
        "weights": scores,
        **({"baselines": baselines} if baselines else {}),
        "n_trips_read": read["n_read"],
        "n_trips_used": int(len(trips)),
        "dropped": {k: int(v) for k, v in read["dropped"].items()},
        "layout": read["layout"],
        **({"zones": read["zones"]} if "zones" in read else {}),
        "pool": config.pool,
    }
    return Evaluation(summary, pd.concat(parts, ignore_index=True))


def write_evaluation(evaluation: Evaluation, out_dir: str | Path) -> dict[str, Path]:
    """``evaluation.json`` and ``predictions.parquet`` in ``out_dir``, atomically."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    text = json.dumps(evaluation.summary, indent=2) + "\n"
    return {
        "evaluation": write_text_atomic(out / "evaluation.json", text),
        "predictions": write_table(out / "predictions.parquet", evaluation.predictions),
    }
