"""Speed and memory of the calibration stages on the shipped Manhattan network.

Prints a table and writes JSON (default ``benchmarks/results.json``). Sections:

- ``match``: points matched per second;
- ``route``: trips routed per second, against libsumo ``simulation.findRoute`` on the same pairs;
- ``fit``: fit time per period against trip count, per method and solver (the busiest period of
  the synthetic weekday below, its first n trips);
- ``fit_periods``: SSM's and RSM's fit time on each real period of the March weekday scenario;
- ``rsm_choice``: RSM's held-out accuracy and fit time on both shipped scenarios, by default, with
  the periods of a window fitted alone (μ = 0), with λ and δ chosen per period, and with squares
  and λ chosen per period;
- ``dense_period``: fit time per method on one dense period (70,000 trips drawn from the weekday
  08:00-08:30 trips with 150 m jitter, most with an origin-destination pair of their own);
- ``paper``, ``month``, ``month_cluster``: synthetic weekdays (150 m jitter) end to end, all four
  methods, 5 folds: two days at ``--pool none`` (the paper's workload), a month of weekdays pooled,
  and the month again on a Dask cluster (``--cluster``, default ``local:2``); ``month_volume``:
  the month's trips with MFM, SSM and RSM and no folds (reading, placing and memory at a month's
  volume);
- ``day``: a dense synthetic weekday (~300,000 trips resampled from the March 2016 sample) end to
  end through the CLI, wall time and peak memory; ``day_zones``: the same weekday from its
  coordinates and from the zone-level Parquet TLC would publish for it (each end's taxi zone),
  side by side, four methods; ``month_zones``: the month of ``month`` from its zone-level files;
- ``replay``: driving speeds tuned with SUMO in the loop (``sumo-config``) on the June 2016
  burst, 21:00-21:30, for the ASM, SSM and RSM networks in meso and micro: the last round's
  replay against the calibrated and the recorded times, the check of the written config with plain
  ``sumo``, SUMO runs and wall time; ``replay_held_out``: ASM's speeds tuned on a random half
  of those trips, the written config driven by plain ``sumo`` on the other half;
- ``controller``: one operator batch (1,500 vehicles, 150 requests) on Manhattan;
- ``fleet``: whole fleet simulations at realistic demand (the March weekday resampled to
  ~300,000 requests a day), 1,500 and 7,500 taxis, meso and micro, as real-time factor; on
  free-flow edge times or those of ``--fleet-weights``.

Usage: ``python benchmarks/run_benchmarks.py
[--sections match,route,fit,fit_periods,dense_period,day,controller,fleet] [--day-folds 0,5]
[--fleet-window 08:00-09:00] [--fleet-weights WEIGHTS.xml] [--data-dir DIR]``; sections not run
keep their last result in the JSON file, and fleet rows of another mode, size, window or edge
times stay too; each section run records beside its commit (``ran_on``) a speed gauge of the
machine (:class:`SpeedGauge`); ``--data-dir`` keeps the synthetic trip files (and calibrations)
for reruns.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.sparse as sp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from threadpoolctl import threadpool_limits  # noqa: E402

from sumo_scaling.calibration.config import CalibrationConfig, json_number  # noqa: E402
from sumo_scaling.calibration.fitting import fit_period  # noqa: E402
from sumo_scaling.calibration.pipeline import calibrate  # noqa: E402
from sumo_scaling.calibration.problem import EdgeTerms, FitProblem, upper_bounds  # noqa: E402
from sumo_scaling.calibration.rsm import RsmOptions  # noqa: E402
from sumo_scaling.core.matching import Candidates, EdgeMatcher  # noqa: E402
from sumo_scaling.core.network import build_network, load_network  # noqa: E402
from sumo_scaling.core.routing import Router, findroute_distance_routes  # noqa: E402
from sumo_scaling.core.trips import read_trips  # noqa: E402
from sumo_scaling.core.zones import TLC_ZONES, load_zone_map, zone_level_records  # noqa: E402
from sumo_scaling.fleet.demand import resample_trips, write_trips_csv  # noqa: E402

NET_DIR = ROOT / "nets" / "manhattan"
BOUNDARY = NET_DIR / "manhattan-boundary.geojson"
MARCH = ROOT / "scenarios" / "data" / "yellow_tripdata_2016-03_sample.csv.gz"
JUNE = ROOT / "scenarios" / "data" / "yellow_tripdata_2016-06-09_2105.csv"


def _day_file(tmp: Path, n: int) -> Path:
    path = tmp / f"weekday_{n}.csv.gz"
    if not path.is_file():
        write_trips_csv(path, resample_trips(pd.read_csv(MARCH), n, seed=1))
    return path


def bench_match(net, trips) -> dict:
    matcher = EdgeMatcher(net)
    x = np.concatenate([trips.pickup_x, trips.dropoff_x])
    y = np.concatenate([trips.pickup_y, trips.dropoff_y])
    t = time.perf_counter()
    matcher.candidates(x, y)
    dt = time.perf_counter() - t
    return {"points": len(x), "seconds": round(dt, 2), "points_per_s": round(len(x) / dt)}


def bench_route(net_file, net, trips, n_findroute: int = 500) -> dict:
    rng = np.random.default_rng(0)
    matcher = EdgeMatcher(net)
    co = matcher.candidates(trips.pickup_x.to_numpy(), trips.pickup_y.to_numpy())
    cd = matcher.candidates(trips.dropoff_x.to_numpy(), trips.dropoff_y.to_numpy())
    ok = co.matched & cd.matched
    o, d = co.edge[ok, 0], cd.edge[ok, 0]
    router = Router(net)
    single = (
        Candidates(o[:, None], np.zeros((len(o), 1)), np.zeros((len(o), 1))),
        Candidates(d[:, None], net.length_m[d][:, None], np.zeros((len(d), 1))),
    )
    t = time.perf_counter()
    routes = router.route(*single)
    dt_single = time.perf_counter() - t
    cands = tuple(Candidates(c.edge[ok], c.pos_m[ok], c.dist_m[ok]) for c in (co, cd))
    t = time.perf_counter()
    router.route(*cands, trips.distance_m.to_numpy()[ok])
    dt_cand = time.perf_counter() - t
    sample = rng.choice(len(o), min(n_findroute, len(o)), replace=False)
    pairs = [(net.edge_id[o[i]], net.edge_id[d[i]]) for i in sample]
    timing: dict = {}
    lengths = [length for _, length in findroute_distance_routes(net_file, pairs, timing)]
    dt_fr = timing["route_s"] / len(sample)
    ref = np.array(lengths, float)
    mine = routes.distance_m[sample]
    both = np.isfinite(mine) & (ref > 0)
    return {
        "trips": int(len(o)),
        "batched_single_pair_trips_per_s": round(len(o) / dt_single),
        "batched_4x4_candidates_trips_per_s": round(len(o) / dt_cand),
        "findroute_trips_per_s": round(1 / dt_fr, 1),
        "speedup_single_pair": round(dt_fr * len(o) / dt_single, 1),
        "speedup_4x4_candidates": round(dt_fr * len(o) / dt_cand, 1),
        "max_length_difference_m": round(float(np.max(np.abs(mine[both] - ref[both]))), 3),
        "findroute_sample": int(len(sample)),
    }


def _best_time(fn, *args, repeat_below_s: float = 0.5, **kwargs):
    """Least wall time of up to 5 calls (one if the first takes ``repeat_below_s`` or more)."""
    best, out = np.inf, None
    for _ in range(5):
        c = time.perf_counter()
        out = fn(*args, **kwargs)
        best = min(best, time.perf_counter() - c)
        if best >= repeat_below_s:
            break
    return best, out


#: The speed gauge's matrix (trips x edges, nonzeros per trip) and seconds between its samples.
GAUGE_SHAPE = (100_000, 7_500, 35)
GAUGE_EVERY_S = 300.0


class SpeedGauge:
    """The machine's speed beside a section's timings, which vary by 2x and more between hours
    on the same code: milliseconds per pair of products m x and mᵀr, on one thread, of a fixed
    random matrix shaped like a dense period's routes (the fits spend most of their time in
    such products), sampled when the section starts, every :data:`GAUGE_EVERY_S` while it runs
    (beside its work, so under its load) and when it ends."""

    def __init__(self) -> None:
        n, k, per_row = GAUGE_SHAPE
        rng = np.random.default_rng(0)
        cols = np.sort(rng.integers(0, k, (n, per_row)), axis=1).ravel()
        indptr = np.arange(0, n * per_row + 1, per_row)
        self.m = sp.csr_matrix((rng.random(n * per_row), cols, indptr), shape=(n, k))
        self.samples_ms: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._every, daemon=True)

    def sample(self, pairs: int = 20) -> None:
        x, r = np.ones(self.m.shape[1]), np.ones(self.m.shape[0])
        with threadpool_limits(1):
            start = time.perf_counter()
            for _ in range(pairs):
                self.m @ x
                self.m.T @ r
        self.samples_ms.append(1e3 * (time.perf_counter() - start) / pairs)

    def _every(self) -> None:
        while not self._stop.wait(GAUGE_EVERY_S):
            self.sample()

    def __enter__(self) -> SpeedGauge:
        self.sample()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.sample()

    def summary(self) -> dict:
        ms = np.array(self.samples_ms)
        return {
            "median_ms": round(float(np.median(ms)), 2),
            "min_ms": round(float(ms.min()), 2),
            "max_ms": round(float(ms.max()), 2),
            "samples": len(ms),
        }


def _gauged(result: dict, section: str, bench, *args):
    """``bench(*args)`` with the speed gauge beside it, recorded in ``result``'s ``ran_on``."""
    with SpeedGauge() as gauge:
        out = bench(*args)
    summary = result["ran_on"][section]["gauge"] = gauge.summary()
    print(section, "gauge", summary, flush=True)
    return out


