"""sumo-scaling: data-driven spatio-temporal scaling of SUMO travel times from taxi trips.

Pipeline, one module per stage: :mod:`network` (netconvert, arrays) -> :mod:`trips` (read, clean)
-> :mod:`matching` (candidate edges) -> :mod:`routing` (shortest-distance routes) -> :mod:`periods`
-> :mod:`fitting` (MFM, SSM, ASM, fill) -> :mod:`evaluation` -> :mod:`weights` and :mod:`plots`;
:mod:`calibrate` runs them in order and :mod:`scenario` reads scenario files. The fleet
simulation: :mod:`requests` -> :mod:`controller` (the operator) -> :mod:`simulation` (libsumo),
checked by :mod:`replay` and swept over fleet sizes and networks by :mod:`sweep`.
"""

from .calibrate import Calibration, CalibrationConfig, calibrate, factor_table, write_outputs
from .errors import InputError
from .network import Network, build_network, load_network
from .requests import build_requests
from .scenario import Scenario, load_scenario, run_scenario
from .simulation import SimulationConfig, TravelTimes, simulate
from .trips import TLC_2016_COLUMNS, TripFilter, read_trips

__version__ = "0.1.0"
__all__ = [
    "Calibration",
    "CalibrationConfig",
    "InputError",
    "Network",
    "Scenario",
    "SimulationConfig",
    "TLC_2016_COLUMNS",
    "TravelTimes",
    "TripFilter",
    "build_network",
    "build_requests",
    "calibrate",
    "factor_table",
    "load_network",
    "load_scenario",
    "read_trips",
    "run_scenario",
    "simulate",
    "write_outputs",
]
