"""Unit tests of pure functions: pooling, clock, error statistics, demand scaling, travel times,
point-in-polygon and route end fractions."""

import numpy as np
import pandas as pd
import pytest

from sumo_scaling.calibration.periods import assign_periods
from sumo_scaling.core.accuracy import error_stats
from sumo_scaling.core.clock import parse_clock, seconds_of_day
from sumo_scaling.core.errors import InputError
from sumo_scaling.core.geojson import inside_rings
from sumo_scaling.core.routing import end_fractions
from sumo_scaling.core.weights import TravelTimes
from sumo_scaling.fleet.demand import scale_demand
from sumo_scaling.fleet.requests import request_span

# Monday 2016-03-07 08:10, Saturday 2016-03-12 08:20, Tuesday 2016-03-08 23:59:59
TIMES = np.array(["2016-03-07T08:10", "2016-03-12T08:20", "2016-03-08T23:59:59"], "datetime64[s]")


def test_pooling_folds_days_by_time_of_day():
    period, begin, day = assign_periods(TIMES, 30.0, "none")
    assert day == np.datetime64("2016-03-07")
    assert list(period) == [16, 5 * 48 + 16, 48 + 47]  # calendar periods from the first midnight
    period, begin, _ = assign_periods(TIMES, 30.0, "weekdays")
    assert list(period) == [16, -1, 47]  # Saturday is not pooled
    assert list(begin[[0, 2]]) == [16 * 1800.0, 47 * 1800.0]
    period, _, _ = assign_periods(TIMES, 30.0, "all")
    assert list(period) == [16, 16, 47]
    second, _ = seconds_of_day(TIMES, "weekdays")
    assert list(second) == [8 * 3600 + 600, -1, 86399]


def test_period_length_must_divide_the_day():
    with pytest.raises(InputError, match="divide 1440"):
        assign_periods(TIMES, 7.0)
    with pytest.raises(InputError, match="unknown pool"):
        seconds_of_day(TIMES, "weekends")


def test_parse_clock():
    assert parse_clock("08:30") == 30600.0
    assert parse_clock("24:00") == 86400.0
    assert parse_clock(120) == 120.0
    for bad in ("8.30", "25:61", "noon", "", True):
        with pytest.raises(InputError, match="HH:MM"):
            parse_clock(bad, "--begin")


def test_error_stats_by_hand():
    s = error_stats(np.array([10.0, 20.0, 30.5, np.nan, 100.0]), np.array([10.0, 25, 30, 5, 0]))
    # absolute errors 0, 5, 0.5, 100; the NaN prediction is left out
    assert s["n"] == 4 and s["max_s"] == 100.0
    assert s["p50_s"] == pytest.approx(2.75)
    assert s["exact_share"] == 0.5
    assert error_stats(np.array([np.nan]), np.array([1.0]))["p50_s"] is None


def _trips(n=200):
    rng = np.random.default_rng(0)
    return pd.DataFrame(
        {
            "request_time_s": np.sort(rng.uniform(3600, 7200, n)),
            "pickup_x": rng.uniform(0, 1000, n),
            "pickup_y": rng.uniform(0, 1000, n),
            "dropoff_x": rng.uniform(0, 1000, n),
            "dropoff_y": rng.uniform(0, 1000, n),
        }
    )


def test_scale_demand_keeps_time_of_day_and_window():
    trips = _trips()
    assert scale_demand(trips, 1.0, 3600, 7200) is trips
    more = scale_demand(trips, 3.0, 3600, 7200, seed=1)
    assert len(more) == 600
    t = more.request_time_s.to_numpy()
    assert (np.diff(t) >= 0).all() and t.min() >= 3600 and t.max() < 7200
    # the hourly profile is kept: about a quarter of the requests in each quarter hour
    quarters = np.histogram(t, bins=[3600, 4500, 5400, 6300, 7200])[0] / len(t)
    expected = np.histogram(trips.request_time_s, bins=[3600, 4500, 5400, 6300, 7200])[0] / 200
    np.testing.assert_allclose(quarters, expected, atol=0.05)
    fewer = scale_demand(trips, 0.5, 3600, 7200)
    assert len(fewer) == 100
    with pytest.raises(InputError, match="demand scale"):
        scale_demand(trips, 0.0, 3600, 7200)


def test_request_span_covers_the_requests_and_the_drain():
    trips = pd.DataFrame({"request_time_s": [75958.0, 76431.0]})
    assert request_span(trips, 1800.0) == (75900.0, 78240.0)


class _Net:
    free_flow_time_s = np.array([10.0, 20.0])
    n_edges = 2


