"""A fleet run's results from SUMO's tripinfo and the operator's ledger: the request table, the
vehicle table and the KPIs (the paper's profit on SUMO's own distances)."""

from __future__ import annotations

import json
import os
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.clock import DAY_S
from ..core.files import write_table, write_text_atomic
from ..core.network import Network
from .ledger import RequestLedger, RequestState
from .rebalancer import PHANTOM
from .sumo import ErrorLog


@dataclass
class SimulationResult:
    kpis: dict
    requests: pd.DataFrame
    vehicles: pd.DataFrame
    wall_s: float
    tripinfo: Path | None = None
    written: dict[str, Path] = field(default_factory=dict)


def occupied_m(taxis: pd.DataFrame, rides: pd.DataFrame, fleet_ids: list[str]) -> np.ndarray:
    """Distance each taxi drove with a customer: the taxi device's occupied distance less the
    placeholder rides of rebalancing."""
    if taxis.empty:
        return np.zeros(len(fleet_ids))
    occ = taxis.set_index("vehicle").occupied_m.reindex(fleet_ids).fillna(0.0)
    ph = rides[rides.person.str.startswith(PHANTOM) & (rides.ride_m > 0)]
    occ = occ - ph.groupby("vehicle").ride_m.sum().reindex(fleet_ids).fillna(0.0)
    return np.maximum(occ.to_numpy(), 0.0)


def request_table(ledger: RequestLedger, rides: pd.DataFrame, network: Network) -> pd.DataFrame:
    """One row per request: times, final status, taxi, wait, pickup, drop-off, ride distance."""
    req = ledger.req
    real = rides[~rides.person.str.startswith(PHANTOM)].set_index("person")
    table = req[["request_id", "request_time_s", "distance_m"]].copy()
    table["origin_edge"] = network.edge_id[req.origin.to_numpy()].astype(str)
    table["destination_edge"] = network.edge_id[req.destination.to_numpy()].astype(str)
    status = np.array([RequestState(s).value for s in ledger.status], dtype=object)
    r = real.reindex(table.request_id)
    picked = r.vehicle.notna().to_numpy() & (r.vehicle.fillna("NULL") != "NULL").to_numpy()
    picked &= (r.pickup_s.fillna(-1) >= 0).to_numpy()
    delivered = picked & (r.dropoff_s.fillna(-1) >= 0).to_numpy()
    status = np.where(delivered, RequestState.SERVED.value, status)
    status = np.where(picked & ~delivered, RequestState.ON_BOARD_AT_END.value, status)
    status = np.where(status == "assigned", RequestState.ASSIGNED_AT_END.value, status)
    status = np.where(status == "pending", RequestState.NOT_REQUESTED_BEFORE_END.value, status)
    table["status"] = status.astype(str)
    table["vehicle"] = ledger.vehicle.astype(str)
    table["assigned_s"] = ledger.assigned_s
    table["planned_pickup_s"] = ledger.planned_pickup_s
    table["planned_dropoff_s"] = ledger.planned_dropoff_s
    table["assigned_busy"] = ledger.assigned_busy
    for col in ("wait_s", "pickup_s", "dropoff_s", "ride_m"):
        table[col] = np.where(picked, r[col].to_numpy(float), np.nan)
    return table


def vehicle_table(
    taxis: pd.DataFrame, rides: pd.DataFrame, fleet_ids: list[str], reposition_m: np.ndarray
) -> pd.DataFrame:
    """One row per taxi: driven, occupied and repositioning metres, occupied time, customers."""
    real = rides[~rides.person.str.startswith(PHANTOM)]
    per_taxi = taxis.set_index("vehicle").reindex(fleet_ids)
    served = real[(real.pickup_s >= 0) & (real.dropoff_s >= 0)]
    occupied_time = (served.dropoff_s - served.pickup_s).groupby(served.vehicle).sum()
    customers = real[real.vehicle.isin(fleet_ids)].groupby("vehicle").size()
    return pd.DataFrame(
        {
            "vehicle": fleet_ids,
            "driven_m": per_taxi.driven_m.fillna(0).to_numpy(),
            "occupied_m": occupied_m(taxis, rides, fleet_ids),
            "repositioning_m": reposition_m,
            "occupied_time_s": occupied_time.reindex(fleet_ids).fillna(0).to_numpy(),
            "customers": customers.reindex(fleet_ids).fillna(0).astype(int).to_numpy(),
        }
    )


