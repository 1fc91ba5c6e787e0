"""The FleetPy export, loaded by FleetPy's own network class (skipped without FleetPy)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from synthetic import make_trips

from sumo_scaling.calibration.config import CalibrationConfig
from sumo_scaling.calibration.outputs import write_outputs
from sumo_scaling.calibration.pipeline import calibrate
from sumo_scaling.core.network import load_network
from sumo_scaling.core.routing import fastest_time_s
from sumo_scaling.core.weights import TravelTimes
from sumo_scaling.fleet.fleetpy import ExpandedGraph, export_fleetpy

FLEETPY = Path(
    os.environ.get("FLEETPY_DIR", Path(__file__).resolve().parents[2] / "shared/clients/FleetPy")
)


def _network_basic():
    if not (FLEETPY / "src" / "routing" / "NetworkBasic.py").is_file():
        pytest.skip(f"FleetPy not found at {FLEETPY} (set FLEETPY_DIR)")
    if str(FLEETPY) not in sys.path:
        sys.path.insert(0, str(FLEETPY))
    from src.routing.NetworkBasic import NetworkBasic

    return NetworkBasic


@pytest.fixture(scope="module")
def calibration(midtown_net, tmp_path_factory):
    """A midtown calibration over two periods with known factors (08:00-09:00)."""
    net = load_network(midtown_net)
    true = np.where(net.centroid_xy[:, 0] > np.median(net.centroid_xy[:, 0]), 2.0, 1.3)
    trips, _ = make_trips(midtown_net, true, 400, seed=7, spread_s=3500.0)
    d = tmp_path_factory.mktemp("fleetpy_cal")
    trips.to_csv(d / "trips.csv", index=False)
    config = CalibrationConfig(methods=("mfm", "ssm"), folds=0, jobs=1)
    cal = calibrate(midtown_net, d / "trips.csv", config)
    write_outputs(cal, d / "cal", plots=False)
    return d / "cal"


def test_fleetpy_loads_the_export_with_the_weight_files_times(calibration, tmp_path):
    network_basic = _network_basic()
    out = export_fleetpy(calibration, "ssm", tmp_path / "midtown_ssm", trips=True, fleets=(5, 9))
    net_file = json.loads((calibration / "summary.json").read_text())["network"]
    net = load_network(net_file)
    times = TravelTimes.from_weight_file(calibration / "weights_ssm.xml.gz", net)
    assert len(times.begin_s) == 2
    graph = ExpandedGraph.of(net)
    edges = pd.read_csv(out / "base" / "edges.csv")
    assert not edges.duplicated(["from_node", "to_node"]).any()  # one edge per node pair
    start, end = graph.start_node(graph.edge), graph.end_node(graph.edge)
    rng = np.random.default_rng(3)
    for row, (begin, stop) in enumerate(zip(times.begin_s, times.end_s)):
        nw = network_basic(str(out), scenario_time=int((begin + stop) / 2))
        fleetpy_s = np.array([nw.get_section_infos(int(a), int(b))[0] for a, b in zip(start, end)])
        np.testing.assert_array_equal(fleetpy_s, times.traveltime_s[row][graph.edge])
        # 100 fastest routes: FleetPy's Dijkstra against the project's on the same times
        o = rng.choice(graph.edge, 100)
        d = rng.choice(graph.edge, 100)
        ours = fastest_time_s(net, times.traveltime_s[row], o)[np.arange(100), d]
        theirs = np.array(
            [
                nw.return_travel_costs_1to1((int(a), None, None), (int(b), None, None))[1]
                for a, b in zip(graph.start_node(o), graph.end_node(d))
            ]
        )
        reachable = np.isfinite(ours)
        assert reachable.mean() > 0.9
        np.testing.assert_allclose(theirs[reachable], ours[reachable], rtol=5e-3)
    after = network_basic(str(out), scenario_time=int(times.end_s[-1]) + 60)
    free = [after.get_section_infos(int(a), int(b))[0] for a, b in zip(start[:50], end[:50])]
    np.testing.assert_allclose(free, net.free_flow_time_s[graph.edge[:50]])
    requests = pd.read_csv(out / "demand" / "requests.csv")
    assert len(requests) > 300 and requests.rq_time.is_monotonic_increasing
    assert requests[["start", "end"]].max().max() < graph.n_nodes
    constant = pd.read_csv(out / "scenarios" / "constant_config.csv", index_col=0).iloc[:, 0]
    start, step = int(constant["start_time"]), int(constant["time_step"])
    # FleetPy drops its first step's requests and switches times when its clock meets a folder
    assert start <= requests.rq_time.min() - step
    assert all((t - start) % step == 0 for t in times.begin_s) and start <= times.begin_s[0]
    scenarios = pd.read_csv(out / "scenarios" / "scenarios.csv")
    assert list(scenarios.op_fleet_composition) == ["sumo_scaling_taxi:5", "sumo_scaling_taxi:9"]


@pytest.mark.slow
def test_export_is_atomic_and_refuses_a_foreign_folder(calibration, tmp_path):
    out = tmp_path / "net"
    cmd = [sys.executable, "-m", "sumo_scaling.cli", "export", "fleetpy"]
    args = ["--calibration", calibration, "--method", "ssm", "--out", out]
    proc = subprocess.run([*cmd, *map(str, args)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    first = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    proc = subprocess.run([*cmd, *map(str, args)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr  # the same network may be exported again
    again = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert again == first
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    for bad, message in (
        (["--out", foreign], "already holds"),
        (["--method", "asm"], "no method 'asm' was calibrated there (it has mfm, ssm)"),
        (["--calibration", tmp_path], "not a calibration directory"),
        (["--method", "xyz"], "invalid choice"),
        (["--fleets", "0,5"], "--fleets expects positive whole numbers"),
        (["--install", tmp_path], "--install needs --trips"),
    ):
        opts = dict(zip(args[::2], args[1::2])) | dict(zip(bad[::2], bad[1::2]))
        flat = [str(v) for kv in opts.items() for v in kv]
        proc = subprocess.run([*cmd, *flat], capture_output=True, text=True)
        assert proc.returncode == 2, proc.stderr
        assert message in proc.stderr and "Traceback" not in proc.stderr
    assert (foreign / "notes.txt").read_text() == "mine" and len(list(foreign.iterdir())) == 1
    proc = subprocess.run(
        [*cmd, *map(str, args), "--trips", "--install", foreign], capture_output=True, text=True
    )
    assert proc.returncode == 2 and "is not a FleetPy folder" in proc.stderr, proc.stderr
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp folder left


def test_exported_graph_gives_the_project_fastest_paths(calibration, tmp_path):
    """Without FleetPy: Dijkstra over the exported nodes and edges equals the project's router."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    out = export_fleetpy(calibration, "mfm", tmp_path / "midtown_mfm")
    net = load_network(json.loads((calibration / "summary.json").read_text())["network"])
    graph = ExpandedGraph.of(net)
    times = TravelTimes.from_weight_file(calibration / "weights_mfm.xml.gz", net)
    edges = pd.read_csv(out / "base" / "edges.csv")
    nodes = pd.read_csv(out / "base" / "nodes.csv")
    assert len(nodes) == graph.n_nodes and set(edges.source_edge_id.dropna()) <= set(net.edge_id)
    period = pd.read_csv(out / str(int(times.begin_s[0])) / "edges_td_att.csv")
    tt = edges.set_index(["from_node", "to_node"]).travel_time
    tt.loc[list(zip(period.from_node, period.to_node))] = period.edge_tt.to_numpy()
    w = np.maximum(tt.to_numpy(), 1e-9)  # junctions without lanes: a weight of 0 is no edge
    g = sp.csr_matrix((w, (edges.from_node, edges.to_node)), shape=(graph.n_nodes,) * 2)
    o = graph.edge[:: max(1, len(graph.edge) // 40)]
    theirs = dijkstra(g, indices=graph.start_node(o))[:, graph.end_node(graph.edge)]
    ours = fastest_time_s(net, times.traveltime_s[0], o)[:, graph.edge]
    np.testing.assert_allclose(theirs, ours, rtol=1e-6)
