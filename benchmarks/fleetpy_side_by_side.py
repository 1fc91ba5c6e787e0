"""Our libsumo fleet and FleetPy's own simulation side by side: the same requests, the same
travel times (free flow, MFM, RSM) and the same fleet sizes.

Cases: the June burst (21:00-21:30) and the dense synthetic weekday's 08:00-09:00 (the March
sample resampled to ~300,000 trips a day), each calibrated on its own trips (MFM and RSM, no
folds). FleetPy runs in its own virtual environment (``make_fleetpy_venv.sh``) on a work copy of
its source with its C++ router compiled, with the scenario ``sumo-scaling export fleetpy``
writes (immediate insertion, one seat per taxi); our fleet runs in meso with the speed
correction of ``sumo-scaling run``. Prints a table and writes JSON (default
``benchmarks/fleetpy_results.json``).

Usage: ``python benchmarks/fleetpy_side_by_side.py [--cases june,dense] [--fleetpy DIR]
[--venv DIR]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sumo_scaling.calibration.config import CalibrationConfig  # noqa: E402
from sumo_scaling.calibration.outputs import write_outputs  # noqa: E402
from sumo_scaling.calibration.pipeline import calibrate  # noqa: E402
from sumo_scaling.core.clock import DAY_S  # noqa: E402
from sumo_scaling.core.network import build_network, load_network  # noqa: E402
from sumo_scaling.core.weights import TravelTimes, weight_file_name  # noqa: E402
from sumo_scaling.fleet.config import SimulationConfig  # noqa: E402
from sumo_scaling.fleet.demand import resample_trips, write_trips_csv  # noqa: E402
from sumo_scaling.fleet.fleetpy import install_into, write_fleetpy  # noqa: E402
from sumo_scaling.fleet.requests import build_requests  # noqa: E402
from sumo_scaling.fleet.sweep import run_sweep  # noqa: E402

NET_DIR = ROOT / "nets" / "manhattan"
BOUNDARY = NET_DIR / "manhattan-boundary.geojson"
MARCH = ROOT / "scenarios" / "data" / "yellow_tripdata_2016-03_sample.csv.gz"
JUNE = ROOT / "scenarios" / "data" / "yellow_tripdata_2016-06-09_2105.csv"
NETWORKS = ("free", "mfm", "rsm")
#: The paper's Fig. 5 (FleetPy on Manhattan, June 2016), for comparison.
PAPER = {
    "free flow, 1,500 vehicles": "90.5 % served, $1.58 M profit",
    "calibrated networks, 1,500 vehicles": "about 30 % served",
    "7,500 vehicles": "92.5 % served",
}
RUNNER = """
import sys
sys.path.insert(0, ".")
from run_examples import run_scenarios
run_scenarios(sys.argv[1], sys.argv[2], log_level="warning")
"""


def _dense_hour(tmp: Path) -> Path:
    """The dense weekday's trips picked up 08:00-09:00."""
    day = resample_trips(pd.read_csv(MARCH), 300_000, seed=1)
    pickup = pd.to_datetime(day.tpep_pickup_datetime)
    path = tmp / "dense_0800.csv.gz"
    write_trips_csv(path, day[pickup.dt.hour == 8].reset_index(drop=True))
    return path


def _cases(tmp: Path) -> dict[str, dict]:
    return {
        "june": {"trips": lambda: JUNE, "begin_s": 75600.0, "end_s": 77400.0, "fleets": (100, 300)},
        "dense": {
            "trips": lambda: _dense_hour(tmp),
            "begin_s": 28800.0,
            "end_s": 32400.0,
            "fleets": (1500, 7500),
        },
    }


def _fleetpy_copy(fleetpy: Path, venv_python: Path, work: Path) -> tuple[Path, str]:
    """A work copy of FleetPy's source with its C++ router built (else its Python router)."""
    copy = work / "FleetPy"
    for part in ("src", "run_examples.py", "__init__.py"):
        src = fleetpy / part
        (shutil.copytree if src.is_dir() else shutil.copy)(src, copy / part)
    cpp = copy / "src" / "routing" / "cpp_router"
    built = subprocess.run(
        [str(venv_python), "setup.py", "build_ext", "--inplace"],
        cwd=cpp,
        capture_output=True,
        text=True,
    )
    if built.returncode == 0 and list(cpp.glob("PyNetwork*.so")):
        return copy, "NetworkBasicCpp"
    print("FleetPy's C++ router did not build; its Python router is much slower", flush=True)
    return copy, "NetworkBasic"


def _fleetpy_row(result_dir: Path, fleet: int, simulated_s: float, requests: int) -> dict:
    ev = pd.read_csv(result_dir / "standard_eval.csv", index_col=0).iloc[:, 0]
    driven_km = float(ev["total vkm"])
    revenue, var_cost = float(ev["mod revenue"]) / 100, float(ev["mod var costs"]) / 100
    fixed = 25.0 * fleet * simulated_s / DAY_S  # prorated as our KPIs do
    return {
        "requests": requests,
        "served_share": float(ev["served online users [%]"]) / 100,
        "wait_mean_s": float(ev["waiting time"]),
        "wait_median_s": float(ev["waiting time (median)"]),
        "profit_usd": revenue - var_cost - fixed,
        "km_driven": driven_km,
        "km_empty": driven_km * float(ev["% empty vkm"]) / 100,
    }


