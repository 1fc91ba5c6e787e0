"""sumo-scaling: data-driven spatio-temporal scaling of SUMO travel times from taxi trips.

Two halves on a small shared core:

- :mod:`sumo_scaling.core`: the network (netconvert, arrays), trip records, placing trips on the
  network (matching, shortest-distance routing), GeoJSON, time of day, SUMO file formats
  (weight files, tripinfo) and atomic output files.
- :mod:`sumo_scaling.calibration`: periods -> fits (MFM, SSM, ASM, RSM, fill) -> evaluation ->
  outputs and plots; :func:`calibrate` runs the pipeline.
- :mod:`sumo_scaling.fleet`: requests -> the operator (dispatching, rebalancing) -> the libsumo
  simulation and its KPIs, checked by the replay and swept over fleet sizes and networks; the
  same times and requests as FleetPy input.

:mod:`sumo_scaling.scenario` holds what a run does (read from a scenario file or a command line,
every setting defined once in the config dataclasses, see :mod:`sumo_scaling.options`),
:mod:`sumo_scaling.run` runs it, and :mod:`sumo_scaling.cli` is the command line over both.
"""

from .calibration.config import CalibrationConfig
from .calibration.outputs import factor_table, write_outputs
from .calibration.pipeline import Calibration, calibrate
from .calibration.rsm import RsmOptions
from .calibration.scoring import evaluate_weights
from .core.errors import InputError
from .core.layouts import TLC_2016_COLUMNS
from .core.network import Network, build_network, load_network
from .core.placement import PlacementOptions
from .core.results import CalibrationResult, FleetResult
from .core.trips import TripFilter, read_trips
from .core.weights import TravelTimes
from .core.zones import load_zone_map
from .fleet.config import OperatorParams, SimulationConfig
from .fleet.fleetpy import export_fleetpy, write_fleetpy
from .fleet.requests import build_requests
from .fleet.simulation import simulate
from .run import run_calibration, run_evaluation, run_fleet, run_scenario
from .scenario import Scenario, load_scenario, save_scenario

__version__ = "0.1.0"
__all__ = [
    "Calibration",
    "CalibrationConfig",
    "CalibrationResult",
    "FleetResult",
    "InputError",
    "Network",
    "OperatorParams",
    "PlacementOptions",
    "RsmOptions",
    "Scenario",
    "SimulationConfig",
    "TLC_2016_COLUMNS",
    "TravelTimes",
    "TripFilter",
    "build_network",
    "build_requests",
    "calibrate",
    "evaluate_weights",
    "export_fleetpy",
    "factor_table",
    "load_network",
    "load_scenario",
    "load_zone_map",
    "read_trips",
    "run_calibration",
    "run_evaluation",
    "run_fleet",
    "run_scenario",
    "save_scenario",
    "simulate",
    "write_fleetpy",
    "write_outputs",
]
