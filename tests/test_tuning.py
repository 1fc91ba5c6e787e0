"""Driving speeds tuned with SUMO in the loop, and the config for plain sumo (real SUMO)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from synthetic import geo_grid

from sumo_scaling.cli import main
from sumo_scaling.core.errors import InputError
from sumo_scaling.core.network import load_network
from sumo_scaling.core.weights import TravelTimes
from sumo_scaling.fleet.config import SimulationConfig
from sumo_scaling.fleet.replay import replay
from sumo_scaling.fleet.tuning import TuningOptions, tune_window

BEGIN = 8 * 3600.0


@pytest.fixture(scope="module")
def signal_grid(tmp_path_factory):
    """A 5 x 5 grid of 150 m blocks at 50 km/h with traffic lights at its junctions, and 300
    trips of at least four edges over one half hour whose calibrated times are 1.5 x free flow."""
    path = geo_grid(
        tmp_path_factory.mktemp("signals") / "grid.net.xml",
        number=5,
        length_m=150.0,
        netconvert_options=("--tls.guess", "true", "--tls.guess.threshold", "0"),
    )
    assert "<tlLogic" in path.read_text()
    net = load_network(path)
    rng = np.random.default_rng(0)
    xy = net.centroid_xy
    o, d = rng.integers(0, net.n_edges, (2, 2000))
    far = np.hypot(*(xy[o] - xy[d]).T) > 350
    o, d = o[far][:300], d[far][:300]
    requests = pd.DataFrame(
        {
            "request_id": [f"r{i}" for i in range(len(o))],
            "request_time_s": np.sort(BEGIN + rng.uniform(0, 1500, len(o))).round(),
            "origin": o,
            "origin_pos_m": 0.5 * net.length_m[o],
            "destination": d,
            "destination_pos_m": 0.5 * net.length_m[d],
            "distance_m": 0.0,
            "recorded_duration_s": 0.0,
        }
    )
    target = 1.5 * net.free_flow_time_s[None, :]
    tt = TravelTimes("x1.5", np.array([BEGIN]), np.array([BEGIN + 1800]), target)
    return net, requests, tt


def _edge_time_error(net, trips, target_s) -> float:
    """Relative gap between the inner edges' simulated and target times, over all passages."""
    return float(np.sum(trips.duration_s - target_s[trips.edge]) / np.sum(target_s[trips.edge]))


@pytest.mark.parametrize("meso", [True, False], ids=["meso", "micro"])
def test_tuned_speeds_bring_edge_and_trip_times_to_the_targets(signal_grid, tmp_path, meso):
    net, requests, tt = signal_grid
    config = SimulationConfig(fleet=1, begin_s=BEGIN, end_s=BEGIN + 1800, meso=meso)
    tuning = tune_window(net, requests, tt, config)
    period = tuning.periods[0]
    target = tt.traveltime_s[0]
    first, kept = (t[t.route_kind == "distance"] for t in (period.first, period.kept))
    # at the calibrated speeds SUMO is slower than the targets (signals, junctions, meso's
    # headways); tuned, the edges take their calibrated times, and so do the trips but for
    # the junction at the end of a trip's first edge, which SUMO adds whole and the calibrated
    # time counts by the share of the edge driven (micro)
    before = first.simulated_s.sum() / first.calibrated_s.sum()
    after = kept.simulated_s.sum() / kept.calibrated_s.sum()
    assert before > 1.08
    assert after == pytest.approx(1.0, abs=0.05 if meso else 0.08)
    again = replay(net, requests, tt, config, period.drive_s)
    assert _edge_time_error(net, again.attrs["traversals"], target) == pytest.approx(0, abs=0.05)
    assert _edge_time_error(net, first.attrs["traversals"], target) > 0.08
    if not meso:
        assert np.all(net.length_m / period.drive_s <= net.speed_mps * 1.5 + 1e-9)
    report = tuning.report()
    assert report["sumo_runs"] == len(period.rounds) <= 5
    assert report["rounds"][-1]["simulated_over_calibrated"] == pytest.approx(after, abs=1e-3)


def test_routes_take_what_an_edge_cannot_from_their_other_edges(signal_grid):
    """Half the edges, drawn at random, calibrated at free flow, which SUMO's signals do not
    allow in micro within the speed cap, the others at 2 x: the routes keep their calibrated
    times, the shortfall taken from their slower edges; edge by edge (a huge edge weight) they
    stay slow."""
    net, requests, _ = signal_grid
    factor = np.where(np.random.default_rng(1).random(net.n_edges) < 0.5, 1.0, 2.0)
    target = factor * net.free_flow_time_s
    tt = TravelTimes("mixed", np.array([BEGIN]), np.array([BEGIN + 1800]), target[None, :])
    config = SimulationConfig(fleet=1, begin_s=BEGIN, end_s=BEGIN + 1800, meso=False)
    ratio, over = {}, {}
    for weight in (TuningOptions.edge_weight, 1e6):
        options = TuningOptions(max_rounds=4, edge_weight=weight)
        period = tune_window(net, requests, tt, config, options).periods[0]
        for kind, trips in period.kept.groupby("route_kind"):
            ratio[weight, kind] = trips.simulated_s.sum() / trips.calibrated_s.sum()
        over[weight] = period.rounds[0]["edges_over_target"]
    assert over[TuningOptions.edge_weight] > 0.2 * net.n_edges
    # the fastest routes by the calibrated times run mostly on the fast edges, with less to
    # take from
    assert ratio[TuningOptions.edge_weight, "distance"] == pytest.approx(1.0, abs=0.05)
    for kind in ("distance", "fastest"):
        assert ratio[1e6, kind] > ratio[TuningOptions.edge_weight, kind] + 0.05


