import json

import numpy as np
import pandas as pd
import pytest
from synthetic import make_trips

from sumo_scaling.calibration.config import CalibrationConfig
from sumo_scaling.calibration.pipeline import calibrate
from sumo_scaling.core.errors import InputError
from sumo_scaling.core.network import load_network
from sumo_scaling.core.trips import read_trips


@pytest.fixture(scope="module")
def good(grid_net):
    trips, net = make_trips(grid_net, np.full(load_network(grid_net).n_edges, 1.5), 40, seed=5)
    return trips.drop(columns="true_duration_s"), net


def _row(good_df, **changes):
    row = good_df.iloc[0].copy()
    for k, v in changes.items():
        row[k] = v
    return row


def test_each_bad_kind_is_dropped_with_its_reason(good, grid_net, tmp_path):
    df, net = good
    # a boundary polygon around the whole grid but its lower right corner
    x0, y0, x1, y1 = net.conv_boundary
    bx = np.array([x0 - 600, x1 - 700, x1 + 600, x1 + 600, x0 - 600])
    by = np.array([y0 - 600, y0 - 600, y0 + 700, y1 + 600, y1 + 600])
    blon, blat = net.xy_to_lonlat(bx, by)
    boundary = tmp_path / "b.geojson"
    boundary.write_text(
        json.dumps(
            {
                "type": "Polygon",
                "coordinates": [
                    [[float(a), float(b)] for a, b in zip(blon, blat)]
                    + [[float(blon[0]), float(blat[0])]]
                ],
            }
        )
    )
    corner_lon, corner_lat = net.xy_to_lonlat(np.array([x1 - 5]), np.array([y0 + 5]))
    off_lon, off_lat = net.xy_to_lonlat(np.array([(x0 + x1) / 2]), np.array([y1 + 300]))
    far_lon, far_lat = net.xy_to_lonlat(np.array([x1 + 1200]), np.array([y1 + 300]))
    ends = net.shape_xy[np.argsort(net.shape_xy.sum(axis=1))[[5, -5]]]
    (lon0, fast_lon), (lat0, fast_lat) = net.xy_to_lonlat(ends[:, 0], ends[:, 1])
    bad = pd.DataFrame(
        [
            _row(df, tpep_pickup_datetime="not a time"),
            _row(df, pickup_longitude=0.0),
            _row(
                df,
                tpep_pickup_datetime="2016-03-13 02:30:00",
                tpep_dropoff_datetime="2016-03-13 03:40:00",
            ),
            _row(df, tpep_dropoff_datetime=df.iloc[0].tpep_pickup_datetime),
            _row(df, trip_distance=30.0),
            _row(df, dropoff_longitude=float(far_lon[0]), dropoff_latitude=float(far_lat[0])),
            _row(df, dropoff_longitude=float(corner_lon[0]), dropoff_latitude=float(corner_lat[0])),
            _row(df, dropoff_longitude=float(off_lon[0]), dropoff_latitude=float(off_lat[0])),
            _row(
                df,
                pickup_longitude=lon0,
                pickup_latitude=lat0,
                dropoff_longitude=fast_lon,
                dropoff_latitude=fast_lat,
                tpep_pickup_datetime="2016-06-09 08:10:00",
                tpep_dropoff_datetime="2016-06-09 08:11:00",
                trip_distance=0.3,
            ),
        ]
    )
    path = tmp_path / "mixed.csv"
    pd.concat([df, bad]).to_csv(path, index=False)
    with open(path, "a") as fh:
        fh.write("1,2,3\n")  # malformed line
    cal = calibrate(
        net, path, CalibrationConfig(methods=("mfm",), folds=0, jobs=1), boundary=boundary
    )
    dropped = cal.summary["dropped"]
    expected = {
        "malformed_row": 1,
        "missing_or_unparsable": 1,
        "zero_coordinates": 1,
        "invalid_local_time": 1,
        "dropoff_not_after_pickup": 1,
        "speed_out_of_range": 1,
        "outside_network_area": 1,
        "outside_boundary": 1,
        "unmatched": 1,
        "path_speed_above_max": 1,
    }
    for reason, n in expected.items():
        assert dropped[reason] == n, (reason, dropped)
    assert cal.summary["n_trips_read"] == len(df) + len(bad) + 1
    assert cal.summary["n_trips_used"] + sum(dropped.values()) == cal.summary["n_trips_read"]


