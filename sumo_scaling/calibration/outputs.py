"""A calibration's files: weight files, factor and trip tables, figures and ``summary.json``."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.files import write_table, write_text_atomic
from ..core.progress import status
from ..core.weights import weight_file_name, write_weight_file
from .pipeline import Calibration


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


def write_outputs(
    cal: Calibration, out_dir: str | Path, plots: bool = True, progress: bool = False
) -> dict[str, Path]:
    """Write weight files, factor and trip tables, plots and summary.json into ``out_dir``;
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
    written: dict[str, Path] = {}
    for method in cal.config.methods:
        written[f"weights_{method}"] = write_weight_file(
            out / weight_file_name(method),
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
