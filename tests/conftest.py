from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))

from synthetic import geo_grid  # noqa: E402

from sumo_scaling.core.network import build_network  # noqa: E402


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--all", action="store_true", help="run the slow tests too (as .ci/run)")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: a test of minutes, left out of plain `pytest`")
    if config.getoption("all"):
        config.option.markexpr = ""


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def grid_net(tmp_path_factory) -> Path:
    """6 x 6 two-way grid, 200 m blocks, 50 km/h, placed in Manhattan."""
    return geo_grid(tmp_path_factory.mktemp("grid") / "grid.net.xml")


@pytest.fixture(scope="session")
def midtown_net(tmp_path_factory) -> Path:
    """The real midtown-Manhattan OSM extract imported with the shipped netconvert options."""
    d = tmp_path_factory.mktemp("midtown")
    src = ROOT / "nets" / "midtown-manhattan"
    return build_network(
        src / "midtown-manhattan-drive_2025-01-25.osm.gz",
        net_file=d / "midtown.net.xml.gz",
        config_file=src / "netconvert.netccfg",
    )


@pytest.fixture(scope="session")
def manhattan_net() -> Path:
    src = ROOT / "nets" / "manhattan"
    return build_network(
        src / "manhattan_highways_2019-10-26.osm.gz", config_file=src / "netconvert.netccfg"
    )
