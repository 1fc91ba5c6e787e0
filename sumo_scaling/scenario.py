"""Scenarios: a network, trip files, the calibration's and the fleet's settings and the output
directory in one object, read from a TOML file or a command line and written back as TOML.

Paths in a file are relative to it. Example::

    name = "manhattan-2016-06-09"
    [network]
    net = "../nets/manhattan/manhattan_highways_2019-10-26.osm.gz"
    boundary = "../nets/manhattan/manhattan-boundary.geojson"
    [trips]
    files = ["data/yellow_tripdata_2016-06-09_2105.csv"]
    [calibration]
    methods = ["mfm", "ssm", "asm"]
    [simulate]
    fleets = [50, 100]

Every key is one setting of :mod:`sumo_scaling.options` (``docs/reference.md`` lists them).
``[calibration] methods = []`` runs no calibration: its placement and cleaning settings then
only place the requests of ``[simulate]``.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from .calibration.config import METHODS, CalibrationConfig
from .calibration.rsm import RsmOptions
from .core.clock import parse_clock
from .core.errors import InputError, require_file
from .core.files import write_text_atomic
from .core.placement import PlacementOptions
from .core.settings import SettingError, check_settings, setting
from .core.trips import TripFilter
from .core.zones import ID_PROPERTY, TLC_ZONES, ZoneMap, load_zone_map
from .fleet.config import OperatorParams, SimulationConfig
from .options import Group, Option, from_toml, locate, options_of, to_toml, value_at, with_values

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

OSM_SUFFIXES = (".osm", ".osm.gz", ".osm.xml", ".osm.xml.gz")


@dataclass(frozen=True)
class NetworkSource:
    """The ``[network]`` section."""

    net: str = setting(
        "", ".net.xml(.gz), or an .osm(.gz) that netconvert imports (cached)", path=True
    )
    netconvert_config: str = setting(
        "",
        "netconvert .netccfg of an OSM import (default: the one beside the OSM file)",
        path=True,
    )
    boundary: str = setting("", "GeoJSON polygon trips must start and end in", path=True)

    @property
    def is_osm(self) -> bool:
        return self.net.lower().endswith(OSM_SUFFIXES)


@dataclass(frozen=True)
class TripSource:
    """The ``[trips]`` section (cleaning rules in ``[filter]``)."""

    files: tuple[str, ...] = setting(
        (), "CSV, CSV.gz or Parquet trip files or globs", flag="trips", path=True
    )
    columns: Mapping[str, str] = setting({}, "FIELD=COLUMN pairs for other trip layouts")
    zones: str = setting(
        "",
        "zone map of zone-level trips, GeoJSON or a shapefile .shp/.zip (default: TLC's taxi "
        "zones); also the fleet's rebalancing regions",
        path=True,
    )
    zone_id_property: str = setting(
        ID_PROPERTY, "the zone map's property (or shapefile field) holding the trips' zone IDs"
    )


@dataclass(frozen=True)
class FleetSpec:
    """The ``[simulate]`` section's runs: fleet sizes x networks on one simulated day."""

    fleets: tuple[int, ...] = setting((100,), "fleet sizes", low=1, flag="fleet")
    networks: tuple[str, ...] = setting(
        (),
        "networks to drive: free (free flow), a method calibrated in the same run, or a weight "
        "file (default: free and every calibrated method)",
        flag="weights",
    )
    begin: str = setting("", "HH:MM of the simulated day (default: the first request's minute)")
    end: str = setting("", "HH:MM (default: drain_s after the last request)")
    demand_scale: float = setting(1.0, "resample K times as many requests", above=0)
    speed_correction: str = setting(
        "auto",
        "factor on every edge speed, or auto: each edge's speed tuned per period on replays "
        "of the recorded trips (replay.json)",
    )


@dataclass(frozen=True)
class OutputSpec:
    """The ``[output]`` section."""

    dir: str = setting("", "output directory (default: results/NAME)", flag="out", path=True)
    plots: bool = setting(True, "write PNG figures", negative="no-plots")


GROUPS = (
    Group(NetworkSource, ("network",), "network"),
    Group(TripSource, ("trips",), "trips"),
    Group(CalibrationConfig, ("calibration",), "calibration"),
    Group(PlacementOptions, ("calibration", "placement"), "calibration"),
    Group(RsmOptions, ("calibration", "rsm"), "calibration", "rsm_"),
    Group(TripFilter, ("calibration", "trip_filter"), "filter"),
    Group(FleetSpec, ("fleet",), "simulate"),
    Group(SimulationConfig, ("simulation",), "simulate"),
    Group(OperatorParams, ("simulation", "operator"), "simulate"),
    Group(OutputSpec, ("output",), "output"),
)
OPTIONS = options_of(GROUPS)
#: Older spellings still read: ``[network] osm`` is ``net``.
ALIASES = {("network", "osm"): ("network", "net")}


