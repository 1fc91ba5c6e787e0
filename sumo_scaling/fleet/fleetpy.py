"""A calibration as FleetPy input: its network folder with one travel-time folder per period,
and optionally the calibration's trips as FleetPy requests with a scenario of the paper's
operator. FleetPy reads these files; the package does not depend on it.

FleetPy allows one edge per node pair and lets routes turn freely at nodes. The export is
therefore edge-expanded: every passenger edge ``e`` of the SUMO network becomes a FleetPy edge
from node ``2k`` (its start) to node ``2k + 1`` (its end), ``k`` its rank among the exported
edges, and every SUMO connection becomes a FleetPy edge from the end of one edge to the start of
the next, with the length and time of the junction lanes it crosses. SUMO's parallel edges then
have nodes of their own, its turn restrictions hold, and FleetPy's fastest paths are the
project's (:func:`~sumo_scaling.core.routing.fastest_time_s`).
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyproj

from ..core.clock import seconds_of_day
from ..core.errors import InputError, require_file
from ..core.network import Network
from ..core.results import CalibrationResult
from ..core.weights import TravelTimes
from .config import OperatorParams, SimulationConfig
from .operator import MAX_CANDIDATES

EDGE_TIMES_FILE = "edges_td_att.csv"
DEMAND_FILE = "requests.csv"
VEHICLE_TYPE = "sumo_scaling_taxi"
INITIAL_DISTRIBUTION_FILE = "even.csv"


@dataclass(frozen=True)
class ExpandedGraph:
    """The edge-expanded graph of a network's passenger edges (see the module's text).

    ``edge``: the network edge of each exported edge (edge ``k`` runs from node ``2k`` to
    ``2k + 1``); ``arc_from``, ``arc_to``: the exported rank of each connection's two edges;
    ``arc``: the connection's row in the network's arrays.
    """

    edge: np.ndarray
    arc_from: np.ndarray
    arc_to: np.ndarray
    arc: np.ndarray

    @classmethod
    def of(cls, network: Network) -> ExpandedGraph:
        edge = np.flatnonzero(network.passenger)
        rank = np.full(network.n_edges, -1, np.int64)
        rank[edge] = np.arange(len(edge))
        arc = np.flatnonzero((rank[network.arc_from] >= 0) & (rank[network.arc_to] >= 0))
        return cls(edge, rank[network.arc_from[arc]], rank[network.arc_to[arc]], arc)

    @property
    def n_nodes(self) -> int:
        return 2 * len(self.edge)

    def start_node(self, edge: np.ndarray) -> np.ndarray:
        """FleetPy node at the start of network edges (-1 for an edge not exported)."""
        return self._node(edge, 0)

    def end_node(self, edge: np.ndarray) -> np.ndarray:
        return self._node(edge, 1)

    def _node(self, edge: np.ndarray, end: int) -> np.ndarray:
        k = np.searchsorted(self.edge, edge)
        found = (k < len(self.edge)) & (self.edge[np.minimum(k, len(self.edge) - 1)] == edge)
        return np.where(found, 2 * k + end, -1)


def crs_text(network: Network) -> str:
    """The network's projection for ``crs.info``: ``EPSG:n`` where one matches, else its proj
    string."""
    crs = pyproj.CRS.from_user_input(network.proj_parameter)
    code = crs.to_epsg()
    return f"EPSG:{code}" if code else network.proj_parameter


def node_table(network: Network, graph: ExpandedGraph) -> pd.DataFrame:
    """``base/nodes.csv``: edge starts and ends in the projection of ``crs.info``."""
    first = network.shape_start[graph.edge]
    last = network.shape_start[graph.edge + 1] - 1
    xy = np.empty((graph.n_nodes, 2))
    xy[0::2], xy[1::2] = network.shape_xy[first], network.shape_xy[last]
    xy -= np.asarray(network.net_offset)
    return pd.DataFrame(
        {
            "node_index": np.arange(graph.n_nodes),
            "is_stop_only": 0,
            "pos_x": xy[:, 0],
            "pos_y": xy[:, 1],
        }
    )


def edge_table(network: Network, graph: ExpandedGraph) -> pd.DataFrame:
    """``base/edges.csv``: the network's edges at free flow, then the junction connections."""
    k = np.arange(len(graph.edge))
    return pd.DataFrame(
        {
            "from_node": np.concatenate([2 * k, 2 * graph.arc_from + 1]),
            "to_node": np.concatenate([2 * k + 1, 2 * graph.arc_to]),
            "distance": np.concatenate(
                [network.length_m[graph.edge], network.arc_via_length_m[graph.arc]]
            ),
            "travel_time": np.concatenate(
                [network.free_flow_time_s[graph.edge], network.arc_via_time_s[graph.arc]]
            ),
            "source_edge_id": np.concatenate(
                [network.edge_id[graph.edge], np.full(len(graph.arc), "")]
            ),
        }
    )


