"""Command line: ``sumo-scaling net | calibrate | simulate | run``, thin over the library."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from .errors import InputError, write_text_atomic
from .periods import POOLS

EXIT_INPUT = 2


def _parse_pairs(text: str | None, option: str, form: str) -> dict[str, str]:
    """``KEY=VALUE,KEY=VALUE`` of a command-line option as a dict."""
    if not text:
        return {}
    out = {}
    for item in text.split(","):
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise InputError(f"{option} expects {form}[,...], got {item!r}")
        out[key.strip()] = value.strip()
    return out


def _network_arg(path: str) -> Path:
    from .network import build_network

    p = Path(path)
    if p.name.endswith((".osm", ".osm.gz", ".osm.xml")):
        return build_network(p)
    return p


def _cmd_net(args: argparse.Namespace) -> None:
    from .network import build_network, load_network

    net_file = build_network(args.osm_file, args.output, args.config, force=args.force)
    net = load_network(net_file)
    print(
        f"{net_file}: {net.n_edges} edges, {net.length_m.sum() / 1000:.1f} km, "
        f"{len(net.arc_from)} connections"
    )


def _print_summary(summary: dict, out: Path) -> None:
    print(
        f"trips read {summary['n_trips_read']}, used {summary['n_trips_used']} "
        f"in {summary['n_periods']} periods; route distance within 250 m / 1 km of the "
        f"recorded: {summary['distance_offset']['within_250m']:.1%} / "
        f"{summary['distance_offset']['within_1km']:.1%}"
    )
    print(f"{'method':8} {'':10} {'p50 [min]':>10} {'p95 [min]':>10} {'within 1 s':>11}")
    for method, res in summary["methods"].items():
        for kind in ("in_sample", "held_out"):
            r = res[kind]
            if r["n"]:
                print(
                    f"{method:8} {kind:10} {r['p50_s'] / 60:10.2f} {r['p95_s'] / 60:10.2f} "
                    f"{r['exact_share']:11.2%}"
                )
    print(f"outputs in {out}")


def _cmd_calibrate(args: argparse.Namespace) -> None:
    from .calibrate import CalibrationConfig, calibrate, write_outputs
    from .trips import TripFilter

    config = CalibrationConfig(
        methods=tuple(args.methods.split(",")),
        period_min=args.period_min,
        cell_m=args.cell_m,
        min_speed_kmh=args.min_speed_kmh,
        folds=args.folds,
        pool=args.pool,
        seed=args.seed,
        jobs=args.jobs,
        solvers=_parse_pairs(args.solver, "--solver", "METHOD=SOLVER"),
        rsm_strength=args.rsm_strength,
        trip_filter=TripFilter(timezone=args.timezone),
    )
    cal = calibrate(
        _network_arg(args.net),
        args.trips,
        config,
        boundary=args.boundary,
        columns=_parse_pairs(args.columns, "--columns", "FIELD=COLUMN"),
        progress=not args.quiet,
    )
    write_outputs(cal, args.out, plots=not args.no_plots)
    _print_summary(cal.summary, Path(args.out))


def _cmd_run(args: argparse.Namespace) -> None:
    from .scenario import load_scenario, run_scenario

    sc = load_scenario(args.scenario)
    out = Path(args.out) if args.out else sc.out_dir
    cal, written = run_scenario(
        sc, out, progress=not args.quiet, plots=not args.no_plots, simulate=not args.no_simulate
    )
    _print_summary(cal.summary, out)
    if "sweep" in written:
        import pandas as pd

        table = pd.read_csv(written["sweep"])
        cols = ["network", "fleet", "served_share", "profit_usd", "wait_median_s"]
        print(table[cols].to_string(index=False))
        print(f"fleet sweep written to {written['sweep'].parent}")


def _cmd_simulate(args: argparse.Namespace) -> None:
    from dataclasses import replace

    from .controller import OperatorParams
    from .network import load_network
    from .requests import build_requests
    from .simulation import SimulationConfig, TravelTimes, parse_clock, simulate
    from .sweep import corrected_config

    net = load_network(_network_arg(args.net))
    config = SimulationConfig(
        fleet=args.fleet,
        begin_s=parse_clock(args.begin, "--begin"),
        end_s=parse_clock(args.end, "--end"),
        seed=args.seed,
        meso=not args.micro,
        operator=OperatorParams(),
        cell_m=args.cell_m,
        zones=args.zones or "",
    ).validated()
    if args.speed_correction != "auto":
        try:
            config = replace(config, speed_correction=float(args.speed_correction)).validated()
        except ValueError:
            raise InputError(
                f"--speed-correction must be a number or 'auto', got {args.speed_correction!r}"
            ) from None
    tt = (
        TravelTimes.from_weight_file(args.weights, net)
        if args.weights
        else TravelTimes.free_flow(net)
    )
    requests, routes, dropped = build_requests(
        net,
        args.trips,
        config.begin_s,
        config.end_s,
        pool=args.pool,
        demand_scale=args.demand_scale,
        seed=args.seed,
        boundary=args.boundary,
        progress=not args.quiet,
    )
    out = Path(args.out)
    if args.speed_correction == "auto":
        config, report = corrected_config(net, requests, tt, config)
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / "replay.json", json.dumps(report, indent=2) + "\n")
        first, last = report["rounds"][0], report["rounds"][-1]
        print(
            "replay check (median abs. error simulated vs calibrated): "
            f"{first['simulated_vs_calibrated']['median_s']:.1f} s uncorrected, "
            f"{last['simulated_vs_calibrated']['median_s']:.1f} s with speed correction "
            f"{config.speed_correction}"
        )
    res = simulate(net, requests, routes, config, tt, out, progress=not args.quiet)
    k = res.kpis
    print(
        f"{k['requests']} requests, {k['served']} served ({k['served_share']:.1%}), "
        f"{k['rejected']} rejected, {k['late_cancelled']} not picked up in time; profit "
        f"{k['profit_usd']:.2f} $; median wait {k['waiting_s']['median']} s; "
        f"{res.wall_s:.0f} s wall ({k['simulated_s'] / max(res.wall_s, 1e-9):.0f}x real time)"
    )
    if not k["complete"]:
        print(f"run incomplete: {k['failure']}", file=sys.stderr)
    print(f"results written to {out}")


def _add_pool(p: argparse.ArgumentParser, help_text: str) -> None:
    p.add_argument("--pool", choices=POOLS, default="none", help=help_text)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sumo-scaling",
        description="Calibrate SUMO edge travel times per period from recorded taxi trips.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("net", help="import an OSM file with netconvert (cached)")
    p.add_argument("osm_file")
    p.add_argument("-o", "--output", help="network file (default: beside the OSM file)")
    p.add_argument("--config", help="netconvert .netccfg with the import options")
    p.add_argument("--force", action="store_true", help="rebuild even if cached")
    p.set_defaults(func=_cmd_net)

    p = sub.add_parser("calibrate", help="fit factors from trips and write weight files")
    p.add_argument("--net", required=True, help=".net.xml(.gz), or an .osm(.gz) to import")
    p.add_argument("--trips", required=True, nargs="+", help="CSV, CSV.gz or Parquet trip files")
    p.add_argument("--methods", default="mfm,ssm,asm", help="comma-separated: mfm,ssm,asm,rsm")
    p.add_argument(
        "--rsm-strength",
        type=float,
        help="fixed RSM regularisation strength λ (default: chosen by inner cross-validation)",
    )
    p.add_argument("--period-min", type=float, default=30.0, help="ΔT_scale in minutes")
    p.add_argument("--cell-m", type=float, default=1000.0, help="fill grid cell size Δs_cell")
    p.add_argument("--min-speed-kmh", type=float, default=1.609, help="S_min (1 mph)")
    p.add_argument("--folds", type=int, default=5, help="cross-validation folds (0: none)")
    p.add_argument("--boundary", help="GeoJSON polygon trips must start and end in")
    _add_pool(p, "fold days onto one by time of day")
    p.add_argument("--columns", help="FIELD=COLUMN,... for other trip layouts")
    p.add_argument("--timezone", default="America/New_York", help="time zone of naive times")
    p.add_argument("--seed", type=int, default=0, help="seed of the folds")
    p.add_argument("--jobs", type=int, default=0, help="fit processes (0: one per core)")
    p.add_argument(
        "--solver",
        help="METHOD=SOLVER,...: ssm=clarabel|cvxpy|lsq, asm=highs|highs-ds|highs-ipm|cvxpy",
    )
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser("simulate", help="AMoD taxi fleet in libsumo on a (calibrated) network")
    p.add_argument("--net", required=True, help=".net.xml(.gz), or an .osm(.gz) to import")
    p.add_argument("--weights", help="weight file of a calibration (default: free flow)")
    p.add_argument("--trips", required=True, nargs="+", help="trip files the requests come from")
    p.add_argument("--fleet", required=True, type=int, help="number of taxis")
    p.add_argument("--begin", default="00:00", help="HH:MM of the simulated day")
    p.add_argument("--end", default="24:00", help="HH:MM of the simulated day")
    p.add_argument("--seed", type=int, default=0)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--meso", action="store_true", help="mesoscopic SUMO (the default)")
    mode.add_argument("--micro", action="store_true", help="microscopic SUMO")
    p.add_argument(
        "--demand-scale", type=float, default=1.0, help="resample K times as many requests"
    )
    _add_pool(p, "fold days onto one by time of day, as in calibration")
    p.add_argument("--boundary", help="GeoJSON polygon trips must start and end in")
    p.add_argument("--cell-m", type=float, default=1000.0, help="rebalancing region size")
    p.add_argument("--zones", help="GeoJSON of rebalancing zones, one per Feature (default: cells)")
    p.add_argument(
        "--speed-correction",
        default="auto",
        help="factor on edge speeds, or 'auto': from a replay check of the busiest 30 min",
    )
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("run", help="network, calibration and report from a scenario TOML")
    p.add_argument("scenario")
    p.add_argument("--out", help="output directory (default: the scenario's)")
    p.add_argument("--no-simulate", action="store_true", help="skip the [simulate] sweep")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except InputError as exc:
        print(f"sumo-scaling: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except OSError as exc:
        print(
            f"sumo-scaling: error: {exc.strerror or exc}: {exc.filename or ''}".rstrip(": "),
            file=sys.stderr,
        )
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("sumo-scaling: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
