"""Command line: ``sumo-scaling net | calibrate | evaluate | simulate | sumo-config | run |
export``: parsing and printing over the run layer (:mod:`sumo_scaling.run`); every setting's flag
comes from its definition (:mod:`sumo_scaling.options`)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

from .calibration.config import METHODS
from .core.clock import POOLS, format_clock
from .core.errors import InputError, SumoError
from .core.log import log_to_stderr, warn
from .options import Option, add_flags, values_from_args

EXIT_INPUT = 2
#: Exit code of a fleet run that SUMO ended before its end (its results are written).
EXIT_INCOMPLETE = 1


class _Incomplete(Exception):
    """Some fleet run ended early: ``interrupted`` if by Ctrl-C."""

    def __init__(self, interrupted: bool):
        self.interrupted = interrupted


EXAMPLES = """examples:
  sumo-scaling run scenarios/manhattan-2016-03.toml --out results/march
  sumo-scaling calibrate --net nets/manhattan/manhattan_highways_2019-10-26.osm.gz \\
      --trips trips.csv.gz --boundary nets/manhattan/manhattan-boundary.geojson --out results/cal
  sumo-scaling simulate --net NET.net.xml.gz --weights results/cal/weights_rsm.xml.gz \\
      --trips trips.csv.gz --fleet 1500 --begin 08:00 --end 09:00 --out results/fleet
"""

#: Flags every run of these commands needs.
REQUIRED = {"network.net", "trips.files", "output.dir"}


class _Help(argparse.RawDescriptionHelpFormatter):
    """Examples kept as written."""


def _options(*, roots: Sequence[str], extra: Callable[[Option], bool] = lambda o: False):
    from .scenario import OPTIONS

    return [o for o in OPTIONS if o.group.path[0] in roots or extra(o)]


def _request_placement(o: Option) -> bool:
    """The calibration settings that place a fleet's requests too."""
    return o.dest == "calibration.pool" or o.group.path[1:] in (("placement",), ("trip_filter",))


def _simulate_setting(o: Option) -> bool:
    return _request_placement(o) or o.dest in (
        "output.dir",
        "calibration.cluster",
        "calibration.jobs",
    )


def _evaluate_setting(o: Option) -> bool:
    placing = _request_placement(o) and o.dest != "calibration.pool"
    return placing or o.dest in ("calibration.seed", "output.dir")


CALIBRATE = {"roots": ("network", "trips", "calibration", "output")}
SIMULATE = {"roots": ("network", "trips", "fleet", "simulation"), "extra": _simulate_setting}
EVALUATE = {"roots": ("network", "trips"), "extra": _evaluate_setting}


def _add_settings(p: argparse.ArgumentParser, options: list[Option], required=()) -> None:
    add_flags(p, options, required=set(required))
    p.set_defaults(options=options)


def _scenario(args: argparse.Namespace, fleet: bool):
    """The command line's scenario, written to ``--save-config`` if given."""
    from .scenario import save_scenario, scenario_from_values

    sc = scenario_from_values(values_from_args(args, args.options), fleet=fleet)
    if getattr(args, "save_config", None):
        save_scenario(sc, args.save_config)
    return sc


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
    for name, res in summary.get("baselines", {}).items():
        r = res.get("held_out")
        if r and r["n"]:
            print(f"{name:8} {'held_out':10} {r['p50_s'] / 60:10.2f} {r['p95_s'] / 60:10.2f}")
        elif "skipped" in res:
            print(f"{name:8} skipped: {res['skipped']}")
    print(f"outputs in {out}")


def _print_fleet(fleet) -> None:
    if fleet.sweep is not None:
        cols = ["network", "fleet", "served_share", "profit_usd", "wait_median_s"]
        print(fleet.sweep[cols].to_string(index=False))
        print(f"fleet sweep written to {fleet.out_dir}")
        incomplete = fleet.sweep[~fleet.sweep.complete.astype(bool)]
        for _, row in incomplete.iterrows():
            warn(f"run incomplete: {row.network} with {row.fleet} taxis")
        if len(incomplete):
            raise _Incomplete(interrupted=False)
        return
    if fleet.replay is not None:
        print(_replay_line(fleet.replay))
    k = fleet.kpis
    print(
        f"{k['requests']} requests, {k['served']} served ({k['served_share']:.1%}), "
        f"{k['rejected']} rejected, {k['late_cancelled']} not picked up in time; profit "
        f"{k['profit_usd']:.2f} $; median wait {k['waiting_s']['median']} s; "
        f"{format_clock(fleet.window_s[0])}-{format_clock(fleet.window_s[1])} simulated in "
        f"{fleet.wall_s:.0f} s ({k['simulated_s'] / max(fleet.wall_s, 1e-9):.0f}x real time)"
    )
    print(f"results written to {fleet.out_dir}")
    if not k["complete"]:
        warn(f"run incomplete: {k['failure']}")
        raise _Incomplete(interrupted=k["failure"] == "interrupted")


