"""The calibration pipeline: trips -> placed on the network -> periods -> fits -> evaluation.

:func:`calibrate` runs it in memory and returns a :class:`Calibration`;
:func:`~sumo_scaling.calibration.outputs.write_outputs` writes it.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import scipy.sparse as sp

from ..core import placement
from ..core.accuracy import error_stats
from ..core.clock import DAY_S, seconds_of_day
from ..core.errors import InputError
from ..core.executor import Executor
from ..core.log import warn
from ..core.network import Network, load_network
from ..core.placement import Placement, place_chunks, rebatched, timed_chunks
from ..core.progress import progress_bar
from ..core.trips import ReadCounts, iter_trips, trip_layout
from ..core.versions import package_versions
from ..core.zone_placement import ZonePoints, points_for, zone_summary
from ..core.zones import ZoneMap, as_zone_map, zone_of_trips
from .baselines import score_baselines
from .config import CalibrationConfig, json_number
from .evaluation import assign_folds, day_folds, held_out_times, in_sample_times
from .fitting import FitJob, FitRunner, fit_period, plan_jobs, rsm_windows, run_jobs
from .methods import Fit
from .periods import assign_periods
from .problem import EdgeTerms, FitProblem


@dataclass
class Calibration:
    """Result of :func:`calibrate`.

    ``factors[method]`` and ``observed`` have shape (periods, edges); period ``i`` begins at
    ``begin_s[i]`` seconds after midnight of ``day``. ``route_matrix`` (trips x edges) holds the
    share of every edge each trip's route drives, row ``i`` for ``trips.iloc[i]``.
    ``zone_points``: the zones' candidate end points (zone-level trips, or ``zone_times``),
    with the trips' ``pickup_zone`` and ``dropoff_zone`` in ``trips``.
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
    zone_points: ZonePoints | None = None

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
    zones: ZoneMap | ZonePoints | str | Path | None = None,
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
        Field -> column name, overriding the layout recognised from the files' header (see
        :data:`sumo_scaling.core.layouts.LAYOUTS`).
    progress
        Show progress on stderr.
    zones
        The zone map of zone-level trips (a :class:`~sumo_scaling.core.zones.ZoneMap` or its
        file; default: TLC's taxi zones, shipped), or the zones' candidate points made before
        (:func:`~sumo_scaling.core.zone_placement.points_for`).
    """
    config = config.validated()
    net = network if isinstance(network, Network) else load_network(network)
    inputs = TripInputs(trip_files, boundary, columns, zones)
    with Executor.open(config.cluster, config.jobs, progress) as executor:
        return _calibrate(net, inputs, config, executor)


@dataclass(frozen=True)
class TripInputs:
    """Where a calibration's trips come from: the files, the boundary, the column names and
    the zone map (see :func:`calibrate`)."""

    files: Any
    boundary: str | Path | None = None
    columns: Mapping[str, str] | None = None
    zones: ZoneMap | ZonePoints | str | Path | None = None


def _calibrate(net, inputs: TripInputs, config, executor: Executor) -> Calibration:
    """:func:`calibrate` on a loaded network, its tasks on ``executor``."""
    placed, read = read_and_place(net, inputs, config, executor)
    trips = placed.trips
    clock = time.perf_counter()
    begin_s, p_of_trip = np.unique(trips.period_begin_s.to_numpy(), return_inverse=True)
    if config.holdout == "days":
        day = pd.to_datetime(trips.pickup_time).dt.normalize().to_numpy()
        folds = day_folds(day, config.folds, config.seed)
    else:
        folds = assign_folds(p_of_trip, config.folds, config.seed)
    trips["period"] = p_of_trip
    trips["fold"] = folds if config.folds else -1
    edges = EdgeTerms.of(net, config.min_speed_kmh, config.cell_m)
    problem = FitProblem(placed.route_matrix, trips.duration_s.to_numpy(), placed.od_key, edges)
    rows_of = [np.flatnonzero(p_of_trip == p) for p in range(len(begin_s))]
    solvers = {m: config.solver(m) for m in config.methods}
    day_s = None if config.pool == "none" else DAY_S
    windows = rsm_windows(begin_s, config.period_min * 60.0, config.rsm.window_periods, day_s)
    jobs = plan_jobs(
        problem, rows_of, folds, config.folds, config.methods, solvers, windows, config.rsm
    )
    runner = FitRunner(config.rsm, config.seed + 1)
    fits, failures = _collect(jobs, runner, problem, executor)
    read["timings_s"]["fit"] = time.perf_counter() - clock
    factors, observed, methods = _evaluate(
        config.methods, problem, trips, rows_of, folds, fits, failures, begin_s
    )
    baselines = {}
    if config.baselines and config.folds >= 2:
        baselines, predicted = score_baselines(trips, config.seed)
        for name, held in predicted.items():
            trips[f"{name}_held_out_s"] = held
    summary = {
        "n_trips_read": read["n_read"],
        "n_trips_used": int(len(trips)),
        "dropped": {k: int(v) for k, v in read["dropped"].items()},
        "layout": read["layout"],
        **({"zones": read["zones"]} if "zones" in read else {}),
        "distance_offset": placed.distance_offset,
        "n_periods": int(len(begin_s)),
        "trips_per_period": {
            "min": int(min(map(len, rows_of))),
            "median": float(np.median([len(r) for r in rows_of])),
            "max": int(max(map(len, rows_of))),
        },
        "observed_edges_per_period_median": float(np.median(observed.sum(axis=1))),
        "simulated_day": str(read["day"]) if config.pool == "none" else f"pooled ({config.pool})",
        "free_flow": error_stats(trips.free_flow_s.to_numpy(), problem.duration_s),
        "methods": methods,
        **({"baselines": baselines} if baselines else {}),
        "network": str(Path(net.path).resolve()),
        "config": config.as_dict(),
        "software": package_versions(),
        "timings_s": read["timings_s"],
    }
    return Calibration(
        net,
        config,
        trips,
        placed.route_matrix,
        begin_s,
        factors,
        observed,
        edges.cells,
        edges.cell_ij,
        read["day"],
        summary,
        read.get("zone_points"),
    )


def read_and_place(
    net: Network, inputs: TripInputs, config: CalibrationConfig, executor: Executor
) -> tuple[Placement, dict]:
    """The trips of the pooled days, cleaned and placed on the network chunk by chunk as they
    are read, with their period's begin (``period_begin_s``); and what reading them counted
    (rows, drops, layout, zones, day, timings); placed on ``executor``."""
    progress = executor.progress
    layout, _ = trip_layout(inputs.files, inputs.columns)
    zones, zone_map, zones_s = None, inputs.zones, {}
    if isinstance(zone_map, ZonePoints) and (layout.zones or config.zone_times):
        if not layout.zones:
            raise InputError("zone times of trips with coordinates need a zone map, not points")
        zones = zone_map
    elif layout.zones or config.zone_times:  # the zones' points, made here
        clock = time.perf_counter()
        zone_map = as_zone_map(zone_map)
        zones = points_for(
            net, zone_map, config.placement.zone_points, inputs.boundary, config.seed, progress
        )
        zones_s["zones"] = time.perf_counter() - clock
    counts = ReadCounts()
    if config.pool == "weekdays":
        counts.dropped["outside_pool_days"] = 0
    first_day: list[np.datetime64] = []
    read_s = [0.0]

    def pooled(chunks: Iterator[pd.DataFrame]) -> Iterator[pd.DataFrame]:
        """The chunks' trips of the pooled days, the time spent reading them counted."""
        for chunk in timed_chunks(chunks, read_s):
            pickup = chunk.pickup_time.to_numpy()
            if len(pickup):
                first_day.append(pickup.astype("datetime64[D]").min())
            second, _ = seconds_of_day(pickup, config.pool)
            if config.pool == "weekdays":
                counts.dropped["outside_pool_days"] += int((second < 0).sum())
            yield chunk[second >= 0]

    with progress_bar(progress, "read, match and route trips", " rows") as bar:
        chunks = iter_trips(
            inputs.files, net, inputs.boundary, inputs.columns, config.trip_filter, counts, bar=bar
        )
        batches = rebatched(pooled(chunks), placement.CHUNK_TRIPS)
        placed = place_chunks(
            executor,
            net,
            batches,
            counts.dropped,
            config.placement,
            config.trip_filter,
            zones=zones if layout.zones else None,
        )
    if placed is None or placed.trips.empty:
        raise InputError(
            f"no usable trips in {inputs.files}: all {counts.n_read} rows dropped "
            f"({_nonzero(counts.dropped)})"
        )
    day = min(first_day)
    _, begin, _ = assign_periods(
        placed.trips.pickup_time.to_numpy(), config.period_min, config.pool, day
    )
    placed.trips["period_begin_s"] = begin
    if config.zone_times and not layout.zones:  # coordinate trips' zones, for zone times
        t = placed.trips
        for end in ("pickup", "dropoff"):
            lon, lat = t[f"{end}_lon"].to_numpy(), t[f"{end}_lat"].to_numpy()
            t[f"{end}_zone"] = zone_of_trips(zone_map, lon, lat)
    timings = {"read": read_s[0], **zones_s, **placed.timings_s}
    return placed, {
        "n_read": counts.n_read,
        "dropped": counts.dropped,
        "layout": {"name": layout.name, "description": layout.description},
        **({"zones": zone_summary(zones, config.placement, layout)} if zones else {}),
        "zone_points": zones,
        "day": day,
        "timings_s": timings,
    }


def _evaluate(
    methods: Sequence[str],
    problem: FitProblem,
    trips: pd.DataFrame,
    rows_of: list[np.ndarray],
    folds: np.ndarray,
    fits: dict[tuple[str, int, int], Fit],
    failures: dict[tuple[str, int, int], str],
    begin_s: np.ndarray,
) -> tuple[dict[str, np.ndarray], np.ndarray, dict]:
    """Each method's factors (periods x edges), the edges routes used, and its error table;
    adds the predicted times to ``trips``."""
    a, dur, free = problem.routes, problem.duration_s, problem.edges.free_time_s
    factors: dict[str, np.ndarray] = {}
    observed = np.zeros((len(begin_s), problem.edges.n_edges), bool)
    summary = {}
    for method in methods:
        in_sample = [fits[(method, p, -1)] for p in range(len(begin_s))]
        x = factors[method] = np.vstack([fit.factor for fit in in_sample])
        observed |= np.vstack([fit.observed for fit in in_sample])
        by_fold = {(p, f): fit.factor for (m, p, f), fit in fits.items() if m == method and f >= 0}
        in_s = in_sample_times(a, free, rows_of, x)
        held = held_out_times(a, free, rows_of, folds, by_fold)
        trips[f"{method}_in_sample_s"] = in_s
        trips[f"{method}_held_out_s"] = held
        summary[method] = {"in_sample": error_stats(in_s, dur), "held_out": error_stats(held, dur)}
        if method == "rsm":
            held_fits = [fit for (m, _, f), fit in fits.items() if m == method and f >= 0]
            for name in ("strength", "huber_s", "smoothing"):
                summary[method][name] = _chosen(name, in_sample, held_fits)
        failed = [
            {"period_begin_s": float(begin_s[p]), "fold": f, "error": msg, "fallback": "mfm"}
            for (m, p, f), msg in sorted(failures.items())
            if m == method
        ]
        if failed:
            summary[method]["failed_fits"] = failed
        for fail in failed:
            warn(
                f"{method} failed on the period beginning {fail['period_begin_s']:.0f} s (fold "
                f"{fail['fold']}): {fail['error']}; MFM's factor used there"
            )
    return factors, observed, summary


def _chosen(name: str, in_sample: list[Fit], held_out: list[Fit]) -> dict:
    """RSM's chosen ``name`` per period in sample, and its median over the held-out fits."""
    chosen = [getattr(fit, name) for fit in held_out]
    return {
        "in_sample_per_period": [json_number(getattr(fit, name)) for fit in in_sample],
        "held_out_folds_median": json_number(float(np.median(chosen))) if chosen else None,
    }


def _collect(
    jobs: list[FitJob],
    runner: FitRunner,
    trips: FitProblem,
    executor: Executor,
) -> tuple[dict[tuple[str, int, int], Fit], dict[tuple[str, int, int], str]]:
    """Every fit by (method, period, fold), in the jobs' order whatever order they finish in;
    a failed fit falls back to MFM on its trips and its solver's message is kept."""
    done = {}
    for res in run_jobs(jobs, runner, trips, executor):
        done[(res.method, res.period, res.fold)] = res
    fits, failures = {}, {}
    for job in jobs:
        for p, fold, rows in job.fits():
            for m in job.methods:
                key = (m, p, fold)
                res = done[key]
                if res.fit is None:
                    failures[key] = res.error
                    fits[key] = fit_period("mfm", trips.subset(rows))
                else:
                    fits[key] = res.fit
    return fits, failures


def _nonzero(dropped: Counter) -> str:
    return ", ".join(f"{k}: {v}" for k, v in dropped.items() if v) or "no rows"
