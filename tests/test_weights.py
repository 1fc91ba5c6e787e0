import subprocess
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pytest
from synthetic import make_trips

from sumo_scaling.calibration.config import CalibrationConfig
from sumo_scaling.calibration.outputs import write_outputs
from sumo_scaling.calibration.pipeline import calibrate
from sumo_scaling.core.network import load_network, sumo_binary
from sumo_scaling.core.weights import read_weight_file


@pytest.fixture(scope="module")
def slow_east(grid_net, tmp_path_factory):
    """Calibration of a grid whose eastern half is four times slower than free flow."""
    net = load_network(grid_net)
    true = np.where(net.centroid_xy[:, 0] > 450, 4.0, 1.0)
    trips, _ = make_trips(grid_net, true, 400, seed=11)
    d = tmp_path_factory.mktemp("slow_east")
    trips.to_csv(d / "trips.csv", index=False)
    cfg = CalibrationConfig(folds=0, jobs=1, cell_m=300.0)
    cal = calibrate(net, d / "trips.csv", cfg)
    write_outputs(cal, d / "out", plots=False)
    return cal, d


def _route(net_file, trips_file, out, weights=None):
    cmd = [
        sumo_binary("duarouter"),
        "-n",
        str(net_file),
        "--route-files",
        str(trips_file),
        "-o",
        str(out),
        "--no-step-log",
        "--ignore-errors",
        "false",
    ]
    if weights:
        cmd += ["--weight-files", str(weights)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "Warning" not in proc.stderr and "Error" not in proc.stderr, proc.stderr
    return {
        v.get("id"): v.find("route").get("edges") for v in ET.parse(out).getroot().iter("vehicle")
    }


def test_duarouter_accepts_weights_and_routes_change(grid_net, slow_east, tmp_path):
    cal, d = slow_east
    net = cal.network
    rng = np.random.default_rng(0)
    begin = cal.begin_s[0]
    lines = ["<routes>"]
    pairs = [(a, b) for a in range(net.n_edges) for b in range(net.n_edges) if a != b]
    for k, i in enumerate(rng.choice(len(pairs), 80, replace=False)):
        a, b = pairs[i]
        lines.append(
            f'  <trip id="t{k}" depart="{begin + k:.1f}" from="{net.edge_id[a]}" '
            f'to="{net.edge_id[b]}"/>'
        )
    lines.append("</routes>")
    trips_file = tmp_path / "t.trips.xml"
    trips_file.write_text("\n".join(lines))
    east = set(net.edge_id[net.centroid_xy[:, 0] > 450])

    def east_km(routes):
        return (
            sum(
                net.length_m[net.index([e])[0]]
                for r in routes.values()
                for e in r.split()
                if e in east
            )
            / 1000
        )

    free = _route(grid_net, trips_file, tmp_path / "free.rou.xml")
    for method in ("mfm", "ssm", "asm"):
        scaled = _route(
            grid_net,
            trips_file,
            tmp_path / f"{method}.rou.xml",
            d / "out" / f"weights_{method}.xml.gz",
        )
        assert scaled.keys() == free.keys()
        if method != "mfm":
            assert sum(free[k] != scaled[k] for k in free) >= 5, method
            # the slow half is avoided where it can be
            assert east_km(scaled) < 0.95 * east_km(free), method


def test_libsumo_loads_weights_into_adapted_traveltime(grid_net, slow_east):
    import libsumo

    cal, d = slow_east
    begins, ends, times = read_weight_file(d / "out" / "weights_ssm.xml.gz")
    np.testing.assert_allclose(begins, cal.begin_s)
    assert len(times[0]) == cal.network.n_edges
    libsumo.start(
        [
            sumo_binary("sumo"),
            "-n",
            str(grid_net),
            "--weight-files",
            str(d / "out" / "weights_ssm.xml.gz"),
            "--no-step-log",
            "--no-warnings",
        ]
    )
    try:
        t = float(begins[0]) + 10
        got = np.array([libsumo.edge.getAdaptedTraveltime(e, t) for e in cal.network.edge_id])
    finally:
        libsumo.close()
    want = np.array([times[0][e] for e in cal.network.edge_id])
    np.testing.assert_allclose(got, want, atol=1e-3)
    free = cal.network.free_flow_time_s
    east = cal.network.centroid_xy[:, 0] > 450
    assert np.median(got[east] / free[east]) > 3.0
    assert np.median(got[~east] / free[~east]) < 1.5


def test_rerun_gives_identical_bytes(grid_net, slow_east, tmp_path):
    cal, d = slow_east
    again = calibrate(cal.network, d / "trips.csv", cal.config)
    write_outputs(again, tmp_path / "again", plots=True)
    for name in (
        "weights_mfm.xml.gz",
        "weights_ssm.xml.gz",
        "weights_asm.xml.gz",
        "factors_ssm.parquet",
        "trips.parquet",
    ):
        assert (tmp_path / "again" / name).read_bytes() == (d / "out" / name).read_bytes(), name
    write_outputs(again, tmp_path / "again2", plots=True)
    for name in ("error_ranges.png", "map_ssm.png", "distances.png"):
        assert (tmp_path / "again" / name).read_bytes() == (tmp_path / "again2" / name).read_bytes()


def test_factor_table_agrees_with_the_weight_file_and_the_network(slow_east):
    cal, d = slow_east
    t = pd.read_parquet(d / "out" / "factors_ssm.parquet")
    assert list(t.columns) == [
        "edge_id",
        "period_begin_s",
        "factor",
        "traveltime_s",
        "speed_kmh",
        "observed",
        "cells",
    ]
    assert len(t) == cal.network.n_edges * len(cal.begin_s)
    begins, _, times = read_weight_file(d / "out" / "weights_ssm.xml.gz")
    in_file = [times[list(begins).index(b)][e] for b, e in zip(t.period_begin_s, t.edge_id)]
    np.testing.assert_allclose(t.traveltime_s, in_file, atol=5e-4)
    length = dict(zip(cal.network.edge_id, cal.network.length_m))
    np.testing.assert_allclose(t.speed_kmh / 3.6 * t.traveltime_s, t.edge_id.map(length))
    # the slow eastern half is four times slower than free flow, where routes observed it
    east = t.edge_id.isin(cal.network.edge_id[cal.network.centroid_xy[:, 0] > 450])
    assert t.factor[east & t.observed].median() > 3.0
    assert t.observed.any() and t.cells.str.len().min() > 0