def _cmd_calibrate(args: argparse.Namespace) -> None:
    from .run import run_calibration

    sc = _scenario(args, fleet=False)
    if not sc.calibrates:
        raise InputError(f"--methods must name at least one of {', '.join(METHODS)}")
    result = run_calibration(sc, progress=not args.quiet)
    _print_summary(result.summary, sc.out_dir)


def _cmd_simulate(args: argparse.Namespace) -> None:
    from .run import run_fleet

    sc = _scenario(args, fleet=True)
    _print_fleet(run_fleet(sc, progress=not args.quiet))


def _cmd_run(args: argparse.Namespace) -> None:
    from .run import run_scenario
    from .scenario import load_scenario, validated

    sc = load_scenario(args.scenario)
    if args.out:
        sc = replace(sc, output=replace(sc.output, dir=str(Path(args.out).resolve())))
    if args.no_plots:
        sc = replace(sc, output=replace(sc.output, plots=False))
    if args.cluster:
        sc = validated(replace(sc, calibration=replace(sc.calibration, cluster=args.cluster)))
    cal, fleet = run_scenario(sc, progress=not args.quiet, simulate=not args.no_simulate)
    if cal is not None:
        _print_summary(cal.summary, sc.out_dir)
    if fleet is not None:
        _print_fleet(fleet)


def _cmd_evaluate(args: argparse.Namespace) -> None:
    from .run import run_evaluation
    from .scenario import scenario_from_values

    sc = scenario_from_values(values_from_args(args, args.options), fleet=False)
    s = run_evaluation(sc, args.weights, args.pool, progress=not args.quiet).summary
    print(f"trips read {s['n_trips_read']}, used {s['n_trips_used']} ({s['layout']['name']})")
    print(f"{'weights':40} {'n':>7} {'p50 [min]':>10} {'p95 [min]':>10} {'mean [min]':>11} RMSLE")
    rows = [(name, r) for name, r in s["weights"].items()]
    rows += [
        (f"{n} (held out)", r["held_out"])
        for n, r in s.get("baselines", {}).items()
        if "held_out" in r
    ]
    for name, r in rows:
        print(
            f"{name[-40:]:40} {r['n']:7d} {r['p50_s'] / 60:10.2f} {r['p95_s'] / 60:10.2f} "
            f"{r['mean_abs_s'] / 60:11.2f} {r['rmsle']:.3f}"
        )
    print(f"outputs in {sc.out_dir}")


def _cmd_export_fleetpy(args: argparse.Namespace) -> None:
    from .fleet.config import OperatorParams, SimulationConfig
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
        operator=OperatorParams(),
        drain_s=SimulationConfig().drain_s,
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
    from .scenario import scenario_from_values

    begin, end = _window(args)
    values = values_from_args(args, args.options)
    sim = scenario_from_values(values, fleet=False, complete=False).simulation
    report = write_calibrated_config(
        args.calibration, args.method, args.out, sim, begin, end, args.net
    )
    check = report["config_check"]["simulated_vs_calibrated"]
    print(_replay_line(report))
    print(
        f"plain sumo on the written config: {check['median_s']:.1f} / {check['p95_s']:.1f} s; "
        f"run it with  sumo -c {Path(args.out) / 'calibrated.sumocfg'} -r ROUTES.xml"
    )


def _quiet(p: argparse.ArgumentParser, text: str = "no progress output") -> None:
    p.add_argument("-q", "--quiet", action="store_true", help=text)


def _save_config(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--save-config",
        metavar="FILE",
        help="also write these settings as a scenario file that `sumo-scaling run FILE` runs again",
    )


