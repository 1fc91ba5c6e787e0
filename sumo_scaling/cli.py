"""Command line: ``sumo-scaling net | calibrate | simulate | run | export``, thin over the
library."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from .calibration.config import METHODS, CalibrationConfig
from .core.clock import POOLS, format_clock
from .core.errors import InputError, SumoError
from .core.files import write_text_atomic
from .core.trips import TripFilter
from .core.zone_placement import ZONE_PLACEMENTS
from .fleet.signals import SIGNALS
from .fleet.simulation import SimulationConfig

EXIT_INPUT = 2
_CAL, _SIM = CalibrationConfig(), SimulationConfig()

EXAMPLES = """examples:
  sumo-scaling run scenarios/manhattan-2016-03.toml --out results/march
  sumo-scaling calibrate --net nets/manhattan/manhattan_highways_2019-10-26.osm.gz \\
      --trips trips.csv.gz --boundary nets/manhattan/manhattan-boundary.geojson --out results/cal
  sumo-scaling simulate --net NET.net.xml.gz --weights results/cal/weights_rsm.xml.gz \\
      --trips trips.csv.gz --fleet 1500 --begin 08:00 --end 09:00 --out results/fleet
"""


class _Help(argparse.RawDescriptionHelpFormatter):
    """Each option's default in its help (where it has one), examples kept as written."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default in (None, False, argparse.SUPPRESS) or "default" in text:
            return text
        return f"{text} (default: %(default)s)"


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


def _network_arg(path: str, progress: bool) -> Path:
    from .core.network import build_network

    p = Path(path)
    if p.name.endswith((".osm", ".osm.gz", ".osm.xml")):
        return build_network(p, progress=progress)
    return p


def _cmd_net(args: argparse.Namespace) -> None:
    from .core.network import build_network, load_network

    net_file = build_network(
        args.osm_file,
        net_file=args.output,
        config_file=args.config,
        force=args.force,
        progress=not args.quiet,
    )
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
        for fail in res.get("failed_fits", []):
            print(
                f"warning: {method} failed on the period beginning {fail['period_begin_s']:.0f} s"
                f" (fold {fail['fold']}): {fail['error']}; MFM's factor used there",
                file=sys.stderr,
            )
    print(f"outputs in {out}")


def _zone_options(args: argparse.Namespace):
    """The placement options with the zone flags' values."""
    return replace(
        _CAL.placement,
        zone_placement=args.zone_placement,
        zone_points=args.zone_points,
        zone_routes=args.zone_routes,
    )


def _zone_map(args: argparse.Namespace):
    """The zone map the arguments name (read now, so that a bad file is reported first), or
    None for TLC's shipped taxi zones."""
    from .core.zones import ID_PROPERTY, TLC_ZONES, load_zone_map

    if not args.zones and args.zone_id_property == ID_PROPERTY:
        return None
    return load_zone_map(args.zones or TLC_ZONES, args.zone_id_property)


def _cmd_calibrate(args: argparse.Namespace) -> None:
    from .calibration.outputs import write_outputs
    from .calibration.pipeline import calibrate

    config = replace(
        _CAL,
        methods=tuple(args.methods.split(",")),
        period_min=args.period_min,
        cell_m=args.cell_m,
        min_speed_kmh=args.min_speed_kmh,
        folds=args.folds,
        pool=args.pool,
        seed=args.seed,
        jobs=args.jobs,
        solvers=_parse_pairs(args.solver, "--solver", "METHOD=SOLVER"),
        cluster=args.cluster or "",
        zone_times=args.zone_times,
        rsm=replace(
            _CAL.rsm,
            strength=args.rsm_strength,
            huber_s=args.rsm_huber_s,
            smoothing=args.rsm_smoothing,
        ),
        placement=_zone_options(args),
        trip_filter=replace(_CAL.trip_filter, timezone=args.timezone, time_format=args.time_format),
    )
    cal = calibrate(
        _network_arg(args.net, not args.quiet),
        args.trips,
        config,
        boundary=args.boundary,
        columns=_parse_pairs(args.columns, "--columns", "FIELD=COLUMN"),
        progress=not args.quiet,
        zones=_zone_map(args),
    )
    write_outputs(cal, args.out, plots=not args.no_plots, progress=not args.quiet)
    _print_summary(cal.summary, Path(args.out))


