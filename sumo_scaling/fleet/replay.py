"""Replay check: do SUMO's vehicles really drive at the calibrated travel times?

The recorded trips of one period are driven as ordinary SUMO vehicles on their shortest-distance
routes, with the period's edge speeds set as in the fleet simulation. Their simulated times are
compared with the calibrated path times (the same routes, the same edge times) and with the
recorded durations. Micro adds junction, signal and acceleration delay that the edge times do not
contain; :func:`speed_correction` finds the factor on edge speeds that removes it on average.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.accuracy import error_stats
from ..core.errors import InputError
from ..core.network import Network
from ..core.routing import end_fractions, findroute_on_length
from ..core.tripinfo import read_tripinfo
from ..core.weights import TravelTimes
from .simulation import SimulationConfig
from .sumo import apply_traveltimes, start_sumo

DRAIN_S = 3600.0


def _path_time_s(network: Network, route, pos_m: float, arrival_m: float, tt) -> float:
    idx = network.index(route)
    frac = np.ones(len(idx))
    length = network.length_m[idx]
    frac[0], frac[-1] = end_fractions(length[0], length[-1], pos_m, arrival_m, len(idx) == 1)
    return float(np.sum(np.clip(frac, 0, 1) * tt[idx]))


def replay(
    network: Network,
    requests: pd.DataFrame,
    traveltimes: TravelTimes,
    begin_s: float,
    end_s: float,
    meso: bool = False,
    speed_correction: float = 1.0,
    seed: int = 0,
    routes: list[tuple[str, ...]] | None = None,
) -> pd.DataFrame:
    """Drive the requests of ``[begin_s, end_s)`` as plain vehicles; one row per trip.

    Columns: ``request_id``, ``recorded_s``, ``calibrated_s`` (route time on the period's edge
    times), ``simulated_s`` (SUMO's tripinfo duration, NaN if it did not arrive). The routes
    (found with findRoute unless given) are kept in ``attrs["routes"]`` for another replay of
    the same trips.
    """
    import libsumo

    sel = requests[(requests.request_time_s >= begin_s) & (requests.request_time_s < end_s)]
    sel = sel[sel.origin != sel.destination].reset_index(drop=True)
    if sel.empty:
        raise InputError(f"no trips to replay between {begin_s} s and {end_s} s")
    config = SimulationConfig(fleet=1, begin_s=begin_s, end_s=end_s, meso=meso, seed=seed)
    tt = traveltimes.at(begin_s, network)
    with tempfile.TemporaryDirectory(prefix="sumo-scaling-replay-") as tmp:
        work = Path(tmp)
        tripinfo = work / "tripinfo.xml"
        start_sumo(network, work, config, tripinfo)
        try:
            if routes is None:
                ids = network.edge_id
                pairs = [(ids[o], ids[d]) for o, d in zip(sel.origin, sel.destination)]
                found = findroute_on_length(pairs, ids, network.length_m)
                routes = [tuple(edges) for edges, _ in found]
            apply_traveltimes(network, tt, speed_correction)
            calibrated = np.full(len(sel), np.nan)
            for i, route in enumerate(routes):
                if not route:
                    continue
                rid = f"replay:{sel.request_id.iat[i]}"
                po, pd_ = float(sel.origin_pos_m.iat[i]), float(sel.destination_pos_m.iat[i])
                calibrated[i] = _path_time_s(network, route, po, pd_, tt)
                libsumo.route.add(f"route:{rid}", list(route))
                libsumo.vehicle.add(
                    rid,
                    f"route:{rid}",
                    typeID="replay",
                    depart=f"{sel.request_time_s.iat[i]:.0f}",
                    departPos=f"{po:.2f}",
                    arrivalPos=f"{pd_:.2f}",
                    departSpeed="0",
                )
            t = begin_s
            while libsumo.simulation.getMinExpectedNumber() > 0 and t < end_s + DRAIN_S:
                t += 10.0
                libsumo.simulationStep(t)
        finally:
            libsumo.close()
        vehicles, _ = read_tripinfo(tripinfo)
        arrived = vehicles[vehicles.arrival_s >= 0]
        simulated = dict(zip(arrived.vehicle.str.removeprefix("replay:"), arrived.duration_s))
    trips = pd.DataFrame(
        {
            "request_id": sel.request_id,
            "recorded_s": sel.recorded_duration_s.to_numpy(),
            "calibrated_s": calibrated,
            "simulated_s": sel.request_id.map(simulated).to_numpy(float),
        }
    )
    trips.attrs["routes"] = routes
    return trips


def replay_table(trips: pd.DataFrame) -> dict:
    """Median and 95 % absolute error (s) between simulated, calibrated and recorded times."""
    ok = trips.dropna()
    pairs = {
        "simulated_vs_calibrated": (ok.simulated_s, ok.calibrated_s),
        "calibrated_vs_recorded": (ok.calibrated_s, ok.recorded_s),
        "simulated_vs_recorded": (ok.simulated_s, ok.recorded_s),
    }
    out: dict = {"trips": int(len(trips)), "arrived": int(len(ok))}
    for name, (a, b) in pairs.items():
        s = error_stats(a.to_numpy(), b.to_numpy())
        out[name] = {"median_s": s["p50_s"], "p95_s": s["p95_s"]}
    out["simulated_over_calibrated"] = (
        round(float(ok.simulated_s.sum() / ok.calibrated_s.sum()), 4) if len(ok) else None
    )
    return out


def speed_correction(
    network: Network,
    requests: pd.DataFrame,
    traveltimes: TravelTimes,
    begin_s: float,
    end_s: float,
    meso: bool = False,
    rounds: int = 2,
) -> tuple[float, list[dict]]:
    """Factor on edge speeds that makes replayed trips take their calibrated time in total.

    Returns the factor and the replay table of every round (the first uncorrected).
    """
    factor, tables, routes = 1.0, [], None
    for _ in range(rounds + 1):
        trips = replay(network, requests, traveltimes, begin_s, end_s, meso, factor, routes=routes)
        routes = trips.attrs["routes"]
        table = replay_table(trips)
        table["speed_correction"] = round(factor, 4)
        tables.append(table)
        ratio = table["simulated_over_calibrated"]
        if ratio is None or abs(ratio - 1.0) < 0.01:
            break
        factor *= ratio
    return factor, tables