def _commit() -> str:
    """The commit the benchmark runs on (``+`` if the work tree has changes)."""
    git = ["git", "-C", str(ROOT)]
    head = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run([*git, "status", "--porcelain", "-uno"], capture_output=True, text=True)
    return head.stdout.strip() + ("+" if dirty.stdout.strip() else "")


def bench_dense_period(net, tmp: Path, n_drawn: int = 70_000, jitter_m: float = 150.0) -> dict:
    """Fit time per method on one dense 30-minute period: ``n_drawn`` trips drawn from the
    weekday trips of 08:00-08:30 with ``jitter_m`` jitter, so that most have an OD pair of
    their own."""
    records = pd.read_csv(MARCH)
    pickup = pd.to_datetime(records.tpep_pickup_datetime)
    morning = records[(pickup.dt.day_of_week < 5) & (pickup.dt.hour == 8) & (pickup.dt.minute < 30)]
    path = tmp / "dense_period.csv.gz"
    write_trips_csv(path, resample_trips(morning, n_drawn, jitter_m=jitter_m, time_jitter_s=0.0))
    config = CalibrationConfig(methods=("mfm",), folds=0, jobs=1)
    cal = calibrate(net, path, config, boundary=BOUNDARY)
    rows = np.flatnonzero(cal.trips.period.to_numpy() == np.bincount(cal.trips.period).argmax())
    key = (cal.trips.origin_edge + "|" + cal.trips.destination_edge).to_numpy()[rows]
    edges = EdgeTerms.of(net, 1.609, 1000.0)
    problem = FitProblem(cal.route_matrix[rows], cal.trips.duration_s.to_numpy()[rows], key, edges)
    out = {
        "drawn": n_drawn,
        "jitter_m": jitter_m,
        "trips": int(len(rows)),
        "distinct_od_pairs": int(len(np.unique(key))),
        "fit_s": {},
    }
    ssm = None
    for method in ("mfm", "ssm", "asm", "rsm"):
        clock = time.perf_counter()
        with threadpool_limits(1, user_api="blas"):  # as the calibration's fit jobs run
            fit = fit_period(method, problem, ssm=ssm)
        out["fit_s"][method] = round(time.perf_counter() - clock, 2)
        ssm = fit if method == "ssm" else ssm
        print(f"  dense period {method}: {out['fit_s'][method]} s", flush=True)
    out["fit_s_total"] = round(sum(out["fit_s"].values()), 2)
    out["rsm_strength"] = float(fit.strength)
    out["rsm_huber_s"] = json_number(fit.huber_s)
    print("dense_period", out, flush=True)
    return out