def _cmd_evaluate(args: argparse.Namespace) -> None:
    from .calibration.scoring import evaluate_weights, write_evaluation

    config = replace(
        _CAL,
        pool=args.pool,
        seed=args.seed,
        placement=_zone_options(args),
        trip_filter=replace(_CAL.trip_filter, timezone=args.timezone, time_format=args.time_format),
    )
    evaluation = evaluate_weights(
        _network_arg(args.net, not args.quiet),
        args.weights,
        args.trips,
        config,
        boundary=args.boundary,
        columns=_parse_pairs(args.columns, "--columns", "FIELD=COLUMN"),
        zones=_zone_map(args),
        progress=not args.quiet,
    )
    write_evaluation(evaluation, args.out)
    s = evaluation.summary
    print(f"trips read {s['n_trips_read']}, used {s['n_trips_used']} ({s['layout']['name']})")
    print(f"{'weights':40} {'n':>7} {'p50 [min]':>10} {'p95 [min]':>10} {'mean [min]':>11} RMSLE")
    for name, r in s["weights"].items():
        print(
            f"{name[-40:]:40} {r['n']:7d} {r['p50_s'] / 60:10.2f} {r['p95_s'] / 60:10.2f} "
            f"{r['mean_abs_s'] / 60:11.2f} {r['rmsle']:.3f}"
        )
    print(f"outputs in {args.out}")


def _cmd_run(args: argparse.Namespace) -> None:
    from .scenario import load_scenario, run_scenario

    sc = load_scenario(args.scenario)
    if args.cluster:
        sc.config = replace(sc.config, cluster=args.cluster).validated()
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


def _cmd_export_fleetpy(args: argparse.Namespace) -> None:
    from .fleet.fleetpy import export_fleetpy, install_into

    fleets = tuple(_positive_ints(args.fleets, "--fleets"))
    if args.install and not args.trips:
        raise InputError("--install needs --trips (FleetPy runs a scenario with demand)")
    out = export_fleetpy(
        args.calibration,
        args.method,
        args.out,
        trips=args.trips,
        net_file=args.net,
        fleets=fleets,
        operator=_SIM.operator,
        drain_s=_SIM.drain_s,
        network_type=args.network_type,
    )
    if not args.quiet:
        print(f"FleetPy network written to {out}")
    if args.install:
        files = install_into(out, args.install)
        if not args.quiet:
            print(f"installed into {args.install}; run it with FleetPy's run_scenarios on")
            print(f"  {files['constant_config']}\n  {files['scenarios']}")