def test_travel_times_intervals():
    tt = TravelTimes(
        "x", np.array([100.0, 200.0]), np.array([200.0, 300.0]), np.array([[11, 40], [30, 21.0]])
    )
    assert tt.interval(99.0) == -1 and tt.interval(100.0) == 0 and tt.interval(299.9) == 1
    np.testing.assert_array_equal(tt.at(50.0, _Net), [10.0, 20.0])  # outside: free flow
    np.testing.assert_array_equal(tt.at(250.0, _Net), [30.0, 21.0])
    assert tt.changes(0.0, 1000.0) == [100.0, 200.0, 300.0]
    assert tt.changes(150.0, 250.0) == [200.0]
    np.testing.assert_array_equal(tt.least(0.0, 1000.0, _Net), [10.0, 20.0])
    np.testing.assert_array_equal(tt.least(150.0, 300.0, _Net), [11.0, 21.0])
    free = TravelTimes.free_flow(_Net)
    assert free.changes(0, 1e6) == [] and free.interval(5.0) == -1


def test_inside_rings_with_a_hole():
    square = np.array([[0, 0], [4, 0], [4, 4], [0, 4], [0, 0]], float)
    hole = np.array([[1, 1], [3, 1], [3, 3], [1, 3], [1, 1]], float)
    lon = np.array([0.5, 2.0, 3.5, 5.0, 2.0, -1.0])
    lat = np.array([0.5, 2.0, 3.5, 2.0, 0.5, 2.0])
    np.testing.assert_array_equal(
        inside_rings([square, hole], lon, lat), [True, False, True, False, True, False]
    )
    # a triangle, against the half-planes that bound it
    tri = np.array([[0, 0], [10, 0], [0, 10]], float)
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-1, 11, 5000), rng.uniform(-1, 11, 5000)
    want = (x > 0) & (y > 0) & (x + y < 10)
    np.testing.assert_array_equal(inside_rings([tri], x, y), want)


def test_end_fractions():
    first, last = end_fractions(
        np.array([100.0, 100.0]),
        np.array([50.0, 100.0]),
        np.array([25.0, 20.0]),
        np.array([10.0, 70.0]),
        np.array([False, True]),
    )
    # two edges: 75 of the first 100 m, 10 of the last 50 m; one edge: from 20 m to 70 m
    np.testing.assert_allclose(first, [0.75, 0.8])
    np.testing.assert_allclose(last, [0.2, 0.5])


def test_a_table_written_in_parts_reads_back_whole(tmp_path):
    import pyarrow.parquet as pq

    from sumo_scaling.core.files import write_table_parts

    table = pd.DataFrame({"edge_id": [f"e{i}" for i in range(10)], "factor": np.arange(10) / 3})
    path = write_table_parts(tmp_path / "t.parquet", (table.iloc[i : i + 4] for i in (0, 4, 8)))
    back = pd.read_parquet(path)
    assert back.equals(table)
    assert pq.ParquetFile(path).num_row_groups == 3
    again = write_table_parts(tmp_path / "u.parquet", (table.iloc[i : i + 4] for i in (0, 4, 8)))
    assert again.read_bytes() == path.read_bytes()


def test_unreadable_weight_files_are_one_clear_error(tmp_path):
    from sumo_scaling.core.weights import read_weight_file

    fake = tmp_path / "weights_ssm.xml.gz"
    fake.write_text('<meandata><interval begin="0" end="1800"/></meandata>')  # not gzip
    with pytest.raises(InputError, match=r"weights_ssm\.xml\.gz is not a readable edgeData"):
        read_weight_file(fake)
    empty = tmp_path / "empty.xml"
    empty.write_text("<meandata></meandata>")
    with pytest.raises(InputError, match=r"empty\.xml holds no <interval>"):
        read_weight_file(empty)


def test_chunks_rebatched_and_stacked_keep_every_row_in_order():
    import pandas as pd
    import scipy.sparse as sp

    from sumo_scaling.core.placement import concat_consuming, rebatched, stacked_rows

    frames = [
        pd.DataFrame({"a": np.arange(i, i + n), "b": [f"e{i}"] * n})
        for i, n in ((0, 5), (5, 0), (5, 12), (17, 3))
    ]
    whole = pd.concat(frames, ignore_index=True)
    batches = list(rebatched(iter(frames), 7))
    assert [len(b) for b in batches] == [7, 7, 6]
    pd.testing.assert_frame_equal(concat_consuming(batches), whole)
    assert batches == []
    rng = np.random.default_rng(0)
    mats = [sp.random(n, 9, density=0.3, format="csr", random_state=rng) for n in (4, 0, 6)]
    expected = sp.vstack(mats, format="csr")
    stacked = stacked_rows(mats)
    assert mats == [] and (stacked != expected).nnz == 0 and stacked.shape == (10, 9)