def bench_fit_periods(net) -> dict:
    """Per-period fit time of SSM and RSM on the real periods of the March weekday scenario."""
    cal = calibrate(
        net, MARCH, CalibrationConfig(methods=("mfm",), folds=0, pool="weekdays"), boundary=BOUNDARY
    )
    period = cal.trips.period.to_numpy()
    t_s = cal.trips.duration_s.to_numpy()
    key = (cal.trips.origin_edge + "|" + cal.trips.destination_edge).to_numpy()
    upper = upper_bounds(net.speed_mps, 1.609 / 3.6)
    edges = EdgeTerms(net.free_flow_time_s, upper, cal.edge_cells, net.length_m)
    rows = []
    for p in range(period.max() + 1):
        r = np.flatnonzero(period == p)
        problem = FitProblem(cal.route_matrix[r], t_s[r], key[r], edges)
        t_ssm, ssm = _best_time(fit_period, "ssm", problem)
        t_rsm, rsm = _best_time(fit_period, "rsm", problem)
        t_beside, _ = _best_time(fit_period, "rsm", problem, ssm=ssm)
        rows.append((len(r), t_ssm, t_rsm, t_beside, rsm.strength))
    n, t_ssm, t_rsm, t_beside, strength = (np.array(v) for v in zip(*rows))
    alone, beside = t_rsm / t_ssm, t_beside / t_ssm
    over = alone > 3.0
    out = {
        "periods": len(rows),
        "trips": int(n.sum()),
        "trips_per_period_median": int(np.median(n)),
        "ssm_s_total": round(float(t_ssm.sum()), 2),
        "rsm_s_total": round(float(t_rsm.sum()), 2),
        "rsm_beside_ssm_extra_s_total": round(float(t_beside.sum()), 2),
        "rsm_over_ssm_total": round(float(t_rsm.sum() / t_ssm.sum()), 2),
        "rsm_over_ssm_median": round(float(np.median(alone)), 2),
        "rsm_over_ssm_max": round(float(alone.max()), 2),
        "rsm_beside_ssm_extra_over_ssm_median": round(float(np.median(beside)), 2),
        "periods_rsm_over_3x_ssm": int(over.sum()),
        "rsm_s_max_of_those": round(float(t_rsm[over].max()), 3) if over.any() else 0.0,
        "trips_max_of_those": int(n[over].max()) if over.any() else 0,
        "strengths_chosen": {
            str(v): int(c) for v, c in zip(*np.unique(strength, return_counts=True))
        },
    }
    print("fit_periods", out, flush=True)
    return out


def bench_rsm_choice(net) -> list[dict]:
    """RSM's held-out accuracy and fit time on both shipped scenarios (5 folds, with MFM as the
    reference): as configured by default (λ, Huber's δ and the smoothing μ chosen per window of
    periods), with the window's periods fitted alone (μ = 0), with λ and δ chosen per period, and
    with squares and λ chosen per period."""
    variants = {
        "default": RsmOptions(),
        "periods alone": RsmOptions(smoothings=(0.0,)),
        "chosen per period": RsmOptions(window_periods=1),
        "squares, per period": RsmOptions(huber_grid_s=(np.inf,), window_periods=1),
    }
    out = []
    for name, trips, pool in (("march_weekday", MARCH, "weekdays"), ("june_burst", JUNE, "none")):
        for variant, rsm in variants.items():
            config = CalibrationConfig(methods=("mfm", "rsm"), folds=5, pool=pool, rsm=rsm)
            cal = calibrate(net, trips, config, boundary=BOUNDARY)
            methods = cal.summary["methods"]
            held, mfm = methods["rsm"]["held_out"], methods["mfm"]["held_out"]
            chosen = {
                field: [str(v) for v in methods["rsm"][field]["in_sample_per_period"]]
                for field in ("huber_s", "smoothing")
            }
            row = {
                "scenario": name,
                "rsm": variant,
                "trips": cal.summary["n_trips_used"],
                "periods": cal.summary["n_periods"],
                "fit_s": round(cal.summary["timings_s"]["fit"], 1),
                "held_out_p50_s": held["p50_s"],
                "held_out_p50_over_mfm": round(held["p50_s"] / mfm["p50_s"], 4),
                "held_out_p95_min": round(held["p95_s"] / 60, 3),
                "mfm_held_out_p50_s": mfm["p50_s"],
            }
            for field, values in chosen.items():
                row[f"{field}_in_sample"] = {v: values.count(v) for v in sorted(set(values))}
            print("rsm_choice", row, flush=True)
            out.append(row)
    return out


