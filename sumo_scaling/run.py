"""The run layer: a scenario's calibration and fleet runs, the only entry points of the command
line and the scenario files (a notebook calls them too)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from .calibration.registry import METHODS
from .core.files import write_text_atomic
from .core.network import Network, load_network
from .core.results import CalibrationResult, FleetResult
from .core.weights import TravelTimes, weight_file_name
from .fleet.config import SimulationConfig
from .scenario import Scenario, load_scenario


def run_calibration(sc: Scenario, progress: bool = False) -> CalibrationResult:
    """Calibrate the scenario's trips on its network and write every output into its output
    directory."""
    from .calibration.outputs import write_outputs
    from .calibration.pipeline import calibrate

    zones = sc.zone_map()
    cal = calibrate(
        sc.network_file(progress),
        sc.trip_files,
        sc.calibration,
        boundary=sc.boundary,
        columns=dict(sc.trips.columns),
        progress=progress,
        zones=zones,
    )
    written = write_outputs(cal, sc.out_dir, plots=sc.output.plots, progress=progress)
    return CalibrationResult(sc.out_dir, cal.summary, written, cal)


def run_evaluation(sc: Scenario, weight_files, pool: str = "all", progress: bool = False):
    """Score ``weight_files`` on the scenario's trips, placed by its settings, each interval on
    the clock ``pool`` says; writes ``evaluation.json`` and ``predictions.parquet`` into its
    output directory and returns the :class:`~sumo_scaling.calibration.scoring.Evaluation`."""
    from .calibration.scoring import evaluate_weights, write_evaluation

    evaluation = evaluate_weights(
        sc.network_file(progress),
        weight_files,
        sc.trip_files,
        replace(sc.calibration, pool=pool),
        boundary=sc.boundary,
        columns=dict(sc.trips.columns),
        zones=sc.zone_map(),
        progress=progress,
    )
    write_evaluation(evaluation, sc.out_dir)
    return evaluation


def fleet_requests(sc: Scenario, network: Network, begin_s: float | None, end_s: float | None):
    """The fleet's requests: the scenario's trips cleaned by its ``[filter]`` and placed by its
    ``[calibration]`` placement settings, as its calibration places them (None: no bound)."""
    from .fleet.requests import build_requests

    spec = sc.fleet
    return build_requests(
        network,
        sc.trip_files,
        begin_s or 0.0,
        np.inf if end_s is None else end_s,
        pool=sc.calibration.pool,
        demand_scale=spec.demand_scale if spec else 1.0,
        seed=sc.simulation.seed,
        boundary=sc.boundary,
        columns=dict(sc.trips.columns),
        trip_filter=sc.calibration.trip_filter,
        placement=sc.calibration.placement,
        zones=sc.zone_map(),
    )


def fleet_out_dir(sc: Scenario) -> Path:
    """Where the fleet's runs go: beside a calibration in ``simulation/``, else the output
    directory."""
    return sc.out_dir / "simulation" if sc.calibrates else sc.out_dir


def run_fleet(sc: Scenario, progress: bool = False, network: Network | None = None) -> FleetResult:
    """Drive the scenario's fleets on its networks (``[simulate]``); networks named by a method
    take that method's weight file from the output directory.

    One run without a calibration writes its files into the output directory itself, with
    ``replay.json`` of its speed tuning; otherwise every run gets a directory of its own beside
    ``sweep.csv`` (:func:`sumo_scaling.fleet.sweep.run_sweep`).
    """
    from .fleet.sweep import run_sweep

    net = network if network is not None else load_network(sc.network_file(progress))
    networks = [_traveltimes(name, net, sc.out_dir) for name in sc.networks()]
    begin, end = sc.window_s()
    requests, routes, _ = fleet_requests(sc, net, begin, end)
    config = _fleet_config(sc, requests, begin, end)
    out = fleet_out_dir(sc)
    correction = sc.speed_correction()
    if len(networks) * len(sc.fleet.fleets) == 1 and not sc.calibrates:
        return _single_run(net, requests, routes, config, networks[0], out, correction, progress)
    table = run_sweep(
        net,
        requests,
        routes,
        config,
        sc.fleet.fleets,
        networks,
        out,
        tune_speeds=correction is None,
        progress=progress,
        cluster=sc.calibration.cluster,
        jobs=sc.calibration.jobs,
    )
    return FleetResult(out, sweep=table)


def _fleet_config(sc: Scenario, requests, begin, end) -> SimulationConfig:
    from .fleet.requests import request_span

    first, last = request_span(requests, sc.simulation.drain_s)
    return replace(
        sc.simulation,
        fleet=sc.fleet.fleets[0],
        begin_s=first if begin is None else begin,
        end_s=last if end is None else end,
        speed_correction=sc.speed_correction() or 1.0,
        zones=sc.simulation.zones or sc.trips.zones,
    ).validated()


def _traveltimes(name: str, net: Network, calibration_dir: Path) -> TravelTimes:
    """A network of ``[simulate] networks``: free flow, a calibrated method's weight file in
    ``calibration_dir``, or a weight file (as :func:`sumo_scaling.scenario.validated` reads
    the names)."""
    if name == "free":
        return TravelTimes.free_flow(net)
    if name in METHODS:
        return TravelTimes.from_weight_file(calibration_dir / weight_file_name(name), net, name)
    return TravelTimes.from_weight_file(name, net)


def _single_run(net, requests, routes, config, traveltimes, out, correction, progress):
    from .fleet.simulation import simulate
    from .fleet.sweep import replay_margin_s, tuned_driving

    driving, report = None, None
    if correction is None:
        driving, report = tuned_driving(net, requests, traveltimes, config)
        config = replace(config, first_margin_s=replay_margin_s(report))
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / "replay.json", json.dumps(report, indent=2) + "\n")
    res = simulate(net, requests, routes, config, traveltimes, out, progress, driving)
    window = (config.begin_s, config.end_s)
    return FleetResult(out, kpis=res.kpis, replay=report, wall_s=res.wall_s, window_s=window)


def run_scenario(
    scenario: Scenario | str | Path, progress: bool = False, simulate: bool = True
) -> tuple[CalibrationResult | None, FleetResult | None]:
    """A scenario's calibration (if it calibrates) and then its fleet runs (if it has
    ``[simulate]`` and ``simulate`` is true)."""
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    cal = run_calibration(sc, progress) if sc.calibrates else None
    fleet = None
    if sc.fleet is not None and simulate:
        network = cal.calibration.network if cal is not None else None
        fleet = run_fleet(sc, progress, network)
    return cal, fleet
