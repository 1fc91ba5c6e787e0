#!/usr/bin/env bash
# FleetPy's own virtual environment, from PyPI packages (FleetPy is no dependency of
# sumo-scaling). Usage: benchmarks/make_fleetpy_venv.sh [VENV] (default benchmarks/.fleetpy-venv)
set -euo pipefail
VENV=${1:-"$(dirname "$0")/.fleetpy-venv"}
python3 -m venv "$VENV"
"$VENV/bin/pip" install --quiet numpy pandas scipy shapely geopandas dill tqdm pyyaml rtree \
    pyproj cython setuptools
echo "FleetPy environment ready: $VENV"