def bench_fit(net, day_file) -> list[dict]:
    """Per-period fit time on the busiest period's first n trips, per method and solver."""
    cal = calibrate(net, day_file, CalibrationConfig(methods=("mfm",), folds=0), boundary=BOUNDARY)
    period = cal.trips.period.to_numpy()
    busiest = np.flatnonzero(period == np.bincount(period).argmax())
    a_all = cal.route_matrix[busiest]
    t_all = cal.trips.duration_s.to_numpy()[busiest]
    key = (cal.trips.origin_edge + "|" + cal.trips.destination_edge).to_numpy()[busiest]
    free = net.free_flow_time_s
    edges = EdgeTerms(free, upper_bounds(net.speed_mps, 1.609 / 3.6), cal.edge_cells, net.length_m)
    fixed = RsmOptions(strength=30.0)
    cases = (
        ("ssm", "clarabel", None),
        ("ssm", "cvxpy", None),
        ("ssm", "lsq", None),
        ("asm", "highs-ds", None),
        ("asm", "highs-ipm", None),
        ("asm", "cvxpy", None),
        ("rsm", "clarabel", fixed),
        ("rsm", "clarabel", RsmOptions()),
        ("rsm", "beside ssm", RsmOptions()),
    )
    rows = []
    for n in (100, 300, 1000, 3000, len(busiest)):
        ssm = None
        for method, solver, rsm in cases:
            if solver == "lsq" and n > 300 or solver == "cvxpy" and n > 3000:
                continue
            problem = FitProblem(a_all[:n], t_all[:n], key[:n], edges)
            dt, fit = _best_time(
                fit_period,
                method,
                problem,
                solver if solver != "beside ssm" else None,
                rsm or RsmOptions(),
                # a calibration fitting SSM too hands its fit to RSM: RSM's extra time
                ssm=ssm if solver == "beside ssm" else None,
            )
            if (method, solver) == ("ssm", "clarabel"):
                ssm = fit
            a, t = problem.averaged()
            r = a @ (fit.factor * free) - t
            label = solver
            if method == "rsm" and solver == "clarabel":
                label = "clarabel, λ=30" if rsm.strength else "clarabel, λ by inner CV"
            elif solver == "beside ssm":
                label = "clarabel, λ by inner CV, beside SSM (extra time)"
            rows.append(
                {
                    "trips": n,
                    "observations": a.shape[0],
                    "observed_edges": int(fit.observed.sum()),
                    "method": method,
                    "solver": label,
                    "seconds": round(dt, 3),
                    "objective": float(np.sum(r**2) if method != "asm" else np.sum(np.abs(r))),
                }
            )
            print(f"  fit {method}/{label} n={n}: {dt:.2f} s", flush=True)
    return rows


def _calibrate_cli(trips: list[str], out: Path, *options: str) -> tuple[float, dict, dict]:
    """``sumo-scaling calibrate`` on Manhattan in a child process: wall seconds, peak memory
    (GiB: ``peak_rss_gib`` of the largest process waited for, ``peak_pss_gib`` of the calibration's
    process tree, shared pages counted once, sampled every 0.5 s or, where a sample takes longer
    than 10 ms (large processes), 50 times as long as a sample: at most 2 % of a core) and the
    summary."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    net = build_network(NET_DIR / "manhattan_highways_2019-10-26.osm.gz")
    cmd = [sys.executable, "-m", "sumo_scaling.cli", "calibrate", "--net", str(net), "--trips"]
    cmd += [*trips, "--boundary", str(BOUNDARY), *options, "--out", str(out), "-q"]
    t = time.perf_counter()
    with tempfile.TemporaryFile("w+") as stderr:  # a file: a full pipe would stall the child
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=stderr, text=True)
        peak_pss_kib = 0
        while proc.poll() is None:
            clock = time.perf_counter()
            peak_pss_kib = max(peak_pss_kib, _tree_pss_kib(proc.pid))
            time.sleep(max(0.5, 50 * (time.perf_counter() - clock)))
        wall = time.perf_counter() - t
        if proc.returncode != 0:
            stderr.seek(0)
            raise RuntimeError(stderr.read())
    peak_kib = max(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, before)
    memory = {
        "peak_rss_gib": round(peak_kib / 2**20, 2),
        "peak_pss_gib": round(peak_pss_kib / 2**20, 2),
    }
    return wall, memory, json.loads((out / "summary.json").read_text())


def _tree_pss_kib(pid: int) -> int:
    """Proportional set size (KiB) of a process and its descendants, from /proc (0: gone)."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            rollup = Path(f"/proc/{p}/smaps_rollup").read_text().splitlines()
            total += next(int(line.split()[1]) for line in rollup if line.startswith("Pss:"))
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except (OSError, StopIteration, ValueError):
            continue
    return total


def _day_run(trips, out: Path, methods: str, folds: int) -> dict:
    """One weekday file calibrated end to end through the CLI: time, memory, counts."""
    wall, memory, summary = _calibrate_cli(
        [str(trips)], out, "--methods", methods, "--folds", str(folds)
    )
    return {
        "folds": folds,
        "rows": summary["n_trips_read"],
        "trips_used": summary["n_trips_used"],
        "wall_s": round(wall, 1),
        **memory,
        "timings_s": summary["timings_s"],
        "held_out_p50_s": {m: v["held_out"]["p50_s"] for m, v in summary["methods"].items()},
    }


