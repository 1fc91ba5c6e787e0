"""The calibration pipeline: trips -> matched routes -> periods -> fitted factors -> evaluation.

:func:`calibrate` runs it in memory and returns a :class:`Calibration`; :func:`write_outputs`
writes weight files, factor and trip tables, plots and ``summary.json``.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import numbers
import os
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.sparse as sp

from .errors import InputError, write_text_atomic
from .evaluation import assign_folds, error_stats
from .fitting import DEFAULT_SOLVER, METHODS, SOLVERS, RsmOptions, fit_period, upper_bounds
from .matching import Candidates, EdgeMatcher
from .network import Network, load_network
from .periods import assign_periods, validate_period
from .routing import Router
from .trips import MPH_TO_MPS, TripFilter, read_trips
from .weights import write_table, write_weight_file


@dataclass(frozen=True)
class CalibrationConfig:
    """Parameters of a calibration (defaults: the paper's)."""

    methods: tuple[str, ...] = METHODS
    period_min: float = 30.0
    cell_m: float = 1000.0
    min_speed_kmh: float = 1.609
    folds: int = 5
    pool: str = "none"
    seed: int = 0
    jobs: int = 0
    candidates: int = 4
    match_radius_m: float = 100.0
    match_tolerance_m: float = 30.0
    solvers: Mapping[str, str] = field(default_factory=dict)
    rsm_strength: float | None = None
    rsm_strengths: tuple[float, ...] = RsmOptions.strengths
    rsm_kappa: float = RsmOptions.kappa
    rsm_inner_folds: int = RsmOptions.inner_folds
    rsm_inner_rounds: int = RsmOptions.inner_rounds
    rsm_stop_errors: float = RsmOptions.stop_errors
    trip_filter: TripFilter = TripFilter()

    def rsm_options(self) -> RsmOptions:
        return RsmOptions(
            strengths=tuple(self.rsm_strengths),
            fixed_strength=self.rsm_strength,
            kappa=self.rsm_kappa,
            inner_folds=self.rsm_inner_folds,
            inner_rounds=self.rsm_inner_rounds,
            seed=self.seed + 1,
            stop_errors=self.rsm_stop_errors,
        )

    def validated(self) -> CalibrationConfig:
        """Check every parameter; raises InputError naming the bad one."""
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type not in ("int", "float", "float | None") or value is None and "None" in f.type:
                continue
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise InputError(f"{f.name} must be a number, got {value!r}")
        methods = tuple(m.strip().lower() for m in self.methods if m.strip())
        bad = [m for m in methods if m not in METHODS]
        if bad or not methods:
            raise InputError(
                f"unknown method(s) {bad or methods}: choose from {', '.join(METHODS)}"
            )
        validate_period(self.period_min, self.pool)
        for name in ("cell_m", "min_speed_kmh", "match_radius_m"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name} must be positive, got {getattr(self, name)}")
        if self.folds < 0 or self.folds == 1:
            raise InputError(
                f"folds must be 0 (no held-out evaluation) or at least 2, got {self.folds}"
            )
        strengths = list(self.rsm_strengths) + [self.rsm_strength or 0.0]
        if not self.rsm_strengths or any(not (v >= 0) for v in strengths):
            raise InputError(f"RSM strengths must be non-negative numbers, got {strengths}")
        rsm_rules = {
            "rsm_inner_folds": (self.rsm_inner_folds >= 2, "at least 2"),
            "rsm_inner_rounds": (self.rsm_inner_rounds >= 1, "at least 1"),
            "rsm_kappa": (self.rsm_kappa > 0, "positive"),
            "rsm_stop_errors": (self.rsm_stop_errors > 0, "positive (inf: the whole λ grid)"),
        }
        for name, (ok, rule) in rsm_rules.items():
            if not ok:
                raise InputError(f"{name} must be {rule}, got {getattr(self, name)}")
        for method, solver in self.solvers.items():
            if method not in SOLVERS or solver not in SOLVERS[method]:
                raise InputError(f"unknown solver {solver!r} for {method!r}: {SOLVERS}")
        return CalibrationConfig(
            **{
                **asdict(self),
                "methods": methods,
                "rsm_strengths": tuple(self.rsm_strengths),
                "trip_filter": self.trip_filter,
            }
        )


@dataclass
class Calibration:
    """Result of :func:`calibrate`.

    ``factors[method]`` and ``observed`` have shape (periods, edges); period ``i`` begins at
    ``begin_s[i]`` seconds after midnight of ``day``. ``route_matrix`` (trips x edges) holds the
    fraction of every edge each trip's route traverses, row ``i`` for ``trips.iloc[i]``.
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


_WORKER: dict = {}


def _init_worker(
    free_s: np.ndarray, upper: np.ndarray, cells: sp.csr_matrix, length_m: np.ndarray
) -> None:
    _WORKER.update(free=free_s, upper=upper, cells=cells, length=length_m)


def _fit_job(job: tuple) -> list[tuple[tuple, np.ndarray, np.ndarray, float]]:
    """The fits of one job's methods on its trips; RSM reuses SSM's fit when it chooses λ = 0."""
    tags, methods, solvers, rsm, a, t_s, key = job
    out, ssm = [], None
    for tag, method, solver in zip(tags, methods, solvers):
        fit = fit_period(
            method,
            a,
            t_s,
            key,
            _WORKER["free"],
            _WORKER["upper"],
            _WORKER["cells"],
            solver,
            rsm,
            _WORKER["length"],
            ssm=ssm,
        )
        if method == "ssm":
            ssm = fit
        out.append((tag, fit.factor, fit.observed, fit.strength))
    return out


def _run_jobs(jobs: list[tuple], n_workers: int, progress: bool) -> dict:
    bar = None
    if progress:
        from tqdm import tqdm

        n_fits = sum(len(job[0]) for job in jobs)
        bar = tqdm(total=n_fits, desc="fit", unit=" fits", leave=False)
    pool = nullcontext()
    if n_workers > 1:
        pool = ProcessPoolExecutor(
            n_workers,
            mp_context=mp.get_context("fork"),
            initializer=_init_worker,
            initargs=(_WORKER["free"], _WORKER["upper"], _WORKER["cells"], _WORKER["length"]),
        )
    out = {}
    with pool as ex:
        fits = map(_fit_job, jobs) if ex is None else ex.map(_fit_job, jobs, chunksize=1)
        for job, results in zip(jobs, fits):
            for tag, *res in results:
                out[tag] = res
            if bar is not None:
                bar.update(len(job[0]))
    if bar is not None:
        bar.close()
    return out


def place_trips(
    net: Network,
    trips: pd.DataFrame,
    config: CalibrationConfig,
    dropped: Counter,
    timings: dict,
    progress: bool,
):
    """Match and route the trips; returns the kept trips, their route matrix, OD keys, offsets."""
    clock = time.perf_counter()
    matcher = EdgeMatcher(net)
    kw = dict(
        k=config.candidates, radius_m=config.match_radius_m, tolerance_m=config.match_tolerance_m
    )
    co = matcher.candidates(trips.pickup_x.to_numpy(), trips.pickup_y.to_numpy(), **kw)
    cd = matcher.candidates(trips.dropoff_x.to_numpy(), trips.dropoff_y.to_numpy(), **kw)
    matched = co.matched & cd.matched
    dropped["unmatched"] = int((~matched).sum())
    trips = trips[matched].reset_index(drop=True)
    co, cd = (Candidates(c.edge[matched], c.pos_m[matched], c.dist_m[matched]) for c in (co, cd))
    timings["match"] = time.perf_counter() - clock

    clock = time.perf_counter()
    routes = Router(net).route(co, cd, trips.distance_m.to_numpy(), progress=progress)
    timings["route"] = time.perf_counter() - clock
    dropped["unroutable"] = int((~routes.ok).sum())
    offset = np.abs(routes.distance_m - trips.distance_m.to_numpy())[routes.ok]
    distance_offset = {
        "within_250m": round(float(np.mean(offset <= 250)), 4),
        "within_1km": round(float(np.mean(offset <= 1000)), 4),
        "n": int(len(offset)),
    }
    with np.errstate(invalid="ignore", divide="ignore"):
        path_speed = routes.distance_m / trips.duration_s.to_numpy()
    too_fast = routes.ok & (path_speed > config.trip_filter.max_path_speed_mph * MPH_TO_MPS)
    dropped["path_speed_above_max"] = int(too_fast.sum())
    use = np.flatnonzero(routes.ok & ~too_fast)
    trips = trips.iloc[use].reset_index(drop=True)
    trips["network_distance_m"] = routes.distance_m[use]
    trips["origin_edge"] = net.edge_id[routes.origin[use]]
    trips["origin_pos_m"] = routes.origin_pos_m[use]
    trips["destination_edge"] = net.edge_id[routes.destination[use]]
    trips["destination_pos_m"] = routes.destination_pos_m[use]
    a = routes.matrix(net.n_edges, use)
    trips["free_flow_s"] = a @ net.free_flow_time_s
    od_key = routes.origin[use] * net.n_edges + routes.destination[use]
    return trips, a, od_key, distance_offset


def _fit_all(
    config: CalibrationConfig,
    a: sp.csr_matrix,
    dur: np.ndarray,
    od_key: np.ndarray,
    rows_of: list[np.ndarray],
    folds: np.ndarray,
    free: np.ndarray,
    upper: np.ndarray,
    edge_cells: sp.csr_matrix,
    length_m: np.ndarray,
    progress: bool,
) -> dict:
    """Every (method, period, fold) fit, fold -1 on all trips of the period; largest first.

    SSM and RSM of the same trips share a job when SSM uses Clarabel: RSM's fit with λ = 0 is
    then SSM's (the same problem and solver), which dense periods usually choose.
    """
    solver = {m: config.solvers.get(m, DEFAULT_SOLVER[m]) for m in config.methods}
    groups = [(m,) for m in config.methods]
    if {"ssm", "rsm"} <= set(config.methods) and solver["ssm"] == "clarabel":
        groups = [g for g in groups if g[0] not in ("ssm", "rsm")] + [("ssm", "rsm")]
    jobs = []
    for group in groups:
        for p, rows in enumerate(rows_of):
            subsets = [(-1, rows)] + [(f, rows[folds[rows] != f]) for f in range(config.folds)]
            for f, train in subsets:
                if len(train) and (f < 0 or len(train) < len(rows)):
                    jobs.append(
                        (
                            tuple((m, p, f) for m in group),
                            group,
                            tuple(solver[m] for m in group),
                            config.rsm_options(),
                            a[train],
                            dur[train],
                            od_key[train],
                        )
                    )
    # longest first (relative cost per method from the fit benchmark), for an even load
    cost = {"mfm": 0.01, "asm": 0.3, "ssm": 1.0, "rsm": 2.5}
    jobs.sort(key=lambda job: (-job[4].nnz * sum(cost[m] for m in job[1]), job[0]))
    _WORKER.update(free=free, upper=upper, cells=edge_cells, length=length_m)
    n_workers = min(config.jobs or os.cpu_count() or 1, max(1, len(jobs)))
    return _run_jobs(jobs, n_workers, progress)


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
        Trip records (CSV, CSV.gz, Parquet); see :func:`sumo_scaling.trips.read_trips`.
    config
        Methods and parameters.
    boundary
        Optional GeoJSON polygon trips must start and end in.
    columns
        Column names of other trip layouts (see :data:`sumo_scaling.trips.TLC_2016_COLUMNS`).
    progress
        Show progress bars on stderr.
    """
    config = config.validated()
    timings: dict[str, float] = {}
    clock = time.perf_counter()
    net = network if isinstance(network, Network) else load_network(network)
    trips, dropped = read_trips(
        trip_files, net, boundary, columns, config.trip_filter, progress=progress
    )
    n_read = int(trips.attrs["n_read"])
    timings["read"] = time.perf_counter() - clock
    period, begin, day = assign_periods(
        trips.pickup_time.to_numpy(), config.period_min, config.pool
    )
    if config.pool == "weekdays":
        dropped["outside_pool_days"] = int((period < 0).sum())
    trips["period_begin_s"] = begin
    trips = trips[period >= 0].reset_index(drop=True)
    if not trips.empty:
        trips, a, od_key, distance_offset = place_trips(
            net, trips, config, dropped, timings, progress
        )
    if trips.empty:
        raise InputError(
            f"no usable trips in {trip_files}: all {n_read} rows dropped ({_nonzero(dropped)})"
        )

    clock = time.perf_counter()
    begin_s, p_of_trip = np.unique(trips.period_begin_s.to_numpy(), return_inverse=True)
    folds = assign_folds(p_of_trip, config.folds, config.seed)
    trips["period"] = p_of_trip
    trips["fold"] = folds if config.folds else -1
    free = net.free_flow_time_s
    upper = upper_bounds(net.speed_mps, config.min_speed_kmh / 3.6)
    edge_cells, cells = net.edge_cells(config.cell_m)
    rows_of = [np.flatnonzero(p_of_trip == p) for p in range(len(begin_s))]
    dur = trips.duration_s.to_numpy()
    results = _fit_all(
        config, a, dur, od_key, rows_of, folds, free, upper, edge_cells, net.length_m, progress
    )
    timings["fit"] = time.perf_counter() - clock

    factors: dict[str, np.ndarray] = {}
    observed = np.zeros((len(begin_s), net.n_edges), bool)
    methods_summary = {}
    for method in config.methods:
        x = np.vstack([results[(method, p, -1)][0] for p in range(len(begin_s))])
        factors[method] = x
        observed |= np.vstack([results[(method, p, -1)][1] for p in range(len(begin_s))])
        in_s = np.full(len(trips), np.nan)
        held = np.full(len(trips), np.nan)
        for p, rows in enumerate(rows_of):
            in_s[rows] = a[rows] @ (x[p] * free)
            for f in range(config.folds):
                test = rows[folds[rows] == f]
                if (method, p, f) in results and len(test):
                    held[test] = a[test] @ (results[(method, p, f)][0] * free)
        trips[f"{method}_in_sample_s"] = in_s
        trips[f"{method}_held_out_s"] = held
        methods_summary[method] = {
            "in_sample": error_stats(in_s, dur),
            "held_out": error_stats(held, dur),
        }
        if method == "rsm":
            chosen = [results[(method, p, -1)][2] for p in range(len(begin_s))]
            folds_chosen = [v[2] for (m, _, f), v in results.items() if m == method and f >= 0]
            methods_summary[method]["strength"] = {
                "in_sample_per_period": chosen,
                "held_out_folds_median": float(np.median(folds_chosen)) if folds_chosen else None,
            }
    summary = {
        "n_trips_read": n_read,
        "n_trips_used": int(len(trips)),
        "dropped": {k: int(v) for k, v in dropped.items()},
        "distance_offset": distance_offset,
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
        "config": _config_dict(config),
        "timings_s": timings,
    }
    return Calibration(
        net, config, trips, a, begin_s, factors, observed, edge_cells, cells, day, summary
    )


def _nonzero(dropped: Counter) -> str:
    return ", ".join(f"{k}: {v}" for k, v in dropped.items() if v) or "no rows"


def _config_dict(config: CalibrationConfig) -> dict:
    d = asdict(config)
    d["methods"] = list(config.methods)
    d["solvers"] = {m: config.solvers.get(m, DEFAULT_SOLVER[m]) for m in config.methods}
    return d


def factor_table(cal: Calibration, method: str) -> pd.DataFrame:
    """Long table of one method's factors: one row per period and edge."""
    net = cal.network
    n_p, n_e = cal.factors[method].shape
    cells_of_edge = cal.edge_cells.tolil().rows
    cell_names = np.array(
        [";".join(f"{cal.cells[c][0]}_{cal.cells[c][1]}" for c in r) for r in cells_of_edge],
        dtype=object,
    )
    x = cal.factors[method]
    tt = x * net.free_flow_time_s[None, :]
    return pd.DataFrame(
        {
            "edge_id": np.tile(net.edge_id, n_p).astype(str),
            "period_begin_s": np.repeat(cal.begin_s, n_e),
            "factor": x.ravel(),
            "traveltime_s": tt.ravel(),
            "speed_kmh": (net.length_m[None, :] / tt * 3.6).ravel(),
            "observed": cal.observed.ravel(),
            "cells": np.tile(cell_names, n_p).astype(str),
        }
    )


def write_outputs(cal: Calibration, out_dir: str | Path, plots: bool = True) -> dict[str, Path]:
    """Write weight files, factor and trip tables, plots and summary.json into ``out_dir``."""
    clock = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    for method in cal.config.methods:
        written[f"weights_{method}"] = write_weight_file(
            out / f"weights_{method}.xml",
            method,
            cal.network.edge_id,
            cal.begin_s,
            cal.period_s,
            cal.traveltime_s(method),
        )
        written[f"factors_{method}"] = write_table(
            out / f"factors_{method}.parquet", factor_table(cal, method)
        )
    written["trips"] = write_table(out / "trips.parquet", cal.trips)
    if plots:
        from .plots import plot_all

        written.update(plot_all(cal, out))
    cal.summary["timings_s"]["write"] = time.perf_counter() - clock
    cal.summary["timings_s"] = {k: round(v, 3) for k, v in cal.summary["timings_s"].items()}
    written["summary"] = write_text_atomic(
        out / "summary.json", json.dumps(cal.summary, indent=2) + "\n"
    )
    return written
