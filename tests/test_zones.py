"""Zone-level trips: TLC's layouts, the taxi zone map, placing trips in their zones, evaluate."""

import json
import zipfile
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from synthetic import make_trips, quadrant_zones

from sumo_scaling.calibration.config import CalibrationConfig
from sumo_scaling.calibration.outputs import write_outputs
from sumo_scaling.calibration.pipeline import calibrate
from sumo_scaling.calibration.zone_times import ZonePairRoutes, zone_times_table
from sumo_scaling.cli import main
from sumo_scaling.core.errors import InputError
from sumo_scaling.core.geojson import inside_rings
from sumo_scaling.core.layouts import LAYOUTS, detect_layout, resolve_layout
from sumo_scaling.core.network import load_network
from sumo_scaling.core.placement import PlacementOptions, place_trips
from sumo_scaling.core.trips import TripFilter, file_header, read_trips
from sumo_scaling.core.zone_placement import points_for
from sumo_scaling.core.zones import TLC_ZONES, load_zone_map, zone_level_records
from sumo_scaling.fleet.fleetpy import export_fleetpy
from sumo_scaling.fleet.requests import build_requests

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "scenarios" / "data"
TLC_ZIP = ROOT / "nets" / "nyc-taxi-zones" / "taxi_zones.zip"


@pytest.mark.parametrize(
    "name, layout",
    [
        ("yellow_tripdata_2016-06-09_2105.csv", "tlc-yellow-2015"),
        ("yellow_tripdata_2013-01_head.csv", "tlc-yellow-2010"),
        ("yellow_tripdata_2020-01_head.csv", "tlc-yellow-zones"),
        ("green_tripdata_2024-01.parquet", "tlc-green-zones"),
    ],
)
def test_real_files_layouts_are_recognised(name, layout):
    assert detect_layout(file_header(DATA / name)).name == layout


@pytest.mark.parametrize(
    "header, layout",
    [
        (
            "vendor_name,Trip_Pickup_DateTime,Trip_Dropoff_DateTime,Passenger_Count,Trip_Distance,"
            "Start_Lon,Start_Lat,Rate_Code,store_and_forward,End_Lon,End_Lat",
            "tlc-yellow-2009",
        ),
        (
            "vendor_id, pickup_datetime, dropoff_datetime, passenger_count, trip_distance,"
            " pickup_longitude, pickup_latitude, rate_code, store_and_fwd_flag,"
            " dropoff_longitude, dropoff_latitude",
            "tlc-yellow-2010",
        ),
        (
            "VendorID,lpep_pickup_datetime,Lpep_dropoff_datetime,Store_and_fwd_flag,RateCodeID,"
            "Pickup_longitude,Pickup_latitude,Dropoff_longitude,Dropoff_latitude,"
            "Passenger_count,Trip_distance",
            "tlc-green-2013",
        ),
        (
            "hvfhs_license_num,dispatching_base_num,originating_base_num,request_datetime,"
            "on_scene_datetime,pickup_datetime,dropoff_datetime,PULocationID,DOLocationID,"
            "trip_miles,trip_time,base_passenger_fare",
            "tlc-fhvhv",
        ),
        (
            "dispatching_base_num,pickup_datetime,dropOff_datetime,PUlocationID,DOlocationID,"
            "SR_Flag,Affiliated_base_number",
            "tlc-fhv",
        ),
    ],
)
def test_every_layout_is_recognised_from_its_header(header, layout):
    found = detect_layout(header.split(","))
    assert found.name == layout
    assert found.zones == ("LocationID" in header or "locationID" in header)


def test_explicit_columns_win_over_the_detected_layout():
    header = ["tpep_pickup_datetime", "tpep_dropoff_datetime", "trip_distance", "PU", "DO"]
    layout, mapping = resolve_layout("f.csv", header, {"pickup_zone": "PU", "dropoff_zone": "DO"})
    assert layout.zones and mapping["pickup_zone"] == "PU" and "pickup_lon" not in mapping
    with pytest.raises(InputError, match="f.csv: missing column.*'PULocationID'.*tlc-yellow-zones"):
        resolve_layout("f.csv", header)
    with pytest.raises(InputError, match="unknown trip field"):
        resolve_layout("f.csv", header, {"fare": "x"})


