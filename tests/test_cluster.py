"""Fits and fleet runs on a real Dask cluster: a scheduler and two workers on loopback, started as a
user would."""

import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from synthetic import make_trips, quadrant_zones

from sumo_scaling.calibration.config import CalibrationConfig
from sumo_scaling.calibration.outputs import write_outputs
from sumo_scaling.calibration.pipeline import calibrate
from sumo_scaling.core.network import load_network
from sumo_scaling.core.weights import TravelTimes
from sumo_scaling.core.zones import load_zone_map, zone_level_records

distributed = pytest.importorskip("distributed", reason="dask.distributed: the cluster extra")
pytestmark = pytest.mark.slow  # real schedulers and workers
DASK = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
OUTPUTS = ("weights_mfm.xml.gz", "weights_ssm.xml.gz", "weights_rsm.xml.gz", "trips.parquet")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _scheduler_alone() -> tuple[str, subprocess.Popen]:
    """A ``dask scheduler`` on 127.0.0.1 without workers: its address and process."""
    if DASK is None:
        pytest.skip("the dask command is not installed")
    port = _free_port()
    proc = subprocess.Popen(
        [DASK, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    return f"tcp://127.0.0.1:{port}", proc


def _worker(address: str, name: str, *options: str) -> subprocess.Popen:
    """A one-thread ``dask worker`` of that name, with more command-line options."""
    return subprocess.Popen(
        [DASK, "worker", address, "--nthreads", "1", "--name", name, "--no-dashboard", *options],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def _stop(*procs: subprocess.Popen) -> None:
    """Terminate the processes, the last started first, and wait for each; kill any that has
    not ended 30 s later (a worker's graceful close can take longer on a loaded machine)."""
    for p in procs[::-1]:
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=30)


@pytest.fixture(scope="module")
def scheduler():
    """``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1."""
    address, proc = _scheduler_alone()
    procs = [proc, _worker(address, "w0"), _worker(address, "w1")]
    try:
        client = distributed.Client(address, timeout="60s")
        client.wait_for_workers(2, timeout=60)
        client.close()
        yield address
    finally:
        _stop(*procs)


@pytest.fixture(scope="module")
def trips_file(grid_net, tmp_path_factory):
    net = load_network(grid_net)
    factor = np.where(net.centroid_xy[:, 0] > 450, 2.5, 1.2)
    trips, _ = make_trips(grid_net, factor, 300, seed=3, noise_sd=0.1)
    path = tmp_path_factory.mktemp("cluster") / "trips.csv"
    trips.to_csv(path, index=False)
    return path


def _calibrate(grid_net, trips_file, out, cluster="", jobs=1):
    config = CalibrationConfig(methods=("mfm", "ssm", "rsm"), folds=3, jobs=jobs, cluster=cluster)
    write_outputs(calibrate(load_network(grid_net), trips_file, config), out, plots=False)


def test_trips_placed_in_chunks_as_read_give_the_bytes_of_one_piece(
    grid_net, trips_file, tmp_path, monkeypatch
):
    from sumo_scaling.core import placement

    _calibrate(grid_net, trips_file, tmp_path / "whole")
    monkeypatch.setattr(placement, "CHUNK_TRIPS", 37)  # 9 chunks, the last one short
    _calibrate(grid_net, trips_file, tmp_path / "chunks")
    for name in OUTPUTS:
        assert (tmp_path / "chunks" / name).read_bytes() == (tmp_path / "whole" / name).read_bytes()


def test_trips_placed_in_pieces_by_two_processes_give_the_bytes_of_one_piece(
    grid_net, trips_file, tmp_path, monkeypatch
):
    from sumo_scaling.core import placement

    _calibrate(grid_net, trips_file, tmp_path / "whole")
    monkeypatch.setattr(placement, "CHUNK_TRIPS", 120)  # chunks in pieces of 15 trips or more
    monkeypatch.setattr(placement, "PIECE_TRIPS_MIN", 15)
    ends = pd.DataFrame({"pickup_x": np.arange(40.0) % 8, "pickup_y": -np.arange(40.0)})
    south, north = placement.pickup_pieces(ends)  # cut across y, the longer extent
    assert list(south) == list(range(20, 40)) and list(north) == list(range(20))
    _calibrate(grid_net, trips_file, tmp_path / "pieces", jobs=2)
    for name in OUTPUTS:
        assert (tmp_path / "pieces" / name).read_bytes() == (tmp_path / "whole" / name).read_bytes()


def test_a_dask_cluster_gives_the_local_runs_bytes(
    grid_net, trips_file, scheduler, tmp_path, monkeypatch
):
    from sumo_scaling.core import placement

    _calibrate(grid_net, trips_file, tmp_path / "local")
    monkeypatch.setattr(placement, "CHUNK_TRIPS", 70)  # trips matched and routed in 5 tasks
    _calibrate(grid_net, trips_file, tmp_path / "dask", scheduler)
    for name in OUTPUTS:
        assert (tmp_path / "dask" / name).read_bytes() == (tmp_path / "local" / name).read_bytes()
    client = distributed.Client(scheduler, timeout="30s")
    try:
        # placing and fitting ran as tasks of this scheduler, on its two workers
        prefixes = client.run_on_scheduler(
            lambda dask_scheduler: list(dask_scheduler.task_prefixes)
        )
        assert {"run", "place_piece"} <= set(prefixes), prefixes
        assert len(client.scheduler_info()["workers"]) == 2
    finally:
        client.close()


def test_zone_level_trips_on_a_dask_cluster_give_the_local_runs_bytes(
    grid_net, trips_file, scheduler, tmp_path, monkeypatch
):
    from sumo_scaling.core import placement

    net = load_network(grid_net)
    zones = load_zone_map(quadrant_zones(net, tmp_path / "quadrants.geojson"))
    zone_file = tmp_path / "zone_trips.csv"
    zone_level_records(pd.read_csv(trips_file), zones).to_csv(zone_file, index=False)
    config = CalibrationConfig(methods=("mfm", "rsm"), folds=3, jobs=1)
    runs = {"local": config, "dask": replace(config, cluster=scheduler)}
    monkeypatch.setattr(placement, "CHUNK_TRIPS", 70)  # zone trips placed in 5 tasks
    for name, cfg in runs.items():
        cal = calibrate(net, zone_file, cfg, zones=zones)
        write_outputs(cal, tmp_path / name, plots=False)
    for name in ("weights_rsm.xml.gz", "trips.parquet", "zone_times_rsm.parquet"):
        assert (tmp_path / "dask" / name).read_bytes() == (tmp_path / "local" / name).read_bytes()


def _calibrate_cli(grid_net, trips_file, out, *options):
    cmd = [sys.executable, "-m", "sumo_scaling.cli", "calibrate", "--net", str(grid_net)]
    cmd += ["--trips", str(trips_file), "--out", str(out), "-q", *options]
    return subprocess.run(cmd, capture_output=True, text=True)


def test_an_unreachable_scheduler_is_one_line_in_time(grid_net, trips_file, tmp_path):
    address = f"tcp://127.0.0.1:{_free_port()}"
    clock = time.monotonic()
    proc = _calibrate_cli(
        grid_net, trips_file, tmp_path / "o", "--folds", "0", "--cluster", address
    )
    assert time.monotonic() - clock < 30 + 15  # the connect timeout, plus the calibration's start
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("sumo-scaling: error: cannot reach the Dask scheduler at " + address)
    assert not (tmp_path / "o").exists()
    proc = _calibrate_cli(grid_net, trips_file, tmp_path / "o", "--cluster", "my-laptop")
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and lines == [
        "sumo-scaling: error: --cluster must be tcp://HOST:PORT, HOST:PORT or local:N (N >= 1 "
        "workers), got 'my-laptop'"
    ], proc.stderr


def test_local_workers_and_the_scenario_key(grid_net, trips_file, tmp_path):
    from sumo_scaling.core.errors import InputError
    from sumo_scaling.scenario import load_scenario

    _calibrate(grid_net, trips_file, tmp_path / "local")
    _calibrate(grid_net, trips_file, tmp_path / "workers", "local:2")
    for name in OUTPUTS:
        assert (tmp_path / "workers" / name).read_bytes() == (
            tmp_path / "local" / name
        ).read_bytes()
    head = f'[network]\nnet = "{grid_net}"\n[trips]\nfiles = ["{trips_file}"]\n'
    good, bad = tmp_path / "good.toml", tmp_path / "bad.toml"
    good.write_text(head + '[cluster]\naddress = "local:2"\n')
    assert load_scenario(good).calibration.cluster == "local:2"
    bad.write_text(head + '[cluster]\naddress = "my-laptop"\n')
    message = r"bad\.toml: \[cluster\] address must be tcp://HOST:PORT.*got 'my-laptop'"
    with pytest.raises(InputError, match=message):
        load_scenario(bad)


def test_a_sweep_on_dask_workers_gives_the_local_bytes(midtown_net, root, tmp_path):
    from sumo_scaling.core.weights import TravelTimes, write_weight_file
    from sumo_scaling.fleet.config import SimulationConfig
    from sumo_scaling.fleet.requests import build_requests
    from sumo_scaling.fleet.sweep import run_sweep

    net = load_network(midtown_net)
    begin, end = 21 * 3600.0, 21 * 3600.0 + 900
    trips = root / "scenarios" / "data" / "yellow_tripdata_2016-06-09_2105.csv"
    requests, routes, _ = build_requests(net, trips, begin, end)
    slow = write_weight_file(
        tmp_path / "weights_slow.xml.gz",
        "slow",
        net.edge_id,
        np.array([begin]),
        900.0,
        1.5 * net.free_flow_time_s[None, :],
    )
    networks = [TravelTimes.free_flow(net), TravelTimes.from_weight_file(slow, net)]
    config = SimulationConfig(begin_s=begin, end_s=end)
    for where, cluster in (("here", ""), ("dask", "local:2")):
        run_sweep(net, requests, routes, config, [15], networks, tmp_path / where, cluster=cluster)
    for name in ("sweep.csv", "replay.json", "free_15/kpis.json", "slow_15/requests.parquet"):
        assert (tmp_path / "dask" / name).read_bytes() == (tmp_path / "here" / name).read_bytes()
    assert (tmp_path / "dask" / "slow_15" / "tripinfo.xml").is_file()


def _killing_a_busy_worker(
    watcher: Any, workers: dict[str, subprocess.Popen], prefix: str, killed: list[str]
) -> threading.Thread:
    """A started thread that SIGKILLs the first worker seen running a task whose key starts
    with ``prefix``, recording its name in ``killed``."""
    import signal

    def kill() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            for addr, keys in watcher.processing().items():
                if any(str(k).startswith(prefix) for k in keys):
                    name = watcher.scheduler_info()["workers"][addr]["name"]
                    workers[name].send_signal(signal.SIGKILL)
                    killed.append(name)
                    return
            time.sleep(0.02)

    thread = threading.Thread(target=kill)
    thread.start()
    return thread


@contextmanager
def _killable_workers() -> Iterator[tuple[str, dict[str, subprocess.Popen], Any]]:
    """A scheduler and two ``--no-nanny`` workers (a killed one stays dead), with a client
    watching them: the address, the workers by name and the client."""
    address, scheduler = _scheduler_alone()
    workers = {name: _worker(address, name, "--no-nanny") for name in ("w0", "w1")}
    watcher = distributed.Client(address, timeout="60s")
    try:
        watcher.wait_for_workers(2, timeout=60)
        yield address, workers, watcher
    finally:
        watcher.close()
        _stop(scheduler, *workers.values())


def test_a_worker_killed_mid_run_changes_nothing(grid_net, trips_file, tmp_path):
    killed: list[str] = []
    with _killable_workers() as (address, workers, watcher):
        _calibrate(grid_net, trips_file, tmp_path / "local")
        thread = _killing_a_busy_worker(watcher, workers, "run-", killed)
        _calibrate(grid_net, trips_file, tmp_path / "dask", address)
        thread.join()
        assert killed, "no fit task was seen running"
        for name in OUTPUTS:
            local = (tmp_path / "local" / name).read_bytes()
            assert (tmp_path / "dask" / name).read_bytes() == local, name


def test_a_worker_killed_mid_sweep_changes_nothing(midtown_net, root, tmp_path):
    """The fleet run of the killed worker runs again on the other; the sweep's files are the
    local ones, each run's written once."""
    from sumo_scaling.fleet.config import SimulationConfig
    from sumo_scaling.fleet.requests import build_requests
    from sumo_scaling.fleet.sweep import run_sweep

    net = load_network(midtown_net)
    begin, end = 21 * 3600.0, 21 * 3600.0 + 900
    trips = root / "scenarios" / "data" / "yellow_tripdata_2016-06-09_2105.csv"
    requests, routes, _ = build_requests(net, trips, begin, end)
    config = SimulationConfig(begin_s=begin, end_s=end)
    free = [TravelTimes.free_flow(net)]
    killed: list[str] = []
    with _killable_workers() as (address, workers, watcher):
        here, dask = tmp_path / "here", tmp_path / "dask"
        run_sweep(net, requests, routes, config, [10, 20, 30], free, here, tune_speeds=False)
        thread = _killing_a_busy_worker(watcher, workers, "_simulate_files", killed)
        run_sweep(net, requests, routes, config, [10, 20, 30], free, dask, False, cluster=address)
        thread.join()
        assert killed, "no fleet run was seen running"
        assert sorted(p.name for p in dask.iterdir() if p.is_dir()) == [
            "free_10",
            "free_20",
            "free_30",
        ]
        for name in ("sweep.csv", "free_10/kpis.json", "free_30/requests.parquet"):
            assert (dask / name).read_bytes() == (here / name).read_bytes(), name


def _slow_sum() -> Callable[[np.ndarray], float]:
    """A task that sums its data in 0.3 s, local so that workers get it by value."""

    def slow_sum(data: np.ndarray) -> float:
        time.sleep(0.3)
        return float(data.sum())

    return slow_sum


def _cancelling_running_tasks(scheduler: str, times: int, cancelled: list) -> threading.Thread:
    """A started thread that force-cancels ``times`` running ``slow_sum`` tasks, one after
    another, from a client of its own, recording their keys in ``cancelled``."""

    def cancel() -> None:
        with distributed.Client(scheduler, timeout="60s") as watcher:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and len(cancelled) < times:
                keys = [k for ks in watcher.processing().values() for k in ks]
                for key in keys:
                    if str(key).startswith("slow_sum") and key not in cancelled:
                        watcher.cancel([distributed.Future(key, watcher)], force=True)
                        cancelled.append(key)
                        break
                time.sleep(0.01)

    thread = threading.Thread(target=cancel)
    thread.start()
    return thread


def test_a_task_cancelled_while_its_data_lives_is_sent_again(scheduler):
    """The scheduler cancels a task whose data died with its worker, often before the client
    hears that the data is lost: a task cancelled while its data is still held is sent again,
    and every result comes back."""
    from sumo_scaling.core.cluster import connect, map_tasks

    items = [np.full(1000, float(i)) for i in range(6)]
    cancelled: list[str] = []
    thread = _cancelling_running_tasks(scheduler, 1, cancelled)
    with connect(scheduler) as client:
        results = dict(map_tasks(client, _slow_sum(), items, {}, per_thread=1))
    thread.join()
    assert cancelled, "no task was seen running"
    assert results == {i: 1000.0 * i for i in range(6)}


def test_a_task_cancelled_again_and_again_is_one_line(scheduler):
    """A task the cluster cancels more often than it is sent again ends the run with one
    InputError naming the cancellation."""
    from sumo_scaling.core.cluster import LOST_ITEM_RESENDS, connect, map_tasks
    from sumo_scaling.core.errors import InputError

    cancelled: list[str] = []
    thread = _cancelling_running_tasks(scheduler, LOST_ITEM_RESENDS + 1, cancelled)
    with connect(scheduler) as client, pytest.raises(InputError) as caught:
        list(map_tasks(client, _slow_sum(), [np.ones(10)], {}, per_thread=1))
    thread.join()
    assert len(cancelled) == LOST_ITEM_RESENDS + 1
    assert str(caught.value).startswith("the Dask cluster cancelled a task: ")
    assert "\n" not in str(caught.value)


def test_shared_values_lost_with_their_only_worker_are_sent_again():
    """Dask keeps a shared value on one worker only (its memory manager drops the other
    copies, or the others joined later): when that worker dies, the value is sent again and
    every result comes back."""
    import signal

    from sumo_scaling.core.cluster import connect, map_tasks

    address, scheduler = _scheduler_alone()
    procs = [scheduler, _worker(address, "w0", "--no-nanny")]
    results = {}
    try:
        with connect(address) as client:
            items = [np.full(1000, float(i)) for i in range(4)]
            for i, total in map_tasks(client, np.sum, items, {"axis": 0}, per_thread=1):
                results[i] = total
                if i == 0:  # the only worker, holding the shared values, dies between items
                    procs[1].send_signal(signal.SIGKILL)
                    procs[1].wait(timeout=30)
                    while client.nthreads():
                        time.sleep(0.1)
                    procs.append(_worker(address, "w1"))
                    client.wait_for_workers(1, timeout=60)
    finally:
        _stop(*procs)
    assert results == {i: 1000.0 * i for i in range(4)}


def test_large_items_go_to_the_workers_outside_the_task_graph(scheduler):
    """Items of 24 MB each (a dense period's trips are hundreds) reach the workers without
    Dask's warning of a large task graph, which the scheduler would hold; the results come back
    in full."""
    import warnings

    from sumo_scaling.core.cluster import connect, map_tasks

    items = [np.full(3_000_000, float(i)) for i in range(3)]
    with connect(scheduler) as client, warnings.catch_warnings():
        warnings.simplefilter("error")  # Dask's "Sending large graph of size ..." is a UserWarning
        results = dict(map_tasks(client, np.sum, items, {"axis": 0}, per_thread=1))
    assert results == {i: 3_000_000 * i for i in range(3)}


def test_loaded_data_is_not_held_once_sent():
    """With ``load``, each item's data is made right before it is sent and is not held here
    while its task runs; the results are those of the loaded data."""
    import gc
    import weakref

    from sumo_scaling.core.cluster import connect, map_tasks

    class Payload(np.ndarray):
        pass

    loaded: dict[int, weakref.ref] = {}

    def load(i: int) -> Payload:
        data = np.full(100_000, float(i)).view(Payload)
        loaded[i] = weakref.ref(data)
        return data

    results = {}
    with connect("local:1") as client:
        for i, total in map_tasks(client, np.sum, range(4), {}, per_thread=2, load=load):
            gc.collect()
            assert loaded[i]() is None, f"item {i}'s data held while its task ran"
            results[i] = total
    assert results == {i: 100_000 * i for i in range(4)}


def test_local_workers_keep_glibcs_adaptive_malloc():
    """Dask's nanny gives its workers MALLOC_TRIM_THRESHOLD_, which turns off glibc's adaptive
    mmap threshold (the fits' numpy temporaries then fault in anew each time); ``local:N``
    workers go without it, and keep the nanny's other settings."""
    import os

    from sumo_scaling.core.cluster import connect

    with connect("local:1") as client:
        trim = client.run(lambda: os.environ.get("MALLOC_TRIM_THRESHOLD_"))
        omp = client.run(lambda: os.environ.get("OMP_NUM_THREADS"))
    assert list(trim.values()) == [None]
    assert list(omp.values()) == ["1"]


def test_a_scheduler_without_workers_is_one_line_naming_it(monkeypatch):
    from sumo_scaling.core import cluster
    from sumo_scaling.core.errors import InputError

    address, proc = _scheduler_alone()
    monkeypatch.setattr(cluster, "WORKERS_TIMEOUT_S", 3)
    try:
        with pytest.raises(InputError) as caught, cluster.connect(address):
            pass
        assert str(caught.value) == (
            f"the Dask scheduler at {address} has no workers after 3 s:"
            f" start them with 'dask worker {address}'"
        )
    finally:
        _stop(proc)


def test_workers_that_join_later_get_work():
    """Items are counted against the workers of the moment: once a second worker joins, two
    items run at a time."""
    from sumo_scaling.core.cluster import connect, map_tasks

    def busy(item: int) -> tuple[str, float, float]:
        start = time.monotonic()
        time.sleep(0.5)
        return distributed.get_worker().name, start, time.monotonic()

    address, scheduler = _scheduler_alone()
    procs = [scheduler, _worker(address, "w0")]
    runs = []
    try:
        with connect(address) as client:
            for i, run in map_tasks(client, busy, range(8), {}, per_thread=1):
                runs.append(run)
                if i == 0:  # one worker so far, so one item at a time
                    procs.append(_worker(address, "w1"))
                    client.wait_for_workers(2, timeout=60)
    finally:
        _stop(*procs)
    assert {name for name, _, _ in runs} == {"w0", "w1"}
    later = sorted(runs[1:], key=lambda run: run[1])
    assert any(b[1] < a[2] for a, b in zip(later, later[1:])), "never two items at a time"


def test_an_item_no_worker_takes_is_one_line(monkeypatch):
    """With its only worker gone, an item is tried again and then ends in one InputError."""
    from sumo_scaling.core import cluster
    from sumo_scaling.core.cluster import LOST_ITEM_RESENDS, connect, scattered
    from sumo_scaling.core.errors import InputError

    address, scheduler = _scheduler_alone()
    worker = _worker(address, "w0")
    try:
        with distributed.Client(address, timeout="60s") as up:
            up.wait_for_workers(1, timeout=60)
        monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 2)  # also each scatter's wait
        with connect(address) as client:
            worker.terminate()
            worker.wait(timeout=30)
            while client.nthreads():
                time.sleep(0.1)
            clock = time.monotonic()
            with pytest.raises(InputError, match="^cannot send a task to the Dask workers: "):
                scattered(client, np.arange(10))
            assert time.monotonic() - clock >= LOST_ITEM_RESENDS  # a second between tries
    finally:
        _stop(scheduler, worker)