@dataclass(frozen=True)
class Scenario:
    """What a run does: see the module's docstring. ``fleet`` None: no fleet runs."""

    name: str = "scenario"
    network: NetworkSource = NetworkSource()
    trips: TripSource = TripSource()
    calibration: CalibrationConfig = CalibrationConfig()
    fleet: FleetSpec | None = None
    simulation: SimulationConfig = SimulationConfig()
    output: OutputSpec = OutputSpec()
    path: Path | None = field(default=None, compare=False)

    @property
    def calibrates(self) -> bool:
        return bool(self.calibration.methods)

    @property
    def out_dir(self) -> Path:
        return Path(self.output.dir) if self.output.dir else Path.cwd() / "results" / self.name

    @property
    def trip_files(self) -> list[Path]:
        return [Path(f) for f in self.trips.files]

    @property
    def boundary(self) -> Path | None:
        return Path(self.network.boundary) if self.network.boundary else None

    def zone_map(self) -> ZoneMap | None:
        """The trips' zone map (None: TLC's shipped taxi zones, read where needed)."""
        if not self.trips.zones and self.trips.zone_id_property == ID_PROPERTY:
            return None
        return load_zone_map(self.trips.zones or TLC_ZONES, self.trips.zone_id_property)

    def network_file(self, progress: bool = False) -> Path:
        """The network, imported from OSM with netconvert (cached) when it is an OSM file."""
        from .core.network import build_network

        if not self.network.is_osm:
            return require_file(self.network.net, "network file")
        config = self.network.netconvert_config or None
        return build_network(self.network.net, config_file=config, progress=progress)

    def networks(self) -> tuple[str, ...]:
        """The fleet's networks, the default filled in."""
        spec = self.fleet or FleetSpec()
        return spec.networks or ("free", *self.calibration.methods)

    def window_s(self) -> tuple[float | None, float | None]:
        """``[simulate]`` begin and end in seconds of the day (None: the requests' span)."""
        spec = self.fleet or FleetSpec()
        begin = parse_clock(spec.begin, "begin") if spec.begin else None
        end = parse_clock(spec.end, "end") if spec.end else None
        return begin, end

    def speed_correction(self) -> float | None:
        """The fleet's factor on every edge speed (None: tuned)."""
        text = str((self.fleet or FleetSpec()).speed_correction)
        return None if text == "auto" else float(text)


def validated(sc: Scenario, source: str | None = None, complete: bool = True) -> Scenario:
    """``sc`` with its configs checked and normalised; raises InputError naming the flag
    (``source`` None) or the scenario file and key of a bad value. ``complete``: it must name
    its network and trips."""
    try:
        return _validated(sc, complete)
    except SettingError as exc:
        root, _, key = exc.key.partition(".")
        raise locate(SettingError(key, exc.problem), (root,), OPTIONS, source) from None


def _prefixed(root: str, exc: SettingError) -> SettingError:
    return SettingError(f"{root}.{exc.key}", exc.problem)


def _validated(sc: Scenario, complete: bool) -> Scenario:
    if complete and not sc.network.net:
        raise SettingError("network.net", "must name a network file")
    if complete and not sc.trips.files:
        raise SettingError("trips.files", "must name at least one trip file")
    sources = ((sc.network, "network"), (sc.trips, "trips"), (sc.output, "output"))
    for obj, root in sources if complete else ():
        try:
            check_settings(obj)
        except SettingError as exc:
            raise _prefixed(root, exc) from None
    cal = sc.calibration
    try:
        if cal.methods:
            cal = cal.validated()
        else:
            cal = replace(replace(cal, methods=METHODS).validated(), methods=())
    except SettingError as exc:
        raise _prefixed("calibration", exc) from None
    sc = replace(sc, calibration=cal)
    if sc.fleet is None:
        return sc
    return replace(sc, fleet=_fleet_checked(sc))


def _fleet_checked(sc: Scenario) -> FleetSpec:
    spec = sc.fleet
    try:
        check_settings(replace(spec, networks=sc.networks()))
    except SettingError as exc:
        raise _prefixed("fleet", exc) from None
    for name in sc.networks():
        if name in METHODS and name not in sc.calibration.methods:
            raise SettingError(
                "fleet.networks",
                f"names {name!r}, which is not calibrated here; use free, one of "
                f"{list(sc.calibration.methods)} or a weight file",
            )
        if name != "free" and name not in METHODS:
            require_file(name, "weight file")
    try:
        begin, end = sc.window_s()
    except InputError as exc:
        raise SettingError(
            "fleet.begin" if "begin" in str(exc) else "fleet.end", f"must be HH:MM: {exc}"
        ) from None
    if begin is not None and end is not None and not end > begin:
        raise SettingError("fleet.end", f"({spec.end}) must be after begin ({spec.begin})")
    try:
        correction = sc.speed_correction()
    except ValueError:
        correction = float("nan")
    if correction is not None and not correction > 0:
        raise SettingError(
            "fleet.speed_correction",
            f"must be a positive number or auto, got {spec.speed_correction!r}",
        )
    try:
        replace(sc.simulation, fleet=spec.fleets[0]).validated()
    except SettingError as exc:
        raise _prefixed("simulation", exc) from None
    return replace(spec, speed_correction=str(spec.speed_correction))


# -- scenario files -----------------------------------------------------------------------------


def load_scenario(path: str | Path) -> Scenario:
    """Read and check a scenario file; raises InputError naming the file and the bad key."""
    path = require_file(path, "scenario file").resolve()
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path} is not valid TOML: {exc}") from None
    by_key = {o.scenario_key: o for o in OPTIONS}
    sections = {section for section, _ in by_key}
    values: dict[Option, Any] = {}
    for section, table in doc.items():
        if section == "name":
            continue
        if section not in sections:
            raise InputError(
                f"{path}: unknown section [{section}]; known: {', '.join(sorted(sections))}"
            )
        if not isinstance(table, dict):
            raise InputError(f"{path}: [{section}] must be a table")
        for key, value in table.items():
            where = ALIASES.get((section, key), (section, key))
            if where not in by_key:
                known = sorted(k for s, k in by_key if s == section)
                raise InputError(f"{path}: unknown key(s) [{key!r}] in [{section}]; known: {known}")
            o = by_key[where]
            values[o] = _resolved(o, from_toml(o, value), path.parent)
    sc = Scenario(name=str(doc.get("name", path.stem)), path=path)
    if "simulate" in doc:
        sc = replace(sc, fleet=FleetSpec())
    sc = with_values(sc, values)
    if not sc.output.dir:
        sc = replace(sc, output=replace(sc.output, dir=str(Path.cwd() / "results" / sc.name)))
    sc = validated(sc, str(path))
    try:
        sc.zone_map()  # a bad zone map is reported before any work
    except InputError as exc:
        raise InputError(f"{path}: [trips] zones: {exc}") from None
    return sc


def _resolved(o: Option, value: Any, base: Path) -> Any:
    """A path setting's value relative to ``base`` made absolute (networks: only files)."""
    if o.name == "networks" and o.group.cls is FleetSpec:
        return tuple(v if v == "free" or v in METHODS else str((base / v).resolve()) for v in value)
    if not o.spec.path or not value:
        return value
    if isinstance(value, tuple):
        return tuple(str((base / v).resolve()) for v in value)
    return str((base / value).resolve())


def scenario_text(sc: Scenario, where: Path) -> str:
    """``sc`` as a scenario file at ``where``: every setting, paths relative to it."""
    lines = [f"name = {to_toml(sc.name)}"]
    for section in dict.fromkeys(o.scenario_key[0] for o in OPTIONS):
        if section == "simulate" and sc.fleet is None:
            continue
        rows = []
        for o in OPTIONS:
            if o.scenario_key[0] != section:
                continue
            value = value_at(sc, o)
            if value is None or (o.spec.path and not value):
                continue
            rows.append(f"{o.scenario_key[1]} = {to_toml(_relative(o, value, where.parent))}")
        if rows:
            lines += ["", f"[{section}]", *rows]
    return "\n".join(lines) + "\n"


def _relative(o: Option, value: Any, base: Path) -> Any:
    def rel(v: str) -> str:
        if o.name == "networks" and (v == "free" or v in METHODS):
            return v
        return Path(os.path.relpath(Path(v).resolve(), base.resolve())).as_posix()

    if not (o.spec.path or o.name == "networks" and o.group.cls is FleetSpec):
        return value
    return tuple(rel(v) for v in value) if isinstance(value, tuple) else rel(value)


def save_scenario(sc: Scenario, path: str | Path) -> Path:
    """Write ``sc`` as a scenario file that :func:`load_scenario` reads back as ``sc``."""
    path = Path(path)
    return write_text_atomic(path, scenario_text(sc, path))


def scenario_from_values(
    values: Mapping[Option, Any], fleet: bool, complete: bool = True
) -> Scenario:
    """A scenario of a command line's settings (the rest default), checked; paths made
    absolute (``complete`` as in :func:`validated`). With ``fleet`` it runs the fleet only."""
    sc = (
        Scenario(fleet=FleetSpec(), calibration=CalibrationConfig(methods=()))
        if fleet
        else Scenario()
    )
    cwd = Path.cwd()
    sc = with_values(sc, {o: _resolved(o, v, cwd) for o, v in values.items()})
    return validated(sc, None, complete)