def test_leading_spaces_of_2014_headers_are_read(manhattan_net, tmp_path):
    net = load_network(manhattan_net)
    raw = pd.read_csv(DATA / "yellow_tripdata_2013-01_head.csv", dtype=str)
    spaced = tmp_path / "yellow_tripdata_2014-01.csv"
    raw.rename(columns=lambda c: f" {c}").to_csv(spaced, index=False)
    a, da = read_trips(DATA / "yellow_tripdata_2013-01_head.csv", net)
    b, db = read_trips(spaced, net)
    assert len(a) > 700 and b.attrs["layout"].name == "tlc-yellow-2010"
    pd.testing.assert_frame_equal(a, b)
    assert da == db


def test_mixed_layouts_in_one_glob_are_one_clear_error(manhattan_net, tmp_path):
    net = load_network(manhattan_net)
    for name in ("yellow_tripdata_2016-06-09_2105.csv", "yellow_tripdata_2020-01_head.csv"):
        (tmp_path / name).write_bytes((DATA / name).read_bytes())
    with pytest.raises(InputError, match="2020-01_head.csv is of the layout tlc-yellow-zones"):
        read_trips(str(tmp_path / "yellow_*.csv"), net)


def test_tlc_shapefile_zip_reprojects_onto_the_geojson_zones():
    geo = load_zone_map(TLC_ZONES)
    shp = load_zone_map(TLC_ZIP, "OBJECTID")  # TLC's zip carries LocationID 56 and 103 twice
    assert list(geo.ids) == list(range(1, 264)) and list(shp.ids) == list(range(1, 264))
    assert load_zone_map(TLC_ZIP).merged == (56, 103)
    rng = np.random.default_rng(1)
    lon, lat = rng.uniform(-74.03, -73.90, 5000), rng.uniform(40.68, 40.88, 5000)
    a, b = geo.zone_of(lon, lat), shp.zone_of(lon, lat)
    assert (a >= 0).sum() > 2500
    assert np.mean(a == b) > 0.999  # the same polygons to within their borders' rounding


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("z.txt", "x", "must be GeoJSON"),
        ("z.geojson", "{not json", "is not valid GeoJSON"),
        ("z.geojson", '{"type": "FeatureCollection", "features": []}', "holds no Polygon"),
        ("z.geojson", "ID", "feature 0 has no property 'LocationID'"),
        ("z.geojson", "ABC", "feature 0's LocationID is 'A1', not an integer"),
        ("z.zip", "not a zip", "not a readable zip"),
    ],
)
def test_bad_zone_files_are_one_line_errors(tmp_path, name, content, message):
    ring = [[-74.0, 40.7], [-73.99, 40.7], [-73.99, 40.71], [-74.0, 40.7]]
    feature = {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]}}
    if content == "ID":
        content = json.dumps({"type": "FeatureCollection", "features": [feature]})
    elif content == "ABC":
        feature["properties"] = {"LocationID": "A1"}
        content = json.dumps({"type": "FeatureCollection", "features": [feature]})
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(InputError, match=message):
        load_zone_map(path)
    with pytest.raises(InputError, match="zone file not found"):
        load_zone_map(tmp_path / "missing.geojson")


def test_zip_without_a_shapefile_is_an_error(tmp_path):
    path = tmp_path / "zones.zip"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("readme.txt", "no shapes")
    with pytest.raises(InputError, match="expected one .shp in the zip"):
        load_zone_map(path)


