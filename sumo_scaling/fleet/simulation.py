"""AMoD fleet simulation in libsumo: SUMO taxis driven by the batch operator.

Requests become SUMO persons with a taxi ride at their request time; taxis use the ``traci``
dispatch algorithm, so only the operator (:mod:`.dispatcher`, :mod:`.rebalancer`) assigns them.
At every period of the travel times, each edge's time is set for routing
(``edge.adaptTraveltime``, and in the rerouting engine that taxis route with) and its speed so that
vehicles also drive at it (``edge.setMaxSpeed``). The operator plans each edge at its slowest
time within ΔT_max ahead, the horizon of a pickup.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.sparse as sp

from ..core.network import Network
from ..core.progress import progress_bar
from ..core.tripinfo import empty_tripinfo, read_teleports, read_tripinfo
from ..core.weights import TravelTimes
from ..core.zones import region_rings
from .config import SimulationConfig
from .dispatcher import Dispatcher
from .kpis import SimulationResult, kpi_dict, request_table, vehicle_table, write_results
from .ledger import FleetState, RequestLedger
from .operator import FleetController
from .rebalancer import Rebalancer
from .sumo import (
    ErrorLog,
    SumoTaxis,
    apply_traveltimes,
    start_sumo,
    taxi_ids,
    write_landmarks,
)


def simulate(
    network: Network,
    requests: pd.DataFrame,
    route_matrix: sp.csr_matrix,
    config: SimulationConfig,
    traveltimes: TravelTimes | None = None,
    out_dir: str | Path | None = None,
    progress: bool = False,
    driving: TravelTimes | None = None,
) -> SimulationResult:
    """Run the fleet on the requests and compute its KPIs.

    Parameters
    ----------
    network
        The loaded network (its ``path`` is given to SUMO).
    requests, route_matrix
        From :func:`sumo_scaling.fleet.requests.build_requests`.
    config
        Fleet size, simulated time, operator and SUMO mode.
    traveltimes
        Edge travel times per period (a weight file); ``None``: free flow.
    driving
        Seconds to drive each edge in per period (from :func:`.tuning.tune_window`); in periods
        it does not cover, edges are driven at ``traveltimes`` over the speed correction.
    out_dir
        Where to write ``kpis.json``, ``requests.parquet``, ``vehicles.parquet``, ``timing.json``
        and SUMO's ``tripinfo.xml``; a temporary directory if not given.
    progress
        Show a progress bar of simulated time.

    Notes
    -----
    An interrupted run (Ctrl-C or an error) still writes what it has, with ``complete`` false.
    """
    import libsumo

    config = config.validated()
    traveltimes = traveltimes or TravelTimes.free_flow(network)
    clock = time.perf_counter()
    zones = region_rings(config.zones) if config.zones else None
    ctl = FleetController(network, config.operator, config.cell_m, zones=zones)
    ctl.check_fleet_fits(config.fleet, config.meso)
    tmp = tempfile.TemporaryDirectory(prefix="sumo-scaling-sim-") if out_dir is None else None
    out = Path(tmp.name if tmp is not None else out_dir)
    work = out / ".sumo"
    work.mkdir(parents=True, exist_ok=True)
    tripinfo = work / "tripinfo.xml"
    ledger, errors = RequestLedger(requests), ErrorLog()
    sumo = SumoTaxis(network, errors)
    least_s = traveltimes.least(config.begin_s, config.end_s, network)
    landmarks = write_landmarks(network, work / "landmarks.txt", least_s, ctl.served_edge)
    start_sumo(network, work, config, tripinfo, landmarks)
    outcome, sim_end, rebalancer = {"complete": True, "failure": ""}, config.begin_s, None
    try:
        fleet = FleetState(
            *sumo.insert_fleet(ctl, config.fleet, config.meso, config.seed), config.begin_s
        )
        dispatcher = Dispatcher(ledger, fleet, ctl, sumo, route_matrix, config)
        rebalancer = Rebalancer(ledger, fleet, ctl, sumo)
        with progress_bar(
            progress, f"simulate {traveltimes.name}", " s", int(config.end_s - config.begin_s)
        ) as bar:
            sim_end = _drive(
                network, config, traveltimes, driving, ctl, sumo, dispatcher, rebalancer, bar
            )
    except KeyboardInterrupt:
        outcome, sim_end = (
            {"complete": False, "failure": "interrupted"},
            libsumo.simulation.getTime(),
        )
    except (libsumo.TraCIException, libsumo.FatalTraCIError) as exc:
        outcome = {"complete": False, "failure": f"libsumo: {exc}"}
        errors.add(outcome["failure"])  # the error that ended the run counts too
        sim_end = libsumo.simulation.getTime()
    except BaseException:
        libsumo.close()
        raise
    try:
        libsumo.close()
    except Exception as exc:  # noqa: BLE001 - closing must not hide the results
        errors.add(f"close: {exc}")
    if landmarks is not None:
        landmarks.unlink(missing_ok=True)
    wall = time.perf_counter() - clock
    result = _results(
        network,
        ledger,
        rebalancer,
        errors,
        config,
        traveltimes.name,
        tripinfo,
        work,
        float(sim_end - config.begin_s),
        outcome,
    )
    result.wall_s = wall
    result.written = write_results(result, out, tripinfo)
    if tmp is not None:
        tmp.cleanup()
        result.written = {}
    return result


def _drive_s(
    t: float, tt: np.ndarray, driving: TravelTimes | None, speed_correction: float
) -> np.ndarray:
    """The seconds each edge is driven in at ``t``, where its routing time is ``tt``."""
    i = -1 if driving is None else driving.interval(t)
    return tt / speed_correction if i < 0 else driving.traveltime_s[i]


def _drive(network, config, traveltimes, driving, ctl, sumo, dispatcher, rebalancer, bar) -> float:
    """The main loop: SUMO steps of 1 s, the operator's batches and rebalancing; returns the
    time reached."""
    import libsumo

    begin, end, batch_s = config.begin_s, config.end_s, config.operator.batch_s
    horizon_s = config.operator.max_wait_s
    period_changes = traveltimes.changes(begin, end)
    # a pickup planned within ΔT_max of a change may be driven after it
    plan_changes = sorted({c for p in period_changes for c in (p, p - horizon_s) if c > begin})
    changes = set(period_changes)
    if driving is not None:
        changes |= set(driving.changes(begin, end))
    tt = traveltimes.at(begin, network)
    ctl.set_traveltimes(traveltimes.most(begin, begin + horizon_s, network))
    apply_traveltimes(network, tt, _drive_s(begin, tt, driving, config.speed_correction))
    new = dispatcher.ledger.release(begin + batch_s, sumo, ctl.served_edge, config.meso)
    next_batch, next_rebalance = begin + batch_s, begin + config.operator.rebalance_s
    t = begin
    while t < end:
        t += 1.0
        libsumo.simulationStep(t)
        bar.update(1)
        if plan_changes and t >= plan_changes[0]:  # reached, or stepped past
            plan_changes = [c for c in plan_changes if c > t]
            ctl.set_traveltimes(traveltimes.most(t, t + horizon_s, network))
        # the first step inserted the taxis and started SUMO's router: its times now
        if t in changes or t == begin + 1.0:
            tt = traveltimes.at(t, network)
            router = sumo.router_vehicle(dispatcher.fleet.ids)
            drive_s = _drive_s(t, tt, driving, config.speed_correction)
            apply_traveltimes(network, tt, drive_s, router)
        rebalancer.dispatch()
        dispatcher.watch_pickups(t)
        dispatcher.check_deadlines(t)
        if rebalancer.active:
            rebalancer.track()
        if t >= next_batch:
            later = dispatcher.batch(t, new)
            new = later + dispatcher.ledger.release(t + batch_s, sumo, ctl.served_edge, config.meso)
            next_batch += batch_s
        dispatcher.dispatch_deferred()
        if t >= next_rebalance:
            rebalancer.rebalance(t)
            next_rebalance += config.operator.rebalance_s
    return t


def _results(
    network, ledger, rebalancer, errors, config, name, tripinfo, work, simulated_s, outcome
):
    """Tables and KPIs from SUMO's outputs and the operator's ledger."""
    try:
        taxis, rides = read_tripinfo(tripinfo)
    except (OSError, ValueError, KeyError, SyntaxError) as exc:
        taxis, rides = empty_tripinfo()
        outcome = {
            "complete": False,
            "failure": outcome["failure"] or f"tripinfo unreadable: {exc}",
        }
    fleet_ids = taxi_ids(config.fleet)
    reposition_m = rebalancer.reposition_m if rebalancer is not None else np.zeros(config.fleet)
    requests = request_table(ledger, rides, network)
    vehicles = vehicle_table(taxis, rides, fleet_ids, reposition_m)
    counts = {
        "rebalancing_moves": rebalancer.moves if rebalancer is not None else 0,
        "teleports": read_teleports(work / "statistics.xml"),
    }
    kpis = kpi_dict(requests, vehicles, taxis, config, name, simulated_s, outcome, counts, errors)
    return SimulationResult(kpis, requests, vehicles, 0.0)
