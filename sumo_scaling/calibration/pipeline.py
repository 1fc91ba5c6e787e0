"""The calibration pipeline: trips -> placed on the network -> periods -> fits -> evaluation.

:func:`calibrate` runs it in memory and returns a :class:`Calibration`;
:func:`~sumo_scaling.calibration.outputs.write_outputs` writes it.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.sparse as sp

from ..core.accuracy import error_stats
from ..core.errors import InputError
from ..core.network import Network, load_network
from ..core.placement import place_trips
from ..core.trips import read_trips
from .config import CalibrationConfig
from .evaluation import assign_folds, held_out_times, in_sample_times
from .fitting import FitJob, FitRunner, fit_period, plan_jobs, run_jobs
from .methods import Fit
from .periods import assign_periods
from .problem import EdgeTerms, FitProblem


@dataclass
class Calibration:
    """Result of :func:`calibrate`.

    ``factors[method]`` and ``observed`` have shape (periods, edges); period ``i`` begins at
    ``begin_s[i]`` seconds after midnight of ``day``. ``route_matrix`` (trips x edges) holds the
    share of every edge each trip's route drives, row ``i`` for ``trips.iloc[i]``.
    """

    network: Network
    config: CalibrationConfig
    trips: pd.DataFrame
    route_matrix: sp.csr_matrix
    begin_s: np.ndarray
    factors: dict[str, np.ndarray]
    observed: np.ndarray
    edge_cells: sp.csr_matrix
    cells: np.ndarray
    day: np.datetime64
    summary: dict

    @property
    def period_s(self) -> float:
        return self.config.period_min * 60.0

    def traveltime_s(self, method: str) -> np.ndarray:
        return self.factors[method] * self.network.free_flow_time_s[None, :]


def calibrate(
    network: Network | str | Path,
    trip_files: str | Path | Sequence[str | Path],
    config: CalibrationConfig = CalibrationConfig(),
    boundary: str | Path | None = None,
    columns: Mapping[str, str] | None = None,
    progress: bool = False,
) -> Calibration:
    """Fit per-edge, per-period travel-time factors from recorded trips.

    Parameters
    ----------
    network
        A loaded :class:`Network` or the path of a ``.net.xml(.gz)``.
    trip_files
        Trip records (CSV, CSV.gz, Parquet); see :func:`sumo_scaling.core.trips.read_trips`.
    config
        Methods and parameters.
    boundary
        Optional GeoJSON polygon trips must start and end in.
    columns
        Column names of other trip layouts (see :data:`sumo_scaling.core.trips.TLC_2016_COLUMNS`).
    progress
        Show progress on stderr.
    """
    config = config.validated()
    clock = time.perf_counter()
    net = network if isinstance(network, Network) else load_network(network)
    trips, dropped = read_trips(
        trip_files, net, boundary, columns, config.trip_filter, progress=progress
    )
    n_read = int(trips.attrs["n_read"])
    timings = {"read": time.perf_counter() - clock}
    period, begin, day = assign_periods(
        trips.pickup_time.to_numpy(), config.period_min, config.pool
    )
    if config.pool == "weekdays":
        dropped["outside_pool_days"] = int((period < 0).sum())
    trips["period_begin_s"] = begin
    trips = trips[period >= 0].reset_index(drop=True)
    placed = None
    if not trips.empty:
        placed = place_trips(net, trips, dropped, config.placement, config.trip_filter, progress)
        trips = placed.trips
        timings.update(placed.timings_s)
    if placed is None or trips.empty:
        raise InputError(
            f"no usable trips in {trip_files}: all {n_read} rows dropped ({_nonzero(dropped)})"
        )

    clock = time.perf_counter()
    begin_s, p_of_trip = np.unique(trips.period_begin_s.to_numpy(), return_inverse=True)
    folds = assign_folds(p_of_trip, config.folds, config.seed)
    trips["period"] = p_of_trip
    trips["fold"] = folds if config.folds else -1
    edges = EdgeTerms.of(net, config.min_speed_kmh, config.cell_m)
    a, dur = placed.route_matrix, trips.duration_s.to_numpy()
    problem = FitProblem(a, dur, placed.od_key, edges)
    rows_of = [np.flatnonzero(p_of_trip == p) for p in range(len(begin_s))]
    solvers = {m: config.solver(m) for m in config.methods}
    jobs = plan_jobs(problem, rows_of, folds, config.folds, config.methods, solvers)
    fits, failures = _collect(jobs, FitRunner(config.rsm, config.seed + 1), config, progress)
    timings["fit"] = time.perf_counter() - clock

    factors: dict[str, np.ndarray] = {}
    observed = np.zeros((len(begin_s), net.n_edges), bool)
    methods_summary = {}
    for method in config.methods:
        in_sample = [fits[(method, p, -1)] for p in range(len(begin_s))]
        x = factors[method] = np.vstack([fit.factor for fit in in_sample])
        observed |= np.vstack([fit.observed for fit in in_sample])
        fold_factors = {(p, f): fit.factor for (m, p, f), fit in fits.items() if m == method}
        fold_factors = {k: v for k, v in fold_factors.items() if k[1] >= 0}
        in_s = in_sample_times(a, edges.free_time_s, rows_of, x)
        held = held_out_times(a, edges.free_time_s, rows_of, folds, fold_factors)
        trips[f"{method}_in_sample_s"] = in_s
        trips[f"{method}_held_out_s"] = held
        methods_summary[method] = {
            "in_sample": error_stats(in_s, dur),
            "held_out": error_stats(held, dur),
        }
        if method == "rsm":
            folds_chosen = [
                fit.strength for (m, _, f), fit in fits.items() if m == method and f >= 0
            ]
            methods_summary[method]["strength"] = {
                "in_sample_per_period": [fit.strength for fit in in_sample],
                "held_out_folds_median": float(np.median(folds_chosen)) if folds_chosen else None,
            }
        failed = [
            {"period_begin_s": float(begin_s[p]), "fold": f, "error": msg, "fallback": "mfm"}
            for (m, p, f), msg in sorted(failures.items())
            if m == method
        ]
        if failed:
            methods_summary[method]["failed_fits"] = failed
    summary = {
        "n_trips_read": n_read,
        "n_trips_used": int(len(trips)),
        "dropped": {k: int(v) for k, v in dropped.items()},
        "distance_offset": placed.distance_offset,
        "n_periods": int(len(begin_s)),
        "trips_per_period": {
            "min": int(min(map(len, rows_of))),
            "median": float(np.median([len(r) for r in rows_of])),
            "max": int(max(map(len, rows_of))),
        },
        "observed_edges_per_period_median": float(np.median(observed.sum(axis=1))),
        "simulated_day": str(day) if config.pool == "none" else f"pooled ({config.pool})",
        "free_flow": error_stats(trips.free_flow_s.to_numpy(), dur),
        "methods": methods_summary,
        "config": config.as_dict(),
        "timings_s": timings,
    }
    return Calibration(
        net, config, trips, a, begin_s, factors, observed, edges.cells, edges.cell_ij, day, summary
    )


def _collect(
    jobs: list[FitJob], runner: FitRunner, config: CalibrationConfig, progress: bool
) -> tuple[dict[tuple[str, int, int], Fit], dict[tuple[str, int, int], str]]:
    """Every fit by (method, period, fold); a failed fit falls back to MFM on its trips and its
    solver's message is kept."""
    problem_of = {(job.period, job.fold): job.problem for job in jobs}
    fits, failures = {}, {}
    for res in run_jobs(jobs, runner, config.jobs, progress):
        key = (res.method, res.period, res.fold)
        if res.fit is None:
            failures[key] = res.error
            fits[key] = fit_period("mfm", problem_of[(res.period, res.fold)])
        else:
            fits[key] = res.fit
    return fits, failures


def _nonzero(dropped: Counter) -> str:
    return ", ".join(f"{k}: {v}" for k, v in dropped.items() if v) or "no rows"