@pytest.fixture(scope="module")
def grid_zone_trips(grid_net, tmp_path_factory):
    """Coordinate trips on the grid with known factors, their zone-level version and the
    quadrant zone map."""
    tmp = tmp_path_factory.mktemp("zones")
    net = load_network(grid_net)
    factor = np.where(net.centroid_xy[:, 0] < np.median(net.centroid_xy[:, 0]), 1.3, 2.2)
    trips, net = make_trips(grid_net, factor, 300, seed=11, spread_s=1500.0)
    zones_file = quadrant_zones(net, tmp / "quadrants.geojson")
    zones = load_zone_map(zones_file)
    coords = tmp / "coords.csv"
    trips.drop(columns="true_duration_s").to_csv(coords, index=False)
    zone_csv = tmp / "zones.csv"
    zone_level_records(trips, zones).to_csv(zone_csv, index=False)
    return {"net": net, "zones": zones, "coords": coords, "zone_csv": zone_csv, "factor": factor}


def test_distance_placement_puts_ends_in_their_zones_at_the_meter(grid_zone_trips):
    g = grid_zone_trips
    net, zones = g["net"], g["zones"]
    trips, dropped = read_trips(g["zone_csv"], net)
    assert trips.attrs["layout"].name == "tlc-yellow-zones"
    points = points_for(net, zones, 16)
    placed = {}
    for how in ("distance", "uniform", "centroid"):
        d = Counter(dropped)
        placed[how] = place_trips(net, trips, d, PlacementOptions(zone_placement=how), zones=points)
    p = placed["distance"]
    assert len(p.trips) > 0.9 * len(trips)
    for end in ("pickup", "dropoff"):
        for zone_id, rings in zip(zones.ids, zones.rings):
            rows = p.trips[f"{end}_zone"].to_numpy() == zone_id
            lon, lat = p.trips[f"{end}_lon"][rows], p.trips[f"{end}_lat"][rows]
            assert inside_rings(rings, lon, lat).all()
    gap = np.abs(p.trips.network_distance_m - p.trips.distance_m)
    assert np.quantile(gap, 0.9) <= 100.0 and gap.max() <= 500.0
    uniform_gap = np.abs(
        placed["uniform"].trips.network_distance_m - placed["uniform"].trips.distance_m
    )
    assert np.median(uniform_gap) > 3 * np.median(gap)
    # the draw is the trip's own: placing a part of the trips gives each the same ends
    part = trips.iloc[::3].reset_index(drop=True)
    q = place_trips(net, part, Counter(), PlacementOptions(), zones=points)
    whole = p.trips.set_index("source_row").loc[q.trips.source_row]
    assert (whole.origin_edge.to_numpy() == q.trips.origin_edge.to_numpy()).all()
    np.testing.assert_array_equal(whole.destination_pos_m.to_numpy(), q.trips.destination_pos_m)
    # trips alike draw alike: copies of the trips at other rows take the same ends...
    twins = trips.assign(source_row=trips.source_row + 10**9)
    t = place_trips(net, twins, Counter(), PlacementOptions(), zones=points).trips
    assert (t.origin_edge.to_numpy() == p.trips.origin_edge.to_numpy()).all()
    # ...unless each trip draws its own
    own = place_trips(net, twins, Counter(), PlacementOptions(zone_draw_m=0.0), zones=points).trips
    first = p.trips.set_index("source_row").origin_edge.loc[own.source_row - 10**9]
    assert (first.to_numpy() != own.origin_edge.to_numpy()).mean() > 0.3


def test_zone_level_calibration_finds_the_slow_half(grid_zone_trips):
    """East of the grid's middle the edges are 2.2x free flow, west 1.3x: a calibration from
    the zone-level file (RSM) gives the east clearly higher factors, as the coordinates do."""
    g = grid_zone_trips
    config = CalibrationConfig(methods=("mfm", "rsm"), folds=0)
    east = g["factor"] > 2
    means = {}
    for name, source in (("zones", g["zone_csv"]), ("coords", g["coords"])):
        cal = calibrate(g["net"], source, config, zones=g["zones"])
        x, seen = cal.factors["rsm"][0], cal.observed[0]
        means[name] = (x[seen & east].mean(), x[seen & ~east].mean())
    assert cal.summary["layout"]["name"] == "tlc-yellow-2015"
    east_z, west_z = means["zones"]
    assert east_z > west_z + 0.4
    assert abs(east_z - means["coords"][0]) < 0.35 and abs(west_z - means["coords"][1]) < 0.35