def test_forked_as_completed_yields_each_index_as_it_finishes():
    """The forked processes inherit the function (a closure, which pickle cannot send), and a
    slow first item comes back after the quick ones that started beside it."""
    import time

    from sumo_scaling.core.cluster import forked_as_completed

    offset = np.arange(5) * 10

    def slow_first(i: int) -> int:
        time.sleep(1.0 if i == 0 else 0.05)
        return int(offset[i]) + i

    done = list(forked_as_completed(slow_first, range(5), workers=2, ahead=2))
    assert sorted(done) == [(i, 11 * i) for i in range(5)]
    assert done[-1] == (0, 0)


def test_forked_map_runs_again_the_items_of_a_process_that_died(tmp_path):
    """A process killed mid-item (as by a crash in libsumo) costs a restart, not the map; one
    that dies on every try ends in one clear error."""
    import os
    import signal

    from sumo_scaling.core.cluster import LOST_ITEM_RESENDS, forked_as_completed, forked_map
    from sumo_scaling.core.errors import InputError

    def dies_once(i: int) -> int:
        marker = tmp_path / f"died{i}"
        if i == 2 and not marker.exists():
            marker.touch()
            os.kill(os.getpid(), signal.SIGKILL)
        return 10 * i

    assert list(forked_map(dies_once, range(6), workers=2, ahead=2)) == [10 * i for i in range(6)]
    (tmp_path / "died2").unlink()
    assert sorted(forked_as_completed(dies_once, range(6), 2, 2)) == [(i, 10 * i) for i in range(6)]

    def always_dies(i: int) -> int:
        os.kill(os.getpid(), signal.SIGKILL)
        return i

    with pytest.raises(InputError, match=f"died {LOST_ITEM_RESENDS + 1} times"):
        list(forked_map(always_dies, range(3), workers=2))


def test_trim_heap_hands_a_threads_freed_arrays_back():
    import platform
    import subprocess
    import sys

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("malloc_trim is glibc's")
    code = """
import re, threading
from pathlib import Path
import numpy as np
from sumo_scaling.core.heap import trim_heap

def rss_mib():
    return int(re.search(r"VmRSS:\\s+(\\d+)", Path("/proc/self/status").read_text())[1]) / 1024

np.ones(2 << 17).sum()  # a freed 2 MiB map raises malloc's map threshold above 1 MiB
kept = []
def work():  # 1 MiB arrays in this thread's heap; the last keeps its top from shrinking
    arrays = [np.ones(1 << 17) for _ in range(300)]
    kept.append(arrays.pop())
thread = threading.Thread(target=work)
thread.start()
thread.join()
before = rss_mib()
trim_heap()
print(before - rss_mib())
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert float(out.stdout) > 200, "MiB handed back"


def test_knn_baseline_averages_the_nearest_trips_of_its_period_in_other_folds():
    from sumo_scaling.calibration.baselines import knn_held_out_s

    rng = np.random.default_rng(0)
    n = 200
    near_a = rng.random(n) < 0.5  # two places: trips near A take 100 s, near B 500 s
    xy = np.where(near_a[:, None], 0.0, 5000.0) + rng.normal(0, 50, (n, 4))
    trips = pd.DataFrame(xy, columns=["pickup_x", "pickup_y", "dropoff_x", "dropoff_y"])
    trips["duration_s"] = np.where(near_a, 100.0, 500.0)
    trips["period"], trips["fold"] = 0, np.arange(n) % 5
    other = trips.assign(period=1, duration_s=9999.0)  # the same places in another period
    held = knn_held_out_s(pd.concat([trips, other], ignore_index=True), k=15)
    assert np.allclose(held[:n], trips.duration_s) and np.allclose(held[n:], 9999.0)


def test_gbm_baseline_learns_duration_from_distance():
    pytest.importorskip("sklearn")
    from sumo_scaling.calibration.baselines import gbm_held_out_s

    rng = np.random.default_rng(1)
    n = 2000
    dist = rng.uniform(500, 8000, n)
    trips = pd.DataFrame(
        rng.uniform(0, 9000, (n, 4)), columns=["pickup_x", "pickup_y", "dropoff_x", "dropoff_y"]
    )
    trips["network_distance_m"], trips["free_flow_s"] = dist, dist / 10
    trips["period_begin_s"], trips["fold"] = 0.0, np.arange(n) % 5
    trips["duration_s"] = 60 + dist / 5 * np.exp(rng.normal(0, 0.05, n))
    held = gbm_held_out_s(trips)
    assert np.median(np.abs(held - trips.duration_s) / trips.duration_s) < 0.05