def bench_day(day_file, folds: int, tmp: Path) -> dict:
    return _day_run(day_file, tmp / f"day_out_{folds}", "mfm,ssm,asm", folds)


def _zone_version(coordinate_file: str | Path) -> Path:
    """The zone-level Parquet TLC would publish today for a coordinate trip file (beside it)."""
    path = Path(coordinate_file)
    out = path.with_name(path.name.split(".")[0] + "_zones.parquet")
    if not out.is_file():
        zones = load_zone_map(TLC_ZONES)
        records = zone_level_records(pd.read_csv(path, dtype=str), zones)
        for col in ("tpep_pickup_datetime", "tpep_dropoff_datetime"):
            records[col] = pd.to_datetime(records[col])
        records["trip_distance"] = records.trip_distance.astype(float)
        records.to_parquet(out, index=False)
    return out


def bench_day_zones(day_file, folds: int, tmp: Path) -> dict:
    """The dense weekday end to end from its coordinates and from its zone-level version, one
    after the other: wall time and memory of each, and their ratios."""
    rows = {}
    for kind, trips in (("coordinates", day_file), ("zones", _zone_version(day_file))):
        rows[kind] = _day_run(trips, tmp / f"day_{kind}_{folds}", "mfm,ssm,asm,rsm", folds)
        print("day_zones", folds, kind, rows[kind], flush=True)
    c, z = rows["coordinates"], rows["zones"]
    return {
        "folds": folds,
        **rows,
        "zones_over_coordinates": {
            "wall": round(z["wall_s"] / c["wall_s"], 3),
            "peak_pss": round(z["peak_pss_gib"] / c["peak_pss_gib"], 3),
            "peak_rss": round(z["peak_rss_gib"] / c["peak_rss_gib"], 3),
        },
    }


def _weekday_files(tmp: Path, days: int, trips_per_day: int) -> list[str]:
    """One synthetic weekday file per day of March 2016's first ``days`` weekdays, drawn from the
    March sample with 150 m jitter (most trips of a dense period with an OD pair of their own)."""
    records = pd.read_csv(MARCH)
    dates = [d for d in pd.date_range("2016-03-01", "2016-03-31") if d.day_of_week < 5][:days]
    files = []
    for k, date in enumerate(dates):
        path = tmp / f"weekday_{date:%Y-%m-%d}_{trips_per_day}.csv.gz"
        if not path.is_file():
            day = resample_trips(records, trips_per_day, f"{date:%Y-%m-%d}", jitter_m=150.0, seed=k)
            write_trips_csv(path, day)
        files.append(str(path))
    return files


def _distinct_od_share(out: Path) -> float:
    """Share of the busiest period's trips with an origin-destination edge pair of their own."""
    trips = pd.read_parquet(
        out / "trips.parquet", columns=["period", "origin_edge", "destination_edge"]
    )
    busiest = trips[trips.period == trips.period.value_counts().idxmax()]
    counts = busiest.groupby(["origin_edge", "destination_edge"]).size()
    return round(float((counts == 1).sum() / len(busiest)), 3)


def bench_workload(
    tmp: Path,
    days: int,
    trips_per_day: int,
    pool: str,
    cluster: str = "",
    methods: str = "mfm,ssm,asm,rsm",
    folds: int = 5,
    zones: bool = False,
) -> dict:
    """Synthetic weekdays calibrated end to end, periods by ``pool`` (``zones``: from the
    zone-level version of their files)."""
    files = _weekday_files(tmp, days, trips_per_day)
    if zones:
        files = [str(_zone_version(f)) for f in files]
    kind = "_zones" if zones else ""
    out = tmp / f"workload_{days}_{pool}_{cluster.replace(':', '')}_{methods}_{folds}{kind}"
    options = ["--pool", pool, "--folds", str(folds), "--methods", methods]
    options += ["--cluster", cluster] if cluster else []
    wall, memory, summary = _calibrate_cli(files, out, *options)
    row = {
        "days": days,
        "trips_per_day": trips_per_day,
        "pool": pool,
        "methods": methods,
        "folds": folds,
        "cluster": cluster or "local processes",
        "input": "zone-level" if zones else "coordinates",
        "rows": summary["n_trips_read"],
        "trips_used": summary["n_trips_used"],
        "periods": summary["n_periods"],
        "busiest_period_trips": summary["trips_per_period"]["max"],
        "busiest_period_own_od_share": _distinct_od_share(out),
        "wall_s": round(wall, 1),
        **memory,
        "timings_s": summary["timings_s"],
        "held_out_p50_s": {m: v["held_out"]["p50_s"] for m, v in summary["methods"].items()},
    }
    print("workload", row, flush=True)
    return row


