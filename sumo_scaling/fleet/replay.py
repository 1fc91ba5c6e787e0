"""Replay check: do SUMO's vehicles really drive at the calibrated travel times?

The recorded trips of one period are driven as ordinary SUMO vehicles on their shortest-distance
routes (and, if asked, on their fastest routes by the period's edge times too), each edge at the
speed that drives it in ``drive_s`` (by default its calibrated time).
Their simulated times are compared with the calibrated path times (the same routes, the same edge
times) and with the recorded durations; the time each vehicle spent on each edge of its route
comes from SUMO's vehroute output with exit times (:class:`Traversals`).
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.sparse as sp
from sumolib import xml as sumoxml

from ..core.accuracy import error_stats
from ..core.clock import format_clock
from ..core.errors import InputError, SumoError
from ..core.network import Network
from ..core.routing import end_fractions, findroute_on_weights
from ..core.tripinfo import read_tripinfo
from ..core.weights import TravelTimes
from .config import SimulationConfig
from .sumo import set_edge_speeds, start_sumo, sumo_message

DRAIN_S = 3600.0
#: How a replayed trip is routed: as the calibration did, and as a taxi or duarouter would.
ROUTE_KINDS = ("distance", "fastest")


@dataclass(frozen=True)
class Traversals:
    """Every passage of a vehicle over an inner edge of its route (not its first or last):
    the edge, the edge before it and the seconds from leaving that one to leaving this one."""

    edge: np.ndarray
    previous: np.ndarray
    duration_s: np.ndarray

    @classmethod
    def empty(cls) -> Traversals:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))


def read_traversals(vehroutes: str | Path, network: Network) -> Traversals:
    """The inner-edge passages of a ``--vehroute-output`` file written with exit times."""
    edges, previous, durations = [], [], []
    for veh in sumoxml.parse(str(vehroutes), "vehicle"):
        route = veh.route[0]
        if route.exitTimes is None:
            continue
        idx = network.index(route.edges.split())
        if len(idx) < 3:
            continue
        exits = np.array(route.exitTimes.split(), float)
        edges.append(idx[1:-1])
        previous.append(idx[:-2])
        durations.append(np.diff(exits)[:-1])
    if not edges:
        return Traversals.empty()
    return Traversals(*(np.concatenate(x) for x in (edges, previous, durations)))


def route_matrix(network: Network, routes, pos_m, arrival_m) -> sp.csr_matrix:
    """Routes x edges: the share of each edge a route drives, its first and last edge counted
    from ``pos_m`` and to ``arrival_m`` (an empty route is a row of zeros)."""
    idx = [network.index(route) if route else np.zeros(0, np.int64) for route in routes]
    n_edges = np.array([len(i) for i in idx])
    ends = np.cumsum(n_edges)
    starts, used = ends - n_edges, n_edges > 0
    cols = np.concatenate(idx) if len(idx) else np.zeros(0, np.int64)
    share = np.ones(len(cols))
    length = network.length_m
    first, last = starts[used], ends[used] - 1
    share[first], share[last] = end_fractions(
        length[cols[first]],
        length[cols[last]],
        np.asarray(pos_m, float)[used],
        np.asarray(arrival_m, float)[used],
        n_edges[used] == 1,
    )
    rows = np.repeat(np.arange(len(idx)), n_edges)
    shape = (len(idx), network.n_edges)
    return sp.csr_matrix((np.clip(share, 0.0, 1.0), (rows, cols)), shape=shape)


def replay(
    network: Network,
    requests: pd.DataFrame,
    traveltimes: TravelTimes,
    config: SimulationConfig,
    drive_s: np.ndarray | None = None,
    routes: list[tuple[str, ...]] | None = None,
    fastest_too: bool = False,
) -> pd.DataFrame:
    """Drive the requests of ``[config.begin_s, config.end_s)`` as plain vehicles in SUMO's mode
    of ``config``; one row per trip and route.

    Each request is driven on its shortest-distance route (``route_kind`` "distance"), and with
    ``fastest_too`` also on its fastest route by the period's edge times ("fastest": the route
    a taxi or duarouter takes on them). Columns: ``request_id``, ``vehicle`` (SUMO's id without
    the ``replay:`` prefix), ``route_kind``, ``recorded_s``, ``calibrated_s`` (route time on the
    period's edge times), ``simulated_s`` (SUMO's tripinfo duration, NaN if it did not arrive)
    and ``waiting_s`` (its time standing: signals, yielding, queues). Each edge is driven at the
    speed that takes ``drive_s`` (default: the calibrated times). The routes (found with
    findRoute unless given, one per row) are kept in ``attrs["routes"]`` for another replay of
    the same trips, their edge shares (:func:`route_matrix`) in ``attrs["route_matrix"]``, the
    edge passages in ``attrs["traversals"]``.
    """
    import libsumo

    begin_s, end_s = config.begin_s, config.end_s
    sel = requests[(requests.request_time_s >= begin_s) & (requests.request_time_s < end_s)]
    sel = sel[sel.origin != sel.destination].reset_index(drop=True)
    if sel.empty:
        raise InputError(
            f"no trips to replay between {format_clock(begin_s)} and {format_clock(end_s)}"
        )
    kinds = ROUTE_KINDS if fastest_too else ROUTE_KINDS[:1]
    sel = pd.concat([sel.assign(route_kind=k) for k in kinds], ignore_index=True)
    vehicle = sel.request_id.astype(str) + np.where(sel.route_kind == "fastest", ":fastest", "")
    window = f"{format_clock(begin_s)}-{format_clock(end_s)}"
    tt = traveltimes.at(begin_s, network)
    pos = sel.origin_pos_m.to_numpy(float)
    arrival = sel.destination_pos_m.to_numpy(float)
    with tempfile.TemporaryDirectory(prefix="sumo-scaling-replay-") as tmp:
        work = Path(tmp)
        tripinfo, vehroutes = work / "tripinfo.xml", work / "vehroutes.xml"
        extra = ["--vehroute-output", str(vehroutes), "--vehroute-output.exit-times"]
        try:
            start_sumo(network, work, config, tripinfo, extra_args=extra)
            if routes is None:
                routes = _find_routes(network, sel, {"distance": network.length_m, "fastest": tt})
            set_edge_speeds(network, network.length_m / (tt if drive_s is None else drive_s))
            for i, route in enumerate(routes):
                if not route:
                    continue
                rid = f"replay:{vehicle.iat[i]}"
                libsumo.route.add(f"route:{rid}", list(route))
                libsumo.vehicle.add(
                    rid,
                    f"route:{rid}",
                    typeID="replay",
                    depart=f"{sel.request_time_s.iat[i]:.0f}",
                    departPos=f"{pos[i]:.2f}",
                    arrivalPos=f"{arrival[i]:.2f}",
                    departSpeed="0",
                )
            t = begin_s
            while libsumo.simulation.getMinExpectedNumber() > 0 and t < end_s + DRAIN_S:
                t += 10.0
                libsumo.simulationStep(t)
        except (libsumo.TraCIException, libsumo.FatalTraCIError) as exc:
            raise SumoError(f"SUMO failed replaying {window}: {sumo_message(work, exc)}") from None
        finally:
            libsumo.close()
        vehicles, _ = read_tripinfo(tripinfo)
        arrived = vehicles[vehicles.arrival_s >= 0]
        rid = arrived.vehicle.str.removeprefix("replay:")
        simulated, waiting = dict(zip(rid, arrived.duration_s)), dict(zip(rid, arrived.waiting_s))
        traversals = read_traversals(vehroutes, network)
    shares = route_matrix(network, routes, pos, arrival)
    trips = pd.DataFrame(
        {
            "request_id": sel.request_id,
            "vehicle": vehicle,
            "route_kind": sel.route_kind,
            "request_time_s": sel.request_time_s.to_numpy(float),
            "origin_pos_m": pos,
            "destination_pos_m": arrival,
            "route": [" ".join(r) for r in routes],
            "recorded_s": sel.recorded_duration_s.to_numpy(),
            "calibrated_s": np.where([bool(r) for r in routes], shares @ tt, np.nan),
            "simulated_s": vehicle.map(simulated).to_numpy(float),
            "waiting_s": vehicle.map(waiting).to_numpy(float),
        }
    )
    trips.attrs["routes"] = routes
    trips.attrs["route_matrix"] = shares
    trips.attrs["traversals"] = traversals
    return trips


def _find_routes(
    network: Network, sel: pd.DataFrame, weights: dict[str, np.ndarray]
) -> list[tuple[str, ...]]:
    """Each row's route by the running libsumo's findRoute on the weights of its ``route_kind``."""
    ids = network.edge_id
    routes: list[tuple[str, ...]] = [()] * len(sel)
    for kind, weight in weights.items():
        rows = np.flatnonzero(sel.route_kind.to_numpy() == kind)
        if len(rows) == 0:
            continue
        pairs = [(ids[sel.origin.iat[i]], ids[sel.destination.iat[i]]) for i in rows]
        for i, (edges, _) in zip(rows, findroute_on_weights(pairs, ids, weight)):
            routes[i] = tuple(edges)
    return routes


def replay_table(trips: pd.DataFrame) -> dict:
    """Median and 95 % absolute error (s) between simulated, calibrated and recorded times, on
    the trips' shortest-distance routes; where some were driven on their fastest routes too,
    the same for those under ``fastest_routes``."""
    kind = trips.route_kind
    out = _error_table(trips[kind == "distance"])
    if (kind == "fastest").any():
        out["fastest_routes"] = _error_table(trips[kind == "fastest"])
    return out


def _error_table(trips: pd.DataFrame) -> dict:
    ok = trips.dropna(subset=["simulated_s", "calibrated_s"])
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
    if "waiting_s" in ok:
        out["waiting_share"] = (
            round(float(ok.waiting_s.sum() / ok.simulated_s.sum()), 4) if len(ok) else None
        )
    return out
