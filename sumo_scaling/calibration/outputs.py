"""A calibration's files: weight files, factor and trip tables, figures and ``summary.json``."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from functools import partial
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.executor import Executor
from ..core.files import write_table, write_table_parts, write_text_atomic
from ..core.progress import status
from ..core.weights import weight_file_name, write_weight_file
from .pipeline import Calibration
from .zone_times import ZonePairRoutes, zone_times_table

#: Periods per row group of the factor tables, and trips per row group of the trip table.
PERIODS_PER_PART = 48
TRIPS_PER_PART = 500_000


def factor_table(cal: Calibration, method: str) -> pd.DataFrame:
    """Long table of one method's factors: one row per period and edge."""
    return pd.concat(list(factor_table_parts(cal, method)), ignore_index=True)


def factor_table_parts(
    cal: Calibration, method: str, periods_per_part: int = PERIODS_PER_PART
) -> Iterator[pd.DataFrame]:
    """:func:`factor_table` in parts of ``periods_per_part`` consecutive periods."""
    net = cal.network
    cell_names = np.array(
        [
            ";".join(f"{cal.cells[c][0]}_{cal.cells[c][1]}" for c in r)
            for r in cal.edge_cells.tolil().rows
        ],
        dtype=str,
    )
    edge_id = net.edge_id.astype(str)
    for lo in range(0, len(cal.begin_s), periods_per_part):
        x = cal.factors[method][lo : lo + periods_per_part]
        n_p = len(x)
        tt = x * net.free_flow_time_s[None, :]
        yield pd.DataFrame(
            {
                "edge_id": np.tile(edge_id, n_p),
                "period_begin_s": np.repeat(cal.begin_s[lo : lo + n_p], net.n_edges),
                "factor": x.ravel(),
                "traveltime_s": tt.ravel(),
                "speed_kmh": (net.length_m[None, :] / tt * 3.6).ravel(),
                "observed": cal.observed[lo : lo + n_p].ravel(),
                "cells": np.tile(cell_names, n_p),
            }
        )


def write_outputs(
    cal: Calibration, out_dir: str | Path, plots: bool = True, progress: bool = False
) -> dict[str, Path]:
    """Write weight files, factor and trip tables, plots and summary.json into ``out_dir``,
    each method's files and the trip table side by side in the calibration's ``jobs`` processes;
    ``progress``: say first how many periods and edges each weight file holds."""
    clock = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n_periods, n_edges = len(cal.begin_s), cal.network.n_edges
    status(
        progress,
        f"write: {len(cal.config.methods)} weight files of {n_periods} periods x {n_edges} edges"
        f" ({n_periods * n_edges:,} edge times each) into {out}",
    )
    pair_routes = None
    if cal.zone_points is not None:
        status(progress, "zone times: routes between the zones' end points")
        pair_routes = ZonePairRoutes.of(cal.network, cal.zone_points)
    tasks = [
        partial(_write_method, cal, method, out, plots, pair_routes)
        for method in cal.config.methods
    ]
    tasks.append(partial(_write_trips, cal, out))
    if plots:
        from .plots import plot_overview

        tasks.append(partial(plot_overview, cal, out))
    written: dict[str, Path] = {}
    workers = min(cal.config.jobs or os.cpu_count() or 1, len(tasks))
    for files in Executor(workers).map(_run_task, tasks, {}):
        written.update(files)
    cal.summary["timings_s"]["write"] = time.perf_counter() - clock
    cal.summary["timings_s"] = {k: round(v, 3) for k, v in cal.summary["timings_s"].items()}
    written["summary"] = write_text_atomic(
        out / "summary.json", json.dumps(cal.summary, indent=2) + "\n"
    )
    return written


def _run_task(task) -> dict[str, Path]:
    return task()


def _write_method(
    cal: Calibration, method: str, out: Path, plots: bool, pair_routes: ZonePairRoutes | None
) -> dict[str, Path]:
    """One method's weight file, factor table, zone-to-zone times (with ``pair_routes``) and
    (``plots``) map."""
    written = {
        f"weights_{method}": write_weight_file(
            out / weight_file_name(method),
            method,
            cal.network.edge_id,
            cal.begin_s,
            cal.period_s,
            cal.traveltime_s(method),
        ),
        f"factors_{method}": write_table_parts(
            out / f"factors_{method}.parquet", factor_table_parts(cal, method)
        ),
    }
    if pair_routes is not None:
        table = zone_times_table(pair_routes, cal.traveltime_s(method), cal.begin_s, cal.trips)
        written[f"zone_times_{method}"] = write_table(out / f"zone_times_{method}.parquet", table)
    if plots:
        from .plots import plot_busiest_map

        written.update(plot_busiest_map(cal, method, out))
    return written


def _write_trips(cal: Calibration, out: Path) -> dict[str, Path]:
    trips = (
        cal.trips.iloc[i : i + TRIPS_PER_PART] for i in range(0, len(cal.trips), TRIPS_PER_PART)
    )
    return {"trips": write_table_parts(out / "trips.parquet", trips)}