def bench_replay(tmp: Path, methods=("asm", "ssm", "rsm"), modes=("meso", "micro")) -> list:
    """``sumo-config`` on the June burst's calibration, per method and SUMO mode."""
    from sumo_scaling.fleet.config import SimulationConfig
    from sumo_scaling.fleet.sumocfg import write_calibrated_config

    cal = tmp / "june-calibration"
    if not (cal / "summary.json").is_file():
        _calibrate_cli(
            [str(ROOT / "scenarios" / "data" / "yellow_tripdata_2016-06-09_2105.csv")],
            cal,
            "--methods",
            ",".join(methods),
            "--folds",
            "0",
        )
    rows = []
    for method in methods:
        for mode in modes:
            clock = time.perf_counter()
            config = SimulationConfig(meso=mode == "meso")
            report = write_calibrated_config(cal, method, tmp / f"cfg-{method}-{mode}", config)
            last, check = report["rounds"][-1], report["config_check"]
            row = {
                "method": method,
                "mode": mode,
                "trips": last["trips"],
                "first_round": report["rounds"][0]["simulated_vs_calibrated"],
                "simulated_vs_calibrated": last["simulated_vs_calibrated"],
                "simulated_over_calibrated": last["simulated_over_calibrated"],
                "simulated_vs_recorded": last["simulated_vs_recorded"],
                "calibrated_vs_recorded": last["calibrated_vs_recorded"],
                "waiting_share": last["waiting_share"],
                "plain_sumo": {
                    k: check[k] for k in ("simulated_vs_calibrated", "simulated_vs_recorded")
                },
                "plain_sumo_over_calibrated": check["simulated_over_calibrated"],
                "fastest_routes": {
                    k: last.get("fastest_routes", {}).get(k)
                    for k in ("simulated_vs_calibrated", "simulated_over_calibrated")
                },
                "plain_sumo_fastest_routes": {
                    k: check.get("fastest_routes", {}).get(k)
                    for k in ("simulated_vs_calibrated", "simulated_over_calibrated")
                },
                "sumo_runs": report["sumo_runs"],
                "wall_s": round(time.perf_counter() - clock, 1),
            }
            print("replay", row, flush=True)
            rows.append(row)
    return rows


def bench_replay_held_out(tmp: Path, method: str = "asm", modes=("meso", "micro")) -> list:
    """Speeds tuned on a random half of the June burst's trips, the written config driven by
    plain ``sumo`` on the other half (trips the tuning never saw)."""
    from sumo_scaling.fleet.config import SimulationConfig
    from sumo_scaling.fleet.replay import replay, replay_table
    from sumo_scaling.fleet.sumocfg import calibration_inputs, check_config, write_config_files
    from sumo_scaling.fleet.tuning import tune_window

    network, times, requests, weights = calibration_inputs(tmp / "june-calibration", method)
    half = np.random.default_rng(0).random(len(requests)) < 0.5
    t = requests.request_time_s.to_numpy()
    rows = []
    for mode in modes:
        clock = time.perf_counter()
        config = SimulationConfig(
            meso=mode == "meso", fleet=1, begin_s=float(t.min()), end_s=float(t.max()) + 1.0
        ).validated()
        tuning = tune_window(network, requests[half], times, config)
        out = tmp / f"held-out-{method}-{mode}"
        out.mkdir(exist_ok=True)
        write_config_files(out, network, tuning, config, weights)
        unseen = replay(network, requests[~half], times, config, fastest_too=True)
        checked = check_config(out / "calibrated.sumocfg", unseen, config.seed)
        row = {
            "method": method,
            "mode": mode,
            "tuned_on": tuning.report()["rounds"][-1],
            "held_out_at_calibrated_speeds": replay_table(unseen),
            "held_out_plain_sumo": replay_table(checked),
            "wall_s": round(time.perf_counter() - clock, 1),
        }
        print("replay_held_out", row, flush=True)
        rows.append(row)
    return rows


def bench_controller(net, factor: float, repeats: int = 20) -> dict:
    """One batch on edge times of ``factor`` x free flow (Manhattan's MFM factors are 2-3)."""
    from sumo_scaling.fleet.operator import FleetController

    ctl = FleetController(net)
    ctl.set_traveltimes(factor * net.free_flow_time_s)
    rng = np.random.default_rng(0)
    served = np.flatnonzero(ctl.served_edge)
    veh = rng.choice(served, 1500)
    busy = rng.random(1500) < 0.5
    req = rng.choice(served, 150)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        a = ctl.assign(
            req,
            0.5 * net.length_m[req],
            rng.uniform(1000, 5000, 150),
            rng.uniform(300, 360, 150),
            veh,
            0.5 * net.length_m[veh],
            np.where(busy, rng.uniform(0, 300, 1500), 0.0),
        )
        times.append(time.perf_counter() - t)
    return {
        "traveltime_factor": factor,
        "vehicles": 1500,
        "requests": 150,
        "assigned": int(len(a.vehicle)),
        "candidate_pairs": int(a.n_candidates),
        "batch_s_median": round(float(np.median(times)), 4),
        "batch_s_max": round(float(np.max(times)), 4),
    }