def _positive_ints(text: str, option: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        values = []
    if not values or min(values) < 1:
        raise InputError(f"{option} expects positive whole numbers N,N,..., got {text!r}")
    return values


def _speed_correction(text: str) -> float | None:
    """``auto`` (None) or a positive factor."""
    if text == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0:
        raise InputError(f"--speed-correction must be a positive number or 'auto', got {text!r}")
    return value


def _replay_line(report: dict) -> str:
    """One line on a tuning's replay check."""
    first, last = report["rounds"][0], report["rounds"][-1]
    return (
        f"replay check, simulated vs calibrated trip times (median / p95): "
        f"{first['simulated_vs_calibrated']['median_s']:.1f} / "
        f"{first['simulated_vs_calibrated']['p95_s']:.1f} s at the calibrated speeds, "
        f"{last['simulated_vs_calibrated']['median_s']:.1f} / "
        f"{last['simulated_vs_calibrated']['p95_s']:.1f} s tuned "
        f"({report['sumo_runs']} SUMO runs)"
    )


def _window(args: argparse.Namespace) -> tuple[float | None, float | None]:
    """``--begin`` and ``--end`` in seconds (None: not given)."""
    from .core.clock import parse_clock

    begin = parse_clock(args.begin, "--begin") if args.begin is not None else None
    end = parse_clock(args.end, "--end") if args.end is not None else None
    if begin is not None and end is not None and not end > begin:
        raise InputError(f"--end ({args.end}) must be after --begin ({args.begin})")
    return begin, end


def _cmd_sumo_config(args: argparse.Namespace) -> None:
    from .fleet.sumocfg import write_calibrated_config

    begin, end = _window(args)
    config = replace(_SIM, meso=not args.micro, signals=args.signals, seed=args.seed)
    report = write_calibrated_config(
        args.calibration, args.method, args.out, config, begin, end, args.net
    )
    check = report["config_check"]["simulated_vs_calibrated"]
    print(_replay_line(report))
    print(
        f"plain sumo on the written config: {check['median_s']:.1f} / {check['p95_s']:.1f} s; "
        f"run it with  sumo -c {Path(args.out) / 'calibrated.sumocfg'} -r ROUTES.xml"
    )


def _cmd_simulate(args: argparse.Namespace) -> None:
    import numpy as np

    from .core.network import load_network
    from .core.weights import TravelTimes
    from .fleet.requests import build_requests, request_span
    from .fleet.simulation import simulate
    from .fleet.sweep import replay_margin_s, tuned_driving

    progress = not args.quiet
    begin, end = _window(args)
    correction = _speed_correction(args.speed_correction)
    config = replace(
        _SIM,
        fleet=args.fleet,
        seed=args.seed,
        meso=not args.micro,
        cell_m=args.cell_m,
        zones=args.zones or "",
        speed_correction=correction or 1.0,
    )
    net = load_network(_network_arg(args.net, progress))
    tt = TravelTimes.from_weight_file(args.weights, net) if args.weights else None
    config = config.validated()  # fleet and zones before the trips are read
    requests, routes, _ = build_requests(
        net,
        args.trips,
        begin if begin is not None else 0.0,
        end if end is not None else np.inf,
        pool=args.pool,
        demand_scale=args.demand_scale,
        seed=args.seed,
        boundary=args.boundary,
        trip_filter=replace(_CAL.trip_filter, time_format=args.time_format),
        progress=progress,
        zones=_zone_map(args),
    )
    first, last = request_span(requests, config.drain_s)
    config = replace(
        config,
        begin_s=first if begin is None else begin,
        end_s=last if end is None else end,
    ).validated()
    tt = tt or TravelTimes.free_flow(net)
    out, driving = Path(args.out), None
    if correction is None:
        driving, report = tuned_driving(net, requests, tt, config)
        config = replace(config, first_margin_s=replay_margin_s(report))
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / "replay.json", json.dumps(report, indent=2) + "\n")
        print(_replay_line(report))
    res = simulate(net, requests, routes, config, tt, out, progress=progress, driving=driving)
    k = res.kpis
    print(
        f"{k['requests']} requests, {k['served']} served ({k['served_share']:.1%}), "
        f"{k['rejected']} rejected, {k['late_cancelled']} not picked up in time; profit "
        f"{k['profit_usd']:.2f} $; median wait {k['waiting_s']['median']} s; "
        f"{format_clock(config.begin_s)}-{format_clock(config.end_s)} simulated in "
        f"{res.wall_s:.0f} s "
        f"({k['simulated_s'] / max(res.wall_s, 1e-9):.0f}x real time)"
    )
    if not k["complete"]:
        print(f"run incomplete: {k['failure']}", file=sys.stderr)
    print(f"results written to {out}")


def _add_mode(p: argparse.ArgumentParser) -> None:
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--meso", action="store_true", help="mesoscopic SUMO (the default)")
    mode.add_argument("--micro", action="store_true", help="microscopic SUMO")