def kpi_dict(
    requests: pd.DataFrame,
    vehicles: pd.DataFrame,
    taxis: pd.DataFrame,
    config,
    network_name: str,
    simulated_s: float,
    outcome: dict,
    counts: dict,
    errors: ErrorLog,
) -> dict:
    """The run's KPIs: ``outcome`` (``complete``, ``failure``) first, then the requests, money,
    waits, distances, the run's ``counts`` (rebalancing moves, teleports) and libsumo errors."""
    fleet = config.fleet
    by_status = Counter(requests.status)
    n_requested = int(len(requests) - by_status[RequestState.NOT_REQUESTED_BEFORE_END.value])
    served = int(by_status[RequestState.SERVED.value])
    wait = requests.wait_s[requests.status == RequestState.SERVED.value].to_numpy()
    driven, occupied = vehicles.driven_m.sum(), vehicles.occupied_m.sum()
    arrival = taxis.set_index("vehicle").arrival_s.reindex(vehicles.vehicle)
    days = simulated_s / DAY_S
    profit = config.operator.profit(served, occupied / 1000.0, driven / 1000.0, fleet * days)
    kpis = {
        **outcome,
        "network": network_name,
        "fleet": fleet,
        "mode": "meso" if config.meso else "micro",
        "simulated_s": simulated_s,
        "requests": n_requested,
        "served": served,
        "served_share": round(served / n_requested, 6) if n_requested else 0.0,
        "rejected": int(by_status[RequestState.REJECTED.value]),
        "late_cancelled": int(by_status[RequestState.LATE.value]),
        "unroutable": int(by_status[RequestState.UNROUTABLE.value]),
        "on_board_at_end": int(by_status[RequestState.ON_BOARD_AT_END.value]),
        "assigned_at_end": int(by_status[RequestState.ASSIGNED_AT_END.value]),
        "lost_in_sumo": int(by_status[RequestState.LOST_IN_SUMO.value]),
        "stranded": int(by_status[RequestState.STRANDED.value]),
        "profit_usd": round(profit, 4),
        "waiting_s": {
            "mean": _round(np.mean(wait)) if len(wait) else None,
            "median": _round(np.median(wait)) if len(wait) else None,
            "p90": _round(np.percentile(wait, 90)) if len(wait) else None,
            "max": _round(np.max(wait)) if len(wait) else None,
        },
        "km": {
            "driven": _round(driven / 1000.0),
            "occupied": _round(occupied / 1000.0),
            "empty": _round((driven - occupied) / 1000.0),
            "repositioning": _round(vehicles.repositioning_m.sum() / 1000.0),
        },
        "utilisation": (
            _round(vehicles.occupied_time_s.sum() / (fleet * simulated_s)) if simulated_s else 0.0
        ),
        **counts,
        "taxis_left_network": int((arrival.fillna(-1) >= 0).sum()),
        "libsumo_errors": errors.count,
        "libsumo_error_messages": errors.messages,
        "config": asdict(config),
    }
    return kpis


def _round(v: float, nd: int = 4) -> float:
    return round(float(v), nd)


def write_results(result: SimulationResult, out: Path, tripinfo_tmp: Path) -> dict[str, Path]:
    """``kpis.json``, ``requests.parquet``, ``vehicles.parquet``, ``timing.json`` and SUMO's
    ``tripinfo.xml`` into ``out``."""
    rtf = round(result.kpis["simulated_s"] / result.wall_s, 2) if result.wall_s else None
    timing = {"wall_s": round(result.wall_s, 3), "real_time_factor": rtf}
    written = {
        "kpis": write_text_atomic(out / "kpis.json", json.dumps(result.kpis, indent=2) + "\n"),
        "requests": write_table(out / "requests.parquet", result.requests),
        "vehicles": write_table(out / "vehicles.parquet", result.vehicles),
        "timing": write_text_atomic(out / "timing.json", json.dumps(timing, indent=2) + "\n"),
    }
    if tripinfo_tmp.is_file():
        os.replace(tripinfo_tmp, out / "tripinfo.xml")
        written["tripinfo"] = out / "tripinfo.xml"
        result.tripinfo = out / "tripinfo.xml"
    return written