def edge_times_table(graph: ExpandedGraph, traveltime_s: np.ndarray) -> pd.DataFrame:
    """``edges_td_att.csv`` of one period: every exported edge's time (junctions keep theirs)."""
    k = np.arange(len(graph.edge))
    return pd.DataFrame(
        {"from_node": 2 * k, "to_node": 2 * k + 1, "edge_tt": traveltime_s[graph.edge]}
    )


def period_folders(times: TravelTimes) -> list[tuple[int, int]]:
    """(folder name in seconds, interval row or -1 for free flow) in time order: each period's
    begin, and free flow at an end that no period begins at."""
    begins = np.rint(times.begin_s).astype(np.int64)
    if len(np.unique(begins)) != len(begins) or not np.allclose(begins, times.begin_s):
        raise InputError(f"{times.name}: period begins must be distinct whole seconds")
    folders = dict(zip(begins.tolist(), range(len(begins))))
    for end in np.rint(times.end_s).astype(np.int64).tolist():
        folders.setdefault(end, -1)
    return sorted(folders.items())


def write_network(
    network: Network,
    times: TravelTimes,
    out_dir: str | Path,
    extra=None,
    graph: ExpandedGraph | None = None,
) -> Path:
    """Write a FleetPy network folder for ``times`` at ``out_dir``, whole or not at all.

    An existing ``out_dir`` is replaced only when it is empty or holds an export of this same
    network (the same ``base/edges.csv``). ``extra(tmp_dir)`` may add files before the folder
    is moved into place; ``graph``: the network's, if the caller has it.
    """
    out = Path(out_dir)
    graph = graph or ExpandedGraph.of(network)
    edges = edge_table(network, graph)
    edges_csv = edges.to_csv(index=False, lineterminator="\n")
    _check_replaceable(out, edges_csv)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        base = tmp / "base"
        base.mkdir()
        node_table(network, graph).to_csv(base / "nodes.csv", index=False, lineterminator="\n")
        (base / "edges.csv").write_text(edges_csv, encoding="utf-8")
        (base / "crs.info").write_text(crs_text(network), encoding="utf-8")
        for name, row in period_folders(times):
            tt = network.free_flow_time_s if row < 0 else times.traveltime_s[row]
            folder = tmp / str(name)
            folder.mkdir()
            edge_times_table(graph, tt).to_csv(
                folder / EDGE_TIMES_FILE, index=False, lineterminator="\n"
            )
        if extra is not None:
            extra(tmp)
        _move_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _check_replaceable(out: Path, edges_csv: str) -> None:
    if not out.exists():
        return
    if not out.is_dir():
        raise InputError(f"{out} exists and is not a folder")
    if not any(out.iterdir()):
        return
    old = out / "base" / "edges.csv"
    if not old.is_file() or old.read_text(encoding="utf-8") != edges_csv:
        raise InputError(
            f"{out} already holds something other than an export of this network; "
            "choose another --out or remove it"
        )