def test_zone_drops_are_counted_by_reason(grid_zone_trips, tmp_path):
    g = grid_zone_trips
    rows = pd.read_csv(g["zone_csv"], dtype={"PULocationID": object}).head(12)
    rows.loc[0, "PULocationID"] = 264  # TLC's unknown
    rows.loc[1, "DOLocationID"] = 265
    rows.loc[2, "PULocationID"] = 77  # not of the map
    rows.loc[3, "trip_distance"] = 0.0  # speed 0
    rows.loc[4, "trip_distance"] = -1.0
    rows.loc[5, "trip_distance"] = np.nan
    rows.loc[6, "trip_distance"] = 9.0  # far longer than any route between the zones
    rows.loc[6, "tpep_dropoff_datetime"] = "2016-06-09 09:30:00"
    rows.loc[7, "PULocationID"] = "one"
    path = tmp_path / "bad.csv"
    rows.to_csv(path, index=False)
    cal = calibrate(g["net"], path, CalibrationConfig(methods=("mfm",), folds=0), zones=g["zones"])
    d = cal.summary["dropped"]
    assert d["unknown_zone"] == 3
    assert d["missing_or_unparsable"] == 3  # distance -1 and missing, zone 'one'
    assert d["speed_out_of_range"] == 1
    assert d["no_distance_match"] == 1
    assert cal.summary["n_trips_used"] == 4
    assert cal.summary["zones"]["zones_on_network"] == 4


def test_zone_outside_the_network_is_a_counted_drop(grid_zone_trips, tmp_path):
    g = grid_zone_trips
    with open(g["zones"].path) as fh:
        doc = json.load(fh)
    far = json.loads(json.dumps(doc["features"][0]))
    far["properties"]["LocationID"] = 9
    far["geometry"]["coordinates"] = [
        [[lon + 1.0, lat] for lon, lat in far["geometry"]["coordinates"][0]]
    ]
    doc["features"].append(far)
    zones = tmp_path / "with_far.geojson"
    zones.write_text(json.dumps(doc))
    rows = pd.read_csv(g["zone_csv"]).head(10)
    rows.loc[:2, "DOLocationID"] = 9
    path = tmp_path / "far.csv"
    rows.to_csv(path, index=False)
    cal = calibrate(g["net"], path, CalibrationConfig(methods=("mfm",), folds=0), zones=zones)
    assert cal.summary["dropped"]["zone_outside_network"] == 3
    assert cal.summary["zones"]["zones"] == 5


def test_non_iso_times_are_refused_naming_the_column_or_parsed_with_a_format(
    grid_zone_trips, tmp_path
):
    g = grid_zone_trips
    rows = pd.read_csv(g["zone_csv"]).head(20)
    for col in ("tpep_pickup_datetime", "tpep_dropoff_datetime"):
        rows[col] = pd.to_datetime(rows[col]).dt.strftime("%m/%d/%Y %H:%M:%S")
    path = tmp_path / "spreadsheet.csv"
    rows.to_csv(path, index=False)
    with pytest.raises(InputError, match=r"'tpep_pickup_datetime'.*not ISO 8601.*06/09/2016"):
        read_trips(path, g["net"])
    with pytest.raises(InputError, match="of the format '%Y'"):
        read_trips(path, g["net"], trip_filter=TripFilter(time_format="%Y"))
    trips, _ = read_trips(path, g["net"], trip_filter=TripFilter(time_format="%m/%d/%Y %H:%M:%S"))
    assert len(trips) == 20


def test_parquet_of_unexpected_types_is_refused(grid_zone_trips, tmp_path):
    rows = pd.read_csv(grid_zone_trips["zone_csv"]).head(5)
    rows["tpep_pickup_datetime"] = np.arange(5)  # seconds, not times
    path = tmp_path / "ints.parquet"
    pq.write_table(pa.Table.from_pandas(rows), path)
    with pytest.raises(InputError, match="'tpep_pickup_datetime' \\(pickup_time\\) is int64"):
        read_trips(path, grid_zone_trips["net"])


