"""A ready configuration for plain ``sumo``: the network routed on a calibration's weight file
and driven at the tuned speeds of each period (variable speed signs), with, in micro, the
signal programs the tuning ran with."""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
from dataclasses import replace
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import pandas as pd

from ..core.errors import SumoError, require_file
from ..core.files import open_text_output, write_atomic, write_text_atomic
from ..core.network import Network, load_network, sumo_binary
from ..core.results import CalibrationResult
from ..core.tripinfo import read_tripinfo
from ..core.weights import TravelTimes
from .config import SimulationConfig
from .replay import replay_table
from .requests import requests_from_calibration
from .signals import write_signals
from .tuning import SpeedTuning, TuningOptions, tune_window


def write_speed_signs(
    path: str | Path, network: Network, begin_s: np.ndarray, drive_s: np.ndarray
) -> Path:
    """One variable speed sign over every edge's lanes: from each period's begin the speed that
    drives the edge in its ``drive_s`` (periods x edges), held until the next period begins (as
    the tuning's replays hold it while their trips finish)."""
    order = np.argsort(np.asarray(begin_s, float), kind="stable")
    times, rows = np.asarray(begin_s, float)[order], network.length_m[None, :] / drive_s[order]

    def write(tmp: Path) -> None:
        with open_text_output(tmp, Path(path).name.endswith(".gz")) as fh:
            fh.write('<?xml version="1.0" encoding="UTF-8"?>\n')
            fh.write("<!-- tuned driving speeds by sumo-scaling -->\n<additional>\n")
            for i, (eid, lanes) in enumerate(zip(network.edge_id, network.n_lanes)):
                lane_ids = " ".join(f"{eid}_{k}" for k in range(lanes))
                fh.write(
                    f"    <variableSpeedSign id={quoteattr(f'speed:{eid}')} "
                    f"lanes={quoteattr(lane_ids)}>\n"
                )
                fh.write(
                    "".join(
                        f'        <step time="{t:.2f}" speed="{v:.4f}"/>\n'
                        for t, v in zip(times, rows[:, i])
                    )
                )
                fh.write("    </variableSpeedSign>\n")
            fh.write("</additional>\n")

    return write_atomic(path, write)


def write_sumocfg(
    path: str | Path,
    network: Network,
    additional: list[Path],
    weight_file: Path,
    meso: bool,
    meso_segment_m: float,
) -> Path:
    """A ``.sumocfg`` loading the network, ``additional`` files and the weight file for
    routing (paths relative to the config's folder)."""
    path = Path(path)
    here = path.parent.resolve()

    def rel(*paths: Path) -> str:
        return quoteattr(",".join(os.path.relpath(Path(p).resolve(), here) for p in paths))

    meso_lines = (
        "    <mesoscopic>\n"
        '        <mesosim value="true"/>\n'
        f'        <meso-edgelength value="{meso_segment_m:g}"/>\n'
        "    </mesoscopic>\n"
        if meso
        else ""
    )
    text = (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        "<!-- by sumo-scaling: run with  sumo -c THIS_FILE -r ROUTES.xml -->\n"
        "<configuration>\n"
        "    <input>\n"
        f"        <net-file value={rel(network.path)}/>\n"
        f"        <additional-files value={rel(*additional)}/>\n"
        f"        <weight-files value={rel(weight_file)}/>\n"
        '        <weight-attribute value="traveltime"/>\n'
        "    </input>\n"
        "    <routing>\n"
        '        <routing-algorithm value="astar"/>\n'
        "    </routing>\n"
        f"{meso_lines}"
        "</configuration>\n"
    )
    return write_text_atomic(path, text)


def write_vtypes(path: str | Path, config: SimulationConfig) -> Path:
    """SUMO's default vehicle type as the tuning drove it: no random slowing and every driver
    at the speed limit (routes of other types drive as those types say)."""
    return write_text_atomic(
        path,
        '<?xml version="1.0" encoding="UTF-8"?>\n<additional>\n'
        f'    <vType id="DEFAULT_VEHTYPE" sigma="{config.driver_sigma:g}" speedDev="0"/>\n'
        "</additional>\n",
    )


def write_routes(path: str | Path, trips: pd.DataFrame) -> Path:
    """The replayed trips (with ``vehicle`` and ``route`` columns) as a SUMO route file, by
    departure."""
    trips = trips.sort_values(["request_time_s", "vehicle"], kind="stable")
    lines = ['<?xml version="1.0" encoding="UTF-8"?>\n', "<routes>\n"]
    for row in trips.itertuples():
        lines.append(
            f'    <vehicle id={quoteattr(str(row.vehicle))} depart="{row.request_time_s:.0f}" '
            f'departPos="{row.origin_pos_m:.2f}" arrivalPos="{row.destination_pos_m:.2f}" '
            f'departSpeed="0">\n        <route edges={quoteattr(row.route)}/>\n    </vehicle>\n'
        )
    lines.append("</routes>\n")
    return write_text_atomic(path, "".join(lines))