def _add_common(p: argparse.ArgumentParser, pool_help: str) -> None:
    p.add_argument("--pool", choices=POOLS, default=_CAL.pool, help=pool_help)
    p.add_argument("--boundary", help="GeoJSON polygon trips must start and end in")
    p.add_argument("--seed", type=int, default=_CAL.seed, help="random seed")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")


def _add_zones(p: argparse.ArgumentParser, zones_help: str) -> None:
    from .core.zones import ID_PROPERTY

    p.add_argument("--zones", help=zones_help)
    p.add_argument(
        "--zone-id-property",
        default=ID_PROPERTY,
        help="the zone map's property (or shapefile field) holding the zone IDs of the trips",
    )
    p.add_argument(
        "--time-format",
        default="",
        help="strftime format of text times, such as '%%m/%%d/%%Y %%H:%%M' (default: ISO 8601)",
    )


def _add_zone_placement(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--zone-placement",
        choices=ZONE_PLACEMENTS,
        default=_CAL.placement.zone_placement,
        help="how a zone-level trip's ends are placed in its zones: by its metered distance, "
        "at random, or at the zones' centres",
    )
    p.add_argument(
        "--zone-points",
        type=int,
        default=_CAL.placement.zone_points,
        help="candidate end points per zone",
    )
    p.add_argument(
        "--zone-routes",
        type=int,
        default=_CAL.placement.zone_routes,
        help="candidate routes per trip whose weighted mean is its row (--zone-placement soft)",
    )


