"""Zone-level calibration against coordinate truth, on the shipped coordinate scenarios.

For each scenario the coordinate trips are split into even and odd rows. The even half is
calibrated twice over: from its coordinates, and from the zone-level file TLC would have
published for it (each end's taxi zone by point in polygon, 264 outside every zone; coordinates
dropped; times and meter kept), once per placement of zone trips. Every calibration's weight
files are then scored (``evaluate_weights``) on the odd half, on its true coordinates.

Usage: ``python benchmarks/zone_truth.py [--scenarios march,june] [--placements ...]
[--methods mfm,rsm] [--out benchmarks/zone_truth.json]``; prints a table of p50 / p95 (min).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sumo_scaling.calibration.outputs import write_outputs  # noqa: E402
from sumo_scaling.calibration.pipeline import calibrate  # noqa: E402
from sumo_scaling.calibration.scoring import evaluate_weights  # noqa: E402
from sumo_scaling.core.network import load_network  # noqa: E402
from sumo_scaling.core.weights import weight_file_name  # noqa: E402
from sumo_scaling.core.zone_placement import points_for  # noqa: E402
from sumo_scaling.core.zones import TLC_ZONES, load_zone_map, zone_level_records  # noqa: E402
from sumo_scaling.scenario import load_scenario  # noqa: E402

SCENARIOS = {
    "march": ROOT / "scenarios" / "manhattan-2016-03.toml",
    "june": ROOT / "scenarios" / "manhattan-2016-06-09.toml",
}
#: Placements measured: name -> PlacementOptions changes.
PLACEMENTS = {
    "centroid": {"zone_placement": "centroid"},
    "uniform": {"zone_placement": "uniform"},
    "distance": {"zone_placement": "distance"},
    "distance_per_trip": {"zone_placement": "distance", "zone_draw_m": 0.0},
    "soft": {"zone_placement": "soft"},
    "soft8": {"zone_placement": "soft", "zone_routes": 8},
    "soft8_per_trip": {"zone_placement": "soft", "zone_routes": 8, "zone_draw_m": 0.0},
    "distance64": {"zone_placement": "distance", "zone_points": 64},
    "distance_w50": {"zone_placement": "distance", "zone_window_m": 50.0},
    "distance_w250": {"zone_placement": "distance", "zone_window_m": 250.0},
    "density": {"zone_placement": "distance"},  # points drawn where the train half's ends are
}


def zone_file(coordinate_csv: pd.DataFrame, path: Path) -> Path:
    """The zone-level file TLC would have published for coordinate trips."""
    zone_level_records(coordinate_csv, load_zone_map(TLC_ZONES)).to_csv(path, index=False)
    return path


def commit() -> str:
    try:
        return subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def run_scenario(
    name: str, placements: list[str], methods: tuple[str, ...], seed: int, tmp: Path
) -> dict:
    sc = load_scenario(SCENARIOS[name])
    config = replace(sc.calibration, methods=methods, folds=0, seed=seed)
    raw = pd.read_csv(sc.trip_files[0], dtype=str)
    halves = {"even": raw.iloc[0::2], "odd": raw.iloc[1::2]}
    files = {}
    for half, rows in halves.items():
        files[half] = tmp / f"{name}_{half}.csv"
        rows.to_csv(files[half], index=False)
    files["even_zones"] = zone_file(halves["even"], tmp / f"{name}_even_zones.csv")
    net = load_network(sc.network_file())
    runs = {"coordinates": (files["even"], config)}
    for p in placements:
        runs[f"zones/{p}"] = (
            files["even_zones"],
            replace(config, placement=replace(config.placement, **PLACEMENTS[p])),
        )
    out, ends = {}, None
    for run, (trips, cfg) in runs.items():
        clock = time.perf_counter()
        zones = None
        if run == "zones/density":
            weight = (ends + 0.5) / net.length_m  # ends per metre, a little everywhere
            zones = points_for(net, None, 32, sc.boundary, seed, edge_weight=weight)
        cal = calibrate(net, trips, cfg, boundary=sc.boundary, zones=zones)
        if run == "coordinates":
            ends = sum(
                np.bincount(net.index(cal.trips[c]), minlength=net.n_edges)
                for c in ("origin_edge", "destination_edge")
            )
        out_dir = tmp / name / run.replace("/", "_")
        write_outputs(cal, out_dir, plots=False)
        weights = [out_dir / weight_file_name(m) for m in methods]
        scored = evaluate_weights(cal.network, weights, files["odd"], cfg, boundary=sc.boundary)
        out[run] = {
            "n_train": cal.summary["n_trips_used"],
            "n_test": scored.summary["n_trips_used"],
            "dropped": {k: v for k, v in cal.summary["dropped"].items() if v},
            "distance_offset": cal.summary["distance_offset"],
            "held_out": {m: scored.summary["weights"][str(w)] for m, w in zip(methods, weights)},
            "wall_s": round(time.perf_counter() - clock, 1),
        }
        print(f"{name} seed {seed} {run}: {_line(out[run], methods)}", flush=True)
    return out


def _line(run: dict, methods) -> str:
    return "  ".join(
        f"{m} {run['held_out'][m]['p50_s'] / 60:.2f} / {run['held_out'][m]['p95_s'] / 60:.2f}"
        for m in methods
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default="march,june")
    parser.add_argument("--placements", default=",".join(PLACEMENTS))
    parser.add_argument("--methods", default="mfm,ssm,asm,rsm")
    parser.add_argument("--seeds", default="0", help="seeds of placement and fits, N,N,...")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "zone_truth.json"))
    args = parser.parse_args()
    methods = tuple(args.methods.split(","))
    result = {"ran_on": {"commit": commit(), "date": time.strftime("%Y-%m-%d %H:%M")}}
    seeds = [int(s) for s in args.seeds.split(",")]
    with tempfile.TemporaryDirectory(prefix="zone-truth-") as tmp:
        for name in args.scenarios.split(","):
            result[name] = {
                f"seed {seed}": run_scenario(
                    name, args.placements.split(","), methods, seed, Path(tmp)
                )
                for seed in seeds
            }
            print(summary_table(name, result[name], methods))
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"written to {args.out}")


def summary_table(name: str, by_seed: dict, methods) -> str:
    """Held-out p50 / p95 (min) per run and method, the mean over the seeds, and each run's
    RSM p50 against the coordinate run's."""
    runs = list(next(iter(by_seed.values())))
    lines = [f"{name}: held out p50 / p95 [min], mean of {len(by_seed)} seed(s)"]
    for run in runs:
        cells = []
        for m in methods:
            p50 = np.mean([s[run]["held_out"][m]["p50_s"] for s in by_seed.values()]) / 60
            p95 = np.mean([s[run]["held_out"][m]["p95_s"] for s in by_seed.values()]) / 60
            cells.append(f"{m} {p50:.2f} / {p95:.2f}")
        ratio = (
            np.mean(
                [
                    s[run]["held_out"]["rsm"]["p50_s"]
                    / s["coordinates"]["held_out"]["rsm"]["p50_s"]
                    for s in by_seed.values()
                ]
            )
            if "rsm" in methods
            else float("nan")
        )
        lines.append(f"  {run:22} " + "  ".join(cells) + f"  rsm p50 x{ratio:.3f}")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