def build_parser() -> argparse.ArgumentParser:
    from .scenario import FleetSpec

    parser = argparse.ArgumentParser(
        prog="sumo-scaling",
        description="Calibrate SUMO edge travel times per period from recorded taxi trips, "
        "and drive an AMoD taxi fleet on them in libsumo.",
        epilog=EXAMPLES,
        formatter_class=_Help,
    )
    sub = parser.add_subparsers(dest="command", required=True)

    def command(name: str, help: str, example: str = "") -> argparse.ArgumentParser:
        epilog = f"example:\n  {example}" if example else None
        return sub.add_parser(name, help=help, epilog=epilog, formatter_class=_Help)

    p = command("net", "import an OSM file with netconvert (cached)")
    p.add_argument("osm_file", help=".osm or .osm.gz")
    p.add_argument("-o", "--output", help="network file (default: beside the OSM file)")
    p.add_argument(
        "--config", help="netconvert .netccfg (default: netconvert.netccfg beside the OSM file)"
    )
    p.add_argument("--force", action="store_true", help="rebuild even if cached")
    _quiet(p, "no status lines")
    p.set_defaults(func=_cmd_net)

    p = command(
        "calibrate",
        "fit factors from trips and write weight files",
        "sumo-scaling calibrate --net city.osm.gz --trips trips.csv --out cal",
    )
    _add_settings(p, _options(**CALIBRATE), REQUIRED)
    _save_config(p)
    _quiet(p)
    p.set_defaults(func=_cmd_calibrate)

    p = command(
        "evaluate",
        "score weight files on the trips of any file",
        "sumo-scaling evaluate --net net.xml.gz --weights march/weights_rsm.xml.gz "
        "--trips april.parquet --out eval",
    )
    p.add_argument("--weights", required=True, nargs="+", help="edgeData weight files to score")
    p.add_argument(
        "--pool",
        choices=POOLS,
        default="all",
        help="the weight files' clock: all or weekdays, time of day; none, seconds from "
        "midnight of the trips' first day (default: all)",
    )
    _add_settings(
        p,
        _options(**EVALUATE),
        REQUIRED,
    )
    _quiet(p)
    p.set_defaults(func=_cmd_evaluate)

    p = command(
        "simulate",
        "AMoD taxi fleet in libsumo on a (calibrated) network",
        "sumo-scaling simulate --net net.xml.gz --weights cal/weights_rsm.xml.gz "
        "--trips trips.csv --fleet 300 --out fleet",
    )
    _add_settings(
        p,
        _options(**SIMULATE),
        REQUIRED | {"fleet.fleets"},
    )
    _save_config(p)
    _quiet(p)
    p.set_defaults(func=_cmd_simulate)

    p = command(
        "sumo-config",
        "a .sumocfg that drives plain sumo at a calibration's times",
        "sumo-scaling sumo-config --calibration cal --method asm --micro --out cfg\n"
        "  sumo -c cfg/calibrated.sumocfg -r routes.xml",
    )
    p.add_argument("--calibration", required=True, help="output directory of a calibration")
    p.add_argument("--method", required=True, help="its method to drive (mfm, ssm, asm, rsm)")
    p.add_argument("--net", help="the calibration's network, if not where it was calibrated")
    p.add_argument("--begin", help="HH:MM of the first period to tune (default: the first trip)")
    p.add_argument("--end", help="HH:MM of the window's end (default: after the last trip)")
    p.add_argument("--out", required=True, help="output directory")
    _add_settings(p, _options(roots=(), extra=lambda o: o.dest in _SUMO_CONFIG_SETTINGS))
    _quiet(p)
    p.set_defaults(func=_cmd_sumo_config)

    p = command("run", "network, calibration and fleet runs from a scenario file")
    p.add_argument("scenario", help="scenario .toml (see scenarios/ and docs/reference.md)")
    p.add_argument("--out", help="output directory (default: the scenario's)")
    p.add_argument("--no-simulate", action="store_true", help="skip the [simulate] runs")
    p.add_argument("--cluster", help="as [cluster] address: tcp://HOST:PORT or local:N")
    p.add_argument("--no-plots", action="store_true", help="write no PNG figures")
    _quiet(p)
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
    p.add_argument(
        "--fleets",
        default=",".join(map(str, FleetSpec().fleets)),
        help="fleet sizes of the scenario, N,N,... (default: %(default)s)",
    )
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
    _quiet(p, "print nothing but errors")
    p.set_defaults(func=_cmd_export_fleetpy)
    return parser


_SUMO_CONFIG_SETTINGS = ("simulation.meso", "simulation.signals", "simulation.seed")


def _error(message: str, bars: bool) -> None:
    """One clean line on stderr: in a terminal (``bars``: progress was shown) the line a progress
    bar left is cleared first; a log has whole lines only."""
    lead = "\r\033[K" if bars and sys.stderr.isatty() else ""
    print(f"{lead}sumo-scaling: error: {message}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log_to_stderr()
    bars = not getattr(args, "quiet", True)
    try:
        args.func(args)
    except InputError as exc:
        _error(str(exc), bars)
        return EXIT_INPUT
    except SumoError as exc:
        _error(str(exc), bars)
        return 1
    except _Incomplete as exc:
        return 130 if exc.interrupted else EXIT_INCOMPLETE
    except OSError as exc:
        _error(f"{exc.strerror or exc}: {exc.filename or ''}".rstrip(": "), bars)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("sumo-scaling: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