def test_fhv_files_without_distance_are_placed_at_random_and_say_so(grid_zone_trips, tmp_path):
    g = grid_zone_trips
    rows = pd.read_csv(g["zone_csv"])
    fhv = pd.DataFrame(
        {
            "dispatching_base_num": "B00001",
            "pickup_datetime": pd.to_datetime(rows.tpep_pickup_datetime),
            "dropOff_datetime": pd.to_datetime(rows.tpep_dropoff_datetime),
            "PUlocationID": rows.PULocationID.astype("float64"),  # as TLC's FHV files have them
            "DOlocationID": rows.DOLocationID.astype("float64"),
        }
    )
    path = tmp_path / "fhv_tripdata_2019-01.parquet"
    fhv.to_parquet(path)
    cal = calibrate(g["net"], path, CalibrationConfig(methods=("mfm",), folds=0), zones=g["zones"])
    assert cal.summary["layout"]["name"] == "tlc-fhv"
    assert cal.summary["zones"]["placement"] == "uniform (the files have no distance)"
    assert cal.summary["n_trips_used"] > 0.9 * len(rows)
    assert cal.summary["distance_offset"]["n"] == 0


def test_same_seed_same_bytes_and_evaluate_scores_weights(grid_zone_trips, tmp_path, grid_net):
    g = grid_zone_trips
    zones = g["zones"].path
    out = {}
    for run in ("a", "b"):
        argv = ["calibrate", "--net", str(grid_net), "--trips", str(g["zone_csv"])]
        argv += ["--zones", zones, "--methods", "mfm,rsm", "--folds", "2", "-q"]
        argv += ["--out", str(tmp_path / run), "--no-plots"]
        assert main(argv) == 0
        out[run] = tmp_path / run
    for name in ("weights_rsm.xml.gz", "trips.parquet", "factors_rsm.parquet"):
        assert (out["a"] / name).read_bytes() == (out["b"] / name).read_bytes()
    weights = [str(out["a"] / "weights_mfm.xml.gz"), str(out["a"] / "weights_rsm.xml.gz")]
    argv = ["evaluate", "--net", str(grid_net), "--weights", *weights, "--pool", "none"]
    argv += ["--trips", str(g["coords"]), "--out", str(tmp_path / "eval"), "-q"]
    assert main(argv) == 0
    summary = json.loads((tmp_path / "eval" / "evaluation.json").read_text())
    assert set(summary["weights"]) == set(weights)
    rsm, mfm = summary["weights"][weights[1]], summary["weights"][weights[0]]
    assert {"n", "p50_s", "p95_s", "mean_abs_s", "rmsle"} <= set(rsm)
    assert rsm["mean_abs_s"] < mfm["mean_abs_s"]  # the halves' speeds, not one factor
    pred = pd.read_parquet(tmp_path / "eval" / "predictions.parquet")
    assert (pred.weights.value_counts() == summary["n_trips_used"]).all()
    # the baselines, trained and held out on these trips, have rows of their own
    assert set(pred.weights) == {*weights, "knn15", "gbm"}
    assert summary["baselines"]["knn15"]["held_out"]["n"] == summary["n_trips_used"]
    assert summary["layout"]["name"] == "tlc-yellow-2015"