def _add_cluster(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--cluster",
        help="fit on a Dask cluster: tcp://HOST:PORT of a running scheduler, or local:N worker "
        "processes (needs the cluster extra; default: local processes, --jobs)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sumo-scaling",
        description="Calibrate SUMO edge travel times per period from recorded taxi trips, "
        "and drive an AMoD taxi fleet on them in libsumo.",
        epilog=EXAMPLES,
        formatter_class=_Help,
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser(
        "net", help="import an OSM file with netconvert (cached)", formatter_class=_Help
    )
    p.add_argument("osm_file", help=".osm or .osm.gz")
    p.add_argument("-o", "--output", help="network file (default: beside the OSM file)")
    p.add_argument(
        "--config", help="netconvert .netccfg (default: netconvert.netccfg beside the OSM file)"
    )
    p.add_argument("--force", action="store_true", help="rebuild even if cached")
    p.add_argument("-q", "--quiet", action="store_true", help="no status lines")
    p.set_defaults(func=_cmd_net)

    p = sub.add_parser(
        "calibrate",
        help="fit factors from trips and write weight files",
        formatter_class=_Help,
        epilog="example:\n  sumo-scaling calibrate --net city.osm.gz --trips trips.csv --out cal",
    )
    p.add_argument("--net", required=True, help=".net.xml(.gz), or an .osm(.gz) to import")
    p.add_argument(
        "--trips", required=True, nargs="+", help="CSV, CSV.gz or Parquet trip files or globs"
    )
    p.add_argument(
        "--methods", default=",".join(_CAL.methods), help=f"comma-separated, of {','.join(METHODS)}"
    )
    p.add_argument(
        "--rsm-strength",
        type=float,
        default=_CAL.rsm.strength,
        help="fixed RSM regularisation strength λ (none: chosen by inner cross-validation)",
    )
    p.add_argument(
        "--rsm-huber-s",
        type=float,
        default=_CAL.rsm.huber_s,
        help="fixed δ of RSM's Huber loss [s] (inf: squares; none: chosen by inner "
        "cross-validation)",
    )
    p.add_argument(
        "--rsm-smoothing",
        type=float,
        default=_CAL.rsm.smoothing,
        help="fixed RSM smoothing μ between neighbouring periods' edge times (0: periods "
        "fitted alone; none: chosen by inner cross-validation)",
    )
    p.add_argument("--period-min", type=float, default=_CAL.period_min, help="ΔT_scale [min]")
    p.add_argument(
        "--cell-m", type=float, default=_CAL.cell_m, help="grid cell side Δs_cell of the fill [m]"
    )
    p.add_argument(
        "--min-speed-kmh", type=float, default=_CAL.min_speed_kmh, help="S_min [km/h] (1 mph)"
    )
    p.add_argument(
        "--folds", type=int, default=_CAL.folds, help="held-out folds per period (0: none)"
    )
    _add_common(p, "fold days onto one by time of day")
    p.add_argument("--columns", help="FIELD=COLUMN,... for other trip layouts")
    p.add_argument("--timezone", default=TripFilter.timezone, help="time zone of naive times")
    _add_zones(p, "zone map of zone-level trips (GeoJSON, or a shapefile .shp/.zip)")
    _add_zone_placement(p)
    p.add_argument(
        "--jobs",
        type=int,
        default=_CAL.jobs,
        help="processes that place trips and fit (0: one per core)",
    )
    _add_cluster(p)
    p.add_argument(
        "--solver",
        help="METHOD=SOLVER,...: ssm=clarabel|cvxpy|lsq, asm=highs|highs-ds|highs-ipm|cvxpy",
    )
    p.add_argument(
        "--zone-times",
        action="store_true",
        help="write zone_times_<method>.parquet for trips with coordinates too (zone-level "
        "trips always get them)",
    )
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--no-plots", action="store_true", help="write no PNG figures")
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser(
        "evaluate",
        help="score weight files on the trips of any file",
        formatter_class=_Help,
        epilog="example:\n  sumo-scaling evaluate --net net.xml.gz --weights "
        "march/weights_rsm.xml.gz --trips april.parquet --out eval",
    )
    p.add_argument("--net", required=True, help=".net.xml(.gz), or an .osm(.gz) to import")
    p.add_argument("--weights", required=True, nargs="+", help="edgeData weight files to score")
    p.add_argument("--trips", required=True, nargs="+", help="trip files or globs to score on")
    p.add_argument(
        "--pool",
        choices=POOLS,
        default="all",
        help="the weight files' clock: all or weekdays, time of day; none, seconds from "
        "midnight of the trips' first day",
    )
    p.add_argument("--boundary", help="GeoJSON polygon trips must start and end in")
    p.add_argument("--seed", type=int, default=_CAL.seed, help="random seed of zone placement")
    p.add_argument("--columns", help="FIELD=COLUMN,... for other trip layouts")
    p.add_argument("--timezone", default=TripFilter.timezone, help="time zone of naive times")
    _add_zones(p, "zone map of zone-level trips (GeoJSON, or a shapefile .shp/.zip)")
    _add_zone_placement(p)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser(
        "simulate",
        help="AMoD taxi fleet in libsumo on a (calibrated) network",
        formatter_class=_Help,
        epilog="example:\n  sumo-scaling simulate --net net.xml.gz --weights cal/weights_rsm.xml.gz"
        " --trips trips.csv --fleet 300 --out fleet",
    )
    p.add_argument("--net", required=True, help=".net.xml(.gz), or an .osm(.gz) to import")
    p.add_argument("--weights", help="weight file of a calibration (default: free flow)")
    p.add_argument("--trips", required=True, nargs="+", help="trip files the requests come from")
    p.add_argument("--fleet", required=True, type=int, help="number of taxis")
    p.add_argument(
        "--begin", help="HH:MM of the simulated day (default: the first request's minute)"
    )
    p.add_argument(
        "--end",
        help=f"HH:MM (default: {_SIM.drain_s / 60:.0f} min after the last request, to drain)",
    )
    _add_mode(p)
    p.add_argument(
        "--demand-scale", type=float, default=1.0, help="resample K times as many requests"
    )
    _add_common(p, "fold days onto one by time of day, as in calibration")
    p.add_argument("--cell-m", type=float, default=_SIM.cell_m, help="rebalancing region side [m]")
    _add_zones(
        p,
        "zone map: places zone-level trips and gives the rebalancing regions, one per zone "
        "(GeoJSON, one region per Feature, or a shapefile .shp/.zip; default: TLC's taxi zones "
        "for zone-level trips, --cell-m cells as regions)",
    )
    p.add_argument(
        "--speed-correction",
        default="auto",
        help="factor on every edge speed, or 'auto': each edge's speed tuned per period on "
        "replays of the recorded trips (replay.json)",
    )
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser(
        "sumo-config",
        help="a .sumocfg that drives plain sumo at a calibration's times",
        formatter_class=_Help,
        epilog="example:\n  sumo-scaling sumo-config --calibration cal --method asm --micro"
        " --out cfg\n  sumo -c cfg/calibrated.sumocfg -r routes.xml",
    )
    p.add_argument("--calibration", required=True, help="output directory of a calibration")
    p.add_argument("--method", required=True, help="its method to drive (mfm, ssm, asm, rsm)")
    p.add_argument("--net", help="the calibration's network, if not where it was calibrated")
    _add_mode(p)
    p.add_argument("--begin", help="HH:MM of the first period to tune (default: the first trip)")
    p.add_argument("--end", help="HH:MM of the window's end (default: after the last trip)")
    p.add_argument(
        "--signals",
        choices=SIGNALS,
        default=_SIM.signals,
        help="micro's signal programs: actuated (the tuned default) or the network's fixed ones",
    )
    p.add_argument("--seed", type=int, default=_SIM.seed, help="SUMO's random seed")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=_cmd_sumo_config)

    p = sub.add_parser(
        "run",
        help="network, calibration and fleet sweep from a scenario TOML",
        formatter_class=_Help,
    )
    p.add_argument("scenario", help="scenario .toml (see scenarios/)")
    p.add_argument("--out", help="output directory (default: the scenario's)")
    p.add_argument("--no-simulate", action="store_true", help="skip the [simulate] sweep")
    _add_cluster(p)
    p.add_argument("--no-plots", action="store_true", help="write no PNG figures")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_run)

    export = sub.add_parser(
        "export", help="a calibration in another simulator's format", formatter_class=_Help
    )
    to = export.add_subparsers(dest="target", required=True)
    p = to.add_parser(
        "fleetpy",
        help="FleetPy network folder (one travel-time folder per period), optionally with demand",
        formatter_class=_Help,
        epilog="example:\n  sumo-scaling export fleetpy --calibration cal --method rsm"
        " --out fleetpy/manhattan_rsm --trips",
    )
    p.add_argument("--calibration", required=True, help="output directory of a calibration")
    p.add_argument("--method", required=True, choices=METHODS, help="whose weight file")
    p.add_argument("--out", required=True, help="FleetPy network folder to write")
    p.add_argument(
        "--trips",
        action="store_true",
        help="also the calibration's trips as FleetPy requests, a taxi type and a scenario",
    )
    p.add_argument("--fleets", default=str(_SIM.fleet), help="fleet sizes of the scenario, N,N,...")
    p.add_argument("--net", help="network file (default: the calibration's, from summary.json)")
    p.add_argument(
        "--network-type",
        default="NetworkBasic",
        choices=("NetworkBasic", "NetworkBasicWithStore", "NetworkBasicCpp"),
        help="FleetPy's routing class in the scenario (Cpp: its compiled router, much faster)",
    )
    p.add_argument(
        "--install", metavar="FLEETPY_DIR", help="with --trips: also copy it into a FleetPy tree"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=_cmd_export_fleetpy)
    return parser


def _error(message: str, bars: bool) -> None:
    """One clean line on stderr: in a terminal (``bars``: progress was shown) the line a progress
    bar left is cleared first; a log has whole lines only."""
    lead = "\r\033[K" if bars and sys.stderr.isatty() else ""
    print(f"{lead}sumo-scaling: error: {message}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    bars = not getattr(args, "quiet", True)
    try:
        args.func(args)
    except InputError as exc:
        _error(str(exc), bars)
        return EXIT_INPUT
    except SumoError as exc:
        _error(str(exc), bars)
        return 1
    except OSError as exc:
        _error(f"{exc.strerror or exc}: {exc.filename or ''}".rstrip(": "), bars)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("sumo-scaling: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