def check_config(sumocfg: Path, trips: pd.DataFrame, seed: int = 0) -> pd.DataFrame:
    """Drive the replayed ``trips`` with plain ``sumo -c sumocfg`` (no Python in the loop);
    their ``simulated_s`` and ``waiting_s`` replaced by what that run took."""
    trips = trips[trips.route != ""].reset_index(drop=True)
    with tempfile.TemporaryDirectory(prefix="sumo-scaling-check-") as tmp:
        work = Path(tmp)
        routes, tripinfo = write_routes(work / "routes.xml", trips), work / "tripinfo.xml"
        run = subprocess.run(
            [
                sumo_binary("sumo"),
                "-c",
                str(sumocfg),
                "-r",
                str(routes),
                "--tripinfo-output",
                str(tripinfo),
                "--seed",
                str(seed),
                "--no-step-log",
                "--no-warnings",
                "--duration-log.disable",
            ],
            capture_output=True,
            text=True,
        )
        if run.returncode != 0:
            message = next((ln for ln in run.stderr.splitlines() if ln.strip()), "no message")
            raise SumoError(f"sumo -c {sumocfg} failed: {message.strip()}")
        vehicles, _ = read_tripinfo(tripinfo)
    arrived = vehicles[vehicles.arrival_s >= 0]
    out = trips.copy()
    out["simulated_s"] = out.vehicle.map(dict(zip(arrived.vehicle, arrived.duration_s)))
    out["waiting_s"] = out.vehicle.map(dict(zip(arrived.vehicle, arrived.waiting_s)))
    return out


def calibration_inputs(
    calibration_dir: str | Path, method: str, net_file: str | Path | None = None
) -> tuple[Network, TravelTimes, pd.DataFrame, Path]:
    """The network, the method's edge times, the requests (the calibration's trips) and the
    weight file of a calibration's output directory."""
    cal = CalibrationResult.load(calibration_dir)
    weights = cal.weight_file(method)
    network = load_network(net_file or cal.network_file)
    trips = pd.read_parquet(require_file(cal.trips_file, "calibration trips"))
    requests = requests_from_calibration(trips, network, cal.period_s)
    return network, TravelTimes.from_weight_file(weights, network, method), requests, weights


def write_config_files(
    out: Path, network: Network, tuning: SpeedTuning, config: SimulationConfig, weights: Path
) -> list[Path]:
    """The .sumocfg and what it loads, in ``out``; the config first."""
    driving = tuning.driving
    additional = [
        write_vtypes(out / "vtypes.add.xml", config),
        write_speed_signs(
            out / "speeds.add.xml.gz", network, driving.begin_s, driving.traveltime_s
        ),
    ]
    if not config.meso:
        signals = write_signals(out / "signals.add.xml", network, config.signals)
        additional += [signals] if signals is not None else []
    weight_copy = write_atomic(out / weights.name, lambda t: t.write_bytes(weights.read_bytes()))
    sumocfg = write_sumocfg(
        out / "calibrated.sumocfg",
        network,
        additional,
        weight_copy,
        config.meso,
        config.meso_segment_m,
    )
    return [sumocfg, *additional, weight_copy]


def write_calibrated_config(
    calibration_dir: str | Path,
    method: str,
    out_dir: str | Path,
    config: SimulationConfig = SimulationConfig(),
    begin_s: float | None = None,
    end_s: float | None = None,
    net_file: str | Path | None = None,
    options: TuningOptions = TuningOptions(),
) -> dict:
    """Tune the driving speeds of a calibration's ``method`` on its recorded trips and write
    ``calibrated.sumocfg`` with what it loads, and ``replay.json``, into ``out_dir``.

    ``config`` gives SUMO's mode (``meso``), signals and driver; ``begin_s``/``end_s`` the
    window (default: every period with trips). Returns the report written to ``replay.json``:
    the tuning's rounds and the check of the written config with plain ``sumo``. Nothing is
    written if the tuning fails.
    """
    network, traveltimes, requests, weights = calibration_inputs(calibration_dir, method, net_file)
    t = requests.request_time_s.to_numpy()
    begin = float(t.min()) if begin_s is None else begin_s
    end = float(t.max()) + 1.0 if end_s is None else end_s
    window = replace(config, fleet=1, begin_s=begin, end_s=end).validated()
    tuning = tune_window(network, requests, traveltimes, window, options)
    out = Path(out_dir).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    # written beside OUT and checked there (the same relative paths), then moved in
    with tempfile.TemporaryDirectory(prefix=f".{out.name}.", dir=out.parent) as tmp:
        staged = Path(tmp)
        files = write_config_files(staged, network, tuning, config, weights)
        report = tuning.report()
        kept = pd.concat([p.kept for p in tuning.periods], ignore_index=True)
        checked = check_config(staged / "calibrated.sumocfg", kept, config.seed)
        report["config_check"] = replay_table(checked)
        report["files"] = [f.name for f in files]
        files.append(write_text_atomic(staged / "replay.json", json.dumps(report, indent=2) + "\n"))
        out.mkdir(exist_ok=True)
        for f in files:
            os.replace(f, out / f.name)
    return report
