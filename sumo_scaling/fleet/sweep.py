"""Fleet-size sweep over networks (free flow and each calibrated method), the paper's Fig. 5."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import pandas as pd
import scipy.sparse as sp

from ..core.files import write_table, write_text_atomic
from ..core.network import Network
from ..core.weights import TravelTimes
from .plots import plot_fleet_sweep
from .replay import speed_correction
from .simulation import SimulationConfig, simulate

REPLAY_WINDOW_S = 1800.0


def busiest_window(requests: pd.DataFrame, begin_s: float, end_s: float) -> tuple[float, float]:
    """The ``REPLAY_WINDOW_S`` window of ``[begin_s, end_s)`` with the most requests."""
    t = requests.request_time_s.to_numpy()
    starts = [b for b in range(int(begin_s), int(end_s), int(REPLAY_WINDOW_S))] or [begin_s]
    best = max(starts, key=lambda b: int(((t >= b) & (t < b + REPLAY_WINDOW_S)).sum()))
    return float(best), float(min(best + REPLAY_WINDOW_S, end_s))


def corrected_config(
    network: Network,
    requests: pd.DataFrame,
    traveltimes: TravelTimes,
    config: SimulationConfig,
) -> tuple[SimulationConfig, dict]:
    """The config with the speed correction of a replay check on the busiest window."""
    lo, hi = busiest_window(requests, config.begin_s, config.end_s)
    factor, tables = speed_correction(network, requests, traveltimes, lo, hi, config.meso)
    report = {
        "network": traveltimes.name,
        "mode": "meso" if config.meso else "micro",
        "window_s": [lo, hi],
        "rounds": tables,
        "speed_correction": round(factor, 4),
    }
    return replace(config, speed_correction=round(factor, 4)), report


def run_sweep(
    network: Network,
    requests: pd.DataFrame,
    route_matrix: sp.csr_matrix,
    base: SimulationConfig,
    fleets: Sequence[int],
    traveltimes: Sequence[TravelTimes],
    out_dir: str | Path,
    correct_speeds: bool = True,
    progress: bool = False,
) -> pd.DataFrame:
    """Simulate every fleet size on every network; writes ``sweep.csv``, ``sweep.parquet``,
    ``fleet_sweep.png``, ``replay.json`` and one directory of results per run."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, replays = [], []
    for tt in traveltimes:
        config = base
        if correct_speeds:
            config, report = corrected_config(network, requests, tt, base)
            replays.append(report)
        for fleet in fleets:
            res = simulate(
                network,
                requests,
                route_matrix,
                replace(config, fleet=int(fleet)),
                tt,
                out / f"{tt.name}_{int(fleet)}",
                progress=progress,
            )
            k = res.kpis
            rows.append(
                {
                    "network": tt.name,
                    "fleet": int(fleet),
                    "mode": k["mode"],
                    "complete": k["complete"],
                    "requests": k["requests"],
                    "served": k["served"],
                    "served_share": k["served_share"],
                    "profit_usd": k["profit_usd"],
                    "wait_mean_s": k["waiting_s"]["mean"],
                    "wait_median_s": k["waiting_s"]["median"],
                    "wait_p90_s": k["waiting_s"]["p90"],
                    "km_driven": k["km"]["driven"],
                    "km_occupied": k["km"]["occupied"],
                    "km_repositioning": k["km"]["repositioning"],
                    "utilisation": k["utilisation"],
                    "speed_correction": config.speed_correction,
                    "teleports": k["teleports"],
                    "libsumo_errors": k["libsumo_errors"],
                }
            )
    table = pd.DataFrame(rows)
    write_text_atomic(out / "sweep.csv", table.to_csv(index=False))
    write_table(out / "sweep.parquet", table)
    if replays:
        write_text_atomic(out / "replay.json", json.dumps(replays, indent=2) + "\n")
    plot_fleet_sweep(table, out / "fleet_sweep.png")
    return table
