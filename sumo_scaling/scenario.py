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
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from .calibrate import Calibration, CalibrationConfig, calibrate, write_outputs
from .errors import InputError, require_file
from .network import build_network
from .trips import TripFilter

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

_SECTIONS = {
    "network": {"osm", "net", "netconvert_config", "boundary"},
    "trips": {"files", "columns", "timezone"},
    "calibration": {f.name for f in fields(CalibrationConfig)} - {"trip_filter"},
    "filter": {f.name for f in fields(TripFilter)} - {"timezone"},
    "output": {"dir"},
    "simulate": None,  # read by the fleet simulation
}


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
    raw: dict[str, Any] = field(default_factory=dict)

    def network_file(self) -> Path:
        """The scenario's network, built from OSM (cached) when it names an OSM file."""
        if self.net is not None:
            return require_file(self.net, f"{self.path}: network file")
        return build_network(self.osm, config_file=self.netconvert_config)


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
    flt = dict(doc.get("filter", {}))
    if "timezone" in trips:
        flt["timezone"] = trips["timezone"]
    try:
        config = CalibrationConfig(**cal, trip_filter=TripFilter(**flt)).validated()
    except TypeError as exc:
        raise InputError(f"{path}: {exc}") from None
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
        raw=doc,
    )


def run_scenario(
    scenario: Scenario | str | Path,
    out_dir: str | Path | None = None,
    progress: bool = False,
    plots: bool = True,
) -> tuple[Calibration, dict]:
    """Build the network, calibrate and write all outputs of a scenario."""
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    net = sc.network_file()
    cal = calibrate(
        net, sc.trip_files, sc.config, boundary=sc.boundary, columns=sc.columns, progress=progress
    )
    written = write_outputs(cal, out_dir or sc.out_dir, plots=plots)
    return cal, written