def test_evaluate_refuses_another_networks_weights_and_no_trips(
    grid_zone_trips, grid_net, tmp_path, capsys
):
    g = grid_zone_trips
    weights = tmp_path / "other.xml"
    weights.write_text(
        '<meandata><interval id="x" begin="0" end="1800"><edge id="nowhere" traveltime="3"/>'
        "</interval></meandata>"
    )
    argv = ["evaluate", "--net", str(grid_net), "--weights", str(weights)]
    argv += ["--trips", str(g["coords"]), "--out", str(tmp_path / "e"), "-q"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "1 of its 1 edges are not in the network" in err and "Traceback" not in err
    empty = tmp_path / "empty.csv"
    pd.read_csv(g["zone_csv"]).head(3).assign(PULocationID=264).to_csv(empty, index=False)
    good = tmp_path / "good.xml"
    good.write_text('<meandata><interval id="x" begin="0" end="1800"/></meandata>')
    argv = ["evaluate", "--net", str(grid_net), "--weights", str(good), "--zones", g["zones"].path]
    argv += ["--trips", str(empty), "--out", str(tmp_path / "e"), "-q"]
    assert main(argv) == 2
    assert "no usable trips" in capsys.readouterr().err


def test_layouts_table_is_consistent():
    names = [la.name for la in LAYOUTS]
    assert len(set(names)) == len(names)
    for la in LAYOUTS:
        assert {"pickup_time", "dropoff_time"} <= set(la.columns)
        assert la.zones or la.has_distance


def test_zone_times_follow_the_calibrated_halves(grid_zone_trips, tmp_path):
    """Zone pairs in the slow east (quadrants 2 and 4) take longer against free flow than in
    the west (1 and 3); every used trip is counted once; a coordinate run writes the table on
    request, its trips' zones found from their coordinates."""
    g = grid_zone_trips
    config = CalibrationConfig(methods=("mfm", "rsm"), folds=0)
    cal = calibrate(g["net"], g["zone_csv"], config, zones=g["zones"])
    write_outputs(cal, tmp_path / "z", plots=False)
    rsm = pd.read_parquet(tmp_path / "z" / "zone_times_rsm.parquet")
    assert list(rsm.columns) == [
        "period_begin_s",
        "origin_zone",
        "destination_zone",
        "travel_time_s",
        "n_trips",
    ]
    assert rsm.n_trips.sum() == cal.summary["n_trips_used"]
    assert len(rsm) == len(cal.begin_s) * 16
    free = ZonePairRoutes.of(g["net"], cal.zone_points)
    free_t = zone_times_table(free, g["net"].free_flow_time_s[None, :], cal.begin_s[:1], cal.trips)
    first = rsm[rsm.period_begin_s == cal.begin_s[0]].travel_time_s.to_numpy()
    ratio = first / free_t.travel_time_s.to_numpy()
    pair = list(zip(free_t.origin_zone, free_t.destination_zone))
    assert ratio[pair.index((2, 4))] > ratio[pair.index((1, 3))] + 0.25  # MFM: equal
    coords = calibrate(g["net"], g["coords"], replace(config, zone_times=True), zones=g["zones"])
    write_outputs(coords, tmp_path / "c", plots=False)
    by_coords = pd.read_parquet(tmp_path / "c" / "zone_times_rsm.parquet")
    assert by_coords.n_trips.sum() == coords.summary["n_trips_used"]
    assert coords.summary["layout"]["name"] == "tlc-yellow-2015"


def test_simulate_serves_zone_level_requests_with_the_zones_as_regions(
    grid_zone_trips, grid_net, tmp_path
):
    g = grid_zone_trips
    argv = ["simulate", "--net", str(grid_net), "--trips", str(g["zone_csv"])]
    argv += ["--zones", g["zones"].path, "--fleet", "12", "--begin", "08:00", "--end", "08:40"]
    argv += ["--speed-correction", "1", "--out", str(tmp_path / "fleet"), "-q"]
    assert main(argv) == 0
    kpis = json.loads((tmp_path / "fleet" / "kpis.json").read_text())
    assert kpis["complete"] and kpis["requests"] > 0.9 * 300 * 1500 / 1800 * 0.9
    assert kpis["served"] > 0.3 * kpis["requests"]
    requests, _, dropped = build_requests(
        g["net"], g["zone_csv"], 8 * 3600, 8 * 3600 + 2400, zones=g["zones"], demand_scale=2.0
    )
    assert len(requests) > 1.8 * kpis["requests"] * 0.9
    assert requests.origin.nunique() > 20  # the copies drew their own ends


def test_fleetpy_export_of_a_zone_level_calibration(grid_zone_trips, tmp_path):
    g = grid_zone_trips
    config = CalibrationConfig(methods=("rsm",), folds=0)
    cal = calibrate(g["net"], g["zone_csv"], config, zones=g["zones"])
    write_outputs(cal, tmp_path / "cal", plots=False)
    out = export_fleetpy(tmp_path / "cal", "rsm", tmp_path / "fp", trips=True)
    demand = pd.read_csv(next(out.parent.rglob("requests.csv")))
    # a request whose pickup and drop-off go to one FleetPy node is left out of the export
    assert 0.98 * cal.summary["n_trips_used"] <= len(demand) <= cal.summary["n_trips_used"]


@pytest.mark.slow
def test_shipped_green_2024_month_calibrates_on_manhattan(manhattan_net, tmp_path):
    """TLC's whole January 2024 green-taxi Parquet, as the shipped scenario reads it."""
    from sumo_scaling.scenario import load_scenario

    sc = load_scenario(DATA.parent / "manhattan-2024-01-green.toml")
    assert sc.zone_map() is None and sc.trips.zone_id_property == "LocationID"  # TLC's map
    assert len(load_zone_map(TLC_ZONES, sc.trips.zone_id_property)) == 263
    out = tmp_path / "green"
    argv = ["calibrate", "--net", str(manhattan_net), "--trips", str(sc.trip_files[0])]
    argv += ["--methods", "mfm", "--folds", "0", "--pool", "weekdays", "--out", str(out), "-q"]
    argv += ["--boundary", str(sc.boundary)]
    assert main(argv) == 0
    for figure in ("distances.png", "error_ranges.png", "map_mfm.png"):
        assert (out / figure).stat().st_size > 10_000
    summary = json.loads((out / "summary.json").read_text())
    assert summary["layout"]["name"] == "tlc-green-zones"
    assert summary["n_trips_read"] == 56_551
    dropped = summary["dropped"]
    assert dropped["zone_outside_network"] > 10_000  # Bronx, Brooklyn, Queens
    assert dropped["unknown_zone"] > 0 and dropped["outside_pool_days"] > 5_000
    assert 20_000 < summary["n_trips_used"] < 30_736  # of the trips within Manhattan zones
    assert summary["zones"]["zones_on_network"] >= 60
    factors = pd.read_parquet(out / "factors_mfm.parquet")
    daytime = factors[(factors.period_begin_s >= 8 * 3600) & (factors.period_begin_s < 18 * 3600)]
    assert daytime.factor.min() > 1.2  # a city day is slower than free flow
    times = pd.read_parquet(out / "zone_times_mfm.parquet")
    lookup = pd.read_csv(TLC_ZIP.with_name("taxi_zone_lookup.csv"))
    manhattan = lookup.LocationID[lookup.Borough == "Manhattan"]
    in_manhattan = times.origin_zone.isin(manhattan) & times.destination_zone.isin(manhattan)
    assert times.n_trips[in_manhattan].sum() > 0.99 * summary["n_trips_used"]  # edge slivers
    assert times.n_trips.sum() > 0.999 * summary["n_trips_used"]  # pairs with a sampled route


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--zone-points", "0"], "--zone-points must be at least 1, got 0"),
        (["--zone-routes", "0"], "--zone-routes must be at least 1, got 0"),
    ],
)
def test_bad_zone_flags_are_one_line_errors(
    grid_zone_trips, grid_net, tmp_path, capsys, flags, message
):
    argv = ["calibrate", "--net", str(grid_net), "--trips", str(grid_zone_trips["zone_csv"])]
    argv += ["--out", str(tmp_path / "o"), "-q", *flags]
    assert main(argv) == 2
    assert capsys.readouterr().err == f"sumo-scaling: error: {message}\n"
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "options, message",
    [
        ({"zone_draw_m": -1.0}, "zone_draw_m must be non-negative, got -1.0"),
        ({"zone_window_m": float("nan")}, "zone_window_m must be a number, got nan"),
        ({"zone_placement": "nearest"}, "zone_placement must be one of distance, soft"),
    ],
)
def test_bad_zone_options_are_refused_before_any_work(options, message):
    config = CalibrationConfig(placement=PlacementOptions(**options))
    with pytest.raises(InputError, match=message):
        config.validated()