def test_dst_switch_gives_the_real_duration(good, tmp_path):
    df, net = good
    row = _row(
        df,
        tpep_pickup_datetime="2016-03-13 01:50:00",
        tpep_dropoff_datetime="2016-03-13 03:10:00",
        trip_distance=3.0,
    )
    path = tmp_path / "dst.csv"
    pd.DataFrame([row]).to_csv(path, index=False)
    trips, dropped = read_trips(path, net)
    assert len(trips) == 1
    assert trips.duration_s.iloc[0] == 20 * 60  # 01:50 EST -> 03:10 EDT
    assert str(trips.pickup_time.iloc[0]) == "2016-03-13 01:50:00"


def test_parquet_and_renamed_columns_read_like_csv(good, tmp_path):
    df, net = good
    csv = tmp_path / "t.csv.gz"
    df.to_csv(csv, index=False)
    renamed = df.rename(columns={"tpep_pickup_datetime": "start", "pickup_latitude": "plat"})
    pq = tmp_path / "t.parquet"
    renamed.to_parquet(pq)
    a, _ = read_trips(csv, net)
    b, _ = read_trips(pq, net, columns={"pickup_time": "start", "pickup_lat": "plat"})
    pd.testing.assert_frame_equal(a.drop(columns="source_row"), b.drop(columns="source_row"))


def test_bad_files_give_clear_errors(good, tmp_path):
    df, net = good
    with pytest.raises(InputError, match="trip file not found"):
        read_trips(tmp_path / "nope.csv", net)
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(InputError, match="empty"):
        read_trips(empty, net)
    header = tmp_path / "header.csv"
    df.head(0).to_csv(header, index=False)
    with pytest.raises(InputError, match="no trip rows"):
        read_trips(header, net)
    wrong = tmp_path / "wrong.csv"
    df.drop(columns="trip_distance").to_csv(wrong, index=False)
    with pytest.raises(InputError, match=r"wrong.csv: missing column\(s\) \['trip_distance'\]"):
        read_trips(wrong, net)
    with pytest.raises(InputError, match="unknown trip field"):
        read_trips(wrong, net, columns={"fare": "x"})


def test_malformed_boundary_is_one_clear_error(tmp_path):
    from sumo_scaling.core.geojson import load_boundary

    bad = tmp_path / "b.geojson"
    bad.write_text('{"type": "Feature", "geometry": {"type": "MultiPolygon"}}')
    with pytest.raises(InputError, match=r"b.geojson: malformed GeoJSON polygon \(missing"):
        load_boundary(bad)


def test_several_files_and_globs_read_like_one(good, tmp_path):
    trips, net = good
    path = tmp_path / "whole.csv"
    trips.to_csv(path, index=False)
    days = tmp_path / "month"
    days.mkdir()
    half = len(trips) // 2
    trips.iloc[:half].to_csv(days / "day-01.csv", index=False)
    trips.iloc[half:].to_csv(days / "day-02.csv.gz", index=False)
    whole, dropped = read_trips(path, net)
    for spec in ([days / "day-01.csv", days / "day-02.csv.gz"], str(days / "day-*.csv*")):
        parts, parts_dropped = read_trips(spec, net)
        assert parts.attrs["n_read"] == whole.attrs["n_read"]
        np.testing.assert_array_equal(parts.duration_s, whole.duration_s)
        assert parts_dropped == dropped
    with pytest.raises(InputError, match=r"no trip file matches .*day-\*\.parquet"):
        read_trips(str(days / "day-*.parquet"), net)
    (days / "day-03.csv").write_text("not,a,trip,file\n1,2,3,4\n")
    with pytest.raises(InputError, match=r"day-03\.csv: missing column"):
        read_trips(str(days / "day-*.csv*"), net)
