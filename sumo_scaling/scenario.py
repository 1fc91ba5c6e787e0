"""Scenario files (TOML): a network, trip files and calibration parameters in one place.

Paths are relative to the scenario file. Example::

    name = "manhattan-2016-06-09"
    [network]
    osm = "../nets/manhattan/manhattan_highways_2019-10-26.osm.gz"
    boundary = "../nets/manhattan/manhattan-boundary.geojson"
    [trips]
    files = ["data/yellow_tripdata_2016-06-09_2105.csv"]
    [calibration]
    methods = ["mfm", "ssm", "asm"]
    pool = "none"
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from .calibration.config import CalibrationConfig
from .calibration.outputs import write_outputs
from .calibration.pipeline import Calibration, calibrate
from .calibration.rsm import RsmOptions
from .core.clock import parse_clock
from .core.errors import InputError, require_file
from .core.network import build_network, load_network
from .core.placement import PlacementOptions
from .core.trips import TripFilter
from .core.weights import TravelTimes, weight_file_name
from .core.zones import ID_PROPERTY, TLC_ZONES, ZoneMap, load_zone_map
from .fleet.operator import OperatorParams
from .fleet.simulation import SimulationConfig

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def _names(cls) -> set[str]:
    return {f.name for f in fields(cls)}


#: [calibration] keys of the nested options: RSM's as ``rsm_<field>``, matching's as they are.
_RSM_KEYS = {f"rsm_{name}": name for name in _names(RsmOptions)}
_PLACEMENT_KEYS = _names(PlacementOptions)
_SECTIONS = {
    "network": {"osm", "net", "netconvert_config", "boundary"},
    "trips": {"files", "columns", "timezone", "time_format", "zones", "zone_id_property"},
    "calibration": (_names(CalibrationConfig) - {"trip_filter", "rsm", "placement", "cluster"})
    | set(_RSM_KEYS)
    | _PLACEMENT_KEYS,
    "filter": {f.name for f in fields(TripFilter)} - {"timezone"},
    "output": {"dir"},
    "cluster": {"address"},
    "simulate": {"fleets", "networks", "begin", "end", "demand_scale"}
    | (_names(SimulationConfig) - {"fleet", "begin_s", "end_s", "operator"})
    | _names(OperatorParams),
}


@dataclass(frozen=True)
class SweepSpec:
    """The ``[simulate]`` section: fleet sizes x networks on one simulated day.

    ``begin_s``/``end_s`` ``None``: the requests' span (plus the config's drain).
    """

    fleets: tuple[int, ...]
    networks: tuple[str, ...]
    config: SimulationConfig
    demand_scale: float = 1.0
    tune_speeds: bool = True
    begin_s: float | None = None
    end_s: float | None = None


def _sweep_spec(path: Path, sec: dict, config: CalibrationConfig) -> SweepSpec:
    sec = dict(sec)
    demand = sec.pop("demand_scale", 1.0)
    if isinstance(demand, bool) or not (isinstance(demand, (int, float)) and demand > 0):
        raise InputError(f"{path}: [simulate] demand_scale must be positive, got {demand}")
    fleets = sec.pop("fleets", [100])
    fleets = [fleets] if isinstance(fleets, int) else list(fleets)
    networks = sec.pop("networks", ["free", *config.methods])
    networks = networks.split(",") if isinstance(networks, str) else list(networks)
    bad = [n for n in networks if n != "free" and n not in config.methods]
    if bad:
        raise InputError(
            f"{path}: [simulate] networks {bad} are not calibrated; use 'free' or one of "
            f"{list(config.methods)}"
        )
    if not fleets or any(not isinstance(f, int) or f < 1 for f in fleets):
        raise InputError(f"{path}: [simulate] fleets must be positive whole numbers, got {fleets}")
    correction = sec.pop("speed_correction", "auto")
    correct = correction == "auto"
    op = {k: sec.pop(k) for k in list(sec) if k in _names(OperatorParams)}
    span = {
        key: parse_clock(sec.pop(key), f"{path}: [simulate] {key}") if key in sec else None
        for key in ("begin", "end")
    }
    try:
        sim = SimulationConfig(
            fleet=fleets[0],
            begin_s=span["begin"] or 0.0,
            end_s=span["end"] or SimulationConfig.end_s,
            operator=OperatorParams(**op),
            cell_m=float(sec.pop("cell_m", config.cell_m)),
            zones=str((path.parent / sec.pop("zones")).resolve()) if "zones" in sec else "",
            speed_correction=1.0 if correct else float(correction),
            **sec,
        ).validated()
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: [simulate] {exc}") from None
    return SweepSpec(
        tuple(fleets), tuple(networks), sim, float(demand), correct, span["begin"], span["end"]
    )


@dataclass
class Scenario:
    """A parsed scenario file with absolute paths."""

    path: Path
    name: str
    osm: Path | None
    net: Path | None
    netconvert_config: Path | None
    boundary: Path | None
    trip_files: list[Path]
    columns: dict[str, str]
    config: CalibrationConfig
    out_dir: Path
    zones: ZoneMap | None = None
    raw: dict[str, Any] = field(default_factory=dict)
    sweep: SweepSpec | None = None

    def network_file(self, progress: bool = False) -> Path:
        """The scenario's network, built from OSM (cached) when it names an OSM file."""
        if self.net is not None:
            return require_file(self.net, f"{self.path}: network file")
        return build_network(self.osm, config_file=self.netconvert_config, progress=progress)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raises InputError naming the file and the bad key."""
    path = require_file(path, "scenario file").resolve()
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path} is not valid TOML: {exc}") from None
    base = path.parent
    for key, value in doc.items():
        if key == "name":
            continue
        if key not in _SECTIONS:
            raise InputError(f"{path}: unknown section [{key}]; known: {', '.join(_SECTIONS)}")
        allowed = _SECTIONS[key]
        if allowed is not None:
            if not isinstance(value, dict):
                raise InputError(f"{path}: [{key}] must be a table")
            bad = set(value) - allowed
            if bad:
                raise InputError(
                    f"{path}: unknown key(s) {sorted(bad)} in [{key}]; known: {sorted(allowed)}"
                )

    def rel(v: str | None) -> Path | None:
        return None if v is None else (base / v).resolve()

    network = doc.get("network", {})
    if ("osm" in network) == ("net" in network):
        raise InputError(f"{path}: [network] needs exactly one of 'osm' or 'net'")
    trips = doc.get("trips", {})
    files = trips.get("files")
    if isinstance(files, str):
        files = [files]
    if not files:
        raise InputError(f"{path}: [trips] needs 'files'")
    cal = dict(doc.get("calibration", {}))
    if isinstance(cal.get("methods"), str):
        cal["methods"] = cal["methods"].split(",")
    if "methods" in cal:
        cal["methods"] = tuple(cal["methods"])
    rsm = {name: cal.pop(key) for key, name in _RSM_KEYS.items() if key in cal}
    for grid in ("strengths", "huber_grid_s", "smoothings"):
        if grid in rsm and not isinstance(rsm[grid], str):
            rsm[grid] = tuple(rsm[grid])
    placement = {key: cal.pop(key) for key in _PLACEMENT_KEYS if key in cal}
    if "address" in doc.get("cluster", {}):
        cal["cluster"] = str(doc["cluster"]["address"])
    flt = dict(doc.get("filter", {}))
    for key in ("timezone", "time_format"):
        if key in trips:
            flt[key] = trips[key]
    try:
        config = CalibrationConfig(
            **cal,
            placement=PlacementOptions(**placement),
            rsm=RsmOptions(**rsm),
            trip_filter=TripFilter(**flt),
        ).validated()
    except (TypeError, InputError) as exc:
        raise InputError(f"{path}: {exc}") from None
    zones = None
    if "zones" in trips or "zone_id_property" in trips:
        zone_file = rel(trips.get("zones")) or TLC_ZONES
        try:
            zones = load_zone_map(zone_file, str(trips.get("zone_id_property", ID_PROPERTY)))
        except InputError as exc:
            raise InputError(f"{path}: [trips] zones: {exc}") from None
    sim = dict(doc.get("simulate", {}))
    if "zones" in trips and "zones" not in sim:  # the trips' zones are the regions too
        sim["zones"] = str(rel(trips["zones"]))
    sweep = _sweep_spec(path, sim, config) if "simulate" in doc else None
    name = str(doc.get("name", path.stem))
    out_dir = rel(doc.get("output", {}).get("dir")) or (Path.cwd() / "results" / name)
    return Scenario(
        path=path,
        name=name,
        osm=rel(network.get("osm")),
        net=rel(network.get("net")),
        netconvert_config=rel(network.get("netconvert_config")),
        boundary=rel(network.get("boundary")),
        trip_files=[rel(f) for f in files],
        columns=dict(trips.get("columns", {})),
        config=config,
        out_dir=out_dir,
        zones=zones,
        raw=doc,
        sweep=sweep,
    )


def run_scenario(
    scenario: Scenario | str | Path,
    out_dir: str | Path | None = None,
    progress: bool = False,
    plots: bool = True,
    simulate: bool = True,
) -> tuple[Calibration, dict]:
    """Build the network, calibrate and write all outputs of a scenario, then run its
    ``[simulate]`` sweep if it has one (and ``simulate`` is true)."""
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    net = sc.network_file(progress)
    cal = calibrate(
        net,
        sc.trip_files,
        sc.config,
        boundary=sc.boundary,
        columns=sc.columns,
        progress=progress,
        zones=sc.zones,
    )
    out = Path(out_dir or sc.out_dir)
    written = write_outputs(cal, out, plots=plots, progress=progress)
    if sc.sweep is not None and simulate:
        written["sweep"] = run_scenario_sweep(sc, cal.network, out, progress)
    return cal, written


def scenario_requests(sc: Scenario, network, begin_s: float | None, end_s: float | None):
    """The requests of a scenario's sweep: its trips, cleaned by its ``[filter]`` and placed by
    its ``[calibration]`` matching settings, as its calibration does (``None``: no bound)."""
    from .fleet.requests import build_requests

    spec = sc.sweep or SweepSpec((1,), ("free",), SimulationConfig())
    return build_requests(
        network,
        sc.trip_files,
        begin_s or 0.0,
        np.inf if end_s is None else end_s,
        pool=sc.config.pool,
        demand_scale=spec.demand_scale,
        seed=spec.config.seed,
        boundary=sc.boundary,
        columns=sc.columns,
        trip_filter=sc.config.trip_filter,
        placement=sc.config.placement,
        zones=sc.zones,
    )


def run_scenario_sweep(sc: Scenario, network, out: Path, progress: bool = False) -> Path:
    """The ``[simulate]`` sweep on the weight files a calibration wrote into ``out``."""
    from .fleet.requests import request_span
    from .fleet.sweep import run_sweep

    spec = sc.sweep
    net = network if network is not None else load_network(sc.network_file(progress))
    requests, routes, _ = scenario_requests(sc, net, spec.begin_s, spec.end_s)
    begin, end = request_span(requests, spec.config.drain_s)
    config = replace(
        spec.config,
        begin_s=begin if spec.begin_s is None else spec.begin_s,
        end_s=end if spec.end_s is None else spec.end_s,
    ).validated()
    networks = [
        TravelTimes.free_flow(net)
        if name == "free"
        else TravelTimes.from_weight_file(out / weight_file_name(name), net, name)
        for name in spec.networks
    ]
    run_sweep(
        net,
        requests,
        routes,
        config,
        spec.fleets,
        networks,
        out / "simulation",
        tune_speeds=spec.tune_speeds,
        progress=progress,
        cluster=sc.config.cluster,
    )
    return out / "simulation" / "sweep.csv"