def _peak_rss_gib() -> float:
    """This process's peak resident memory so far (SUMO runs inside it, through libsumo)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def bench_fleet(
    net, window: str, fleets=(1500, 7500), modes=("meso", "micro"), weights: str = ""
) -> list[dict]:
    from sumo_scaling.core.clock import parse_clock
    from sumo_scaling.core.weights import TravelTimes
    from sumo_scaling.fleet.config import SimulationConfig
    from sumo_scaling.fleet.requests import build_requests
    from sumo_scaling.fleet.simulation import simulate

    times = TravelTimes.from_weight_file(weights, net) if weights else None

    pooled, _, _ = build_requests(net, MARCH, 0, 86400, pool="weekdays", boundary=BOUNDARY)
    scale = 300_000 / len(pooled)
    lo, hi = (parse_clock(t) for t in window.split("-"))
    requests, routes, _ = build_requests(
        net, MARCH, lo, hi, pool="weekdays", demand_scale=scale, seed=1, boundary=BOUNDARY
    )
    out = []
    for mode in modes:
        for fleet in fleets:
            cfg = SimulationConfig(fleet=fleet, begin_s=lo, end_s=hi, meso=mode == "meso")
            res = simulate(net, requests, routes, cfg, times, progress=True)
            k = res.kpis
            row = {
                "mode": mode,
                "fleet": fleet,
                "window": window,
                "edge_times": times.name if times else "free",
                "demand_scale": round(scale, 3),
                "requests": k["requests"],
                "served_share": k["served_share"],
                "complete": k["complete"],
                "failure": k["failure"],
                "libsumo_errors": k["libsumo_errors"],
                "lost_in_sumo": k["lost_in_sumo"],
                "simulated_s": k["simulated_s"],
                "wall_s": round(res.wall_s, 1),
                "real_time_factor": round(k["simulated_s"] / res.wall_s, 1),
                # the process's peak so far: this run's where a benchmark runs one size
                "peak_rss_gib": round(_peak_rss_gib(), 2),
            }
            print("fleet", row, flush=True)
            out.append(row)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", default="match,route,fit,fit_periods,day")
    ap.add_argument("--day-trips", type=int, default=300_000)
    ap.add_argument("--day-folds", default="0,5")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results.json"))
    ap.add_argument("--fleet-window", default="08:00-09:00")
    ap.add_argument("--fleet-sizes", default="1500,7500")
    ap.add_argument("--fleet-modes", default="meso,micro")
    ap.add_argument("--fleet-weights", default="", help="weight file (default: free flow)")
    ap.add_argument("--paper-trips", type=int, default=330_000, help="trips per day of 'paper'")
    ap.add_argument("--month-days", type=int, default=22, help="weekdays of 'month'")
    ap.add_argument("--month-trips", type=int, default=300_000, help="trips per day of 'month'")
    ap.add_argument("--cluster", default="local:2", help="Dask cluster of 'month_cluster'")
    ap.add_argument("--data-dir", default="", help="keep the synthetic trip files here for reruns")
    args = ap.parse_args()
    sections = args.sections.split(",")
    net_file = build_network(NET_DIR / "manhattan_highways_2019-10-26.osm.gz")
    net = load_network(net_file)
    previous = Path(args.json)
    result: dict = json.loads(previous.read_text()) if previous.is_file() else {}
    result["machine"] = {"python": platform.python_version(), "cpus": os.cpu_count()}
    result["date"] = time.strftime("%Y-%m-%d")
    for section in sections:  # which code each section last ran on
        result.setdefault("ran_on", {})[section] = {"commit": _commit(), "date": result["date"]}
    if "controller" in sections:
        result["controller"] = _gauged(
            result, "controller", lambda: [bench_controller(net, f) for f in (1.0, 2.0)]
        )
        print("controller", result["controller"], flush=True)
    if "fleet" in sections:
        rows = _gauged(
            result,
            "fleet",
            bench_fleet,
            net,
            args.fleet_window,
            tuple(int(v) for v in args.fleet_sizes.split(",")),
            tuple(args.fleet_modes.split(",")),
            args.fleet_weights,
        )
        # a run replaces the row of the same mode, fleet, window and edge times; other rows stay
        key = lambda r: (r["mode"], r["fleet"], r["window"], r.get("edge_times", "free"))  # noqa: E731
        kept = {key(r): r for r in result.get("fleet", [])}
        kept.update({key(r): r for r in rows})
        result["fleet"] = sorted(kept.values(), key=key)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(args.data_dir or d)
        tmp.mkdir(parents=True, exist_ok=True)
        calibration = {"match", "route", "fit", "day", "day_zones"} & set(sections)
        day_file = _day_file(tmp, args.day_trips) if calibration else None
        trips = read_trips(day_file, net, BOUNDARY)[0] if {"match", "route"} & calibration else None
        if "match" in sections:
            result["match"] = _gauged(result, "match", bench_match, net, trips)
            print("match", result["match"], flush=True)
        if "route" in sections:
            result["route"] = _gauged(result, "route", bench_route, net_file, net, trips)
            print("route", result["route"], flush=True)
        if "fit" in sections:
            result["fit"] = _gauged(result, "fit", bench_fit, net, day_file)
        if "fit_periods" in sections:
            result["fit_periods"] = _gauged(result, "fit_periods", bench_fit_periods, net)
        if "rsm_choice" in sections:
            result["rsm_choice"] = _gauged(result, "rsm_choice", bench_rsm_choice, net)
        if "dense_period" in sections:
            result["dense_period"] = _gauged(result, "dense_period", bench_dense_period, net, tmp)
        month = (args.month_days, args.month_trips, "weekdays")
        workloads = {
            "paper": (2, args.paper_trips, "none", ""),
            "month": (*month, ""),
            "month_cluster": (*month, args.cluster),
            "month_volume": (*month, "", "mfm,ssm,rsm", 0),
            "month_zones": (*month, "", "mfm,ssm,asm,rsm", 5, True),
        }
        for name, (days, n, pool, *rest) in workloads.items():
            if name in sections:
                result[name] = _gauged(result, name, bench_workload, tmp, days, n, pool, *rest)
        if "replay" in sections:
            result["replay"] = _gauged(result, "replay", bench_replay, tmp)
        if "replay_held_out" in sections:
            result["replay_held_out"] = _gauged(
                result, "replay_held_out", bench_replay_held_out, tmp
            )
        folds = [int(f) for f in args.day_folds.split(",")]
        if "day_zones" in sections:
            result["day_zones"] = _gauged(
                result, "day_zones", lambda: [bench_day_zones(day_file, f, tmp) for f in folds]
            )
        if "day" in sections:
            result["day"] = _gauged(
                result, "day", lambda: [bench_day(day_file, f, tmp) for f in folds]
            )
            for r in result["day"]:
                print("day", r, flush=True)
    previous.write_text(json.dumps(result, indent=2) + "\n")
    print_table(result)


def print_table(result: dict) -> None:
    print("\n| benchmark | value |\n|---|---|")
    for r in result.get("replay_held_out", []):
        a, b = r["tuned_on"], r["held_out_plain_sumo"]
        print(
            f"| replay {r['method']} {r['mode']}, tuned on half the trips / plain sumo on the "
            f"other half, simulated vs calibrated median / p95, total ratio | "
            f"{a['simulated_vs_calibrated']['median_s']} / {a['simulated_vs_calibrated']['p95_s']}"
            f" s, {a['simulated_over_calibrated']}; {b['simulated_vs_calibrated']['median_s']} / "
            f"{b['simulated_vs_calibrated']['p95_s']} s, {b['simulated_over_calibrated']} |"
        )
    for r in result.get("replay", []):
        a, b = r["simulated_vs_calibrated"], r["plain_sumo"]["simulated_vs_calibrated"]
        print(
            f"| replay {r['method']} {r['mode']}, simulated vs calibrated median / p95, total "
            f"ratio; plain sumo | {a['median_s']} / {a['p95_s']} s, "
            f"{r['simulated_over_calibrated']}; {b['median_s']} / {b['p95_s']} s, "
            f"{r['plain_sumo_over_calibrated']} ({r['sumo_runs']} runs, {r['wall_s']} s) |"
        )
    for r in result.get("rsm_choice", []):
        print(
            f"| RSM held out, {r['scenario']} ({r['rsm']}): p50 over MFM's, p95; fit time | "
            f"{r['held_out_p50_over_mfm']}x, {r['held_out_p95_min']} min; {r['fit_s']} s |"
        )
    if "match" in result:
        print(f"| points matched per second | {result['match']['points_per_s']:,} |")
    if "route" in result:
        r = result["route"]
        one, four = r["batched_single_pair_trips_per_s"], r["batched_4x4_candidates_trips_per_s"]
        print(f"| trips routed per second, one pair / 4x4 candidates | {one:,} / {four:,} |")
        print(f"| libsumo findRoute per second | {r['findroute_trips_per_s']} |")
        print(
            f"| speed-up over findRoute, one pair / 4x4 candidates | "
            f"{r['speedup_single_pair']}x / {r['speedup_4x4_candidates']}x |"
        )
    for f in result.get("fit", []):
        print(
            f"| fit {f['method']}/{f['solver']}, {f['trips']} trips ({f['observations']} OD), "
            f"{f['observed_edges']} edges | {f['seconds']} s |"
        )
    if "fit_periods" in result:
        f = result["fit_periods"]
        print(
            f"| fit per real period ({f['periods']} periods of the March weekday, median "
            f"{f['trips_per_period_median']} trips): RSM / SSM, total, median, max | "
            f"{f['rsm_over_ssm_total']}x, {f['rsm_over_ssm_median']}x, {f['rsm_over_ssm_max']}x |"
        )
    if "dense_period" in result:
        d = result["dense_period"]
        fits = ", ".join(f"{m} {v}" for m, v in d["fit_s"].items())
        print(
            f"| dense period, {d['trips']:,} trips ({d['distinct_od_pairs']:,} OD pairs): fit s "
            f"{fits} | {d['fit_s_total']} s |"
        )
    for d in result.get("day", []):
        print(
            f"| weekday {d['rows']:,} rows ({d['trips_used']:,} used), {d['folds']} folds | "
            f"{d['wall_s']} s, peak {d['peak_rss_gib']} GiB (tree {d.get('peak_pss_gib')} GiB) |"
        )
    for d in result.get("day_zones", []):
        c, z, r = d["coordinates"], d["zones"], d["zones_over_coordinates"]
        print(
            f"| weekday from coordinates / from zones, {d['folds']} folds, 4 methods | "
            f"{c['wall_s']} / {z['wall_s']} s ({r['wall']}x), tree {c['peak_pss_gib']} / "
            f"{z['peak_pss_gib']} GiB ({r['peak_pss']}x) |"
        )
    for name in ("paper", "month", "month_cluster", "month_volume", "month_zones"):
        if name in result:
            w = result[name]
            print(
                f"| {name}: {w['days']} x {w['trips_per_day']:,} trips, --pool {w['pool']}, "
                f"{w['periods']} periods, {w.get('methods', 'mfm,ssm,asm,rsm')}, "
                f"{w.get('folds', 5)} folds, {w['cluster']}, {w.get('input', 'coordinates')} | "
                f"{w['wall_s']} s, "
                f"peak {w['peak_rss_gib']} GiB (tree {w.get('peak_pss_gib')} GiB) |"
            )
    for section, ran in result.get("ran_on", {}).items():
        if "gauge" in ran:
            g = ran["gauge"]
            print(
                f"| speed gauge during {section} ({ran['commit']}, {ran['date']}), ms per product "
                f"pair, median (min-max) | {g['median_ms']} ({g['min_ms']}-{g['max_ms']}) |"
            )
    for c in result.get("controller", []):
        print(
            f"| operator batch, {c['vehicles']} vehicles x {c['requests']} requests, edge times "
            f"{c['traveltime_factor']} x free flow | "
            f"{c['batch_s_median']} s median, {c['batch_s_max']} s max |"
        )
    for f in result.get("fleet", []):
        ended = "" if f.get("complete", True) else f", stopped after {f['simulated_s']:.0f} s"
        times = f.get("edge_times", "free")
        print(
            f"| fleet {f['fleet']} {f['mode']}, {f['window']}, {times} edge times, "
            f"{f['requests']:,} requests | "
            f"{f['wall_s']} s wall, {f['real_time_factor']}x real time{ended}"
            + (f", peak {f['peak_rss_gib']} GiB" if "peak_rss_gib" in f else "")
            + " |"
        )


if __name__ == "__main__":
    main()