def run_case(name: str, case: dict, net, args, work: Path, fleetpy: Path, network_type: str):
    print(f"== {name}", flush=True)
    trips = case["trips"]()
    clock = time.perf_counter()
    config = CalibrationConfig(methods=("mfm", "rsm"), folds=0, jobs=2)
    cal = calibrate(net, trips, config, boundary=BOUNDARY)
    write_outputs(cal, work / f"{name}_cal", plots=False)
    print(f"  calibrated in {time.perf_counter() - clock:.0f} s", flush=True)
    requests, routes, _ = build_requests(
        net, trips, case["begin_s"], case["end_s"], boundary=BOUNDARY
    )
    times = [TravelTimes.free_flow(net)] + [
        TravelTimes.from_weight_file(work / f"{name}_cal" / weight_file_name(m), net)
        for m in NETWORKS[1:]
    ]
    base = SimulationConfig(begin_s=case["begin_s"])
    end_s = float(requests.request_time_s.max()) + base.drain_s
    base = replace(base, end_s=end_s)
    ours_dir = work / f"{name}_ours"
    table = run_sweep(net, requests, routes, base, case["fleets"], times, ours_dir)
    rows = []
    for _, r in table.iterrows():
        timing = json.loads((ours_dir / f"{r.network}_{r.fleet}" / "timing.json").read_text())
        rows.append(
            {
                "case": name,
                "simulator": "sumo-scaling (libsumo meso)",
                "network": r.network,
                "fleet": int(r.fleet),
                "requests": int(r.requests),
                "served_share": float(r.served_share),
                "wait_mean_s": float(r.wait_mean_s),
                "wait_median_s": float(r.wait_median_s),
                "profit_usd": float(r.profit_usd),
                "km_driven": float(r.km_driven),
                "km_empty": float(r.km_driven - r.km_occupied),
                "wall_s": float(timing["wall_s"]),
            }
        )
        print("  ours", rows[-1], flush=True)
    for tt in times:
        export = work / f"{name}_{tt.name}"
        write_fleetpy(
            net, tt, export, requests, case["fleets"], base.operator, base.drain_s, network_type
        )
        files = install_into(export, fleetpy)
        scenarios = pd.read_csv(files["scenarios"])
        constant = pd.read_csv(files["constant_config"], index_col=0).iloc[:, 0]
        simulated_s = float(constant["end_time"]) - float(constant["start_time"])
        n_requests = len(pd.read_csv(export / "demand" / "requests.csv"))
        for fleet, (_, scenario) in zip(case["fleets"], scenarios.iterrows()):
            one = files["scenarios"].with_name(f"scenario_{fleet}.csv")
            scenario.to_frame().T.to_csv(one, index=False)
            clock = time.perf_counter()
            proc = subprocess.run(
                [str(args.venv_python), "-c", RUNNER, str(files["constant_config"]), str(one)],
                cwd=fleetpy,
                capture_output=True,
                text=True,
            )
            wall = time.perf_counter() - clock
            if proc.returncode != 0:
                raise SystemExit(f"FleetPy failed on {export.name}:\n{proc.stderr[-3000:]}")
            result_dir = fleetpy / "studies" / export.name / "results" / scenario.scenario_name
            row = _fleetpy_row(result_dir, fleet, simulated_s, n_requests)
            rows.append(
                {
                    "case": name,
                    "simulator": f"FleetPy ({network_type}, PoolingIRSOnly)",
                    "network": tt.name,
                    "fleet": fleet,
                    **row,
                    "wall_s": wall,
                }
            )
            print("  FleetPy", rows[-1], flush=True)
    return rows


def print_table(rows: list[dict]) -> None:
    print(
        "| case | network | fleet | simulator | served | wait mean / median [s] | profit [$] "
        "| driven / empty [km] | wall [s] |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in sorted(rows, key=lambda r: (r["case"], r["network"], r["fleet"], r["simulator"])):
        print(
            f"| {r['case']} | {r['network']} | {r['fleet']:,} | {r['simulator']} "
            f"| {r['served_share']:.1%} of {r['requests']:,} "
            f"| {r['wait_mean_s']:.0f} / {r['wait_median_s']:.0f} | {r['profit_usd']:,.0f} "
            f"| {r['km_driven']:,.0f} / {r['km_empty']:,.0f} | {r['wall_s']:.0f} |"
        )


def _commit() -> str:
    out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True)
    return out.stdout.decode().strip() or "unknown"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="june,dense")
    ap.add_argument("--fleetpy", default=str(ROOT.parent / "shared" / "clients" / "FleetPy"))
    ap.add_argument("--venv", default=str(ROOT / "benchmarks" / ".fleetpy-venv"))
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "fleetpy_results.json"))
    args = ap.parse_args()
    commit = _commit()  # of the code that runs, read before it does
    fleetpy_src = Path(args.fleetpy)
    if not (fleetpy_src / "src" / "FleetSimulationBase.py").is_file():
        raise SystemExit(f"FleetPy not found at {fleetpy_src} (--fleetpy)")
    args.venv_python = Path(args.venv) / "bin" / "python"
    if not args.venv_python.is_file():
        raise SystemExit(f"no FleetPy environment at {args.venv}: make_fleetpy_venv.sh makes it")
    net = load_network(build_network(NET_DIR / "manhattan_highways_2019-10-26.osm.gz"))
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="fleetpy-bench-") as tmp:
        work = Path(tmp)
        fleetpy, network_type = _fleetpy_copy(fleetpy_src, args.venv_python, work)
        cases = _cases(work)
        for name in args.cases.split(","):
            rows += run_case(name, cases[name], net, args, work, fleetpy, network_type)
    result = {
        "commit": commit,
        "date": time.strftime("%Y-%m-%d"),
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
        "rows": rows,
        "paper_fig5": PAPER,
    }
    Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    print_table(rows)


if __name__ == "__main__":
    main()