def test_vehroute_passages_sum_to_the_trip(signal_grid, tmp_path):
    net, requests, tt = signal_grid
    config = SimulationConfig(fleet=1, begin_s=BEGIN, end_s=BEGIN + 600, meso=True)
    trips = replay(net, requests, tt, config)
    passages = trips.attrs["traversals"]
    assert len(passages.edge) > 100
    assert np.all(passages.duration_s > 0)
    # a vehicle's passages follow its route: each edge is reached from the one before it
    pairs = set(zip(net.arc_from.tolist(), net.arc_to.tolist()))
    assert all(p in pairs for p in zip(passages.previous.tolist(), passages.edge.tolist()))


@pytest.fixture(scope="module")
def calibration(midtown_net, root, tmp_path_factory):
    out = tmp_path_factory.mktemp("cal") / "cal"
    trips = root / "scenarios" / "data" / "yellow_tripdata_2016-06-09_2105.csv"
    code = main(
        [
            "calibrate", "--net", str(midtown_net), "--trips", str(trips), "--out", str(out),
            "--methods", "mfm,asm", "--folds", "0", "--no-plots", "-q",
        ]
    )  # fmt: skip
    assert code == 0
    return out


def _sumo_config(calibration, out, *extra):
    return main(
        ["sumo-config", "--calibration", str(calibration), "--method", "asm", "--out", str(out)]
        + list(extra)
    )


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["--meso", "--micro"])
def test_sumo_config_drives_plain_sumo_at_the_calibrated_times(calibration, tmp_path, mode):
    out = tmp_path / "cfg"
    assert _sumo_config(calibration, out, mode, "-q") == 0
    report = json.loads((out / "replay.json").read_text())
    assert (out / "calibrated.sumocfg").is_file()
    assert set(report["files"]) >= {"calibrated.sumocfg", "speeds.add.xml.gz", "weights_asm.xml.gz"}
    assert ("signals.add.xml" in report["files"]) == (mode == "--micro")
    first, tuned = report["rounds"][0], report["rounds"][-1]
    check = report["config_check"]
    # plain `sumo -c` (no Python) drives the replayed trips as the tuning did: in meso at the
    # calibrated times
    assert check["arrived"] == check["trips"] > 20
    ratio = check["simulated_over_calibrated"]
    assert ratio == pytest.approx(tuned["simulated_over_calibrated"], abs=0.03)
    if mode == "--meso":
        assert ratio == pytest.approx(1.0, abs=0.05)
    assert (
        tuned["simulated_vs_calibrated"]["median_s"] < first["simulated_vs_calibrated"]["median_s"]
    )
    # the same inputs give the same bytes
    again = tmp_path / "again"
    assert _sumo_config(calibration, again, mode, "-q") == 0
    for name in report["files"] + ["replay.json"]:
        assert (again / name).read_bytes() == (out / name).read_bytes(), name


def test_sumo_config_bad_input_is_one_line(calibration, tmp_path, capsys):
    cases = [
        (["--method", "ssm"], "no method 'ssm' was calibrated"),
        (["--begin", "03:00", "--end", "04:00"], "no period between 03:00 and 04:00"),
    ]
    for extra, message in cases:
        args = ["sumo-config", "--calibration", str(calibration), "--out", str(tmp_path / "x")]
        code = main(args + (extra if "--method" in extra else ["--method", "asm", *extra]))
        err = capsys.readouterr().err.strip()
        assert code == 2 and message in err and len(err.splitlines()) == 1, err
    missing = tmp_path / "cal-without-asm"
    missing.mkdir()
    for f in calibration.iterdir():
        if f.name != "weights_asm.xml.gz":
            (missing / f.name).write_bytes(f.read_bytes())
    assert _sumo_config(missing, tmp_path / "y") == 2
    err = capsys.readouterr().err.strip()
    assert "asm weight file not found" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_a_sumo_failure_mid_tuning_is_one_line_and_writes_nothing(
    calibration, tmp_path, capsys, monkeypatch
):
    """Speeds SUMO refuses (negative) after the first round: SUMO's own message in one line,
    exit 1, and no OUT."""
    import sumo_scaling.fleet.tuning as tuning

    monkeypatch.setattr(tuning, "drive_for_s", lambda network, *args: -network.free_flow_time_s)
    out = tmp_path / "cfg"
    assert _sumo_config(calibration, out, "--meso", "-q") == 1
    err = capsys.readouterr().err.strip()
    assert "SUMO failed replaying" in err and "Departure speed" in err, err
    assert len(err.splitlines()) == 1
    assert not out.exists() and not list(tmp_path.glob(".cfg.*"))


def test_tuning_options_name_the_bad_field():
    with pytest.raises(InputError, match="edge_weight must be positive, got 0"):
        TuningOptions(edge_weight=0.0).validated()
    with pytest.raises(InputError, match="max_rounds must be at least 1"):
        TuningOptions(max_rounds=0).validated()