def _move_into_place(tmp: Path, out: Path) -> None:
    """Rename ``tmp`` to ``out``, an older ``out`` first moved aside and then removed."""
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        out.rename(old)
    tmp.rename(out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def calibration_requests(network: Network, trips: pd.DataFrame, pool: str) -> pd.DataFrame:
    """A calibration's trip table as requests of the fleet's layout (``request_time_s``,
    ``origin``, ``origin_pos_m``, ``destination``, ``destination_pos_m``), timed by the
    pickup's second of the simulated day (``pool`` as in the calibration)."""
    second, _ = seconds_of_day(trips.pickup_time.to_numpy(), pool)
    return pd.DataFrame(
        {
            "request_time_s": second.astype(float),
            "origin": network.index(trips.origin_edge.to_numpy()),
            "origin_pos_m": trips.origin_pos_m.to_numpy(),
            "destination": network.index(trips.destination_edge.to_numpy()),
            "destination_pos_m": trips.destination_pos_m.to_numpy(),
        }
    )


def request_table(network: Network, graph: ExpandedGraph, requests: pd.DataFrame) -> pd.DataFrame:
    """FleetPy requests (``rq_time,start,end,request_id``) of requests in the fleet's layout
    (see :func:`calibration_requests`), in time order; pickup and drop-off go to the nearer end
    of their edge. Requests before the simulated day, or whose two ends meet, are left out."""
    o, d = requests.origin.to_numpy(), requests.destination.to_numpy()
    at_start_o = requests.origin_pos_m.to_numpy() < network.length_m[o] / 2
    at_start_d = requests.destination_pos_m.to_numpy() < network.length_m[d] / 2
    start = np.where(at_start_o, graph.start_node(o), graph.end_node(o))
    end = np.where(at_start_d, graph.start_node(d), graph.end_node(d))
    second = requests.request_time_s.to_numpy()
    keep = np.flatnonzero((second >= 0) & (start >= 0) & (end >= 0) & (start != end))
    keep = keep[np.argsort(second[keep], kind="stable")]
    return pd.DataFrame(
        {
            "rq_time": np.floor(second[keep]).astype(np.int64),
            "start": start[keep],
            "end": end[keep],
            "request_id": np.arange(len(keep)),
        }
    )


def initial_distribution_table(network: Network, graph: ExpandedGraph) -> pd.DataFrame:
    """Taxis start evenly over the starts of the edges in the network's main strongly connected
    part, from where every other such edge can be reached (as the fleet's operator places them)."""
    edges = graph.edge[network.main_component[graph.edge]]
    nodes = graph.start_node(edges)
    return pd.DataFrame({"node_index": nodes, "probability": 1.0 / len(nodes)})


def vehicle_type_table(op: OperatorParams) -> pd.DataFrame:
    """A one-seat taxi (no pooling) with the operator's costs in cents, as FleetPy's
    ``key,value`` vehicle file."""
    rows = {
        "vtype_name_full": VEHICLE_TYPE,
        "maximum_passengers": 1,
        "daily_fix_cost [cent]": round(op.cost_per_vehicle_day * 100),
        "per_km_cost [cent]": round(op.cost_per_km * 100),
        "battery_size [kWh]": 50,
        "range [km]": 100000,
    }
    return pd.DataFrame({"key": list(rows), "value": list(rows.values())})


def scenario_begin(times: TravelTimes, first_s: int, step_s: int) -> int:
    """FleetPy's start time: a step before the first request (FleetPy drops the requests of its
    first step), at a travel-time folder's time or, before any, on a step.

    FleetPy switches travel times only when its clock, stepping from the start, meets a
    folder's time, so folder times must be multiples of the step.
    """
    folders = [t for t, _ in period_folders(times)]
    if any(t % step_s for t in folders):
        raise InputError(
            f"{times.name}: FleetPy's step of {step_s} s must divide every period begin and end"
        )
    latest = first_s - step_s
    return max((t for t in folders if t <= latest), default=latest // step_s * step_s)


def scenario_tables(
    name: str,
    begin_s: int,
    end_s: int,
    fleets: list[int],
    op: OperatorParams,
    network_type: str = "NetworkBasic",
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """FleetPy's constant config and scenario table: the paper's operator where FleetPy has
    an equivalent, one scenario per fleet size.

    Immediate insertion without pooling, on the requests of each batch (FleetPy's time step),
    among the nearest vehicles as many as the fleet's operator considers; the maximum wait,
    fares and costs. FleetPy's repositioning modules all need a commercial solver, so there is
    none (``op_repo_timestep`` says how often it would run)."""
    constant = {
        "sim_env": "ImmediateDecisionsSimulation",
        "network_type": network_type,
        "network_name": name,
        "demand_name": name,
        "random_seed": 0,
        "start_time": begin_s,
        "end_time": end_s,
        "time_step": int(op.batch_s),
        "route_output_flag": False,
        "replay_flag": False,
        "nr_mod_operators": 1,
        "rq_type": "BasicRequest",
        "user_max_decision_time": 0,
        "op_module": "PoolingIRSOnly",
        "op_rh_immediate_max_routes": MAX_CANDIDATES,
        "op_init_veh_distribution": INITIAL_DISTRIBUTION_FILE,
        "op_min_wait_time": 0,
        "op_max_wait_time": int(op.max_wait_s),
        "op_max_detour_time_factor": 100,
        "op_const_boarding_time": 0,
        "op_add_boarding_time": 0,
        "op_base_fare": round(op.fare_per_request * 100),
        "op_distance_fare": op.fare_per_km * 100 / 1000,
        "op_time_fare": 0,
        "op_min_standard_fare": 0,
        "op_vr_control_func_dict": "func_key:total_system_time",
        "op_reoptimisation_timestep": int(op.batch_s),
        "op_repo_timestep": int(op.rebalance_s),
    }
    constant_table = pd.DataFrame(
        {"Input_Parameter_Name": list(constant), "Parameter_Value": list(constant.values())}
    )
    scenarios = pd.DataFrame(
        {
            "scenario_name": [f"{name}_{n}" for n in fleets],
            "rq_file": DEMAND_FILE,
            "op_fleet_composition": [f"{VEHICLE_TYPE}:{n}" for n in fleets],
        }
    )
    return constant_table, scenarios


def calibration_network(cal: CalibrationResult, net_file: str | Path | None = None) -> Network:
    """The network a calibration was fitted on, or ``net_file``."""
    from ..core.network import load_network

    net_file = net_file or cal.network_file
    if net_file is None:
        raise InputError("the calibration's summary.json names no network; give --net")
    if not Path(net_file).is_file():
        raise InputError(f"network file {net_file} not found; give --net")
    return load_network(net_file)


def export_fleetpy(
    calibration_dir: str | Path,
    method: str,
    out_dir: str | Path,
    trips: bool = False,
    net_file: str | Path | None = None,
    fleets: tuple[int, ...] = (SimulationConfig.fleet,),
    operator: OperatorParams = OperatorParams(),
    drain_s: float = SimulationConfig.drain_s,
    network_type: str = "NetworkBasic",
) -> Path:
    """Write a calibration's ``method`` times as a FleetPy network folder at ``out_dir``; with
    ``trips``, its trips as the requests of a FleetPy scenario (see :func:`write_fleetpy`)."""
    cal = CalibrationResult.load(calibration_dir)
    network = calibration_network(cal, net_file)
    times = TravelTimes.from_weight_file(cal.weight_file(method), network)
    requests = None
    if trips:
        trip_table = require_file(cal.trips_file, "calibration trips")
        pool = cal.summary.get("config", {}).get("pool", "none")
        requests = calibration_requests(network, pd.read_parquet(trip_table), pool)
    return write_fleetpy(network, times, out_dir, requests, fleets, operator, drain_s, network_type)


def write_fleetpy(
    network: Network,
    times: TravelTimes,
    out_dir: str | Path,
    requests: pd.DataFrame | None = None,
    fleets: tuple[int, ...] = (SimulationConfig.fleet,),
    operator: OperatorParams = OperatorParams(),
    drain_s: float = SimulationConfig.drain_s,
    network_type: str = "NetworkBasic",
) -> Path:
    """A FleetPy network folder of ``times``, and with ``requests`` (the fleet's layout, see
    :func:`calibration_requests`) a scenario to run them.

    The scenario adds ``demand/requests.csv``, ``vehicles/`` (a one-seat taxi type),
    ``fleetctrl/`` (the taxis' initial spread) and ``scenarios/`` (constant config and one
    scenario per fleet size, from :func:`scenario_begin` to ``drain_s`` after the last request,
    routed by FleetPy's ``network_type``: ``NetworkBasicCpp`` once FleetPy's
    C++ router is compiled, which Manhattan-sized networks need). In a FleetPy
    tree they go under ``data/demand/NAME/matched/NAME/``, ``data/vehicles/``,
    ``data/fleetctrl/initial_vehicle_distribution/NAME/`` and ``studies/NAME/scenarios/``, with
    ``NAME`` the folder's name (:func:`install_into` puts them there).
    """
    out = Path(out_dir)
    if requests is None:
        return write_network(network, times, out)
    graph = ExpandedGraph.of(network)
    table = request_table(network, graph, requests)
    if table.empty:
        raise InputError("no requests fall on the simulated day")
    begin = scenario_begin(times, int(table.rq_time.min()), int(operator.batch_s))
    end = int(table.rq_time.max() + drain_s)
    constant, scenarios = scenario_tables(
        out.name, begin, end, list(fleets), operator, network_type
    )
    files = (
        ("demand", table, DEMAND_FILE),
        ("vehicles", vehicle_type_table(operator), f"{VEHICLE_TYPE}.csv"),
        ("fleetctrl", initial_distribution_table(network, graph), INITIAL_DISTRIBUTION_FILE),
        ("scenarios", constant, "constant_config.csv"),
        ("scenarios", scenarios, "scenarios.csv"),
    )

    def extra(tmp: Path) -> None:
        for sub, frame, name in files:
            (tmp / sub).mkdir(exist_ok=True)
            header = sub != "vehicles"
            frame.to_csv(tmp / sub / name, index=False, header=header, lineterminator="\n")

    return write_network(network, times, out, extra, graph)


def install_into(export_dir: str | Path, fleetpy_dir: str | Path) -> dict[str, Path]:
    """Copy an export (with its trips) into a FleetPy tree where FleetPy looks for each part;
    returns the scenario files to give FleetPy's ``run_scenarios``."""
    src, root = Path(export_dir), Path(fleetpy_dir)
    name = src.name
    if not (root / "src" / "FleetSimulationBase.py").is_file():
        raise InputError(f"{root} is not a FleetPy folder (no src/FleetSimulationBase.py)")
    if not (src / "scenarios" / "constant_config.csv").is_file():
        raise InputError(f"{src} holds no scenario; export it with --trips")
    data = root / "data"
    places = {
        src: data / "networks" / name,
        src / "demand": data / "demand" / name / "matched" / name,
        src / "vehicles": data / "vehicles",
        src / "fleetctrl": data / "fleetctrl" / "initial_vehicle_distribution" / name,
        src / "scenarios": root / "studies" / name / "scenarios",
    }
    for source, target in places.items():
        shutil.copytree(source, target, dirs_exist_ok=True)
    scenarios = places[src / "scenarios"]
    return {
        "constant_config": scenarios / "constant_config.csv",
        "scenarios": scenarios / "scenarios.csv",
    }
