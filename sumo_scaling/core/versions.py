"""Versions of the installed packages a result depends on, recorded with the outputs."""

from __future__ import annotations

from importlib import metadata

#: Distributions whose versions can change a result: SUMO, the solvers, the Parquet writer.
PACKAGES = (
    "sumo-scaling",
    "eclipse-sumo",
    "libsumo",
    "sumolib",
    "numpy",
    "scipy",
    "pandas",
    "cvxpy",
    "clarabel",
    "highspy",
    "pyarrow",
)


def package_versions(packages: tuple[str, ...] = PACKAGES) -> dict[str, str | None]:
    """Installed version of each distribution in ``packages``, None where it is not installed."""
    versions: dict[str, str | None] = {}
    for name in packages:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions
